"""`thimble-host run`: a teleoperation session — operator, controller, robot team, thimbles.

    thimble-host run [--robots N] [--operator scripted|keyboard|replay:PATH|qualisys:HOST|zenoh]
                     [--thimbles thumb=1,index=2 | none] [--emulated-thimbles]
                     [--duration S] [--record PATH] [--realtime | --no-realtime]
                     [--mode ... --connect ENDPOINT --listen ENDPOINT --zenoh-config FILE]

The robot team is the simulated MuJoCo team (N LWR arms around a box, or a cylinder for
N ≥ 5). Thimbles are Zenoh devices (``pi-thimble run`` on the Pi, or a bridge for a
serial/CAN thimble); without ``--connect/--listen/--zenoh-config`` the host connects to the
device service's default endpoint. ``--emulated-thimbles`` starts emulated device services
on this machine instead (as ``thimble-host demo`` does). The session is described in
docs/session.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from pi_thimble.zenoh_config import add_zenoh_arguments

    p = sub.add_parser(
        "run", help="run a teleoperation session (operator, team, thimbles)",
        description="Connect an operator source, the subtask controller at 1 kHz over the "
        "simulated robot team, and the thimbles (backward mapping at 100 Hz); record every "
        "stream into one MCAP file.")
    p.add_argument("--robots", type=int, default=2, help="number of arms N, 2..8 (default 2)")
    p.add_argument("--operator", default="scripted",
                   help="scripted | keyboard | replay:PATH | qualisys:HOST[:PORT] | zenoh "
                   "(default scripted; docs/session.md)")
    p.add_argument("--thimbles", default="thumb=1,index=2",
                   help="NAME=ID,... or none (default thumb=1,index=2)")
    p.add_argument("--emulated-thimbles", action="store_true",
                   help="start emulated thimble device services on this machine")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: when the operator is done, else 60 s)")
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
    from host.controller.rendering import add_rendering_arguments

    add_rendering_arguments(p)  # --finger-stiffness: with --emulated-thimbles only
    p.add_argument("--no-progress", action="store_true",
                   help="no live progress line on stderr")
    p.add_argument("--no-figures", action="store_true",
                   help="do not write the figures and metrics next to the recording")
    p.add_argument("--wait", type=float, default=20.0, metavar="S",
                   help="how long to wait for every thimble's first state [s] (default 20)")
    from host.cli.common import add_view_arguments

    add_view_arguments(p)
    add_zenoh_arguments(p)
    p.set_defaults(func=run)
    return p


def make_operator(spec: str, *, seed: int, zenoh_session: Any = None, prefix: str = "pt",
                  names: tuple[str, ...] = ("thumb", "index")) -> Any:
    """An operator source from its command-line spec; ValueError names what is allowed."""
    if spec == "scripted":
        from host.experiments.iv import OPERATOR_GAINS
        from host.operators.scripted import ScriptedOperator, ScriptedParams

        params = ScriptedParams(seed=seed, **OPERATOR_GAINS)
        return ScriptedOperator(params, threaded=False)
    if spec.startswith("replay:"):
        from host.operators.replay import ReplayOperator

        return ReplayOperator(spec[len("replay:"):])
    if spec.startswith("qualisys:"):
        from host.operators.qualisys import QualisysConfig, QualisysOperator

        host, _, port = spec[len("qualisys:"):].partition(":")
        cfg = (QualisysConfig(host=host or "127.0.0.1", port=int(port)) if port
               else QualisysConfig(host=host or "127.0.0.1"))
        return QualisysOperator(cfg)
    if spec == "keyboard":
        from host.operators.keyboard import KeyboardOperator

        return KeyboardOperator()
    if spec == "zenoh":
        from host.operators.zenoh_topic import ZenohOperatorSource

        if zenoh_session is None:
            raise ValueError("--operator zenoh needs a Zenoh session")
        return ZenohOperatorSource(zenoh_session, prefix, fingertip_names=names)
    from pi_thimble.errors import ConfigError

    raise ConfigError("--operator", spec, OPERATOR_SPECS)


MCAP_MAGIC = b"\x89MCAP0\r\n"
OPERATOR_SPECS = ("scripted, keyboard, replay:PATH (an MCAP recording), qualisys:HOST[:PORT], "
                  "zenoh")


def check_operator_spec(spec: str) -> None:
    """ConfigError (exit 2) unless ``spec`` is an operator spec whose file/port make sense."""
    from pi_thimble.errors import ConfigError

    from host.cli.common import input_file

    if spec in ("scripted", "keyboard", "zenoh"):
        return
    if spec.startswith("replay:"):
        try:
            path = input_file("--operator", spec[len("replay:"):], "a recording")
        except ConfigError as exc:
            raise ConfigError("--operator", spec, "replay:PATH with PATH "
                              + exc.allowed) from None
        with open(path, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise ConfigError("--operator", spec, "replay:PATH with PATH an MCAP "
                                  "recording of thimble-host (this file is not MCAP)")
        return
    if spec.startswith("qualisys:"):
        host, _, port = spec[len("qualisys:"):].partition(":")
        if port and not (port.isdigit() and 1 <= int(port) <= 65535):
            raise ConfigError("--operator", spec, "qualisys:HOST[:PORT] with PORT 1..65535")
        return
    raise ConfigError("--operator", spec, OPERATOR_SPECS)


class _RunProgress:
    """The demo's progress line, on stderr, for `run`."""

    def __init__(self, enabled: bool) -> None:
        from host.cli.demo import LiveLine

        self.line = LiveLine(enabled)

    def __call__(self, p: Any) -> None:
        self.line(p)

    def end(self) -> None:
        self.line.end()


