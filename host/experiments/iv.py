"""Experiment (iv): a human pick and place through the full path (paper Sec. IV, Figs. 9–10).

``thimble-host experiment iv [--robots N] [--json] [--out DIR] [--seed S] [--no-noise]
[--duration S] [--hold S] [--no-progress]`` (``--viewer`` is not used by (iv); the command is
in ``host.cli.experiment``):

- two emulated thimbles (thumb = device 1, index = device 2), each the real device service
  ``python -m pi_thimble.cli run --hardware emulated`` in its own process, Zenoh peer-to-peer
  on 127.0.0.1 with explicit free ports and multicast scouting off;
- the scripted operator (host.operators.scripted) performing approach, close, lift,
  carry, place, open, regulating its squeeze from the FSR forces to 12 N (``--hold S``: it
  holds the object still at the top of the lift S s longer);
- the MuJoCo team of N LWR arms holding a box (a cylinder for N ≥ 5), the paper's gains,
  paced to wall time;
- the session (host.session.loop) records everything into ``<out>/iv_n<N>.mcap``;
  the figures (``iv_n<N>_velocity.png``, ``iv_n<N>_force.png``, like Figs. 9 and 10) and the
  metrics (``iv_n<N>.json``) are computed from that recording (host.experiments.session_report);
- each emulated thimble writes its finger's ground truth to ``<out>/iv_n<N>_<name>.truth.csv``
  (named in the recording's metadata), against which the report gives the felt force beside
  the FSR-based figure (host.experiments.felt_truth).

Operator gains: the scripted operator uses the gains of a person adapted to the device
(``host.operators.scripted.PICK_AND_PLACE_GAINS``, where the reason is given).

The team is the pick-and-place team of the team back end (``host.session.teams``; for MuJoCo
``sim.team.backend.MujocoTeamConfig.pick_and_place``: the 0.6 m table on which the place
position is still reachable).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pi_thimble.zenoh_session import open_session

from host.experiments import felt_truth, session_report
from host.operators.base import OperatorSource
from host.operators.scripted import PICK_AND_PLACE_GAINS, ScriptedOperator, ScriptedParams
from host.recording.recorder import read_recording
from host.session.config import SessionConfig
from host.session.live_view import LiveView
from host.session.loop import Progress, TeleopSession
from host.session.runner import SessionHooks, recording_failure, run_recorded
from host.session.teams import open_team, team_config
from host.session.thimble_services import (
    ThimbleServices,
    ThimbleSpec,
    host_zenoh_config,
    open_clients,
)
from host.team.interface import RobotTeam

log = logging.getLogger(__name__)

#: Real time is kept when sim time advances at least this fast against the wall clock.
REALTIME_MIN = 0.99
#: Every pad carries at least this share of the mean pad squeeze (while manipulating).
PAD_SHARE_MIN = 1.0 / 3.0
THIMBLES = (("thumb", 1), ("index", 2))
#: the longest hold of the lifted object that ``--hold`` takes [s]
MAX_HOLD_S = 3600.0


@dataclass(frozen=True)
class PickPlaceConfig:
    """One (iv) run on this machine (SI units)."""

    n_robots: int = 2  # N
    out_dir: Path = Path("out/experiments")  # the recording, figures and metrics go here
    seed: int = 0  # sensor noise, tremor and the emulated fingers
    realtime: bool = True  # paced to the wall clock
    stem: str | None = None  # file names (None: iv_n<N>)
    noise: bool = True  # wrist F/T noise on
    finger_stiffness: float | None = None  # every emulated finger [N/m] (None: drawn)
    rendering: str = "force"  # SessionConfig.rendering
    team: str = "mujoco"  # the team back end (host.session.teams)
    operator_params: dict[str, Any] = field(default_factory=dict)  # ScriptedParams fields
    session_overrides: dict[str, Any] = field(default_factory=dict)  # SessionConfig fields
    services_dir: Path | None = None  # the device services' working directory
    hold_s: float = 0.0  # the scripted operator holds the lifted object this much longer [s]
    figures: bool = True  # draw the velocity and force figures (False: the metrics alone)


@dataclass(frozen=True)
class PickPlaceHooks:
    """What tests and the CLI add to a run."""

    progress: Callable[[Progress], None] | None = None
    #: (tests) called from a thread while the session runs; the services then run one
    #: process per thimble, so that one may be killed
    during: Callable[[TeleopSession, ThimbleServices], None] | None = None
    operator_wrapper: Callable[[OperatorSource], OperatorSource] | None = None  # a dropout
    view_factory: Callable[[RobotTeam], LiveView | None] | None = None  # --view
    tap: Callable[[Any, RobotTeam], Any] | None = None  # --ros2 (SessionHooks.tap)


@dataclass
class PickPlaceResult:
    metrics: dict[str, Any]
    summary: dict[str, Any]
    recording: Path
    wall_s: float


def run_pick_and_place(cfg: PickPlaceConfig | None = None,
                       hooks: PickPlaceHooks | None = None) -> PickPlaceResult:
    """The whole (iv) system on this machine; returns metrics, summary and the recording path.

    Two emulated thimbles (one device service for both, as on the lab's Pi; one process each
    when ``hooks.during`` may kill one), the scripted operator, the team, the recorded
    session; then the report from the recording (host.experiments.session_report).
    """
    cfg = cfg or PickPlaceConfig()
    hooks = hooks or PickPlaceHooks()
    wall0 = time.perf_counter()
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = cfg.stem or f"iv_n{cfg.n_robots}"
    rec_path = out / f"{stem}.mcap"
    team = open_team(cfg.team, team_config(cfg.team, cfg.n_robots, seed=cfg.seed,
                                           noise=None if cfg.noise else _no_noise()))
    specs = [ThimbleSpec(name, ident, seed=cfg.seed * 10 + ident,
                         finger_stiffness_n_m=cfg.finger_stiffness,
                         truth_file=truth_file(out, stem, name)) for name, ident in THIMBLES]
    params = ScriptedParams(seed=cfg.seed, finger_names=tuple(n for n, _ in THIMBLES),
                            **{**PICK_AND_PLACE_GAINS, **({"hold_s": cfg.hold_s}
                                                          if cfg.hold_s else {}),
                               **cfg.operator_params})
    operator: OperatorSource = ScriptedOperator(params, threaded=False)
    if hooks.operator_wrapper is not None:
        operator = hooks.operator_wrapper(operator)
    base = SessionConfig(realtime=cfg.realtime, rendering=cfg.rendering)
    # a long hold: the session's hard stop that much later
    scfg = replace(base, **{"max_duration_s": base.max_duration_s + params.hold_s,
                            **cfg.session_overrides})
    during = hooks.during
    services = ThimbleServices(specs, workdir=cfg.services_dir, one_process=during is None)
    truth = services.truth_paths
    try:
        services.start()
        with open_session(host_zenoh_config(services.endpoints)) as zs:
            clients = open_clients(zs, services.specs)
            try:
                summary = run_recorded(team, operator, clients, scfg, rec_path, SessionHooks(
                    progress=hooks.progress, view_factory=hooks.view_factory, tap=hooks.tap,
                    during=None if during is None else (lambda sess: during(sess, services)),
                    metadata={"experiment": "iv", "n_robots": cfg.n_robots,
                              "seed": cfg.seed, "hold_s": params.hold_s,
                              felt_truth.METADATA_KEY: felt_truth.truth_metadata(truth,
                                                                                 rec_path)}))
            finally:
                for c in clients.values():
                    c.close()
    finally:
        services.close()
        operator.close()
    m = _metrics(cfg, stem, rec_path, summary, truth)
    wall = time.perf_counter() - wall0
    m["wall_time_s"] = round(wall, 3)
    (out / f"{stem}.json").write_text(json.dumps(session_report.clean(m), indent=2) + "\n")
    return PickPlaceResult(metrics=m, summary=summary, recording=rec_path, wall_s=wall)


def truth_file(out: Path, stem: str, name: str) -> Path:
    """Where a run's emulated thimble ``name`` writes its ground truth: beside the recording."""
    return (Path(out) / f"{stem}_{name}.truth.csv").absolute()


