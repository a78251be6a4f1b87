"""The paper's experiments (i)–(iii) (Sec. IV; docs/experiments.md) on the simulated LWR team.

The object is a 0.2 m box for N ≤ 4 and an upright cylinder of 0.2 m diameter for N ≥ 5
(``object_shape``): a box has four faces, and six or eight pads on a circle meet it obliquely
or at its edges, where neighbouring pads slide into each other.

Every experiment runs the paper's controller (``host.controller.team_controller``, the gains
of Sec. IV-A) at 1 kHz over :class:`sim.team.mujoco_team.MujocoTeam`, with the wrist-sensor
noise on by default (``FT_NOISE``) and the object unknown to the controller (M_c is the team's
own inertia). The controller reads the wrist wrenches only after its tare, and carries what a
real controller adds (each can be switched off in :class:`ExperimentConfig`): an identified
joint friction model (``friction_identified``) and the object's measured load fed forward
(``load_compensation``, :class:`host.controller.grasp.LoadCompensation`).

Phases (t = sim time; t = 0 is the start of the paper's window):

(i), (ii): grasp, then the profile.
  1. latch the grasp frame at the home pose (pads at ``gap`` from the object); hold still for
     ``tare_time`` and tare the wrist sensors (mean wrench → bias; noise → contact threshold);
  2. close: each pad moves inward at ``close_speed`` along its normal n̂_i (relative subtask,
     v_r,k^d = s (n̂_k − n̂_{k+1})) until a pad feels contact
     (:class:`host.controller.grasp.SqueezeSensing`: tared, filtered, held);
  3. squeeze: the relative set point is ramped to the pure squeeze of
     :func:`host.controller.grasp.squeeze_set_point` (every pad pressed with
     F = ``squeeze_per_pad``, 30 N / N by default, along its normal, the moment preload for
     N ≥ 3); settle — the grasp is made, and from
     here on every control period is recorded (the whole run);
  4. prelude (outside the paper's window): a minimum-jerk cooperative move to the profile's
     start (lift by ``lift`` and, for (i), −A_y along y so that the y stroke is centred on the
     workspace), the load compensation armed; settle (the load averaged), freeze the load
     estimate at that mean, settle;
  5. the paper's window: (i) v_c^d = a sin(2π f t), a = [0, .07, .07] m/s,
     f = [0, 1/16, 1/8] Hz for 16 s; (ii) ω_z^d = −0.07 sin(2π t / 6) rad/s for 12 s (two
     periods; the first period's mean is reported too).
     v̇_c^d is fed forward (the analytic derivative), as M_c v̇_c^d in (20).

(iii): relative approach and hold.
  1. latch at the home pose, the pads ``gap_iii`` = 5 cm from the object; tare;
  2. approach: each end effector at 0.05 m/s along its normal (±0.05 m/s in y for N = 2;
     the pairs' v_r,k^d and the centroid's v_c^d = Σ P_i v_i), a pad that feels contact
     waiting for the others; once every pad touches, all approach until the largest filtered
     squeeze reaches the impact force (``impact_force_iii``: 2 F, the paper's 30 N at N = 2);
  3. hold: a fixed relative set point p_r,k^d = p_r,k(impact) + (F/k_r) Σ_{i≤k} n̂_i
     (F = ``squeeze_per_pad``, with the same moment preload as above), v_r^d = 0; the
     "energy stored in the virtual stiffness" holds the grasp;
  4. manipulation: the cooperative subtask lifts the object (v_c,z^d = 0.07 sin(2π t / 8) for
     4 s, then holds), the load compensation following the load, so that the relative error
     measures the decoupling.

Each result reports the paper's metrics on the paper's window (:data:`WINDOWS`), the same on
the whole run after the grasp (``*_whole_run``), whether the object reached its target, the
pads' true contact forces (evaluation only), the goals and a list of ``failures``.

Relative velocities are reported along each pair's line u_k = (p_k − p_{k+1}) / ‖·‖ at the
latch (for N = 2, the y axis: the paper's Fig. 8).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np

from host.controller import quaternion as quat
from host.controller.friction import FrictionCompensation
from host.controller.grasp import (
    LoadCompensation,
    SqueezeSensing,
    closing_pattern,
    squeeze_set_point,
)
from host.controller.reference import ReferenceIntegrator
from host.controller.team_controller import ControlOutput, TeamController
from host.controller.tick import ControlTick
from host.experiments import figures
from host.experiments.config import (
    A_I,
    F_I,
    PHASE_MOVE,
    PHASE_WINDOW,
    TARGET_TOL_M,
    TARGET_TOL_RAD,
    ExperimentConfig,
    ExperimentError,
    min_jerk,
    profile_i,
    profile_ii,
    profile_iii_manip,
)
from host.experiments.judge import failures, figure_series, goal_check, measure
from host.team.interface import TeamObservation
from sim.team.backend import MujocoTeamConfig, open_team
from sim.team.mujoco_team import MujocoTeam, SensorNoise
from sim.team.scene import SceneConfig

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------- the loop
class _Recorder:
    """Column store of per-tick samples."""

    def __init__(self) -> None:
        self.cols: dict[str, list] = {}

    def add(self, **kw: object) -> None:
        for k, v in kw.items():  # every value is a fresh array or a scalar: no copy needed
            self.cols.setdefault(k, []).append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=float) for k, v in self.cols.items()}


class _Run:
    """Team + controller + reference, stepped one control period at a time."""

    def __init__(self, cfg: ExperimentConfig, gap: float,
                 progress: Callable[[float], None] | None, total_time: float) -> None:
        self.cfg = cfg
        noise = cfg.ft_noise if cfg.noise else SensorNoise.off()
        self.team = open_team(MujocoTeamConfig(
            scene=SceneConfig(n_robots=cfg.n_robots, object_mass=cfg.object_mass,
                              timestep=cfg.timestep, gap=gap, arm=cfg.arm,
                              object_shape=cfg.object_shape, **dict(cfg.scene_options)),
            control_dt=1e-3, noise=noise, seed=cfg.seed))
        self.dt = self.team.dt
        fi = cfg.friction_identified
        self.ctl = TeamController(cfg.n_robots, cfg.gains, FrictionCompensation(
            coulomb=fi * cfg.arm.frictionloss, viscous=fi * cfg.arm.damping,
            measured=cfg.friction_measured, adapt_rate=cfg.friction_adapt_rate,
            adapt_range=cfg.friction_adapt_range))
        obs = self.team.observe()
        self.ref0 = self.ctl.latch(obs)
        self.load = LoadCompensation(cfg.load_cutoff_hz) if cfg.load_compensation else None
        #: the one control tick (host.controller.tick), as the session runs it
        self.ctick = ControlTick(self.team, self.ctl, self.ctl.integrator(self.ref0), obs,
                                 self.load)
        self.integ: ReferenceIntegrator = self.ctick.integrator
        R = quat.to_matrix(obs.quat)  # (N, 3, 3)
        self.n_hat = R[:, :, 2].copy()  # tool z = inward normals at home (N, 3)
        p = obs.p
        d = p[:-1] - p[1:]
        self.u_pair = d / np.linalg.norm(d, axis=1, keepdims=True)  # (N−1, 3)
        self.rec = _Recorder()
        self.progress = progress
        self.total_steps = max(1, int(round(total_time / self.dt)))
        self.k = 0
        self.obj_rel: np.ndarray | None = None  # object centre in the cooperative frame
        self.sense = SqueezeSensing(cfg.n_robots, self.dt, threshold=cfg.contact_force)
        self.sensed = np.zeros(cfg.n_robots)  # tared, filtered squeeze of each pad [N]
        self.contact_true: bool | None = None  # did a pad touch when contact was detected
        self.rec_phase: int | None = None  # record every tick with this phase once set
        self.t_window0 = 0.0  # start of the paper's window (t = 0 of the series) [s]
        self.grasp0: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.viewer = _open_viewer(self.team) if cfg.viewer else None
        self.limits = self.team.limits()

    @property
    def obs(self) -> TeamObservation:
        """The newest observation (wrist tare applied): what the next tick's law reads."""
        return self.ctick.obs

    @property
    def out(self) -> ControlOutput | None:
        return self.ctick.out

    @property
    def h_bias(self) -> np.ndarray:
        """The wrist F/T tare subtracted from h^m (N, 6) [N; N m]."""
        return self.ctick.h_bias

    # one control period
    def tick(self, v_c_d: np.ndarray | None = None, dv_c_d: np.ndarray | None = None,
             v_r_d: np.ndarray | None = None) -> ControlOutput:
        out = self.ctick.step(v_c_d=v_c_d, dv_c_d=dv_c_d, v_r_d=v_r_d).out
        self.sensed = self.sense.update(self.squeeze())
        self.k += 1
        if self.rec_phase is not None:
            self.record(self.rec_phase, True)
        if self.progress is not None and self.k % 100 == 0:
            self.progress(min(self.k / self.total_steps, 1.0))
        if self.viewer is not None and self.k % 20 == 0:
            self.viewer.sync()
        return out

    def squeeze(self) -> np.ndarray:
        """Measured squeeze of each pad along its normal, −h_m,i · n̂_i [N] (N,)."""
        return -np.einsum("ni,ni->n", self.obs.h_m[:, :3], _tool_z(self.obs.quat))

    def v_r_pair(self) -> np.ndarray:
        """Relative velocity along each pair's line (N−1,) [m/s] (from the last step)."""
        out = self._out()
        return np.einsum("ki,ki->k", out.v_r[:, :3], self.u_pair)

    def _out(self) -> ControlOutput:
        if self.out is None:
            raise ExperimentError("internal: the controller has not stepped yet (no output)")
        return self.out

    def hold_state(self) -> None:
        """The grasp is made: remember where the object sits in the cooperative frame (drop
        detection) and where it and the cooperative set point are (target check)."""
        out = self._out()
        p_o, q_o = self.team.object_pose()
        self.obj_rel = _mat(out.q_c).T @ (p_o - out.p_c)
        ref = self.integ.reference
        self.grasp0 = (p_o, q_o, ref.p_c_d.copy(), ref.q_c_d.copy())

    def target_error(self) -> tuple[float, float]:
        """How far the object ended from where it was sent: the object's displacement since
        the grasp against the cooperative set point's (position [m], rotation [rad])."""
        if self.grasp0 is None:
            return math.inf, math.inf
        p0, q0, pd0, qd0 = self.grasp0
        p1, q1 = self.team.object_pose()
        ref = self.integ.reference
        e_p = float(np.linalg.norm((p1 - p0) - (ref.p_c_d - pd0)))
        # object rotation since the grasp against the set point's: both as world-frame rotations
        r_obj = quat.mul(q1[None], quat.conj(q0[None]))
        r_set = quat.mul(ref.q_c_d[None], quat.conj(qd0[None]))
        d = quat.normalize(quat.mul(r_obj, quat.conj(r_set)))[0]
        e_r = float(2.0 * math.atan2(np.linalg.norm(d[1:]), abs(d[0])))
        return e_p, e_r

    def object_offset(self) -> float:
        if self.obj_rel is None or self.out is None:
            return 0.0
        p_o, _ = self.team.object_pose()
        return float(np.linalg.norm(p_o - (self.out.p_c + _mat(self.out.q_c) @ self.obj_rel)))

    def record(self, phase: int, held: bool) -> None:
        """One sample (absolute sim time; shifted to the paper's window at the end)."""
        out, ref = self._out(), self.integ.reference
        p_o, _ = self.team.object_pose()
        slip, rate = self.team.pad_contact_motion()  # evaluation only
        self.rec.add(
            t=self.obs.t, phase=phase, held=held,
            v_c=out.v_c, v_c_d=ref.v_c_d, v_r=self.v_r_pair(), e_c=out.e_c,
            v_r_d=np.einsum("ki,ki->k", ref.v_r_d[:, :3], self.u_pair),
            e_vr=(out.v_r[:, :3] - ref.v_r_d[:, :3]).ravel(),
            squeeze=float(np.mean(self.sensed)), pad_force=self.team.pad_contact_forces(),
            obj_z=p_o[2], obj_offset=self.object_offset(),
            on_support=self.team.object_on_support(), v_obj=self.team.object_velocity(),
            pad_slip_v=slip, pad_normal_rate=rate,
            margin=self.limits.margin(self.obs.q),
        )

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
            self.viewer = None


