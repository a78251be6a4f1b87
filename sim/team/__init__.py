"""The simulated robot team: an LWR 4+ arm model, the N-arm scene and the MuJoCo team.

``sim.team.scene.build_scene`` builds a scene; ``sim.team.mujoco_team.MujocoTeam`` implements
``host.team.interface.RobotTeam`` over it.
"""

from sim.team.errors import SceneError, StepError, TeamSimError

__all__ = ["SceneError", "StepError", "TeamSimError"]
