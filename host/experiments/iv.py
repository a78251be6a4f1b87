"""Experiment (iv): a human pick and place through the full path (paper Sec. IV, Figs. 9–10).

``thimble-host experiment iv [--robots N] [--json] [--out DIR] [--seed S] [--no-noise]
[--duration S] [--no-progress]`` (``--viewer`` is not used by (iv)):

- two emulated thimbles (thumb = device 1, index = device 2), each the real device service
  ``python -m pi_thimble.cli run --hardware emulated`` in its own process, Zenoh peer-to-peer
  on 127.0.0.1 with explicit free ports and multicast scouting off;
- the scripted operator (host.operators.scripted) performing approach, close, lift,
  carry, place, open, regulating its squeeze from the FSR forces to 12 N;
- the MuJoCo team of N LWR arms holding a box (a cylinder for N ≥ 5), the paper's gains,
  paced to wall time;
- the session (host.session.loop) records everything into ``<out>/iv_n<N>.mcap``;
  the figures (``iv_n<N>_velocity.png``, ``iv_n<N>_force.png``, like Figs. 9 and 10) and the
  metrics (``iv_n<N>.json``) are computed from that recording (host.experiments.session_report).

Operator gains: the scripted operator's default PI gains (k_p = 8 mm/s per N) close the
force loop through the relative damping D_r (a closing command v_r^d presses at once with
D_r s_d v_r^d), a direct loop gain of k_p D_r s_d ≈ 6 — it oscillates. A person adapts to
the device; here the operator uses k_p = 1 mm/s per N and k_i = 4 mm/s² per N (the loop's
direct gain ≈ 0.7, poles near −1.2 ± 1.2j rad/s), see ``OPERATOR_GAINS``.

The table is enlarged to 0.6 m × 0.6 m so that the place position (10 cm, 5 cm from the pick)
is still on it (the default 16 cm table sits inside the grasp only; pads never touch it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from host.session.thimble_services import (
    ThimbleServices,
    ThimbleSpec,
    host_zenoh_config,
    wait_for,
)

log = logging.getLogger(__name__)

#: Real time is kept when sim time advances at least this fast against the wall clock.
REALTIME_MIN = 0.99
#: Every pad carries at least this share of the mean pad squeeze (while manipulating).
PAD_SHARE_MIN = 1.0 / 3.0
#: [m/s /N], [m/s² /N], [m/s]
OPERATOR_GAINS: dict[str, Any] = {"kp": 0.001, "ki": 0.004, "max_aperture_rate": 0.01}
THIMBLES = (("thumb", 1), ("index", 2))
TABLE_SIZE = (0.6, 0.6)  # [m]


@dataclass
class PickPlaceResult:
    metrics: dict[str, Any]
    summary: dict[str, Any]
    recording: Path
    wall_s: float


def open_clients(session: Any, specs: list[ThimbleSpec], prefix: str = "pt",
                 stale_after: float = 0.15, timeout: float = 20.0) -> dict[str, Any]:
    """One ThimbleClient per spec over a shared Zenoh session; waits for every first state."""
    from pi_thimble.links.zenoh_link import ZenohLink

    from host.bridge.client import ThimbleClient

    clients: dict[str, Any] = {}
    try:
        for s in specs:
            link = ZenohLink(session, prefix, "host", s.device_id)
            clients[s.name] = ThimbleClient(link, stale_after=stale_after, owns_link=True)
        if not wait_for(lambda: all(c.state() is not None for c in clients.values()), timeout):
            missing = [n for n, c in clients.items() if c.state() is None]
            raise RuntimeError(f"no state from thimble(s) {missing} within {timeout:g} s")
    except BaseException:
        for c in clients.values():
            c.close()
        raise
    return clients


def run_pick_and_place(n_robots: int = 2, out_dir: Path = Path("out/experiments"), *,
                       seed: int = 0, realtime: bool = True, stem: str | None = None,
                       progress: Callable[[Any], None] | None = None,
                       operator_params: dict[str, Any] | None = None,
                       session_overrides: dict[str, Any] | None = None,
                       services_dir: Path | None = None,
                       during: Callable[[Any, ThimbleServices], None] | None = None,
                       operator_wrapper: Callable[[Any], Any] | None = None,
                       noise: bool = True,
                       finger_stiffness: float | None = None,
                       rendering: str = "force",
                       view_factory: Callable[[Any], Any] | None = None,
                       ) -> PickPlaceResult:
    """The whole (iv) system on this machine; returns metrics, summary and the recording path.

    ``during(session, services)`` (tests) is called from a thread while the session runs;
    ``operator_wrapper(op)`` may wrap the scripted operator (e.g. in a ``OperatorDropout``).
    ``operator_params`` override ``ScriptedParams`` fields, ``session_overrides`` those of
    ``SessionConfig``; ``finger_stiffness`` [N/m] sets every emulated finger (None: each drawn
    by its emulator from the seed); ``rendering``: "force" or "pose" (SessionConfig.rendering).
    ``view_factory(team)`` (``--view``) returns a live view (host.session.live_view.LiveView)
    that taps the recording; it is closed at the end.
    """
    from pi_thimble.zenoh_session import open_session

    from host.experiments import session_report
    from host.operators.scripted import ScriptedOperator, ScriptedParams
    from host.recording.recorder import read_recording
    from host.session.loop import SessionConfig
    from sim.team.mujoco_team import MujocoTeam, SensorNoise
    from sim.team.scene import SceneConfig, build_scene

    wall0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = stem or f"iv_n{n_robots}"
    rec_path = out / f"{stem}.mcap"
    team = MujocoTeam(build_scene(SceneConfig(n_robots=n_robots, table_size=TABLE_SIZE)),
                      seed=seed, noise=None if noise else SensorNoise.off())
    specs = [ThimbleSpec(name, ident, seed=seed * 10 + ident,
                         finger_stiffness_n_m=finger_stiffness) for name, ident in THIMBLES]
    params = ScriptedParams(seed=seed, finger_names=tuple(n for n, _ in THIMBLES),
                            **{**OPERATOR_GAINS, **(operator_params or {})})
    operator: Any = ScriptedOperator(params, threaded=False)
    if operator_wrapper is not None:
        operator = operator_wrapper(operator)
    cfg = replace(SessionConfig(realtime=realtime, rendering=rendering),
                  **(session_overrides or {}))
    # one service for both thimbles, as on the lab's Pi; a fault injection (``during``) may
    # kill one thimble's process, so then one process each
    services = ThimbleServices(specs, workdir=services_dir, one_process=during is None)
    try:
        services.start()
        with open_session(host_zenoh_config(services.endpoints)) as zs:
            clients = open_clients(zs, services.specs)
            try:
                summary = _record_session(
                    team, operator, clients, cfg, rec_path,
                    {"experiment": "iv", "n_robots": n_robots, "seed": seed},
                    progress=progress, view_factory=view_factory,
                    during=None if during is None else (lambda sess: during(sess, services)))
            finally:
                for c in clients.values():
                    with contextlib.suppress(Exception):
                        c.close()
    finally:
        services.close()
        operator.close()
    rec_data = read_recording(rec_path)
    m = session_report.report(rec_data, out, stem, title=f"Experiment (iv), N = {n_robots}")
    m.update(pad_share(session_report.series(rec_data)))
    m["n_robots"] = n_robots
    m["seed"] = seed
    m["recording"] = str(rec_path)
    m["finger_stiffness_n_m"] = finger_stiffness
    m["rendering"] = rendering
    m["session"] = {k: summary[k] for k in ("t_end_s", "wall_s", "realtime_factor", "max_lag_s",
                                            "operator_freezes", "feedback_lost",
                                            "thimble_commands_sent", "s_d", "rendering",
                                            "device_safe_s", "rendering_saturated_s",
                                            "stalled_s", "late_ticks", "commands_kept_alive",
                                            "loop_busy")
                    if k in summary}
    rtf = summary.get("realtime_factor")
    m["realtime_kept"] = bool(rtf is not None and rtf >= REALTIME_MIN) if realtime else None
    m["failures"] = failures(m)
    m["ok"] = not m["failures"]
    wall = time.perf_counter() - wall0
    m["wall_time_s"] = round(wall, 3)
    (out / f"{stem}.json").write_text(json.dumps(session_report._clean(m), indent=2) + "\n")
    return PickPlaceResult(metrics=m, summary=summary, recording=rec_path, wall_s=wall)


def _record_session(team: Any, operator: Any, clients: dict[str, Any], cfg: Any,
                    rec_path: Path, metadata: dict[str, Any], *,
                    progress: Callable[[Any], None] | None,
                    view_factory: Callable[[Any], Any] | None,
                    during: Callable[[Any], None] | None) -> dict[str, Any]:
    """One TeleopSession recorded into ``rec_path`` (+ the team and object on Foxglove's /tf
    and /scene, + the live view ``view_factory(team)`` if given, closed after the recording);
    ``during(session)`` runs on a thread meanwhile. Returns the session's summary."""
    import threading

    from host.recording.process import RecorderProcess
    from host.session.loop import TeleopSession

    view = None
    try:  # encoded and written in a child process, beside the loop
        with RecorderProcess(rec_path, metadata=metadata) as rec:
            from host.recording.foxglove_scene import SceneRecorder

            rec = SceneRecorder(rec, team)  # type: ignore[assignment]  # + /tf, /scene  # + the team and object on Foxglove's /tf, /scene
            view = view_factory(team) if view_factory is not None else None
            if view is not None:
                from host.session.live_view import LiveViewRecorder

                rec = LiveViewRecorder(rec, view)  # type: ignore[assignment]  # a Recorder + view
            sess = TeleopSession(team, operator, clients, cfg, recorder=rec, progress=progress)
            th = None
            if during is not None:
                th = threading.Thread(target=during, args=(sess,), daemon=True)
                th.start()
            summary = sess.run()
            if th is not None:
                th.join(5.0)
        return summary
    finally:
        if view is not None:
            view.close()


