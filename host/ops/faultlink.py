"""A fault-injecting Zenoh link between a host and its thimbles (the HIL tests in hil_tests/).

    python -m host.ops.faultlink --listen tcp/127.0.0.1:H --connect tcp/127.0.0.1:D [...]
        [--prefix pt] [--delay-ms 20] [--jitter-ms 5] [--loss 0.05] [--reorder 0.05]
        [--duplicate 0.02] [--blackout AT:DUR ...] [--seed 0] [--stats-file PATH]

Two separate Zenoh sessions, not connected to each other (gossip and multicast scouting off):
the *host side* listens where the host connects, the *device side* connects to the device
services. The thimble keys are forwarded:

- ``<prefix>/thimble/<id>/cmd``   host → device (faults applied)
- ``<prefix>/thimble/<id>/state`` device → host (faults applied)
- ``<prefix>/thimble/<id>/info``  queries host → device, replies back (only the blackout)
- ``<prefix>/thimble/<id>/alive`` liveliness tokens mirrored device → host (no faults)

Faults per message, drawn from one seeded generator (:func:`fate`): loss with probability
``loss``; otherwise a delay uniform in ``delay ± jitter``; with probability ``reorder`` an
extra ``reorder_extra_s`` (longer than a 100 Hz period plus the jitter span, so the next
message overtakes it); with probability ``duplicate`` a second copy ``duplicate_gap_s``
later. Blackouts ``AT:DUR`` [s] count from the first command forwarded (≈ the host session's
start): nothing passes in either direction, also what was already queued.

Each direction also reports, per key, its *quiet spells*: when the link went ``QUIET_S``
(30 ms) or longer without forwarding a fresh message of that key, one newer than every message
of the key it forwarded before (a reordered message that arrives after a newer one, or a
duplicate's second copy, is not fresh: the device refuses it). Lost messages, the jitter, a
late message and a host that stops sending all make such a spell; it is what a device's 50 ms
watchdog sees, so a trip without one is the device's fault.

Counters (what was injected) are written as JSON to ``--stats-file`` every 0.25 s and at
exit, and printed on stdout at exit (SIGTERM/SIGINT → exit 0).
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import logging
import os
import queue
import random
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pi_thimble.zenoh_config import make_config
from pi_thimble.zenoh_session import settle_after_close

from sim.team.errors import TeamSimError

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

DIRECTIONS = ("cmd", "state")  #: host → device, device → host


class FaultLinkError(TeamSimError, RuntimeError):
    """Bad fault parameters (names the field, the value and what is allowed)."""


@dataclass(frozen=True)
class FaultParams:
    """What to inject (SI units; probabilities in [0, 1])."""

    delay_s: float = 0.020  #: mean one-way delay [s]
    jitter_s: float = 0.005  #: delay uniform in delay ± jitter [s]
    loss: float = 0.05  #: probability a message is lost
    reorder: float = 0.05  #: probability a message is held back by reorder_extra_s
    reorder_extra_s: float = 0.025  #: > one 100 Hz period + the jitter span [s]
    duplicate: float = 0.02  #: probability a second copy is sent
    duplicate_gap_s: float = 0.002  #: the copy's extra delay [s]
    blackouts: tuple[tuple[float, float], ...] = ()  #: (start, duration) [s] after 1st cmd
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "reorder", "duplicate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise FaultLinkError(f"{name} = {v!r}; allowed: a probability in [0, 1]")
        for name in ("delay_s", "jitter_s", "reorder_extra_s", "duplicate_gap_s"):
            v = getattr(self, name)
            if not 0.0 <= v <= 10.0:
                raise FaultLinkError(f"{name} = {v!r}; allowed: 0..10 s")
        if self.jitter_s > self.delay_s:
            raise FaultLinkError(f"jitter_s = {self.jitter_s!r}; allowed: <= delay_s "
                                 f"({self.delay_s!r} s)")
        for a, d in self.blackouts:
            if not (a >= 0.0 and d > 0.0):
                raise FaultLinkError(f"blackout {a}:{d}; allowed: AT >= 0 s, DUR > 0 s")


@dataclass(frozen=True)
class Fate:
    """What happens to one message: the delays of the copies sent (empty: lost)."""

    delays: tuple[float, ...]
    lost: bool = False
    reordered: bool = False
    duplicated: bool = False


def fate(rng: random.Random, p: FaultParams) -> Fate:
    """Draw one message's fate (pure given the generator's state)."""
    if rng.random() < p.loss:
        return Fate((), lost=True)
    d = p.delay_s + rng.uniform(-p.jitter_s, p.jitter_s)
    reordered = rng.random() < p.reorder
    if reordered:
        d += p.reorder_extra_s
    duplicated = rng.random() < p.duplicate
    delays = (d, d + p.duplicate_gap_s) if duplicated else (d,)
    return Fate(delays, reordered=reordered, duplicated=duplicated)


def in_blackout(now: float, t0: float | None, blackouts: Sequence[tuple[float, float]]) -> bool:
    """Whether ``now`` [s] falls in a blackout counted from ``t0`` (None: not started)."""
    if t0 is None:
        return False
    return any(t0 + a <= now < t0 + a + d for a, d in blackouts)


@dataclass
class Counters:
    """What one direction saw and injected."""

    received: int = 0
    forwarded: int = 0  #: copies sent on
    lost: int = 0  #: random loss
    blackout: int = 0  #: dropped in a blackout (on arrival or while queued)
    reordered: int = 0
    duplicated: int = 0
    delay_min_ms: float = float("inf")
    delay_max_ms: float = 0.0
    delay_sum_ms: float = 0.0
    per_key: dict[str, int] = field(default_factory=dict)
    #: per key, the spells of QUIET_S or longer without a fresh message forwarded: (the last
    #: fresh forward before, the first after [s, monotonic]); see the module doc
    quiet: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    _fresh: dict[str, tuple[int, float]] = field(default_factory=dict)  # (arrival no., when)

    def forwarded_at(self, key: str, arrival: int, now: float) -> None:
        """Note the ``arrival``-th message of ``key`` forwarded at ``now``: fresh when it
        arrived after every message of the key forwarded before."""
        last = self._fresh.get(key)
        if last is not None and arrival <= last[0]:
            return  # overtaken, or a duplicate's second copy: the device refuses it
        if last is not None and now - last[1] >= QUIET_S:
            self.quiet.setdefault(key, []).append((last[1], now))
        self._fresh[key] = (arrival, now)

    def as_dict(self) -> dict[str, Any]:
        n = max(1, self.forwarded)
        return {"received": self.received, "forwarded": self.forwarded, "lost": self.lost,
                "blackout": self.blackout, "reordered": self.reordered,
                "duplicated": self.duplicated,
                "delay_ms": {"min": None if self.forwarded == 0 else round(self.delay_min_ms, 3),
                             "mean": round(self.delay_sum_ms / n, 3),
                             "max": round(self.delay_max_ms, 3)},
                "per_key": dict(self.per_key),
                "quiet": {k: [list(q) for q in v] for k, v in self.quiet.items()}}


#: a spell this long without a fresh message forwarded is reported (``Counters.quiet``): three
#: periods of a 100 Hz stream, 20 ms short of a device's 50 ms watchdog
QUIET_S = 0.03


class FaultLink:
    """The two sessions, the forwarding and the scheduler thread (see the module doc)."""

    def __init__(self, params: FaultParams, prefix: str, listen: Sequence[str],
                 connect: Sequence[str]) -> None:
        import zenoh

        self.p = params
        self.prefix = prefix
        self._z = zenoh
        self._rng = random.Random(params.seed)
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self._heap: list[tuple[float, int, str, str, bytes, float, int]] = []
        self._tie = itertools.count()
        self.counters = {d: Counters() for d in DIRECTIONS}
        self.t0: float | None = None
        self.info_forwarded = 0
        self.info_answered = 0
        self.tokens: dict[str, zenoh.LivelinessToken] = {}
        self._pubs: dict[tuple[str, str], zenoh.Publisher] = {}
        self._stop = threading.Event()
        extra = {"scouting/gossip/enabled": False}
        self.host_side = zenoh.open(make_config(mode="peer", listen=list(listen), extra=extra))
        try:
            self.device_side = zenoh.open(make_config(mode="peer", connect=list(connect),
                                                      extra=extra))
        except BaseException:
            self.host_side.close()
            raise
        root = f"{prefix}/thimble/*"
        self._queries: queue.Queue[zenoh.Query] = queue.Queue(maxsize=64)
        self._entities: list[zenoh.Subscriber[None] | zenoh.Queryable[None]] = [
            self.host_side.declare_subscriber(f"{root}/cmd", lambda s: self._on("cmd", s)),
            self.device_side.declare_subscriber(f"{root}/state",
                                                lambda s: self._on("state", s)),
            self.host_side.declare_queryable(f"{root}/info", self._on_query),
            self.device_side.liveliness().declare_subscriber(f"{root}/alive", self._on_alive,
                                                             history=True),
        ]
        self._threads = [threading.Thread(target=self._schedule, name="faultlink-sched",
                                          daemon=True),
                         threading.Thread(target=self._serve_queries, name="faultlink-info",
                                          daemon=True)]
        for t in self._threads:
            t.start()

    # ------------------------------------------------------------------ zenoh callbacks
    def _on(self, direction: str, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
        except Exception:  # noqa: BLE001 - never out of a zenoh callback
            log.exception("unreadable sample")
            return
        now = time.monotonic()
        with self._cv:
            c = self.counters[direction]
            c.received += 1
            c.per_key[key] = c.per_key.get(key, 0) + 1
            if direction == "cmd" and self.t0 is None:
                self.t0 = now
            if in_blackout(now, self.t0, self.p.blackouts):
                c.blackout += 1
                return
            f = fate(self._rng, self.p)
            if f.lost:
                c.lost += 1
                return
            c.reordered += f.reordered
            c.duplicated += f.duplicated
            arrival = c.per_key[key]
            for d in f.delays:
                heapq.heappush(self._heap, (now + d, next(self._tie), direction, key, payload,
                                            now, arrival))
            self._cv.notify()

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            log.warning("info queries pile up: one dropped")

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            with self._lock:
                if sample.kind == self._z.SampleKind.PUT and key not in self.tokens:
                    self.tokens[key] = self.host_side.liveliness().declare_token(key)
                elif sample.kind != self._z.SampleKind.PUT and key in self.tokens:
                    self.tokens.pop(key).undeclare()
        except Exception:  # noqa: BLE001 - a callback must not raise into Zenoh
            log.exception("liveliness mirror failed")

    # ------------------------------------------------------------------ threads
    def _publisher(self, direction: str, key: str) -> zenoh.Publisher:
        pub = self._pubs.get((direction, key))
        if pub is None:
            z = self._z
            sess = self.device_side if direction == "cmd" else self.host_side
            prio = z.Priority.REAL_TIME if direction == "cmd" else z.Priority.DATA_HIGH
            pub = sess.declare_publisher(key, priority=prio,
                                         congestion_control=z.CongestionControl.DROP,
                                         express=True)
            self._pubs[(direction, key)] = pub
        return pub

    def _schedule(self) -> None:
        while not self._stop.is_set():
            with self._cv:
                while not self._heap and not self._stop.is_set():
                    self._cv.wait(0.1)
                if self._stop.is_set():
                    return
                due = self._heap[0][0]
                now = time.monotonic()
                if due > now:
                    self._cv.wait(due - now)
                    continue
                _, _, direction, key, payload, t_arrival, arrival = heapq.heappop(self._heap)
                c = self.counters[direction]
                if in_blackout(now, self.t0, self.p.blackouts):
                    c.blackout += 1
                    continue
                c.forwarded += 1
            try:
                self._publisher(direction, key).put(payload)
            except Exception as exc:  # noqa: BLE001 - a closed session at shutdown
                log.debug("forward failed: %s", exc)
            sent = time.monotonic()
            lat = 1e3 * (sent - t_arrival)  # the delay as injected [ms]
            with self._lock:
                c.forwarded_at(key, arrival, sent)
                c.delay_min_ms = min(c.delay_min_ms, lat)
                c.delay_max_ms = max(c.delay_max_ms, lat)
                c.delay_sum_ms += lat

    def _serve_queries(self) -> None:
        while not self._stop.is_set():
            try:
                q = self._queries.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                if in_blackout(time.monotonic(), self.t0, self.p.blackouts):
                    continue
                key = str(q.key_expr)
                payload = q.payload.to_bytes() if q.payload is not None else None
                self.info_forwarded += 1
                replies = self.device_side.get(key, payload=payload, timeout=1.0)
                for r in replies:
                    if r.ok is not None:
                        q.reply(str(r.ok.key_expr), r.ok.payload.to_bytes())
                        self.info_answered += 1
            except Exception:  # noqa: BLE001 - one bad query must not stop the link
                log.exception("info query forwarding failed")
            finally:
                try:
                    q.drop()
                except Exception as exc:  # noqa: BLE001 - the query is over either way
                    log.debug("info query drop failed: %s", exc)

    # ------------------------------------------------------------------ results
    def stats(self) -> dict[str, Any]:
        with self._lock:
            t0 = self.t0
            return {
                "params": {k: v for k, v in self.p.__dict__.items()},
                "t0": t0,
                "blackouts_mono": [[t0 + a, t0 + a + d] for a, d in self.p.blackouts]
                if t0 is not None else [],
                **{d: self.counters[d].as_dict() for d in DIRECTIONS},
                "info": {"forwarded": self.info_forwarded, "answered": self.info_answered},
                "tokens": sorted(self.tokens),
            }

    def close(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        for t in self._threads:
            t.join(2.0)
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception as exc:  # noqa: BLE001 - closing the rest matters more
                log.debug("undeclare of %s failed: %s", e, exc)
        for s in (self.device_side, self.host_side):
            try:
                s.close()
            except Exception as exc:  # noqa: BLE001 - as above
                log.debug("close of a Zenoh session failed: %s", exc)


def _write(path: Path | None, stats: dict[str, Any]) -> None:
    if path is None:
        return
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(stats))
    os.replace(tmp, path)


def _blackout(text: str) -> tuple[float, float]:
    a, sep, d = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return float(a), float(d)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--blackout {text!r}; allowed: AT:DUR in seconds, "
                                         "e.g. 7:2") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m host.ops.faultlink", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                    help="where the host connects (host side)")
    ap.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                    help="a device endpoint (device side; repeatable)")
    ap.add_argument("--prefix", default="pt")
    ap.add_argument("--delay-ms", type=float, default=20.0)
    ap.add_argument("--jitter-ms", type=float, default=5.0)
    ap.add_argument("--loss", type=float, default=0.05)
    ap.add_argument("--reorder", type=float, default=0.05)
    ap.add_argument("--duplicate", type=float, default=0.02)
    ap.add_argument("--blackout", type=_blackout, action="append", default=[],
                    metavar="AT:DUR", help="blackout [s] after the first command (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stats-file", type=Path, default=None)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        params = FaultParams(delay_s=args.delay_ms / 1e3, jitter_s=args.jitter_ms / 1e3,
                             loss=args.loss, reorder=args.reorder, duplicate=args.duplicate,
                             blackouts=tuple(args.blackout), seed=args.seed)
    except FaultLinkError as exc:
        print(f"faultlink: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    link = FaultLink(params, args.prefix, args.listen, args.connect)
    print(json.dumps({"faultlink": {"listen": args.listen, "connect": args.connect}}),
          flush=True)
    try:
        while not stop.wait(0.25):
            _write(args.stats_file, link.stats())
    finally:
        link.close()
        stats = link.stats()
        _write(args.stats_file, stats)

        settle_after_close()
    print(json.dumps(stats), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