def run(args: argparse.Namespace) -> int:
    from host.bridge.zenoh_args import DEVICE_ENDPOINTS, zenoh_config
    from host.cli.common import zenoh_session
    from host.operators.base import SteppedSource
    from host.session.thimble_services import ThimbleServices, host_zenoh_config

    thimbles, specs = _check_run_args(args)
    keys_dir = getattr(args, "tls_dir", None)
    services = ThimbleServices(specs, keys_dir=keys_dir, one_process=True) \
        if (args.emulated_thimbles and specs) else None
    clients: dict[str, Any] = {}
    operator = None
    op_samples = None
    stamp = time.strftime("%Y%m%d-%H%M%S")
    rec_path = None if args.no_record else (args.record or
                                            Path(f"out/run-{stamp}.mcap").absolute())
    try:
        if services is not None:
            services.start()
            zconf = host_zenoh_config(services.endpoints, keys_dir)
        else:
            zconf = zenoh_config(args, connect=DEVICE_ENDPOINTS)
        # the thimbles' and the zenoh operator's session: closed, its callback threads joined
        # and settled on the way out (pi_thimble.zenoh_session.open_session)
        with (zenoh_session(zconf) if specs or args.operator == "zenoh"
              else contextlib.nullcontext()) as zs:
            try:
                if specs:
                    clients = _connect_thimbles(zs, zconf, args, thimbles, specs, services)
                operator = _run_operator(args, zs, thimbles)
                summary = _run_session(args, operator, clients, rec_path)
                op_samples = None if isinstance(operator, SteppedSource) \
                    else operator.stats.samples
            finally:
                for c in clients.values():
                    with contextlib.suppress(Exception):
                        c.close()
                if operator is not None:
                    with contextlib.suppress(Exception):
                        operator.close()
    finally:
        if services is not None:
            services.close()
    return _report(args, summary, rec_path, op_samples)


def _check_run_args(args: argparse.Namespace) -> tuple[list[tuple[str, int]], list[Any]]:
    """The arguments checked (ConfigError names what is allowed): the thimbles as (name, id)
    and their ThimbleSpecs."""
    from pi_thimble.errors import ConfigError

    from host.cli.common import check_robots, output_file, positive
    from host.controller.rendering import check_finger_stiffness
    from host.session.thimble_services import ThimbleSpec, parse_thimbles

    check_robots(args.robots)
    positive("--duration", args.duration, unit="s")
    positive("--wait", args.wait, unit="s")
    check_operator_spec(args.operator)
    try:
        thimbles = parse_thimbles(args.thimbles)
    except ValueError as exc:
        raise ConfigError("--thimbles", args.thimbles, "NAME=ID,... with ID 0..65535 (e.g. "
                          "thumb=1,index=2), or none") from exc
    if args.record is not None:
        args.record = output_file("--record", args.record)
    stiff = getattr(args, "finger_stiffness", None)
    if check_finger_stiffness(stiff):
        raise ConfigError("--finger-stiffness", stiff, "50..10000 N/m")
    if stiff is not None and not args.emulated_thimbles:
        raise ConfigError("--finger-stiffness", stiff,
                          "only with --emulated-thimbles (it sets the emulated fingers)")
    specs = [ThimbleSpec(n, i, seed=args.seed * 10 + i, finger_stiffness_n_m=stiff)
             for n, i in thimbles]
    return thimbles, specs


def _connect_thimbles(zs: Any, zconf: Any, args: argparse.Namespace,
                      thimbles: list[tuple[str, int]], specs: list[Any],
                      services: Any) -> dict[str, Any]:
    """A client per thimble once its first state arrived (RunError says what to start), and
    no thimble id claimed twice."""
    from pi_thimble.errors import RunError

    from host.bridge.discovery import find_clashes
    from host.cli.common import describe_endpoints
    from host.experiments.iv import open_clients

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
        for c in clients.values():  # not returned: the caller cannot close them
            with contextlib.suppress(Exception):
                c.close()
        raise RunError("; ".join(f"{names[e.device_id]}: {e.clash_text()}" for e in clash))
    return clients


