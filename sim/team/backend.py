"""The MuJoCo team as a back end: its configuration and the one place it is built.

The host's table of team back ends (``host.session.teams.TEAMS``) names this module; the
session, the experiments and the benchmarks build their team through :func:`open_team`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from sim.team.errors import SceneError
from sim.team.mujoco_team import MujocoTeam, SensorNoise
from sim.team.scene import SceneConfig, build_scene

__all__ = ["MujocoTeamConfig", "open_team", "PICK_AND_PLACE_TABLE"]

#: The table of the pick-and-place sessions (``run``, ``demo``, experiment (iv)) [m]: large
#: enough that the place position (10 cm, 5 cm from the pick) is still on it; the scene's
#: default 16 cm table sits inside the grasp only, which experiments (i)–(iii) want.
PICK_AND_PLACE_TABLE = (0.6, 0.6)


@dataclass(frozen=True)
class MujocoTeamConfig:
    """A simulated LWR 4+ team (SI units)."""

    scene: SceneConfig = field(default_factory=SceneConfig)  # arms, object, table, physics
    control_dt: float = 1e-3  # control period [s]: a whole number of physics steps
    noise: SensorNoise | None = None  # wrist F/T noise and bias; None: SensorNoise()'s default
    seed: int = 0  # seed of the noise and bias

    def __post_init__(self) -> None:
        if not isinstance(self.scene, SceneConfig):
            raise SceneError(f"MujocoTeamConfig.scene = {self.scene!r}; allowed: a SceneConfig")
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool)):
            raise SceneError(f"MujocoTeamConfig.seed = {self.seed!r}; allowed: an integer")

    @classmethod
    def pick_and_place(cls, n_robots: int, *, seed: int = 0,
                       noise: SensorNoise | None = None) -> MujocoTeamConfig:
        """The team of the teleoperated pick and place: N arms, the large table."""
        return cls(scene=SceneConfig(n_robots=n_robots, table_size=PICK_AND_PLACE_TABLE),
                   noise=noise, seed=seed)


def open_team(cfg: MujocoTeamConfig) -> MujocoTeam:
    """Build the scene and the team of ``cfg``."""
    return MujocoTeam(build_scene(cfg.scene), control_dt=cfg.control_dt, noise=cfg.noise,
                      seed=cfg.seed)
