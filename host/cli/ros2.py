"""`thimble-host ros2`: the thimbles on a ROS 2 graph (docs/ros2.md).

    thimble-host ros2 haptic [--grasp TOPIC] [--wrench TOPIC] [--scale S] [--stale S]
                             [--thimbles thumb=1,index=2] [--emulated-thimbles]
                             [--operator SPEC] [--duration S] [--realtime-priority PRIO]
                             [--json] [--ros-domain-id ID]
                             [--mode ... --connect ENDPOINT --listen ENDPOINT]
    thimble-host ros2 bench [--seconds S] [--rate HZ] [--realtime-priority PRIO] [--json]

``haptic`` renders a lab's grasp force or wrench, published on ROS 2, on the thimbles
(host.ros2.haptic) and publishes what the fingertips feel; ``bench`` measures a wrench
published on ROS 2 to the thimble's force set point beside ROS 2's own one-way latency
(host.ops.bench_ros2).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
from collections.abc import Iterator
from typing import Any

from pi_thimble.errors import ConfigError, RunError
from pi_thimble.latency import set_process_realtime
from pi_thimble.zenoh_config import add_zenoh_arguments

from host.bridge.zenoh_args import DEVICE_ENDPOINTS, zenoh_config
from host.cli.common import describe_endpoints, positive, zenoh_session
from host.controller.mappings import S_H
from host.operators.backends import OPERATOR_SPECS, OperatorContext, open_operator, parse_operator
from host.operators.base import OperatorConfigError, OperatorSource
from host.ros2.env import Ros2Error
from host.ros2.haptic import HapticConfig, HapticDevice
from host.ros2.options import add_domain_argument, check_domain
from host.session.thimble_services import (
    ThimbleServices,
    ThimbleSpec,
    host_zenoh_config,
    open_clients,
    parse_thimbles,
)


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("ros2", help="the thimbles on ROS 2: a haptic device for a lab's robot, "
                       "and its latency benchmark",
                       description="The thimbles on a ROS 2 graph (docs/ros2.md).")
    targets = p.add_subparsers(dest="target", metavar="TARGET", required=True)
    h = targets.add_parser(
        "haptic", help="render a grasp force or wrench published on ROS 2 on the thimbles",
        description="Subscribe to a lab's grasp force (--grasp) and/or object wrench "
        "(--wrench), geometry_msgs/WrenchStamped, and render them on the thimbles through the "
        "backward mapping with the session's saturation rules; publish the fingertips' "
        "forces, the platforms, the modes and the operator's poses. No input for --stale "
        "seconds: no more commands, the thimbles go SAFE.")
    h.add_argument("--grasp", default=None, metavar="TOPIC",
                   help="the grasp's squeeze σ = force.z [N] (WrenchStamped)")
    h.add_argument("--wrench", default=None, metavar="TOPIC",
                   help="the wrench on the grasped object, world axes (WrenchStamped)")
    h.add_argument("--scale", type=float, default=S_H, metavar="S_H",
                   help=f"fingertip force / robot force (default {S_H:.4f}, the paper's s_h)")
    h.add_argument("--stale", type=float, default=0.15, metavar="S",
                   help="input older than this [s] stops the commands: SAFE (default 0.15)")
    h.add_argument("--thimbles", default="thumb=1,index=2",
                   help="NAME=ID,... (default thumb=1,index=2)")
    h.add_argument("--emulated-thimbles", action="store_true",
                   help="start emulated thimble device services on this machine")
    h.add_argument("--operator", default=None,
                   help="the operator's fingertips: " + OPERATOR_SPECS.replace(", ", " | ")
                   + " (default: a hand at rest)")
    h.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: Ctrl-C)")
    h.add_argument("--prefix", default="pt", help="Zenoh key prefix (default 'pt')")
    h.add_argument("--wait", type=float, default=20.0, metavar="S",
                   help="how long to wait for every thimble's first state [s] (default 20)")
    h.add_argument("--seed", type=int, default=0, help="the emulated fingers' seed")
    h.add_argument("--realtime-priority", dest="realtime", type=int, default=0, metavar="PRIO",
                   help="SCHED_FIFO priority 1..90 for this process, its ROS 2 node and its "
                   "threads (default 0: normal scheduling; needs root or an RLIMIT_RTPRIO)")
    h.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    add_domain_argument(h)
    add_zenoh_arguments(h)
    h.set_defaults(func=run_haptic)
    b = targets.add_parser(
        "bench", help="wrench on ROS 2 → thimble force set point, beside ROS 2's one-way "
        "latency",
        description="Publish wrenches on ROS 2 from one node, render them on an emulated "
        "thimble (the real device service) through `ros2 haptic`'s path, and print the "
        "latency from the publish to the device's new force set point beside the raw ROS 2 "
        "one-way latency of the same messages (docs/ros2.md).")
    b.add_argument("--seconds", type=float, default=10.0, help="measured time [s] (default 10)")
    b.add_argument("--rate", type=float, default=100.0, help="wrenches per second (default 100)")
    b.add_argument("--realtime-priority", dest="realtime", type=int, default=0, metavar="PRIO",
                   help="SCHED_FIFO priority 1..90 for every process of the run (default 0: "
                   "normal scheduling; needs root or an RLIMIT_RTPRIO)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    add_domain_argument(b)
    b.set_defaults(func=run_bench)
    return p


@contextlib.contextmanager
def _stop_on_sigint(stop: threading.Event) -> Iterator[None]:
    old = signal.signal(signal.SIGINT, lambda *_: stop.set())
    old_term = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        signal.signal(signal.SIGTERM, old_term)


def _check(args: argparse.Namespace) -> tuple[HapticConfig, list[ThimbleSpec], Any]:
    positive("--duration", args.duration, unit="s")
    positive("--wait", args.wait, unit="s")
    check_domain(args.ros_domain_id)
    for flag in ("grasp", "wrench"):
        topic = getattr(args, flag)
        if topic is not None and not _topic_ok(topic):
            raise ConfigError(f"--{flag}", topic, "a ROS 2 topic name: /name/space, tokens of "
                              "letters, digits and _ not starting with a digit")
    if not (args.grasp or args.wrench):
        raise ConfigError("--grasp/--wrench", None, "at least one topic to render")
    try:
        cfg = HapticConfig(grasp_topic=args.grasp, wrench_topic=args.wrench, s_h=args.scale,
                           stale_s=args.stale)
    except Ros2Error as exc:
        raise ConfigError("--scale/--stale", f"{args.scale}/{args.stale}", str(exc)) from exc
    try:
        thimbles = parse_thimbles(args.thimbles)
    except ValueError as exc:
        raise ConfigError("--thimbles", args.thimbles, "NAME=ID,... with ID 0..65535") from exc
    if not thimbles:
        raise ConfigError("--thimbles", args.thimbles, "at least one NAME=ID")
    op = None
    if args.operator is not None:
        try:
            op = parse_operator(args.operator)
        except OperatorConfigError as exc:
            raise ConfigError("--operator", args.operator, exc.allowed) from exc
    specs = [ThimbleSpec(n, i, seed=args.seed * 10 + i) for n, i in thimbles]
    return cfg, specs, op


def _topic_ok(topic: str) -> bool:
    """A ROS 2 topic name (absolute or relative): tokens of [A-Za-z0-9_], none starting with
    a digit, no empty token, no trailing slash."""
    body = topic[1:] if topic.startswith("/") else topic
    if not body or body.endswith("/"):
        return False
    return all(tok and not tok[0].isdigit() and all(c.isalnum() or c == "_" for c in tok)
               and tok.isascii() for tok in body.split("/"))


def run_haptic(args: argparse.Namespace) -> int:
    cfg, specs, op_spec = _check(args)
    if not 0 <= args.realtime <= 90:
        raise ConfigError("--realtime-priority", args.realtime, "0 (off) or a priority 1..90")
    sched = set_process_realtime(args.realtime)  # first: later threads and children inherit
    services = ThimbleServices(specs, one_process=True) if args.emulated_thimbles else None
    operator: OperatorSource | None = None
    stop = threading.Event()
    try:
        if services is not None:
            services.start()
            zconf = host_zenoh_config(services.endpoints, None)
        else:
            zconf = zenoh_config(args, connect=DEVICE_ENDPOINTS)
        with zenoh_session(zconf) as zs:
            try:
                clients = open_clients(zs, specs if services is None else services.specs,
                                       prefix=args.prefix, timeout=args.wait)
            except RuntimeError as exc:
                raise RunError(f"{exc} ({describe_endpoints(zconf)}); start the thimbles' "
                               "device services or use --emulated-thimbles") from exc
            try:
                if op_spec is not None:
                    operator = open_operator(op_spec, OperatorContext(
                        seed=args.seed, zenoh_session=zs, prefix=args.prefix,
                        fingertip_names=tuple(s.name for s in specs)))
                    operator.start()
                with HapticDevice(clients, cfg, operator,
                                  domain_id=args.ros_domain_id) as dev, _stop_on_sigint(stop):
                    print("thimble-host ros2 haptic: rendering " + ", ".join(
                        f"{k} {t}" for k, t in (("grasp", cfg.grasp_topic),
                                                ("wrench", cfg.wrench_topic)) if t)
                        + " on " + ", ".join(s.name for s in specs) + " (Ctrl-C stops)",
                        file=sys.stderr, flush=True)
                    dev.run(args.duration, stop)
                    summary = dev.summary()
                summary["node"] = dev.close()
                summary["scheduling"] = sched
            finally:
                for c in clients.values():
                    c.close()
                if operator is not None:
                    operator.close()
    finally:
        if services is not None:
            services.close()
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        for k in ("received", "rejected", "renders", "input_lost_events", "latency_ms",
                  "thimbles"):
            print(f"  {k:<18} {summary[k]}")
    return 0


def run_bench(args: argparse.Namespace) -> int:
    from host.ops.bench_ros2 import format_bench  # deferred: the bench's device process
    from host.ops.bench_ros2 import run_bench as bench  # deferred: the same

    positive("--seconds", args.seconds, unit="s")
    positive("--rate", args.rate, unit="Hz")
    check_domain(args.ros_domain_id)
    if not 0 <= args.realtime <= 90:
        raise ConfigError("--realtime-priority", args.realtime, "0 (off) or a priority 1..90")
    r = bench(seconds=args.seconds, rate_hz=args.rate, domain_id=args.ros_domain_id,
              realtime=args.realtime)
    print(json.dumps(r, default=str) if args.json else format_bench(r))
    return 0