def pad_share(s: dict[str, Any]) -> dict[str, Any]:
    """Each pad's mean normal force while the object is manipulated off its support
    (``pad_force_mean_per_pad`` [N]), the smallest (``pad_force_min``) and its share of the
    mean (``pad_force_min_share``; the goal is ≥ ``PAD_SHARE_MIN``)."""
    import numpy as np

    from host.experiments import session_report

    pf = s.get("pad_forces")
    if pf is None or pf.ndim != 2 or pf.shape[0] != s["t"].shape[0]:
        return {"pad_force_mean_per_pad": None, "pad_force_min": None,
                "pad_force_min_share": None}
    sel = session_report._window(s, session_report.MANIPULATION) & ~s["on_support"]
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


def _progress_line(p: Any) -> None:
    ff = " ".join(f"{k}={v:4.2f}" for k, v in p.finger_forces_n.items())
    sys.stderr.write(f"\r t={p.t:5.1f}s {p.phase:<8} squeeze={p.squeeze_n:5.1f} N "
                     f"fingers[N]: {ff} object dz={1000 * p.object_z:5.1f} mm   ")
    sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    """``thimble-host experiment iv``: print a table, or one JSON object with ``--json``."""
    from pi_thimble.errors import ConfigError

    from host.experiments import session_report

    if not 2 <= args.robots <= 8:  # the simulated team's range
        raise ConfigError("--robots", args.robots, "an integer 2..8 (arms of the team)")

    from host.controller.rendering import check_finger_stiffness

    if check_finger_stiffness(getattr(args, "finger_stiffness", None)):
        raise ConfigError("--finger-stiffness", args.finger_stiffness, "50..10000 N/m")
    show = not getattr(args, "no_progress", False) and sys.stderr is not None
    dur = getattr(args, "duration", None)
    res = run_pick_and_place(args.robots, Path(args.out), seed=args.seed,
                             progress=_progress_line if show else None,
                             noise=not getattr(args, "no_noise", False),
                             session_overrides={"duration_s": dur} if dur else None,
                             finger_stiffness=getattr(args, "finger_stiffness", None),
                             rendering=getattr(args, "rendering", "force"))
    if show:
        sys.stderr.write("\n")
    m = session_report._clean(res.metrics)
    if args.json:
        print(json.dumps(m))
    else:
        print(f"experiment (iv), N = {args.robots}, seed {args.seed}: "
              f"{res.metrics['wall_time_s']:.1f} s wall")
        for k, v in m.items():
            if isinstance(v, dict):
                continue
            if isinstance(v, list):
                v = "[" + ", ".join(f"{x:.3g}" if isinstance(x, float) else str(x)
                                    for x in v) + "]"
            elif isinstance(v, float):
                v = f"{v:.4g}"
            print(f"  {k:<34} {v}")
        print("  goals: " + ", ".join(f"{k}={'ok' if ok else 'MISSED'}"
                                      for k, ok in m.get("goals", {}).items()))
        print(f"  haptic: {m.get('haptic', '')}")

    from host.experiments.session_report import report_failures

    return report_failures(f"experiment (iv) N={args.robots}", m["failures"],
                           getattr(args, "check", False))