def _run_operator(args: argparse.Namespace, zs: Any, thimbles: list[tuple[str, int]]) -> Any:
    """The operator source of ``--operator`` (on the Zenoh session ``zs`` for "zenoh")."""
    from pi_thimble.errors import ConfigError

    from host.operators.base import OperatorError

    try:
        return make_operator(args.operator, seed=args.seed, zenoh_session=zs,
                             prefix=args.prefix,
                             names=tuple(n for n, _ in thimbles) or ("thumb", "index"))
    except OperatorError as exc:
        raise ConfigError("--operator", args.operator, f"{OPERATOR_SPECS} ({exc})") from exc


def _run_session(args: argparse.Namespace, operator: Any, clients: dict[str, Any],
                 rec_path: Path | None) -> dict[str, Any]:
    """The MuJoCo team and one TeleopSession, recorded (with the scene; tapped by the live
    view with ``--view``), stopped by Ctrl-C; returns its summary."""
    from host.cli.common import open_view
    from host.experiments.iv import TABLE_SIZE
    from host.recording.process import RecorderProcess
    from host.session.config import SessionConfig
    from host.session.loop import TeleopSession
    from sim.team.mujoco_team import MujocoTeam
    from sim.team.scene import SceneConfig, build_scene

    team = MujocoTeam(build_scene(SceneConfig(n_robots=args.robots, table_size=TABLE_SIZE)),
                      seed=args.seed)
    duration = args.duration
    if duration is None and args.operator.startswith(("qualisys:", "zenoh")):
        duration = 60.0
    cfg = SessionConfig(realtime=args.realtime, duration_s=duration,
                        rendering=getattr(args, "rendering", "force"))
    rec_cm = RecorderProcess(rec_path, metadata={"command": "run", "operator": args.operator,
                                          "n_robots": args.robots}) \
        if rec_path is not None else contextlib.nullcontext()
    live = _RunProgress(not args.no_progress)
    view = None
    try:
        with rec_cm as rec:
            if rec is not None:  # + the team and object on Foxglove's /tf and /scene
                from host.recording.foxglove_scene import SceneRecorder

                rec = SceneRecorder(rec, team)  # type: ignore[assignment]  # a Recorder + scene
            view = open_view(args, team)
            if view is not None:  # --view: the live view taps what the session records
                from host.session.live_view import LiveViewRecorder

                rec = LiveViewRecorder(rec, view)  # type: ignore[assignment]  # a Recorder + view
            sess = TeleopSession(team, operator, clients, cfg, recorder=rec, progress=live)
            old = signal.signal(signal.SIGINT, lambda *_: sess.request_stop())
            try:
                summary = sess.run()
            finally:
                signal.signal(signal.SIGINT, old)
                live.end()
        return summary
    finally:
        if view is not None:
            view.close()


def _report(args: argparse.Namespace, summary: dict[str, Any], rec_path: Path | None,
            op_samples: int | None) -> int:
    """The recording's figures and latency added to the summary, printed (``--json``: as
    JSON); 1 when the operator never delivered a sample."""
    if rec_path is not None:
        summary["recording"] = str(rec_path)
        summary.update(_from_recording(rec_path, figures=not args.no_figures))
    failed = None
    if op_samples == 0:
        summary["operator_connected"] = False
        failed = (f"the operator {args.operator} never delivered a sample during the session "
                  f"({summary.get('operator')}); check that it runs and is reachable")
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        for k in ("t_end_s", "wall_s", "realtime_factor", "max_lag_s", "operator",
                  "operator_freezes", "feedback_lost", "thimble_commands_sent",
                  "object_displacement_m", "recording", "figures"):
            if k in summary:
                print(f"  {k:<24} {summary[k]}")
        from host.experiments.latency_report import format_stages

        for line in format_stages(summary.get("latency", {})):
            print(f"  latency {line}")
    if failed:
        print(f"thimble-host run: FAILED: {failed}", file=sys.stderr)
        return 1
    return 0


def _from_recording(rec_path: Path, *, figures: bool) -> dict[str, Any]:
    """The per-stage latency of the haptic path, and (``figures``) the session's figures and
    metrics next to the recording (as `replay` writes them), from the recording."""
    from host.experiments import session_report
    from host.experiments.latency_report import latency_stages
    from host.recording.recorder import read_recording

    out: dict[str, Any] = {}
    try:
        rec = read_recording(rec_path)
        out["latency"] = latency_stages(rec)
        if figures:
            m = session_report.report(rec, rec_path.parent, rec_path.stem,
                                      title=f"Session {rec_path.stem}")
            out["figures"] = [*m.get("figures", []), str(rec_path.with_suffix(".json"))]
    except Exception as exc:  # noqa: BLE001 - the session itself succeeded: say, go on
        log.warning("figures/latency of %s not computed: %s", rec_path, exc)
    return out
