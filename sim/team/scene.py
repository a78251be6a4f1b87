"""Scene generator: N = 2..8 LWR arms on a circle around a table, facing one shared object.

Layout (world frame, z up): arm i's base stands on the floor at
``centre + radius·(cos θ_i, sin θ_i, 0)`` with θ_i = π/2 + 2π i / N (so for N = 2 the arms face
each other along y, as in the paper's experiment (iii)), its base x axis pointing at the centre.
The object (a box for up to four arms, an upright cylinder for more, or as configured) rests
on a table at the centre. Only the pads, the object, the table and the floor collide: pads
touch the object (and each other),
the object touches the table and the floor, the links touch nothing.

The initial configuration of each arm puts its pad tip on the horizontal ray from the object's
centre towards the arm's base, at ``gap`` from the object's surface, the tool z axis (the
inward normal n̂_i) pointing at the object's vertical axis. It is solved numerically at build
time (damped least squares with a posture bias, several seeds; see :func:`solve_home`) and
stored as the keyframe ``home``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim.team.errors import SceneError
from sim.team.lwr import ArmParams, actuator_xml, arm_xml, sensor_xml

N_MIN, N_MAX = 2, 8
#: Contact softness of every geom (MuJoCo solref: time constant [s], damping ratio; solimp):
#: the stiff-contact range, a 15 N squeeze indents the pad ≈ 1 mm.
SOLREF = (0.005, 1.0)
SOLIMP = (0.95, 0.99, 0.001)


@dataclass(frozen=True)
class SceneConfig:
    """Everything that defines a scene (SI units)."""

    n_robots: int = 2  # number of arms, 2..8
    radius: float = 0.73  # arm base distance from the centre [m]
    #: "box", "cylinder" (upright), or None: the box for N ≤ 4 and the cylinder of the same
    #: diameter for N ≥ 5 (six or eight pads on a circle meet a box's four faces obliquely or
    #: at its edges, where neighbouring pads slide into each other); see ``shape``
    object_shape: str | None = None
    object_size: tuple[float, float, float] = (0.2, 0.2, 0.2)  # box full sizes / cyl (d, d, h) [m]
    object_mass: float = 0.5  # [kg]
    object_friction: tuple[float, float, float] = (1.0, 0.02, 0.001)  # sliding, torsional, rolling
    object_height: float = 0.61  # object centre above the floor when on the table [m]
    table_size: tuple[float, float] = (0.16, 0.16)  # table top full sizes x, y [m] (inside grasp)
    gap: float = 0.01  # initial pad tip → object surface distance [m]
    timestep: float = 0.0005  # physics step [s]
    arm: ArmParams = field(default_factory=ArmParams)
    #: Contact model of the grasp (see ``scene_xml`` and docs/experiments.md, "The creep").
    #: Time constant [s] of the pad–object contacts' friction rows (MuJoCo ``solreffriction``
    #: of an explicit pair per pad): MuJoCo holds a sticking contact only through a velocity
    #: feedback of rate 2/(d_max τ) on the slip, so that a slip acceleration a it does not
    #: model (the J̇ q̇ of a moving arm's pad, the regularisation of the soft friction) leaves
    #: a steady slip a d_max τ / 2. Two physics steps (1 ms) is the smallest τ MuJoCo keeps
    #: stable; None: the pads' contacts take the geoms' solref (0.005 s) and priority.
    pad_friction_timeconst: float | None = 0.001
    #: Iterations of MuJoCo's noslip solver (0: off): a second pass over every friction row
    #: without the soft-constraint regularisation, so that a contact inside its friction cone
    #: does not creep under a steady tangential load (and a joint's Coulomb friction holds it
    #: at rest instead of letting it creep).
    noslip_iterations: int = 10
    #: MuJoCo's ratio of frictional to normal constraint impedance (elliptic cones): the soft
    #: friction's regularisation falls as 1 / impratio, and with it the creep of a contact
    #: under a steady tangential load
    impratio: float = 10.0

    def __post_init__(self) -> None:
        if not N_MIN <= self.n_robots <= N_MAX:
            raise SceneError(f"n_robots={self.n_robots}: allowed {N_MIN}..{N_MAX}")
        if self.object_shape not in (None, "box", "cylinder"):
            raise SceneError(f"object_shape={self.object_shape!r}: allowed 'box', 'cylinder' "
                             "or None (box for N <= 4, cylinder for N >= 5)")
        if self.object_mass <= 0 or min(self.object_size) <= 0:
            raise SceneError(
                f"object_mass={self.object_mass}, object_size={self.object_size}: must be > 0"
            )
        if not 0 < self.timestep <= 1e-3:
            raise SceneError(f"timestep={self.timestep}: allowed (0, 1e-3] s")
        if self.gap < 0:
            raise SceneError(f"gap={self.gap}: must be >= 0 m")
        tc = self.pad_friction_timeconst
        if tc is not None and not (isinstance(tc, int | float) and 2 * self.timestep <= tc <= 1.0):
            raise SceneError(f"pad_friction_timeconst={tc!r}: allowed None or a time in "
                             f"[2 timestep = {2 * self.timestep:g}, 1] s (MuJoCo is unstable "
                             "below two physics steps)")
        if not (isinstance(self.impratio, int | float) and 1 <= self.impratio <= 1000):
            raise SceneError(f"impratio={self.impratio!r}: allowed a number in [1, 1000]")
        if not (isinstance(self.noslip_iterations, int) and 0 <= self.noslip_iterations <= 1000):
            raise SceneError(f"noslip_iterations={self.noslip_iterations!r}: allowed an "
                             "integer in 0..1000")

    def base_angles(self) -> np.ndarray:
        """θ_i [rad] of each arm's base around the centre, shape (N,)."""
        n = self.n_robots
        return math.pi / 2 + 2 * math.pi * np.arange(n) / n

    @property
    def shape(self) -> str:
        """The object's shape: ``object_shape``, or box for N ≤ 4 and cylinder for N ≥ 5."""
        if self.object_shape is not None:
            return self.object_shape
        return "box" if self.n_robots <= 4 else "cylinder"

    def surface_distance(self, theta: float) -> float:
        """Distance [m] from the object's vertical axis to its side along direction θ."""
        if self.shape == "cylinder":
            return 0.5 * self.object_size[0]
        hx, hy = 0.5 * self.object_size[0], 0.5 * self.object_size[1]
        c, s = abs(math.cos(theta)), abs(math.sin(theta))
        return min(hx / c if c > 1e-9 else math.inf, hy / s if s > 1e-9 else math.inf)