def _tool_z(q: np.ndarray) -> np.ndarray:
    """z column of the rotation of each unit quaternion (N, 4) wxyz → (N, 3)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)


def _mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of one unit quaternion (4,) wxyz."""
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, np.ascontiguousarray(q, dtype=float))
    return out.reshape(3, 3)


def _open_viewer(team: MujocoTeam):
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        log.warning("--viewer: no display (DISPLAY/WAYLAND_DISPLAY unset); running headless")
        return None
    try:
        import mujoco.viewer

        return mujoco.viewer.launch_passive(team.model, team.data)
    except Exception as exc:  # noqa: BLE001 - a viewer failure must not stop the run
        log.warning("--viewer: could not open the MuJoCo viewer (%s); running headless", exc)
        return None


def _tare(run: _Run) -> None:
    """Hold still with the pads in free space and tare the wrist readings: the mean wrench
    becomes the bias subtracted from h_m from now on; the squeeze sensing sets its contact
    threshold from the spread of the tared samples."""
    n = max(10, int(round(run.cfg.tare_time / run.dt)))
    h = []
    for _ in range(n):
        run.tick()
        h.append(run.obs.h_m.copy())
    hs = np.asarray(h)  # (n, N, 6)
    run.ctick.h_bias = run.h_bias + hs.mean(axis=0)
    z = _tool_z(run.obs.quat)
    for x in hs - hs.mean(axis=0):
        run.sense.tare_sample(-np.einsum("ni,ni->n", x[:, :3], z))
    run.sense.tare()


