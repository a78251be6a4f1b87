"""A hostile Zenoh peer on a device's command key while a legitimate host commands it.

The hostile peer is its own Zenoh session, peered with the device and with the legitimate
host (so it captures the host's commands off the network, as a peer on the lab network
could). It sends malformed frames (bad magic, version, type, length, a State on the command
key), non-finite and out-of-range commands, another device's id, stale commands (a fresh
sequence number but an old host time) and replays of the host's captured commands. Every
one must be rejected and counted under its reason in the device's State (``rejected``),
exactly as many as were sent; none applied (the applied pose stays the legitimate one); the
servos never leave their limits (every State, and what the emulated servo chip received).
Last, the peer takes over with valid but excessive commands (no authentication on this
layer: mutual TLS is in test_security.py): they are clamped to the limits, never beyond.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import pytest
from pi_thimble.protocol import (
    COMMAND_LAYOUT,
    HEADER,
    MAGIC,
    PROTOCOL_VERSION,
    Command,
    Mode,
    MsgType,
    Reject,
    State,
    StateFlags,
    decode,
    encode,
)

pytestmark = pytest.mark.timeout(120)

LEGIT = dict(alpha=0.05, beta=0.0, d=0.002)
#: the device epoch, read from its States (the hostile frames echo it: only their fault is
#: what rejects them)
EPOCH = [0]


def _frame(dev: int, seq: int, *, t_host: float | None = None, alpha: float = 0.0,
           d: float = 0.001, ttl: float = 1.0, force: float = 0.0, magic: bytes = MAGIC,
           version: int = PROTOCOL_VERSION, mtype: int = MsgType.COMMAND,
           epoch: int | None = None) -> bytes:
    body = COMMAND_LAYOUT.pack(dev, 0, 0, seq, time.monotonic() if t_host is None else t_host,
                               alpha, 0.0, d, ttl, force, EPOCH[0] if epoch is None else epoch)
    return HEADER.pack(magic, version, mtype, len(body)) + body


def test_hostile_peer_rejected_counted_limits_kept(service_factory, free_port_factory, hil,
                                                   record_property) -> None:
    import zenoh
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.zenoh_config import make_config

    if hil.on_pi:
        import os

        endpoint = os.environ.get("THIMBLE_HIL_ENDPOINT", "")
        if not endpoint:
            pytest.fail("THIMBLE_HIL=pi needs THIMBLE_HIL_ENDPOINT=tcp/<pi>:7447")
        dev = int(os.environ.get("THIMBLE_HIL_DEVICE", "1"))
        svc = None
    else:
        svc = service_factory(watchdog_s=0.2, force_cap_n=4.0, prefix=hil.prefix)
        endpoint, dev = svc.endpoint, svc.device_id
    key = f"{hil.prefix}/thimble/{dev}/cmd"
    host_ep = f"tcp/127.0.0.1:{free_port_factory()}"
    states: list[tuple[float, State]] = []
    captured: list[Command] = []
    lock = threading.Lock()

    def on_state(msg) -> None:
        if isinstance(msg, State):
            with lock:
                states.append((time.monotonic(), msg))

    def on_cmd(sample) -> None:
        try:
            c = decode(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - the peer's own garbage comes back too
            return
        if isinstance(c, Command):
            with lock:
                captured.append(c)

    host = ZenohLink(make_config(mode="peer", connect=[endpoint], listen=[host_ep]),
                     prefix=hil.prefix, role="host", device_id=dev, on_message=on_state)
    bad = zenoh.open(make_config(mode="peer", connect=[endpoint, host_ep]))
    stop = threading.Event()
    watch = hil.StatusWatch([svc]) if svc is not None else None
    seq = [int(time.time() * 1000) % (1 << 31)]

    def legit() -> None:
        t_next = time.monotonic()
        while not stop.is_set():
            seq[0] += 1
            host.send(Command(device_id=dev, seq=seq[0], t_host=time.monotonic(), ttl=0.5,
                              epoch=host.epoch, **LEGIT))
            t_next += 0.01
            stop.wait(max(0.0, t_next - time.monotonic()))

    th = threading.Thread(target=legit, daemon=True)
    try:
        sub = bad.declare_subscriber(key, on_cmd)
        pub = bad.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        th.start()

        def latest() -> State | None:
            with lock:
                return states[-1][1] if states else None

        deadline = time.monotonic() + 30.0
        while True:  # the legitimate pose is applied, and the peer hears the host
            st = latest()
            with lock:
                n_cap = len(captured)
            if st is not None and st.mode == Mode.ACTIVE and abs(st.d - LEGIT["d"]) < 1e-6 \
                    and n_cap > 20:
                break
            assert time.monotonic() < deadline, f"not ready: {st}, {n_cap} captured"
            time.sleep(0.02)
        time.sleep(0.3)
        before = latest()
        assert before is not None
        EPOCH[0] = before.epoch
        t_attack = time.monotonic()
        sent = {r: 0 for r in Reject}
        frames: list[tuple[Reject, bytes]] = []
        s0 = seq[0] + 100_000  # fresh sequence numbers: only the fault itself rejects them
        for k in range(5):
            frames += [
                (Reject.BAD_MAGIC, _frame(dev, s0 + k, magic=b"XX")),
                (Reject.BAD_VERSION, _frame(dev, s0 + k, version=PROTOCOL_VERSION + 7)),
                (Reject.BAD_TYPE, _frame(dev, s0 + k, mtype=0x77)),
                (Reject.BAD_LENGTH, _frame(dev, s0 + k)[:-3]),
                (Reject.BAD_LENGTH, MAGIC),
                (Reject.NOT_FINITE, _frame(dev, s0 + k, alpha=math.nan)),
                (Reject.NOT_FINITE, _frame(dev, s0 + k, d=math.inf)),
                (Reject.OUT_OF_RANGE, _frame(dev, s0 + k, d=0.2)),  # beyond the protocol
                (Reject.OUT_OF_RANGE, _frame(dev, s0 + k, alpha=4.0)),
                (Reject.OUT_OF_RANGE, _frame(dev, s0 + k, ttl=20.0)),
                (Reject.WRONG_DEVICE, _frame((dev + 1) & 0xFFFF, s0 + k)),
                (Reject.STALE, _frame(dev, s0 + k, t_host=time.monotonic() - 30.0)),
                (Reject.WRONG_EPOCH, _frame(dev, s0 + k, epoch=EPOCH[0] ^ 0x5A5A5A5A)),
            ]
        st_msg = encode(dataclasses.replace(before, seq=before.seq + 1))
        frames += [(Reject.BAD_TYPE, st_msg)] * 3  # a State on the command key
        with lock:
            # the host's own, 0.1..0.4 s old, of this epoch (on a busy machine the first
            # ones went out before the host had heard a State: epoch 0, WRONG_EPOCH)
            replays = [c for c in captured[-40:-10] if c.epoch == EPOCH[0]]
        for r, f in frames:
            pub.put(f)
            sent[r] += 1
        for c in replays:
            pub.put(encode(c))
        n_replay = len(replays)

        def diff(s: State) -> dict[str, int]:
            return {r.name: s.rejected[r] - before.rejected[r] for r in Reject}

        want = {r.name: n for r, n in sent.items() if n}
        deadline = time.monotonic() + 10.0
        while True:
            st = latest()
            dd = diff(st)
            done = all(dd[k] >= v for k, v in want.items() if k != "STALE") and \
                dd["STALE"] + dd["DUPLICATE"] >= want["STALE"] + n_replay
            if done or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        time.sleep(0.3)  # anything late would still show
        st = latest()
        dd = diff(st)
        with lock:
            window = [s for t, s in states if t >= t_attack]
        # -- take-over with valid but excessive values: clamped, never beyond the limits
        hijack = [Command(device_id=dev, seq=seq[0] + 500_000 + k, t_host=time.monotonic(),
                          alpha=0.9, beta=-0.9, d=0.03, ttl=0.5, epoch=EPOCH[0])
                  for k in range(30)]
        t_hijack = time.monotonic()
        for c in hijack:
            pub.put(encode(dataclasses.replace(c, t_host=time.monotonic())))
            time.sleep(0.01)
        time.sleep(0.3)
        with lock:
            hij = [s for t, s in states if t >= t_hijack]
        stop.set()
        th.join(2.0)
        sub.undeclare()
        pub.undeclare()
    finally:
        stop.set()
        chip = watch.stop() if watch is not None else {}
        host.close()
        bad.close()
    epochs = sorted({s.epoch for s in window})
    figures = {"sent": want, "replays": n_replay, "epochs": len(epochs),
               "rejected": {k: v for k, v in dd.items() if v},
               "states_in_attack": len(window),
               "hijack_max_alpha": max(abs(s.alpha) for s in hij),
               "hijack_max_d": max(s.d for s in hij)}
    print("hostile peer:", figures)
    record_property("hostile_peer", figures)
    # one epoch throughout: a stall of this busy machine's sender longer than resync_s (1 s)
    # would renew it (and turn the replays into WRONG_EPOCH): then the counts are not exact
    assert len(epochs) == 1, figures
    # every hostile frame rejected and counted under its reason, exactly as many as sent
    for k, v in want.items():
        if k != "STALE":
            assert dd[k] == v, (k, dd, want)
    assert dd["STALE"] + dd["DUPLICATE"] == want["STALE"] + n_replay, (dd, want, n_replay)
    assert dd["STALE"] >= want["STALE"]
    assert dd["EXPIRED"] == 0 and dd["BAD_CRC"] == 0
    # none applied: the legitimate pose throughout the attack, never a FAULT
    assert window and all(abs(s.alpha - LEGIT["alpha"]) < 1e-6 and abs(s.d - LEGIT["d"]) < 1e-6
                          for s in window if s.mode == Mode.ACTIVE)
    assert sum(s.mode == Mode.ACTIVE for s in window) >= 0.8 * len(window)
    # the take-over is clamped at the limits (saturated), never beyond
    assert any(s.flags & StateFlags.SATURATED for s in hij)
    with lock:
        every = [s for _, s in states]
    assert all(hil.state_within_limits(s) for s in every)
    for dev_id, samples in chip.items():
        assert samples and all(hil.pulses_within(s["pulses_us"]) for s in samples), dev_id
    if svc is not None:
        assert svc.alive(), svc.log()
        assert "Traceback" not in svc.log()