@dataclass(frozen=True)
class Scene:
    """A compiled scene: the model, its config, names and the home configuration."""

    config: SceneConfig
    model: mujoco.MjModel
    xml: str
    prefixes: tuple[str, ...]  # arm name prefixes, "r0_" …
    q_home: np.ndarray  # (N, 7) [rad]
    targets: np.ndarray  # (N, 3) pad tip targets at home [m]

    @property
    def n_robots(self) -> int:
        return self.config.n_robots


def scene_xml(cfg: SceneConfig) -> str:
    """The MJCF text of a scene (no keyframe)."""
    n = cfg.n_robots
    thetas = cfg.base_angles()
    arms, acts, sens = [], [], []
    for i in range(n):
        pre = f"r{i}_"
        th = float(thetas[i])
        bx, by = cfg.radius * math.cos(th), cfg.radius * math.sin(th)
        yaw = math.degrees(th + math.pi)  # base x axis points at the centre
        arms.append(
            f'<body name="{pre}base" pos="{bx:.6f} {by:.6f} 0" euler="0 0 {yaw:.6f}">'
            f'<geom type="cylinder" size="0.08 0.05" pos="0 0 0.05" contype="0" conaffinity="0" '
            f'group="1" rgba="0.4 0.4 0.4 1"/>'
            + arm_xml(pre, cfg.arm)
            + "</body>"
        )
        acts.append(actuator_xml(pre))
        sens.append(sensor_xml(pre))
    sx, sy, sz = cfg.object_size
    fr = " ".join(f"{f:g}" for f in cfg.object_friction)
    if cfg.shape == "box":
        ogeom = f'type="box" size="{sx / 2} {sy / 2} {sz / 2}"'
    else:
        ogeom = f'type="cylinder" size="{sx / 2} {sz / 2}"'
    half_h = sz / 2
    table_top = cfg.object_height - half_h
    tx, ty = cfg.table_size
    _solimp = " ".join(f"{x:g}" for x in SOLIMP)
    pairs = ""
    if cfg.pad_friction_timeconst is not None:
        # an explicit pair per pad: the pad's own friction and condim (as its priority gives
        # them to the dynamic contact), the default softness in the normal direction and the
        # friction rows' own time constant; MuJoCo then drops the dynamic pad–object contact
        mu, tors, roll = cfg.arm.friction
        pairs = "<contact>" + "".join(
            f'<pair geom1="r{i}_pad" geom2="object" condim="{cfg.arm.condim}" '
            f'friction="{mu:g} {mu:g} {tors:g} {roll:g} {roll:g}" solref="{SOLREF[0]:g} '
            f'{SOLREF[1]:g}" solimp="{_solimp}" '
            f'solreffriction="{cfg.pad_friction_timeconst:g} 1"/>'
            for i in range(n)) + "</contact>"
    # contype/conaffinity: pads (1,1), object (1,3), table and floor (2,2):
    # pad–object, pad–pad, object–table, object–floor collide; pad–table/floor do not.
    return f"""<mujoco model="lwr_team_{n}">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="{cfg.timestep}" integrator="implicitfast" cone="elliptic"
          impratio="{cfg.impratio:g}" noslip_iterations="{cfg.noslip_iterations}"
          gravity="0 0 -9.81"/>
  <size memory="8M"/>
  <visual><global offwidth="1280" offheight="960"/></visual>
  <default><geom solref="{SOLREF[0]:g} {SOLREF[1]:g}" solimp="{_solimp}"/></default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" contype="2" conaffinity="2"
          rgba="0.85 0.85 0.85 1"/>
    <geom name="table" type="box" pos="0 0 {table_top / 2:.6f}"
          size="{tx / 2} {ty / 2} {table_top / 2:.6f}" contype="2" conaffinity="2"
          friction="0.6 0.005 0.0001" rgba="0.55 0.4 0.25 1"/>
    <body name="object" pos="0 0 {cfg.object_height + 1e-4:.6f}">
      <freejoint name="object_free"/>
      <geom name="object" {ogeom} mass="{cfg.object_mass}" condim="6" friction="{fr}"
            contype="1" conaffinity="3" rgba="0.2 0.5 0.9 1"/>
      <site name="object_c" size="0.01"/>
    </body>
    {"".join(arms)}
  </worldbody>
  {pairs}
  <actuator>{"".join(acts)}</actuator>
  <sensor>{"".join(sens)}</sensor>
</mujoco>
"""