def _establish_grasp(run: _Run) -> None:
    """Tare, close along the normals until a pad feels contact (tared, filtered, held),
    ramp the squeeze set point, settle."""
    cfg = run.cfg
    _tare(run)
    vr_close = np.zeros((cfg.n_robots - 1, 6))
    vr_close[:, :3] = cfg.close_speed * closing_pattern(run.n_hat)
    t_max = 3.0 * (cfg.gap + 0.02) / cfg.close_speed + 1.0
    t0 = run.obs.t
    while not np.any(run.sense.contact):
        run.tick(v_r_d=vr_close)
        if run.obs.t - t0 > t_max:
            raise ExperimentError(f"grasp: no contact within {t_max:.1f} s of closing "
                                  f"(threshold {run.sense.threshold:.2f} N)")
    run.contact_true = bool(np.any(run.team.pad_contact_forces() > 0))  # evaluation only
    _set_squeeze(run, cfg.squeeze_per_pad, cfg.squeeze_ramp)
    t1 = run.obs.t
    while run.obs.t - t1 < cfg.settle:
        run.tick()
    run.hold_state()
    run.rec_phase = PHASE_MOVE  # from here on every tick is recorded: the whole run after it


def _squeeze_set_point(run: _Run, force: float) -> tuple[np.ndarray, np.ndarray]:
    """x_r^d of a pure squeeze from the current state: every pad pressed with ``force`` along
    its normal and no moment on any pad (:func:`squeeze_moments`). Returns p_r^d (N−1, 3)
    and q_r^d (N−1, 4): p_r^d = p_r + (F/k_r) Σ_{i≤k} n̂_i, and q_r^d such that the rotational
    spring of (25) gives h_r,rot = F m_k (error −F m_k / κ_r).
    """
    out = run._out()
    g = run.cfg.gains
    p_r_d, q_r_d = squeeze_set_point(out.p_r, run.obs.quat, run.n_hat, out.r, force, g.k_r,
                                     g.kappa_r)
    return p_r_d, (run.integ.reference.q_r_d.copy() if q_r_d is None else q_r_d)


