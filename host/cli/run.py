"""`thimble-host run`: a teleoperation session — operator, controller, robot team, thimbles.

    thimble-host run [--robots N] [--team mujoco]
                     [--operator scripted|keyboard|replay:PATH|qualisys:HOST|zenoh]
                     [--thimbles thumb=1,index=2 | none] [--emulated-thimbles]
                     [--duration S] [--hold S] [--phases NAME=S,...] [--record PATH]
                     [--realtime | --no-realtime]
                     [--ros2 [--ros-domain-id ID]]
                     [--mode ... --connect ENDPOINT --listen ENDPOINT --zenoh-config FILE]

The robot team is built from the table of team back ends (``host.session.teams``: today the
simulated MuJoCo team, N LWR arms around a box, or a cylinder for N ≥ 5), the operator source
from the table of operator back ends (``host.operators.backends``). Thimbles are Zenoh devices
(``pi-thimble run`` on the Pi, or a bridge for a serial/CAN thimble); without
``--connect/--listen/--zenoh-config`` the host connects to the device service's default
endpoint. ``--emulated-thimbles`` starts emulated device services on this machine instead (as
``thimble-host demo`` does); each then writes its finger's ground truth beside the recording
(``<recording stem>_<thimble>.truth.csv``), and the summary gives the felt force against it
beside the FSR-based figure (``felt_force``). The session is described in docs/session.md.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any

import zenoh
from pi_thimble.errors import ConfigError, RunError
from pi_thimble.zenoh_config import add_zenoh_arguments

from host.bridge.client import ThimbleClient
from host.bridge.discovery import find_clashes
from host.bridge.zenoh_args import DEVICE_ENDPOINTS, zenoh_config
from host.cli.common import (
    add_view_arguments,
    check_robots,
    describe_endpoints,
    open_view,
    output_file,
    positive,
    zenoh_session,
)
from host.cli.demo import LiveLine
from host.controller.rendering import add_rendering_arguments, check_finger_stiffness
from host.experiments import felt_truth, session_report
from host.experiments.iv import MAX_HOLD_S
from host.experiments.latency_report import format_stages, latency_stages
from host.experiments.outcome import clean
from host.operators.backends import (
    OPERATOR_SPECS,
    OperatorContext,
    ScriptedSpec,
    ZenohSpec,
    open_operator,
    parse_operator,
)
from host.operators.base import (
    OperatorConfigError,
    OperatorError,
    OperatorSource,
    SteppedSource,
)
from host.operators.scripted import PHASES, PhaseDurations
from host.recording.recorder import read_recording
from host.ros2.options import add_ros2_arguments, check_domain, tap_factory
from host.session.config import SessionConfig
from host.session.runner import SessionHooks, recording_failure, run_recorded
from host.session.teams import TEAMS, open_team, team_config
from host.session.thimble_services import (
    ThimbleServices,
    ThimbleSpec,
    host_zenoh_config,
    open_clients,
    parse_thimbles,
)

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "run", help="run a teleoperation session (operator, team, thimbles)",
        description="Connect an operator source, the subtask controller at 1 kHz over the "
        "simulated robot team, and the thimbles (backward mapping at 100 Hz); record every "
        "stream into one MCAP file.")
    p.add_argument("--robots", type=int, default=2, help="number of arms N, 2..8 (default 2)")
    p.add_argument("--team", default="mujoco", choices=sorted(TEAMS),
                   help="the robot team's back end (default mujoco: " + TEAMS["mujoco"].summary
                   + ")")
    p.add_argument("--operator", default="scripted",
                   help=OPERATOR_SPECS.replace(", ", " | ") + " (default scripted; "
                   "docs/session.md)")
    p.add_argument("--thimbles", default="thumb=1,index=2",
                   help="NAME=ID,... or none (default thumb=1,index=2)")
    p.add_argument("--emulated-thimbles", action="store_true",
                   help="start emulated thimble device services on this machine")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: when the operator is done, else 60 s)")
    p.add_argument("--hold", type=float, default=0.0, metavar="S",
                   help="(--operator scripted) hold the lifted object still, squeezing, S "
                   "seconds longer at the top of the lift before carrying it (default 0)")
    p.add_argument("--phases", default=None, metavar="NAME=S,...",
                   help="(--operator scripted) the plan's phase durations [s], any of "
                   + ", ".join(PHASES) + " (default "
                   + ",".join(f"{n}={d:g}" for n, d in zip(PHASES, PhaseDurations().as_tuple(),
                                                            strict=True)) + ")")
    p.add_argument("--record", type=Path, default=None, metavar="PATH",
                   help="MCAP recording (default out/run-<timestamp>.mcap)")
    p.add_argument("--no-record", action="store_true", help="do not record")
    p.add_argument("--realtime", dest="realtime", action="store_true", default=True,
                   help="pace to wall time (default)")
    p.add_argument("--no-realtime", dest="realtime", action="store_false",
                   help="run as fast as possible")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise and tremor seed")
    p.add_argument("--prefix", default="pt", help="Zenoh key prefix (default 'pt')")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    add_rendering_arguments(p)  # --finger-stiffness: with --emulated-thimbles only
    p.add_argument("--no-progress", action="store_true",
                   help="no live progress line on stderr")
    p.add_argument("--no-figures", action="store_true",
                   help="do not write the figures and metrics next to the recording")
    p.add_argument("--wait", type=float, default=20.0, metavar="S",
                   help="how long to wait for every thimble's first state [s] (default 20)")
    add_view_arguments(p)
    add_ros2_arguments(p)
    add_zenoh_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    thimbles, specs, op_spec = _check_run_args(args)
    keys_dir = getattr(args, "tls_dir", None)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    rec_path = None if args.no_record else (args.record or
                                            Path(f"out/run-{stamp}.mcap").absolute())
    if rec_path is not None:  # the emulated fingers' truth beside the recording
        specs = [dataclasses.replace(s, truth_file=rec_path.with_name(
            f"{rec_path.stem}_{s.name}.truth.csv")) for s in specs]
    services = ThimbleServices(specs, keys_dir=keys_dir, one_process=True) \
        if (args.emulated_thimbles and specs) else None
    truth = services.truth_paths if services is not None and rec_path is not None else None
    clients: dict[str, ThimbleClient] = {}
    operator: OperatorSource | None = None
    op_samples = None
    try:
        if services is not None:
            services.start()
            zconf = host_zenoh_config(services.endpoints, keys_dir)
        else:
            zconf = zenoh_config(args, connect=DEVICE_ENDPOINTS)
        # the thimbles' and the zenoh operator's session: closed, its callback threads joined
        # and settled on the way out (pi_thimble.zenoh_session.open_session)
        with (zenoh_session(zconf) if specs or isinstance(op_spec, ZenohSpec)
              else contextlib.nullcontext()) as zs:
            try:
                if zs is not None and specs:
                    clients = _connect_thimbles(zs, zconf, args, thimbles, specs, services)
                operator = _open_operator(args, op_spec, zs, thimbles)
                summary = _run_session(args, operator, clients, rec_path, truth)
                op_samples = None if isinstance(operator, SteppedSource) \
                    else operator.stats.samples
            finally:
                _close_all(clients, operator)
    finally:
        if services is not None:
            services.close()
    return _report(args, summary, rec_path, op_samples, truth)


def _close_all(clients: dict[str, ThimbleClient], operator: OperatorSource | None) -> None:
    """Close every client and the operator, logging (not raising) what fails: the session's
    own outcome is what the command reports."""
    for name, c in clients.items():
        try:
            c.close()
        except Exception as exc:  # noqa: BLE001 - closing the rest matters more
            log.warning("thimble %s: close failed: %s", name, exc)
    if operator is not None:
        try:
            operator.close()
        except Exception as exc:  # noqa: BLE001 - as above
            log.warning("operator %s: close failed: %s", operator.describe(), exc)


def _check_run_args(args: argparse.Namespace) -> tuple[list[tuple[str, int]], list[ThimbleSpec],
                                                       Any]:
    """The arguments checked (ConfigError names what is allowed): the thimbles as (name, id),
    their ThimbleSpecs and the operator's parsed spec."""
    check_robots(args.robots)
    positive("--duration", args.duration, unit="s")
    positive("--wait", args.wait, unit="s")
    try:
        op_spec = parse_operator(args.operator)
    except OperatorConfigError as exc:  # names what that back end allows
        raise ConfigError("--operator", args.operator, exc.allowed) from exc
    try:
        thimbles = parse_thimbles(args.thimbles)
    except ValueError as exc:
        raise ConfigError("--thimbles", args.thimbles, "NAME=ID,... with ID 0..65535 (e.g. "
                          "thumb=1,index=2), or none") from exc
    if args.record is not None:
        args.record = output_file("--record", args.record)
    check_domain(getattr(args, "ros_domain_id", None))
    stiff = getattr(args, "finger_stiffness", None)
    if check_finger_stiffness(stiff):
        raise ConfigError("--finger-stiffness", stiff, "50..10000 N/m")
    if stiff is not None and not args.emulated_thimbles:
        raise ConfigError("--finger-stiffness", stiff,
                          "only with --emulated-thimbles (it sets the emulated fingers)")
    hold = args.hold
    if not (math.isfinite(hold) and 0.0 <= hold <= MAX_HOLD_S):
        raise ConfigError("--hold", hold, f"0..{MAX_HOLD_S:g} s")
    if hold:
        if not isinstance(op_spec, ScriptedSpec):
            raise ConfigError("--hold", hold, "with --operator scripted only (the hold is the "
                              "scripted operator's)")
        op_spec = dataclasses.replace(op_spec, overrides={**op_spec.overrides, "hold_s": hold})
    if args.phases is not None:
        if not isinstance(op_spec, ScriptedSpec):
            raise ConfigError("--phases", args.phases, "with --operator scripted only (the "
                              "phases are the scripted operator's plan)")
        op_spec = dataclasses.replace(op_spec, overrides={
            **op_spec.overrides, "durations": parse_phases(args.phases)})
    specs = [ThimbleSpec(n, i, seed=args.seed * 10 + i, finger_stiffness_n_m=stiff)
             for n, i in thimbles]
    return thimbles, specs, op_spec