def _no_noise() -> Any:
    from sim.team.mujoco_team import SensorNoise  # deferred: MuJoCo, only for --no-noise

    return SensorNoise.off()


#: the session's figures the (iv) metrics carry
SESSION_FIGURES = ("t_end_s", "wall_s", "realtime_factor", "max_lag_s", "operator_freezes",
                   "feedback_lost", "thimble_commands_sent", "s_d", "rendering",
                   "device_safe_s", "device_safe_s_loop", "rendering_saturated_s", "stalled_s",
                   "longest_stall_s", "late_ticks", "commands_kept_alive", "loop_busy",
                   "recording")


def _metrics(cfg: PickPlaceConfig, stem: str, rec_path: Path, summary: dict[str, Any],
             truth: dict[str, Path]) -> dict[str, Any]:
    """The report of the recording (against the thimbles' truth), the session's figures
    beside it, and the failures."""
    rec_data = read_recording(rec_path)
    m = session_report.report(rec_data, Path(cfg.out_dir), stem,
                              title=f"Experiment (iv), N = {cfg.n_robots}", truth=truth,
                              figures=cfg.figures)
    m.update(pad_share(session_report.series(rec_data)))
    m["n_robots"] = cfg.n_robots
    m["seed"] = cfg.seed
    m["recording"] = str(rec_path)
    m["finger_stiffness_n_m"] = cfg.finger_stiffness
    m["rendering"] = cfg.rendering
    m["hold_s"] = cfg.hold_s
    m["session"] = {k: summary[k] for k in SESSION_FIGURES if k in summary}
    rtf = summary.get("realtime_factor")
    m["realtime_kept"] = bool(rtf is not None and rtf >= REALTIME_MIN) if cfg.realtime else None
    m["failures"] = failures(m)
    m["ok"] = not m["failures"]
    return m