def _set_squeeze(run: _Run, force: float, ramp: float) -> None:
    """Ramp x_r^d to the pure-squeeze set point (:func:`_squeeze_set_point`) over ``ramp``
    seconds, then hold it."""
    run._out()
    cfg = run.cfg
    target, q_target = _squeeze_set_point(run, force)
    ref = run.integ.reference
    delta = target - ref.p_r_d  # (N−1, 3)
    q0 = ref.q_r_d.copy()
    # the rotation from the current to the target q_r^d, in q_r^d's own frame: q_t = q0 ⋆ D
    d_log = quat.log(quat.mul(quat.conj(q0), q_target))  # (N−1, 3) half-angle vectors
    n = max(1, int(round(ramp / run.dt)))
    vr = np.zeros((cfg.n_robots - 1, 6))
    vr[:, :3] = delta / (n * run.dt)
    for k in range(n):
        ref.q_r_d = quat.normalize(quat.mul(q0, quat.exp((k + 1) / n * d_log)))
        run.tick(v_r_d=vr)
    run.integ.command(v_r_d=np.zeros((cfg.n_robots - 1, 6)))


def _prelude(run: _Run, delta_p: np.ndarray) -> None:
    """The cooperative move to the profile's start (lift-off included), then a settle; the
    load compensation identifies the object's load from the lift on and is frozen before the
    paper's window."""
    cfg = run.cfg
    if run.load is not None:
        run.load.arm()
    lift0 = np.array([0.0, 0.0, min(cfg.liftoff, float(delta_p[2]))])
    for delta, duration, hold in ((lift0, cfg.liftoff_time, cfg.liftoff_hold),
                                  (delta_p - lift0, cfg.prelude, 0.0)):
        if duration <= 0 or not np.any(delta):
            continue
        t0 = run.obs.t
        while run.obs.t - t0 < duration:
            v, a = min_jerk(run.obs.t - t0, duration, delta)
            vc, ac = np.zeros(6), np.zeros(6)
            vc[:3], ac[:3] = v, a
            run.tick(v_c_d=vc, dv_c_d=ac)
        t1 = run.obs.t
        while run.obs.t - t1 < hold:
            run.tick(v_c_d=np.zeros(6))
    t1 = run.obs.t
    if run.load is not None:
        run.load.average()  # identified as the mean over the settle (LoadCompensation)
    while run.obs.t - t1 < cfg.settle:
        run.tick(v_c_d=np.zeros(6))
    if run.load is not None:
        run.load.freeze()
        t2 = run.obs.t
        while run.obs.t - t2 < cfg.settle:  # the frozen estimate settles in
            run.tick(v_c_d=np.zeros(6))