def _look_at(z_axis: np.ndarray) -> np.ndarray:
    """Rotation (3, 3) whose z column is ``z_axis`` (horizontal) and whose x column is down."""
    z = z_axis / np.linalg.norm(z_axis)
    x = np.array([0.0, 0.0, -1.0])
    x = x - z * (x @ z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


#: IK seeds in each arm's base frame. The first two (and their mirror images) swing the elbow
#: aside and bend A6 by about 65°: away from the wrist singularity that the planar posture
#: (A6 ≈ 0.3 rad) sits next to, where yawing the pad about the vertical needs the whole arm
#: (a task-space yaw inertia of ≈ 4 kg m² instead of ≈ 0.26 kg m²). The planar ones are
#: fallbacks for other geometries.
HOME_SEEDS: tuple[tuple[float, ...], ...] = (
    (-0.55, -1.55, -0.73, -1.51, 0.45, -1.17, 0.62),
    (-0.69, -1.40, -0.94, -1.51, 0.59, -1.07, 0.83),
    (0.0, -0.6, 0.0, 1.6, 0.0, 0.9, 0.0),
    (0.0, 0.6, 0.0, -1.6, 0.0, -0.9, 0.0),
)
MIN_MARGIN = 0.3  # joint-limit margin a home pose must keep [rad]
ROT_LENGTH = 0.2  # length that scales rotation rows when scoring dexterity [m]


def solve_home(
    model: mujoco.MjModel, prefixes: tuple[str, ...], targets: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """IK for each arm's home pose: pad tip at ``targets[i]``, tool z along ``normals[i]``.

    Damped least squares on the 6D pose error from each seed of :data:`HOME_SEEDS` (and the
    mirror image of each); among the solutions that converge (position < 0.1 mm, orientation
    < 1 mrad) and keep ``MIN_MARGIN`` from every joint limit, keeps the most dexterous one:
    the largest smallest singular value of [J_p; ROT_LENGTH·J_r]. Returns q (N, 7) [rad].
    """
    data = mujoco.MjData(model)
    out = np.zeros((len(prefixes), 7))
    mirror = np.array([-1.0, 1, -1, 1, -1, 1, -1])
    seeds = [np.array(s) for s in HOME_SEEDS] + [mirror * np.array(s) for s in HOME_SEEDS]
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for i, pre in enumerate(prefixes):
        jids = [model.joint(f"{pre}A{k + 1}").id for k in range(7)]
        qadr = np.array([model.jnt_qposadr[j] for j in jids])
        dadr = np.array([model.jnt_dofadr[j] for j in jids])
        lim = model.jnt_range[jids]  # (7, 2)
        sid = model.site(f"{pre}ee").id
        R_des = _look_at(normals[i])
        best, best_score = None, -np.inf
        for seed in seeds:
            q = seed.copy()
            ok = False
            for _ in range(200):
                data.qpos[qadr] = q
                mujoco.mj_kinematics(model, data)
                mujoco.mj_comPos(model, data)
                R = data.site_xmat[sid].reshape(3, 3)
                e_p = targets[i] - data.site_xpos[sid]
                e_r = 0.5 * (np.cross(R[:, 0], R_des[:, 0]) + np.cross(R[:, 1], R_des[:, 1])
                             + np.cross(R[:, 2], R_des[:, 2]))
                mujoco.mj_jacSite(model, data, jp, jr, sid)
                J = np.vstack([jp[:, dadr], jr[:, dadr]])  # (6, 7)
                if np.linalg.norm(e_p) < 1e-4 and np.linalg.norm(e_r) < 1e-3:
                    ok = True
                    break
                dq = J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), np.concatenate([e_p, e_r]))
                q = np.clip(q + np.clip(dq, -0.2, 0.2), lim[:, 0] * 0.98, lim[:, 1] * 0.98)
            if not ok:
                continue
            margin = float(np.min(np.minimum(q - lim[:, 0], lim[:, 1] - q)))
            if margin < MIN_MARGIN:
                continue
            score = float(np.linalg.svd(np.vstack([J[:3], ROT_LENGTH * J[3:]]),
                                        compute_uv=False)[-1])
            if score > best_score:
                best, best_score = q.copy(), score
        if best is None:
            raise SceneError(
                f"home pose of arm {pre!r}: no IK solution for target {targets[i].round(3)}; "
                "allowed: a reachable target (check radius, object_height, object_size)"
            )
        out[i] = best
    return out


