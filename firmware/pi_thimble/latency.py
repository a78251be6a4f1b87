"""The device side of the latency benchmark (``thimble-host bench latency``).

``python -m pi_thimble.latency --listen tcp/127.0.0.1:7447 [--hardware emulated|pi]
[--config PATH] [--rate HZ] [--prefix bench] [--realtime PRIO]`` runs the real device
service (DeviceService, the configured drivers over the real chips or the chip emulators, a
ZenohLink in the device role) and, on the same Zenoh session, two benchmark entities:

``<prefix>/bench/<id>/ping`` → ``<prefix>/bench/<id>/pong``
    an echo: each ping (``PING``: seq u64, host send time f64) is published back at once as a
    pong (``PONG``: seq, host send time, device receive time f64 [s, device monotonic]) with
    the commands' QoS (Priority.REAL_TIME, CongestionControl.DROP, express). The host's
    round trips are the raw Zenoh baseline; the device times give the clock offset when host
    and device do not share a clock.
``<prefix>/bench/<id>/samples`` (queryable)
    payload ``reset``: forget every sample so far (the host's measurement window starts;
    the reply is the device's counters as JSON);
    ``fetch``: reply with every sample since (:func:`encode_samples`).

What is stamped, all on the device's ``time.monotonic()`` [s] (CLOCK_MONOTONIC):

- per command (on the link's receive thread): ``t_cb`` when the link hands the decoded
  command to the service (its on_message), ``t_lock`` once the service holds its lock (the
  loop's period may hold it), ``t_ik0``/``t_ik1`` around inverse kinematics + pulse limits,
  ``t_drv`` when the servo driver's write returned, ``t_chip`` the servo chip's own stamp of
  the register write under ``--hardware emulated`` with a PCA9685 (else ``t_drv``: on a Pi the
  write is on the wire when the driver returns), ``t_applied`` the service's
  ``on_command_applied`` time. Flags: the chip (driver) was written by this command on this
  thread; the rate limiter or a limit held the command back (the applied pose is not the
  commanded one); the chip's PWM register values changed.
- per State: ``t_device`` (the State's own stamp: the period's time, taken just before the
  ADC is read), ``t_conv`` (the emulated ADC's last conversion; NaN on a Pi), ``t_adc`` (the
  ADC driver's oversampled read returned), ``t_put`` / ``t_put_ret`` around the link's send;
  flag: published by the period (an FSR sample), not by a mode change.

The stamps are taken by thin wrappers set on the instances (``link.on_message``,
``link.send``, ``hw.read_volts``, ``hw.write_pulses`` and the service's command handler and
pulse computation) plus the service's ``on_command_applied`` and ``on_period`` hooks: the
device code that runs is the shipped code; each wrapper costs about a microsecond.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import signal
import struct
import sys
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from types import FrameType
from typing import TYPE_CHECKING, Any

from pi_thimble import config as config_mod
from pi_thimble.hardware import Hardware, open_hardware
from pi_thimble.links.zenoh_link import ZenohLink
from pi_thimble.protocol import Command, Message, State
from pi_thimble.zenoh_config import make_config
from pi_thimble.zenoh_session import settle_after_close

if TYPE_CHECKING:
    import zenoh

    from pi_thimble.device import DeviceService

log = logging.getLogger(__name__)

PING = struct.Struct("<Qd")  #: seq, host send time [s]
PONG = struct.Struct("<Qdd")  #: seq, host send time [s], device receive time [s]
MAX_SAMPLES = 1 << 19  #: per series (87 min at 100 Hz); beyond it nothing is kept until a reset

CMD_FIELDS = ("t_host", "t_cb", "t_lock", "t_ik0", "t_ik1", "t_drv", "t_chip", "t_applied")
STATE_FIELDS = ("t_device", "t_conv", "t_adc", "t_put", "t_put_ret")
FLAG_WRITTEN = 1  #: the servo chip was written while this command was applied
FLAG_HELD = 2  #: the applied pose is not the commanded one (rate limit or a limit)
FLAG_CHANGED = 4  #: the chip's PWM register values changed (emulated PCA9685 only)
FLAG_PERIOD = 1  #: state flag: published by the loop's period (an FSR sample)


def bench_key(prefix: str, device_id: int, leaf: str) -> str:
    """``<prefix>/bench/<id>/<leaf>`` (leaf: "ping", "pong", "samples")."""
    return f"{prefix}/bench/{device_id}/{leaf}"


# ----------------------------------------------------------------------------- samples wire


def encode_samples(meta: dict[str, Any], series: dict[str, array]) -> bytes:
    """One reply: a JSON header line (``meta`` and each array's name, type code, length),
    then the arrays' raw bytes in that order (little-endian machine arrays)."""
    if sys.byteorder != "little":  # the Pi and x86 are little-endian; refuse to guess
        raise RuntimeError("encode_samples: big-endian machines are not supported")
    names = list(series)
    head = {"meta": meta, "arrays": [[n, series[n].typecode, len(series[n])] for n in names]}
    return json.dumps(head).encode() + b"\n" + b"".join(series[n].tobytes() for n in names)


def decode_samples(buf: bytes) -> tuple[dict[str, Any], dict[str, array]]:
    """The inverse of :func:`encode_samples`; ValueError if ``buf`` is cut short."""
    nl = buf.index(b"\n")
    head = json.loads(buf[:nl])
    out: dict[str, array] = {}
    pos = nl + 1
    for name, code, n in head["arrays"]:
        a = array(code)
        size = a.itemsize * int(n)
        if pos + size > len(buf):
            raise ValueError(f"samples reply cut short in {name!r}: {len(buf)} bytes")
        a.frombytes(buf[pos:pos + size])
        out[name] = a
        pos += size
    return head["meta"], out


# ----------------------------------------------------------------------------- the recorder


class LatencyRecorder:
    """Stamps the command and state paths of one running DeviceService (see module doc).

    ``attach`` installs the wrappers; the arrays are appended from the link's receive thread
    (commands) and the loop thread (states) and read after :meth:`snapshot` under the lock.
    """

    def __init__(self, service: DeviceService, hw: Hardware, link: ZenohLink,
                 clock: Callable[[], float]) -> None:
        self.service, self.hw, self.link = service, hw, link
        self.clock = clock
        self._lock = threading.Lock()
        emu = getattr(hw, "emulator", None)
        self._pca = getattr(emu, "pca", None) if emu is not None else None
        adc_chip = getattr(emu, "adc_chip", None) if emu is not None else None
        self._adc_chip = adc_chip if hasattr(adc_chip, "t_conversion") else None
        self.cmd_stamp = ("emulated PCA9685 register write" if self._pca is not None
                          else "servo driver write returned")
        self._reset_arrays()
        # scratch of the command in flight (one receive thread applies commands)
        self._cmd_thread = 0
        self._t_cb = self._t_lock = self._t_ik0 = self._t_ik1 = math.nan
        self._t_drv = math.nan
        self._drv_thread = 0
        self._t_adc = math.nan

    def _reset_arrays(self) -> None:
        self.cmd_seq = array("q")
        self.cmd = {f: array("d") for f in CMD_FIELDS}
        self.cmd_flags = array("b")
        self.st_seq = array("q")
        self.st = {f: array("d") for f in STATE_FIELDS}
        self.st_flags = array("b")
        self.no_write = 0

    def reset(self) -> None:
        with self._lock:
            self._reset_arrays()

    # -- the service's probe (pi_thimble.device.DeviceProbe) ------------------------------

    def command_locked(self) -> None:
        if threading.get_ident() == self._cmd_thread:
            self._t_lock = self.clock()  # called with the service's lock held

    def ik_started(self) -> None:
        if threading.get_ident() == self._cmd_thread:
            self._t_ik0 = self.clock()

    def ik_done(self) -> None:
        if threading.get_ident() == self._cmd_thread:
            self._t_ik1 = self.clock()

    # -- wrappers -----------------------------------------------------------------------

    def attach(self) -> None:
        svc, hw, link = self.service, self.hw, self.link
        clock = self.clock
        get_ident = threading.get_ident
        deliver = link.on_message  # the service's on_message (set by service.attach)
        assert deliver is not None, "the service is attached to the link first"

        def on_message(msg: Message) -> None:
            self._cmd_thread = get_ident()
            self._t_cb = clock()
            self._t_lock = self._t_ik0 = self._t_ik1 = self._t_drv = math.nan
            deliver(msg)

        link.on_message = on_message

        svc.probe = self  # command_locked, ik_started, ik_done (pi_thimble.device.DeviceProbe)

        write = hw.write_pulses

        def write_pulses(pulses_us: Sequence[float]) -> None:
            write(pulses_us)
            self._t_drv = clock()
            self._drv_thread = get_ident()

        hw.write_pulses = write_pulses  # type: ignore[method-assign]

        read = hw.read_volts

        def read_volts(out: list[float]) -> int:
            r = read(out)
            self._t_adc = clock()
            return int(r)

        hw.read_volts = read_volts  # type: ignore[method-assign]

        send = link.send

        def send_wrapped(msg: Message) -> bool:
            if not isinstance(msg, State):  # only a State is stamped
                return bool(send(msg))
            t_put = clock()
            ok = send(msg)
            t_ret = clock()
            chip = self._adc_chip
            with self._lock:
                if len(self.st_seq) < MAX_SAMPLES:
                    self.st_seq.append(msg.seq)
                    st = self.st
                    st["t_device"].append(msg.t_device)
                    st["t_conv"].append(chip.t_conversion if chip is not None else math.nan)
                    st["t_adc"].append(self._t_adc)
                    st["t_put"].append(t_put)
                    st["t_put_ret"].append(t_ret)
                    self.st_flags.append(0)
            return bool(ok)

        link.send = send_wrapped  # type: ignore[method-assign]
        prev_period = svc.on_period

        def on_period(now: float) -> None:
            with self._lock:
                if self.st_seq and self.st["t_device"][-1] == now:
                    self.st_flags[-1] = FLAG_PERIOD
            if prev_period is not None:
                prev_period(now)

        svc.on_period = on_period
        svc.on_command_applied = self._on_command_applied

    def _on_command_applied(self, cmd: Command, t_after: float) -> None:
        me = threading.get_ident()
        if me != self._cmd_thread:
            return
        t_cb = self._t_cb
        written = self._drv_thread == me and self._t_drv >= t_cb
        flags = 0
        t_chip = math.nan
        if written:
            flags |= FLAG_WRITTEN
            pca = self._pca
            if pca is not None and pca.pulse_write_thread == me and pca.t_pulse_write >= t_cb:
                t_chip = pca.t_pulse_write
                if pca.pulse_write_changed:
                    flags |= FLAG_CHANGED
            elif pca is None:
                t_chip = self._t_drv
        applied = getattr(self.service, "_applied", None)
        if applied is not None and (abs(applied.alpha - cmd.alpha) > 1e-9
                                    or abs(applied.beta - cmd.beta) > 1e-9
                                    or abs(applied.d - cmd.d) > 1e-12):
            flags |= FLAG_HELD
        with self._lock:
            if not written:
                self.no_write += 1
            if len(self.cmd_seq) >= MAX_SAMPLES:
                return
            self.cmd_seq.append(cmd.seq)
            c = self.cmd
            c["t_host"].append(cmd.t_host)
            c["t_cb"].append(t_cb)
            c["t_lock"].append(self._t_lock)
            c["t_ik0"].append(self._t_ik0)
            c["t_ik1"].append(self._t_ik1)
            c["t_drv"].append(self._t_drv if written else math.nan)
            c["t_chip"].append(t_chip)
            c["t_applied"].append(t_after)
            self.cmd_flags.append(flags)

    def snapshot(self, meta: dict[str, Any]) -> bytes:
        """Every sample since the last reset, encoded (:func:`encode_samples`)."""
        with self._lock:
            series: dict[str, array] = {"cmd_seq": array("q", self.cmd_seq)}
            series.update({f"cmd_{k}": array("d", v) for k, v in self.cmd.items()})
            series["cmd_flags"] = array("b", self.cmd_flags)
            series["st_seq"] = array("q", self.st_seq)
            series.update({f"st_{k}": array("d", v) for k, v in self.st.items()})
            series["st_flags"] = array("b", self.st_flags)
            meta = dict(meta, commands_not_written=self.no_write, cmd_stamp=self.cmd_stamp,
                        adc_stamp=("emulated ADC conversion" if self._adc_chip is not None
                                   else None))
        return encode_samples(meta, series)


# ----------------------------------------------------------------------------- bench entities


class BenchEntities:
    """The echo and the samples queryable on the device link's Zenoh session."""

    def __init__(self, session: zenoh.Session, prefix: str, device_id: int,
                 recorder: LatencyRecorder,
                 meta: Callable[[], dict[str, Any]], clock: Callable[[], float]) -> None:
        import zenoh

        self.recorder, self.meta, self.clock = recorder, meta, clock
        self.pings = 0
        self._pong = session.declare_publisher(
            bench_key(prefix, device_id, "pong"), priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP, express=True)
        self._entities: list[zenoh.Publisher | zenoh.Subscriber[None] | zenoh.Queryable[None]] = [
            self._pong,
            session.declare_subscriber(bench_key(prefix, device_id, "ping"), self._on_ping),
            session.declare_queryable(bench_key(prefix, device_id, "samples"), self._on_query),
        ]

    def _on_ping(self, sample: zenoh.Sample) -> None:
        t = self.clock()
        try:
            seq, t_host = PING.unpack(sample.payload.to_bytes())
            self._pong.put(PONG.pack(seq, t_host, t))
            self.pings += 1
        except Exception:  # never let anything out of a zenoh callback
            log.exception("bad ping")

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            what = query.payload.to_bytes() if query.payload is not None else b"fetch"
            if what == b"reset":
                self.recorder.reset()
                query.reply(query.key_expr, json.dumps(self.meta()).encode())
            else:
                query.reply(query.key_expr, self.recorder.snapshot(self.meta()))
        except Exception:  # a Zenoh query callback: nothing may escape into Zenoh's thread
            log.exception("samples query failed")

    def close(self) -> None:
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - closing: keep closing the rest
                log.debug("undeclare failed", exc_info=True)
        self._entities.clear()


# ----------------------------------------------------------------------------- main


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m pi_thimble.latency",
        description="The device side of `thimble-host bench latency`: the device service "
                    "with an echo and a samples queryable on its Zenoh session.")
    p.add_argument("--config", default=None, help="device config TOML (default: shipped)")
    p.add_argument("--hardware", choices=("emulated", "pi"), default=None,
                   help="override hardware.backend")
    p.add_argument("--listen", action="append", default=[],
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--connect", action="append", default=[],
                   help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--rate", type=float, default=None, help="device loop rate [Hz]")
    p.add_argument("--prefix", default="bench", help="Zenoh key prefix (default bench)")
    p.add_argument("--seconds", type=float, default=None,
                   help="stop after this long [s] (default: until SIGTERM/SIGINT)")
    p.add_argument("--realtime", type=int, default=0, metavar="PRIO",
                   help="SCHED_FIFO priority 1..90 for the whole process (every thread, Zenoh's "
                        "receive threads included, inherits it); 0 = off (default)")
    p.add_argument("--log-level", default="WARNING")
    return p.parse_args(argv)


def set_process_realtime(prio: int) -> str:
    """SCHED_FIFO ``prio`` for the calling thread, before any other thread exists, so that
    every thread created later (Zenoh's runtime and callback threads, the device loop)
    inherits it. Returns the policy in effect ("SCHED_FIFO <prio>" or "SCHED_OTHER")."""
    if prio <= 0:
        return "SCHED_OTHER"
    if not 1 <= prio <= 90:
        raise ValueError(f"realtime priority {prio!r}: allowed 1..90 (0 = off)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except (OSError, AttributeError) as exc:
        log.warning("SCHED_FIFO %d not applied (%s): needs CAP_SYS_NICE or an RLIMIT_RTPRIO",
                    prio, exc)
        return "SCHED_OTHER"
    return f"SCHED_FIFO {prio}"


def main(argv: list[str] | None = None) -> int:
    """Run the device with the benchmark entities until a signal; 0 on a clean stop."""
    a = _parse(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=a.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sched = set_process_realtime(a.realtime)  # first: every later thread inherits it
    # the device loads numpy, whose BLAS threads start on import, so its import is
    # deferred until after set_process_realtime: they inherit its policy
    from pi_thimble.device import DeviceService

    cfg = config_mod.load(a.config)
    if a.hardware is not None:
        cfg = dataclasses.replace(cfg, hardware=dataclasses.replace(cfg.hardware,
                                                                    backend=a.hardware))
    if a.rate is not None:
        cfg = dataclasses.replace(cfg, rates=dataclasses.replace(cfg.rates,
                                                                 loop_hz=float(a.rate)))
    if not a.listen and not a.connect:
        print("--listen or --connect: at least one Zenoh endpoint", file=sys.stderr)
        return 2
    clock = time.monotonic
    hw = open_hardware(cfg, clock)
    link: ZenohLink | None = None
    bench: BenchEntities | None = None
    try:
        service = DeviceService(cfg, hw, None, clock=clock)
        link = ZenohLink(make_config(mode="peer", connect=a.connect, listen=a.listen),
                         prefix=a.prefix, role="device", device_id=cfg.device.id)
        service.attach(link)
        rec = LatencyRecorder(service, hw, link, clock)
        rec.attach()

        def meta() -> dict[str, Any]:
            st = service.stats()
            return {"device_id": cfg.device.id, "loop_hz": cfg.rates.loop_hz,
                    "hardware": cfg.hardware.backend, "adc": cfg.hardware.adc.chip,
                    "servos": cfg.hardware.servos.driver, "periods": st.periods,
                    "overruns": st.overruns, "commands_applied": st.commands_applied,
                    "rejected": sum(service.rejected_totals()),
                    "watchdog_trips": st.watchdog_trips, "faults": st.faults,
                    "mode": service.safety.mode.name, "pings": bench.pings if bench else 0,
                    "scheduling": sched,
                    "t_device_now": clock()}

        bench = BenchEntities(link.session, a.prefix, cfg.device.id, rec, meta, clock)

        def _stop(_signum: int, _frame: FrameType | None) -> None:
            service.request_stop()

        signal.signal(signal.SIGTERM, _stop)
        signal.signal(signal.SIGINT, _stop)
        crashed: list[BaseException] = []

        def loop() -> None:
            try:
                service.run(duration=a.seconds)
            except BaseException as exc:  # noqa: BLE001 - handed to the main thread, re-raised
                crashed.append(exc)

        worker = threading.Thread(target=loop, name="pi-thimble-loop")
        worker.start()
        print(json.dumps({"ready": True, "device_id": cfg.device.id}), flush=True)
        while worker.is_alive():
            worker.join(0.2)
        if crashed:
            log.critical("device loop crashed: %r", crashed[0])
            return 1
        return 0
    finally:
        if bench is not None:
            bench.close()
        if link is not None:
            link.close()
        hw.close()
        settle_after_close(0.1)


if __name__ == "__main__":
    sys.exit(main())
