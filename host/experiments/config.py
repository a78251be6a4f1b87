"""The configuration of the paper's experiments (i)–(iii): what is run, what is judged, and
the paper's velocity profiles (Sec. IV-A). Pure: the procedure is ``host.experiments.runner``,
the judging of a recorded run ``host.experiments.judge``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from host.controller.team_controller import Gains
from sim.team.errors import TeamSimError
from sim.team.lwr import ArmParams
from sim.team.mujoco_team import SensorNoise

EXPERIMENTS = ("i", "ii", "iii")
#: (iii): the impact error is taken from the first contact to this long after the latch [s].
IMPACT_WINDOW = 0.2
#: Phases of the recorded series: the paper's window (the profile of Sec. IV-A applied, or for
#: (iii) the manipulation phase), and the rest of the run after the grasp (lift-off, the
#: prelude move, the settles). (iii) also records its approach (−1) and impact (0).
PHASE_WINDOW, PHASE_MOVE = 1, 2
#: Where the paper defines each window (Sec. IV-A, the experiment list; Sec. IV-B).
WINDOWS = {
    "i": "the motion v_c^d = a sin(2π f t) itself, from its start to its end ('(i) ... by "
         "applying v_c^d = a sin(2π f t)'; 'the spike in error ... at the start and ... at "
         "the end of the motion'): one period of the y component, 16 s",
    "ii": "the rotation ω_z^d = a sin(2π f t) itself ('(ii) ... by applying angular "
          "velocities ω_z^d = a sin(2π f t)'): two periods, 12 s",
    "iii": "the approach ('v_r,y^d = ±0.05 m/s ... during the approach phase') and the "
           "manipulation phase ('After an impact force of 30 N is detected the manipulation "
           "phase starts and a fixed set point distance is commanded'): the lift, 5 s",
}
#: The object is where it was sent when its displacement since the grasp is within these of
#: the cooperative set point's displacement (position [m], rotation [rad]).
TARGET_TOL_M, TARGET_TOL_RAD = 0.02, 0.05
#: A pad carrying less than this normal force [N] while the object is held off its support
#: has lost contact (the drop rule's threshold).
PAD_MIN_FORCE = 0.5
#: Fewer than two pads pressing while the object is off its support fails at once (no grace
#: time: one pad cannot hold an object by friction). A single pad below PAD_MIN_FORCE while at
#: least two others press (N ≥ 3) has lost contact when it stays there for at least this long
#: [s]; shorter dips are contact chatter at a change of load (lift-off: 1–4 ms at N = 8, the
#: object's slip over the pads during them reported as ``dip_slip_path_max_m``), reported as
#: ``pad_contact_chatter_s`` and not judged. Why a grace time is physical there: the other
#: pads still hold the object (their normal forces and friction carry it), and a soft pad
#: whose load changes within a few milliseconds is a pad whose indentation (≈ 1 mm at 15 N)
#: passes through zero, not a pad that left: see docs/experiments.md.
PAD_LOSS_MIN_S = 0.01
#: The slip criterion, part of the drop rule: no pad may slide over the held object by more
#: than this in a run [m] (the path ∫ |v_slip| dt of the pad's material point over the
#: object's at their contact, MuJoCo's, evaluation only). Below the tangential displacement a
#: soft pad takes elastically before it slides as a whole (Mindlin's partial slip of a Hertz
#: contact, δ = 3 μ P / (16 G a): 1.5 mm at the paper's 15 N on the 2 cm silicone pad, 0.6 mm
#: at 3.75 N), so more than this is gross slip, not the pad's compliance; see
#: docs/experiments.md.
SLIP_MAX_M = 1e-3
#: The held squeeze of all pads together by default [N] (ExperimentConfig.squeeze_per_pad).
TOTAL_SQUEEZE = 30.0
#: The pads' mean normal force while held is within this share of the squeeze set point, and
#: every pad carries at least PAD_SHARE_MIN of the mean.
SQUEEZE_TOL, PAD_SHARE_MIN = 0.25, 1.0 / 3.0
#: The paper's numbers (Sec. IV-B), for the side-by-side table.
PAPER = {
    "i": {"velocity_error_mean": [None, 2.3e-5, 8.0e-5],
          "velocity_error_peak_start": [None, 5.2e-3, 4.4e-3],
          "velocity_error_peak_end": [None, 3.8e-3, -4.8e-3]},
    "ii": {"angular_velocity_error_mean": -8.0481e-4, "angular_velocity_error_peak": 0.017},
    "iii": {"approach_overshoot": 3.2e-2, "impact_error_peak": 5.3e-2,
            "manipulation_error_mean": 2.6e-3},
}
#: The goals: bounds on the magnitudes of the paper's Sec. IV-B figures.
GOALS: dict[str, dict[str, Any]] = {
    "i": {"velocity_error_mean": [None, 2.3e-5, 8.0e-5],
          "velocity_error_peak": [None, 5.2e-3, 4.4e-3]},
    "ii": {"angular_velocity_error_mean": 8.05e-4, "angular_velocity_error_peak": 0.017},
    "iii": {"manipulation_error_mean": 2.6e-3},
}
#: The same goals on the object's true motion (the simulator's, evaluation only): (i), (ii) the
#: object's twist against v_c^d instead of v_c = J_c v; (iii) each pad's velocity relative to
#: the object at their contact (what the relative subtask is to hold at zero) instead of v_r.
OBJECT_GOALS: dict[str, dict[str, Any]] = {
    "i": {"object_velocity_error_mean": GOALS["i"]["velocity_error_mean"],
          "object_velocity_error_peak": GOALS["i"]["velocity_error_peak"]},
    "ii": {"object_angular_velocity_error_mean": GOALS["ii"]["angular_velocity_error_mean"],
           "object_angular_velocity_error_peak": GOALS["ii"]["angular_velocity_error_peak"]},
    "iii": {"object_manipulation_error_mean": GOALS["iii"]["manipulation_error_mean"]},
}
#: The margin the runs keep on the goals, on v_c and on the object's truth alike (reported, not
#: judged): |metric| ≤ (1 − MARGIN) × bound.
MARGIN = 0.3


#: Wrist F/T imperfections of the experiments (1σ white noise per axis and 1σ of each arm's
#: constant bias): the order of the LWR's joint-torque based external wrench estimate that the
#: paper's h^m is (Sec. IV-A); see docs/experiments.md.
FT_NOISE = SensorNoise(force_std=1.0, torque_std=0.05, force_bias=2.0, torque_bias=0.1)


class ExperimentError(TeamSimError):
    """An experiment could not run as specified."""


@dataclass(frozen=True)
class ExperimentConfig:
    """One run (SI units)."""

    name: str = "i"  # "i", "ii" or "iii"
    n_robots: int = 2  # N, 2..8
    seed: int = 0  # sensor noise seed
    noise: bool = True  # wrist F/T noise and bias on (``ft_noise``)
    ft_noise: SensorNoise = field(default_factory=lambda: FT_NOISE)  # when ``noise`` is on
    duration: float | None = None  # measured phase [s]; None: 16 (i), 12 (ii), 5 (iii)
    viewer: bool = False  # open the MuJoCo viewer if a display exists
    gains: Gains = field(default_factory=Gains)
    arm: ArmParams = field(default_factory=ArmParams)  # arm dynamics (friction, damping, pad)
    object_mass: float = 0.5  # [kg]
    #: the scene's contact model (sim.team.scene.SceneConfig): None keeps the scene's default
    scene_options: tuple[tuple[str, Any], ...] = ()
    timestep: float = 0.0005  # physics step [s] (2 per 1 ms control period)
    gap: float = 0.01  # pad → object at home for (i), (ii) [m]
    gap_iii: float = 0.05  # pad → object at home for (iii) [m]
    close_speed: float = 0.05  # pad closing speed along n̂ [m/s]
    contact_force: float = 1.0  # smallest filtered, tared squeeze that counts as contact [N]
    tare_time: float = 0.2  # free-space F/T tare before closing [s]
    load_compensation: bool = True  # feed the measured object load forward (LoadCompensation)
    load_cutoff_hz: float = 2.0  # its low-pass while it identifies the load [Hz]
    #: joint friction compensation: the share of the arm's true Coulomb and viscous friction
    #: the controller's identified model has (0: off; see host.controller.friction)
    friction_identified: float = 0.8
    friction_measured: bool = True  # its Coulomb term also reads the measured q̇ (in motion)
    #: the online identification of its Coulomb coefficient, γ [N m / (rad/s) / s] (0: off)
    friction_adapt_rate: float = 5.0
    friction_adapt_range: tuple[float, float] = (0.8, 1.5)  # f̂_c within these × identified
    #: "box", "cylinder", or None: the scene's default (box for N ≤ 4, cylinder for N ≥ 5;
    #: ``sim.team.scene.SceneConfig.shape``)
    object_shape: str | None = None
    #: held squeeze per pad [N]; None: the two-arm grasp's 30 N in all shared by the N pads,
    #: 30/N (15 N at N = 2 as in the paper; see ``squeeze_per_pad``)
    squeeze: float | None = None
    squeeze_ramp: float = 0.3  # time to ramp the squeeze set point [s]
    #: (iii): squeeze that ends the approach [N]; None: twice the held squeeze (the paper's
    #: 30 N for 15 N at N = 2)
    impact_force: float | None = None
    lift: float = 0.05  # prelude lift [m]
    #: the lift-off: the first ``liftoff`` [m] of the lift in ``liftoff_time`` [s], then held
    #: ``liftoff_hold`` [s], so that the pads take the object's weight from the table slowly
    #: and the load feed-forward has identified it before the object moves (0: one move)
    liftoff: float = 0.005
    liftoff_time: float = 1.5
    liftoff_hold: float = 1.0
    prelude: float = 2.5  # prelude move duration [s]
    settle: float = 3.0  # pause after the grasp, after the prelude and after the load freeze [s]

    def __post_init__(self) -> None:
        if self.name not in EXPERIMENTS:
            raise ExperimentError(f"name={self.name!r}: allowed {EXPERIMENTS}")
        if not 2 <= self.n_robots <= 8:
            raise ExperimentError(f"n_robots={self.n_robots}: allowed 2..8")
        if self.duration is not None and not self.duration > 0:
            raise ExperimentError(f"duration={self.duration}: allowed > 0 s")
        for name in ("squeeze", "impact_force"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and 0 < v < math.inf):
                raise ExperimentError(f"{name}={v!r}: allowed None (the default) or a "
                                      "finite force > 0 N")

    @property
    def squeeze_per_pad(self) -> float:
        """The held squeeze per pad [N]: ``squeeze``, or TOTAL_SQUEEZE / N. Shared this way the
        grip's margin against the object's weight stays the two-arm grasp's (N μ F = 30 μ N),
        and so does the squeeze's effect on turning the team: measured in (ii), the lag of a
        turn grows with N F (at N = 8, 15 N per pad turns the team at half the commanded rate;
        3.75 N meets the paper's goals), which a rigid grasp would not show (pad rolling
        friction 0.05 m instead of 2e-4 m removes it); see docs/experiments.md."""
        return TOTAL_SQUEEZE / self.n_robots if self.squeeze is None else float(self.squeeze)

    @property
    def impact_force_iii(self) -> float:
        """(iii): the squeeze that ends the approach [N]."""
        return 2.0 * self.squeeze_per_pad if self.impact_force is None else float(
            self.impact_force)

    @property
    def measured_duration(self) -> float:
        if self.duration is not None:
            return float(self.duration)
        return {"i": 16.0, "ii": 12.0, "iii": 5.0}[self.name]


# ---------------------------------------------------------------------- profiles (pure)
A_I = np.array([0.0, 0.07, 0.07])  # [m/s]
F_I = np.array([0.0, 1.0 / 16.0, 1.0 / 8.0])  # [Hz]
A_II, F_II = -0.07, 1.0 / 6.0  # [rad/s], [Hz]


def profile_i(t: float) -> tuple[np.ndarray, np.ndarray]:
    """(v_c^d, v̇_c^d) of experiment (i) at t [s]: (6,), (6,)."""
    w = 2 * math.pi * F_I
    v, a = np.zeros(6), np.zeros(6)
    v[:3] = A_I * np.sin(w * t)
    a[:3] = A_I * w * np.cos(w * t)
    return v, a


def profile_ii(t: float) -> tuple[np.ndarray, np.ndarray]:
    """(v_c^d, v̇_c^d) of experiment (ii) at t [s]: ω_z = −0.07 sin(2π t/6)."""
    w = 2 * math.pi * F_II
    v, a = np.zeros(6), np.zeros(6)
    v[5] = A_II * math.sin(w * t)
    a[5] = A_II * w * math.cos(w * t)
    return v, a


def profile_iii_manip(t: float) -> tuple[np.ndarray, np.ndarray]:
    """(v_c^d, v̇_c^d) of the manipulation in (iii): a 4 s lift (z), then hold."""
    v, a = np.zeros(6), np.zeros(6)
    if 0.0 <= t < 4.0:
        w = 2 * math.pi / 8.0
        v[2] = 0.07 * math.sin(w * t)
        a[2] = 0.07 * w * math.cos(w * t)
    return v, a


def min_jerk(t: float, T: float, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration of a minimum-jerk move by ``delta`` in T [s] at t [s]."""
    if t <= 0.0 or t >= T:
        return np.zeros_like(delta), np.zeros_like(delta)
    s = t / T
    return (delta / T * (30 * s**2 - 60 * s**3 + 30 * s**4),
            delta / T**2 * (60 * s - 180 * s**2 + 120 * s**3))