def build_scene(cfg: SceneConfig | None = None) -> Scene:
    """Compile the scene, solve the home configuration and add it as keyframe ``home``."""
    cfg = cfg or SceneConfig()
    xml = scene_xml(cfg)
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        raise SceneError(f"scene with n_robots={cfg.n_robots} does not compile: {exc}") from exc
    prefixes = tuple(f"r{i}_" for i in range(cfg.n_robots))
    thetas = cfg.base_angles()
    targets = np.zeros((cfg.n_robots, 3))
    normals = np.zeros((cfg.n_robots, 3))
    for i, th in enumerate(thetas):
        u = np.array([math.cos(th), math.sin(th), 0.0])  # centre → base (outward)
        targets[i] = (0.0, 0.0, cfg.object_height) + (cfg.surface_distance(th) + cfg.gap) * u
        normals[i] = -u
    q_home = solve_home(model, prefixes, targets, normals)
    # keyframe via the spec so that the XML stays the single definition
    spec = mujoco.MjSpec.from_string(xml)
    qpos = np.zeros(model.nq)
    oadr = model.jnt_qposadr[model.joint("object_free").id]
    qpos[oadr:oadr + 7] = [0, 0, cfg.object_height + 1e-4, 1, 0, 0, 0]
    for i, pre in enumerate(prefixes):
        for k in range(7):
            qpos[model.jnt_qposadr[model.joint(f"{pre}A{k + 1}").id]] = q_home[i, k]
    key = spec.add_key()
    key.name = "home"
    key.qpos = qpos
    model = spec.compile()
    return Scene(cfg, model, spec.to_xml(), prefixes, q_home, targets)