def _profile(run: _Run, fn: Callable[[float], tuple[np.ndarray, np.ndarray]],
             duration: float) -> None:
    """The paper's window: the profile applied from t = 0 to ``duration``."""
    n = int(round(duration / run.dt))
    run.t_window0 = run.obs.t
    run.rec_phase = PHASE_WINDOW
    for k in range(n):
        v, a = fn((k + 1) * run.dt)  # the reference is integrated to the end of the period
        run.tick(v_c_d=v, dv_c_d=a)
    run.rec_phase = None


def _total_time(cfg: ExperimentConfig) -> float:
    grasp = (cfg.gap + 0.01) / cfg.close_speed + cfg.squeeze_ramp + cfg.settle
    if cfg.name == "iii":
        return cfg.gap_iii / 0.05 + cfg.measured_duration
    return grasp + cfg.prelude + cfg.settle + cfg.measured_duration


def run_experiment(cfg: ExperimentConfig, out_dir: Path | str | None = None,
                   progress: Callable[[float], None] | None = None) -> dict:
    """Run one experiment; write its figure (PNG) into ``out_dir`` if given.

    Returns the metrics (JSON-ready dict), including ``object_dropped``, the sim and wall
    times and ``figure`` (the PNG path) when written. The raw series are under ``"_series"``
    (numpy arrays; dropped before JSON by the CLI).
    """
    wall0 = time.perf_counter()
    gap = cfg.gap_iii if cfg.name == "iii" else cfg.gap
    run = _Run(cfg, gap, progress, _total_time(cfg))
    try:
        if cfg.name == "i":
            _establish_grasp(run)
            a_y = A_I[1] / (2 * math.pi * F_I[1])  # half the y stroke [m]
            _prelude(run, np.array([0.0, -a_y, cfg.lift]))
            _profile(run, profile_i, cfg.measured_duration)
        elif cfg.name == "ii":
            _establish_grasp(run)
            _prelude(run, np.array([0.0, 0.0, cfg.lift]))
            _profile(run, profile_ii, cfg.measured_duration)
        else:
            _run_iii(run)
    finally:
        run.close()
        if progress is not None:
            progress(1.0)
    s = run.rec.arrays()
    if "t" not in s:
        raise ExperimentError(f"({cfg.name}): nothing was recorded (the run ended before it "
                              "reached its measured phase)")
    s["t"] = s["t"] - run.t_window0
    res = measure(cfg, s, run.dt)
    e_p, e_r = run.target_error()
    res["target_error_m"] = e_p
    res["target_error_rad"] = e_r
    res["target_tolerance"] = [TARGET_TOL_M, TARGET_TOL_RAD]
    res["target_reached"] = bool(e_p <= TARGET_TOL_M and e_r <= TARGET_TOL_RAD)
    res["contact_detected_on_touch"] = run.contact_true
    res["contact_threshold_n"] = run.sense.threshold
    res["ft_tare_force_n"] = np.linalg.norm(run.h_bias[:, :3], axis=1).tolist()  # per arm
    res["squeeze_set_n"] = cfg.squeeze_per_pad
    res["object_shape"] = run.team.scene.config.shape
    res.update(
        experiment=cfg.name, n_robots=cfg.n_robots, seed=cfg.seed, noise=cfg.noise,
        object_mass=cfg.object_mass, measured_duration_s=cfg.measured_duration,
        sim_time_s=round(float(run.obs.t), 3),
        wall_time_run_s=round(time.perf_counter() - wall0, 3),
        torque_clips=run.team.clip_count, mujoco_warnings=run.team.warnings(),
    )
    if out_dir is not None:
        path = Path(out_dir) / f"experiment_{cfg.name}_n{cfg.n_robots}.png"
        title = {"i": "Experiment (i): cooperative translation",
                 "ii": "Experiment (ii): cooperative rotation about z",
                 "iii": "Experiment (iii): relative approach and hold"}[cfg.name]
        title += f" — N = {cfg.n_robots}, noise {'on' if cfg.noise else 'off'}"
        fig = {"i": figures.figure_i, "ii": figures.figure_ii, "iii": figures.figure_iii}
        res["figure"] = str(fig[cfg.name](figure_series(cfg, s), path, title))
    res["goals"] = goal_check(cfg.name, res)
    res["failures"] = failures(cfg.name, res)
    res["ok"] = not res["failures"]
    res["_series"] = s
    return res