def pad_share(s: dict[str, Any]) -> dict[str, Any]:
    """Each pad's mean normal force while the object is manipulated off its support
    (``pad_force_mean_per_pad`` [N]), the smallest (``pad_force_min``) and its share of the
    mean (``pad_force_min_share``; the goal is ≥ ``PAD_SHARE_MIN``)."""
    import numpy as np

    pf = s.get("pad_forces")
    if pf is None or pf.ndim != 2 or pf.shape[0] != s["t"].shape[0]:
        return {"pad_force_mean_per_pad": None, "pad_force_min": None,
                "pad_force_min_share": None}
    sel = session_report.window(s, session_report.MANIPULATION) & ~s["on_support"]
    if not sel.any():
        return {"pad_force_mean_per_pad": None, "pad_force_min": None,
                "pad_force_min_share": None}
    per = np.mean(pf[sel], axis=0)
    mean = float(np.mean(per))
    return {"pad_force_mean_per_pad": per.tolist(), "pad_force_min": float(per.min()),
            "pad_force_min_share": float(per.min() / mean) if mean > 0 else 0.0}


def failures(m: dict[str, Any]) -> list[str]:
    """Everything that went wrong in an (iv) run, one sentence each."""
    out = []
    lost = recording_failure(m.get("session", {}))
    if lost:
        out.append(lost)
    if m.get("object_dropped"):
        out.append("the object was dropped")
    elif m.get("object_dropped") is not False:  # fails closed: not judged is not a pass
        out.append("whether the object was dropped was not judged (no object pose recorded)")
    share = m.get("pad_force_min_share")
    if share is None:
        out.append("no manipulation off the table was recorded (no pad forces to judge)")
    elif share < PAD_SHARE_MIN:
        out.append(f"uneven grasp: the smallest pad's mean squeeze is {share:.2f} of the mean "
                   f"(allowed ≥ {PAD_SHARE_MIN:.2f}; pads {m['pad_force_mean_per_pad']})")
    if m.get("realtime_kept") is False:
        busy = m["session"].get("loop_busy") or {}
        out.append(f"real time lost: real-time factor {m['session'].get('realtime_factor')} "
                   f"(allowed ≥ {REALTIME_MIN}; the loop was busy {busy.get('duty')} of each "
                   f"period on average, {busy.get('p99_ms')} ms p99 of "
                   f"{busy.get('period_ms')} ms)")
    for k, ok in m.get("goals", {}).items():
        if not ok:
            out.append(f"goal {k} missed")
    if not m.get("goals"):
        out.append("goals not evaluated (no manipulation phase in the recording)")
    return out