#: the longest phase ``--phases`` takes [s]
MAX_PHASE_S = 60.0


def parse_phases(text: str) -> PhaseDurations:
    """``approach=0.5,close=2.5`` → the default plan with those phases' durations [s]."""
    allowed = (f"NAME=S,... with NAME one of {', '.join(PHASES)} and S in "
               f"(0, {MAX_PHASE_S:g}] s, e.g. approach=0.5,carry=2")
    got: dict[str, float] = {}
    for part in text.split(","):
        name, sep, value = part.strip().partition("=")
        try:
            seconds = float(value)
        except ValueError:
            raise ConfigError("--phases", text, allowed) from None
        if (not sep or name not in PHASES or name in got or not math.isfinite(seconds)
                or not 0.0 < seconds <= MAX_PHASE_S):
            raise ConfigError("--phases", text, allowed)
        got[name] = seconds
    return dataclasses.replace(PhaseDurations(), **got)


def _connect_thimbles(zs: zenoh.Session, zconf: zenoh.Config, args: argparse.Namespace,
                      thimbles: list[tuple[str, int]], specs: list[ThimbleSpec],
                      services: ThimbleServices | None) -> dict[str, ThimbleClient]:
    """A client per thimble once its first state arrived (RunError says what to start), and
    no thimble id claimed twice."""
    where = describe_endpoints(zconf)
    print("thimble-host run: waiting up to "
          f"{args.wait:g} s for thimble(s) "
          + ", ".join(f"{n} (id {i})" for n, i in thimbles) + f" ({where})",
          file=sys.stderr, flush=True)
    try:
        clients = open_clients(zs, specs if services is None else services.specs,
                               prefix=args.prefix, timeout=args.wait)
    except RuntimeError as exc:
        raise RunError(
            f"{exc} ({where}, key prefix {args.prefix!r}). Start each thimble's "
            "device service (`pi-thimble run` on its Pi, or `thimble-host bridge` for "
            "a serial/CAN one) and point --connect at it, or use --emulated-thimbles, "
            "or --thimbles none") from exc
    # --- duplicate ids: refuse to run a team whose thimble id is claimed twice ---
    names = {s.device_id: s.name for s in specs}
    clash = find_clashes(zs, args.prefix, list(names))
    if clash:
        _close_all(clients, None)  # not returned: the caller cannot close them
        raise RunError("; ".join(f"{names[e.device_id]}: {e.clash_text()}" for e in clash))
    return clients