def _run_iii(run: _Run) -> None:
    cfg = run.cfg
    m = cfg.n_robots - 1
    vr = np.zeros((m, 6))
    _tare(run)
    t0 = run.obs.t
    run.t_window0 = t0
    contact = False
    # every pad approaches until it feels contact and then waits for the others; once all
    # touch, all approach together until the impact (with two pads this is the paper's
    # approach; with more, the first impact does not end the approach of pads still in the
    # air, which would leave them unloaded)
    touched = np.zeros(cfg.n_robots, dtype=bool)
    P = run.ctl.grasp.position_weights  # (N, 3, 3)
    t_max = 3.0 * cfg.gap_iii / 0.05 + 1.0
    while True:
        moving = np.ones_like(touched) if touched.all() else ~touched
        # pad velocities 0.05 n̂_i (0 while waiting) as subtask velocities: the pairs' v_r^d
        # and the centroid's v_c^d = Σ P_i v_i, so that a pad that waits stays where it is
        v_pad = 0.05 * run.n_hat * moving[:, None]  # (N, 3)
        vr[:, :3] = closing_pattern(v_pad)
        vc = np.zeros(6)
        vc[:3] = np.einsum("nij,nj->i", P, v_pad)
        run.tick(v_c_d=vc, v_r_d=vr)
        if not contact and np.any(run.sense.contact):
            contact = True
            run.contact_true = bool(np.any(run.team.pad_contact_forces() > 0))
        run.record(-1 if not contact else 0, False)
        touched |= run.sense.contact
        if touched.all() and np.max(run.sensed) >= cfg.impact_force_iii:
            break
        if run.obs.t - t0 > t_max:
            raise ExperimentError(f"(iii): no {cfg.impact_force_iii:g} N impact within "
                                  f"{t_max:.1f} s "
                                  f"(pads without contact: {np.flatnonzero(~touched).tolist()})")
    # fixed set point: the contact distance minus the squeeze depth, v_r^d = 0
    run.integ.command(v_c_d=np.zeros(6))
    ref = run.integ.reference
    ref.p_r_d, ref.q_r_d = _squeeze_set_point(run, cfg.squeeze_per_pad)
    run.integ.command(v_r_d=np.zeros((m, 6)))
    run.hold_state()
    if run.load is not None:
        run.load.arm()  # the lift is in the window: the load is followed as it is taken on
    n = int(round(cfg.measured_duration / run.dt))
    run.rec_phase = PHASE_WINDOW
    for k in range(n):
        v, a = profile_iii_manip((k + 1) * run.dt)
        run.tick(v_c_d=v, dv_c_d=a)
    run.rec_phase = None


__all__ = ["run_experiment"]