def _open_operator(args: argparse.Namespace, spec: object, zs: zenoh.Session | None,
                   thimbles: list[tuple[str, int]]) -> OperatorSource:
    """The operator source of ``--operator`` (on the Zenoh session ``zs`` for "zenoh")."""
    ctx = OperatorContext(seed=args.seed, zenoh_session=zs, prefix=args.prefix,
                          fingertip_names=tuple(n for n, _ in thimbles) or ("thumb", "index"))
    try:
        return open_operator(spec, ctx)
    except OperatorError as exc:
        raise ConfigError("--operator", args.operator, f"{OPERATOR_SPECS} ({exc})") from exc


def _run_session(args: argparse.Namespace, operator: OperatorSource,
                 clients: dict[str, ThimbleClient], rec_path: Path | None,
                 truth: dict[str, Path] | None = None) -> dict[str, Any]:
    """The team of ``--team`` and one recorded TeleopSession (with the scene; tapped by the
    live view with ``--view``), stopped by Ctrl-C; returns its summary. ``truth``: the
    emulated thimbles' truth files, named in the recording's metadata."""
    team = open_team(args.team, team_config(args.team, args.robots, seed=args.seed))
    duration = args.duration
    if duration is None and args.operator.startswith(("qualisys:", "zenoh", "ros2")):
        duration = 60.0
    cfg = SessionConfig(realtime=args.realtime, duration_s=duration,
                        rendering=getattr(args, "rendering", "force"))
    if args.hold:  # a long hold: the hard stop that much later
        cfg = dataclasses.replace(cfg, max_duration_s=cfg.max_duration_s + args.hold)
    meta: dict[str, Any] = {"command": "run", "operator": args.operator,
                            "n_robots": args.robots, "hold_s": args.hold}
    if truth and rec_path is not None:
        meta[felt_truth.METADATA_KEY] = felt_truth.truth_metadata(truth, rec_path)
    live = LiveLine(not args.no_progress)
    try:
        return run_recorded(team, operator, clients, cfg, rec_path, SessionHooks(
            progress=live, view_factory=lambda tm: open_view(args, tm), sigint_stops=True,
            tap=tap_factory(args),
            metadata=meta))
    finally:
        live.end()
        team.close()


def _report(args: argparse.Namespace, summary: dict[str, Any], rec_path: Path | None,
            op_samples: int | None, truth: dict[str, Path] | None = None) -> int:
    """The recording's figures, felt force and latency added to the summary, printed
    (``--json``: as JSON); 1 when the operator never delivered a sample."""
    if rec_path is not None:
        summary.setdefault("recording", {})["path"] = str(rec_path)
        summary.update(_from_recording(rec_path, figures=not args.no_figures, truth=truth))
    failed = recording_failure(summary)
    if op_samples == 0:
        summary["operator_connected"] = False
        failed = (f"the operator {args.operator} never delivered a sample during the session "
                  f"({summary.get('operator')}); check that it runs and is reachable")
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        for k in ("t_end_s", "wall_s", "realtime_factor", "max_lag_s", "operator",
                  "operator_freezes", "feedback_lost", "thimble_commands_sent",
                  "object_displacement_m", "recording", "figures", "ros2"):
            if k in summary:
                print(f"  {k:<24} {summary[k]}")
        if "felt_force" in summary:
            print(f"  {felt_truth.summary_line(summary['felt_force'])}")
        for line in format_stages(summary.get("latency", {})):
            print(f"  latency {line}")
    if failed:
        print(f"thimble-host run: FAILED: {failed}", file=sys.stderr)
        return 1
    return 0


#: the report's felt-force figures the summary carries (``felt_force``)
FELT_FORCE_KEYS = ("felt_force_error_rms", "felt_force_error_max", "felt_force_error_rms_pct",
                   "felt_force_set_point_mean", *felt_truth.TRUTH_KEYS, "felt_force_truth",
                   "felt_force_truth_per_thimble", "truth_files")


def _from_recording(rec_path: Path, *, figures: bool,
                    truth: dict[str, Path] | None = None) -> dict[str, Any]:
    """The per-stage latency of the haptic path, the report's felt force (FSR-based and
    against the emulated fingers' ``truth``: ``felt_force``) and (``figures``) the session's
    figures and metrics next to the recording (as `replay` writes them), from the recording."""
    out: dict[str, Any] = {}
    try:
        # the figures draw on more channels than the metrics and the latency read
        rec = read_recording(rec_path, where=None if figures else session_report.series_topic)
        out["latency"] = latency_stages(rec)
        if figures:
            m = session_report.report(rec, rec_path.parent, rec_path.stem,
                                      title=f"Session {rec_path.stem}", truth=truth)
            out["figures"] = [*m.get("figures", []), str(rec_path.with_suffix(".json"))]
        else:
            m = session_report.metrics(session_report.series(rec), truth)
        out["felt_force"] = clean({k: m.get(k) for k in FELT_FORCE_KEYS})
    except Exception as exc:  # noqa: BLE001 - the session itself succeeded: say, go on
        log.warning("figures/latency of %s not computed: %s", rec_path, exc)
    return out
