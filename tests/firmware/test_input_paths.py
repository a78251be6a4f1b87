"""Every input path of a device (docs/security.md, "Input paths"): nothing but a Command on the
command path changes the platform.

One real DeviceService over the emulated chips with all three link kinds attached: Zenoh
(loopback, its own port), serial (a pty pair) and CAN (python-can's virtual bus). A hostile
sender that knows the wire format (bytes packed by hand from docs/protocol.md, not with the
project's encoder) tries every other path: the Zenoh state, info and alive keys, other keys
under the thimble's prefix, info queries carrying a Command, a State, garbage or another
device's InfoRequest, a liveliness token of its own, every serial frame type and CAN kind,
standard-id CAN frames. Each is counted under its reason (or, where nothing listens, has no
effect at all) and the platform never moves: no command applied, mode INIT, pose and pulses
of the safe pose. Then one well-formed Command on each link's command path moves it (the
positive control: the paths above were not simply dead).
"""

from __future__ import annotations

import importlib.util
import os
import struct
import threading
import time
import tty
from pathlib import Path
from typing import Any

import pytest

_spec = importlib.util.spec_from_file_location("_net", Path(__file__).with_name("_net.py"))
_net = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_net)  # type: ignore[union-attr]
free_port, wait_until = _net.free_port, _net.wait_until

pytestmark = pytest.mark.timeout(120)

DEV = 5
PREFIX = "paths"

# ---- the wire format, from docs/protocol.md alone -------------------------------------------
HDR = struct.Struct("<2sBBH")
#: device_id, mode, reserved, seq, t_host, α, β, d, ttl, F, epoch
CMD = struct.Struct("<HBBIdfffffI")
STATE = struct.Struct("<HBBIdfifff3fHH12IIIffI")
INFO_REQ = struct.Struct("<HHI")
INFO = struct.Struct("<HBB16s16sIff5f5fI")
#: the device epoch the commands echo (the test reads it from the device's States)
EPOCH = [0]


def pt(mtype: int, body: bytes) -> bytes:
    return HDR.pack(b"PT", 2, mtype, len(body)) + body


def command(seq: int, *, dev: int = DEV, d: float = 0.003, alpha: float = 0.1,
            ttl: float = 0.5) -> bytes:
    return pt(1, CMD.pack(dev, 0, 0, seq, time.monotonic(), alpha, 0.0, d, ttl, 0.0,
                          EPOCH[0]))


def state(dev: int = DEV) -> bytes:
    return pt(2, STATE.pack(dev, 1, 0, 9, 1.0, 2.0, 100, 0.2, 0.0, 0.004, 1500.0, 1500.0,
                            1500.0, 0, 0, *([0] * 12), 0, 0, 0.0, 1.5, 1))


def info_request(dev: int = DEV, seq: int = 1) -> bytes:
    return pt(3, INFO_REQ.pack(dev, 0, seq))


def info(dev: int = DEV) -> bytes:
    return pt(4, INFO.pack(dev, 2, 0, b"evil", b"9.9", 0, 100.0, 0.05, 2.5, 1.0, 0.2, 1e4, 3.3,
                           0.5, 0.05, 50.0, 500.0, 2500.0, 1))


def crc16(data: bytes) -> int:  # CRC-16/CCITT-FALSE, as protocol.md states it
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs(data: bytes) -> bytes:
    out, block = bytearray(), bytearray()
    for b in data:
        if b == 0:
            out += bytes([len(block) + 1]) + block
            block = bytearray()
        else:
            block.append(b)
            if len(block) == 254:
                out += b"\xff" + block
                block = bytearray()
    return bytes(out + bytes([len(block) + 1]) + block)


def serial_frame(msg: bytes) -> bytes:
    return b"\x00" + cobs(msg + struct.pack("<H", crc16(msg))) + b"\x00"


def can_id(kind: int, tag: int, index: int, dev: int = DEV) -> int:
    return 2 << 26 | kind << 24 | (tag & 0xF) << 20 | index << 16 | dev


def can_command(seq: int, dev: int = DEV) -> list[tuple[int, bytes]]:
    """The four frames of a COMMAND group (kind 0), quanta from the CAN table."""
    f0 = struct.pack("<IHBB", seq, 500, 0, 0)
    f1 = struct.pack("<d", time.monotonic())
    f2 = struct.pack("<hhHH", 1000, 0, 3000, 0)  # α 0.1 rad, β 0, d 3 mm, F 0
    f3 = struct.pack("<II", EPOCH[0], 0)
    return [(can_id(0, seq, i, dev), f) for i, f in enumerate((f0, f1, f2, f3))]


# ---- the device under attack ----------------------------------------------------------------


class Pty:
    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def device(tmp_path: Path) -> Any:
    import can
    from pi_thimble import config
    from pi_thimble.device import DeviceService
    from pi_thimble.hardware import open_emulated
    from pi_thimble.links.can_link import CanLink
    from pi_thimble.links.serial_link import SerialLink
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.zenoh_config import make_config

    cfg = config.loads(f'calibration_path = "{tmp_path / "cal.json"}"\n[device]\nid = {DEV}\n'
                       '[hardware]\nbackend = "emulated"\n')
    hw = open_emulated(cfg)
    svc = DeviceService(cfg, hw)
    ep = f"tcp/127.0.0.1:{free_port()}"
    channel = f"paths-{os.getpid()}-{time.monotonic_ns()}"
    pty = Pty()
    links: list[Any] = []
    bus = None
    worker = threading.Thread(target=svc.run, daemon=True)
    try:
        links.append(ZenohLink(make_config(listen=[ep]), prefix=PREFIX, role="device",
                               device_id=DEV))
        links.append(SerialLink(pty.path, role="device", device_id=DEV, baud=1_000_000))
        links.append(CanLink(channel, role="device", device_id=DEV, interface="virtual"))
        for link in links:
            svc.attach(link)
        bus = can.Bus(interface="virtual", channel=channel)
        worker.start()
        yield svc, ep, pty, bus, links
    finally:
        svc.request_stop()
        if worker.is_alive():
            worker.join(10.0)
        for link in links:
            link.close()
        if bus is not None:
            bus.shutdown()
        pty.close()
        hw.close()


def _untouched(svc: Any) -> None:
    from pi_thimble.protocol import Mode
    from pi_thimble.safety import SAFE_POSE

    st = svc.state(time.monotonic())
    assert svc.stats().commands_applied == 0
    assert st.mode == Mode.INIT, st
    assert (st.alpha, st.beta, st.d) == tuple(SAFE_POSE), st


def test_no_path_but_the_command_path_changes_the_platform(device: Any) -> None:
    import can
    import zenoh
    from pi_thimble.protocol import Mode, Reject
    from pi_thimble.zenoh_config import make_config

    svc, ep, pty, bus, links = device
    zl, sl, cl = links
    rest = svc.state(time.monotonic()).pulses_us
    EPOCH[0] = svc.epoch  # what its States carry (offset 122): the commands echo it
    peer = zenoh.open(make_config(connect=[ep]))
    try:
        key = f"{PREFIX}/thimble/{DEV}"
        assert wait_until(lambda: any(True for _ in peer.liveliness().get(f"{key}/alive",
                                                                          timeout=0.5)), 10.0)
        before = svc.rejected_totals()
        want = {r: 0 for r in Reject}
        # -- Zenoh, the command key: every other message type (one type per key)
        for payload in (state(), info_request(), info()):
            peer.put(f"{key}/cmd", payload)
            want[Reject.BAD_TYPE] += 1
        # -- Zenoh, keys on which the device has no subscriber: nothing happens at all
        for leaf in ("state", "info", "alive", "cmd/x", "x", "info/cmd"):
            peer.put(f"{key}/{leaf}", command(1000))
        peer.put(f"{PREFIX}/thimble/{DEV + 1}/cmd", command(1001))  # another thimble's
        token = peer.liveliness().declare_token(f"{key}/alive/evil")  # a token of its own
        # -- Zenoh, info queries: only an InfoRequest of this device (or nothing) is answered
        answers: dict[str, list[bool]] = {}
        for what, payload, reason in (
                ("a Command", command(1002), Reject.BAD_TYPE),
                ("a State", state(), Reject.BAD_TYPE),
                ("an Info", info(), Reject.BAD_TYPE),
                ("garbage", b"\x01\x02\x03", Reject.BAD_LENGTH),
                ("another device's InfoRequest", info_request(DEV + 1), Reject.WRONG_DEVICE)):
            replies = list(peer.get(f"{key}/info", payload=payload, timeout=2.0))
            answers[what] = [r.ok is not None for r in replies]
            want[reason] += 1
        ok = [r.ok is not None for r in peer.get(f"{key}/info", payload=info_request(),
                                                 timeout=2.0)]
        # -- serial: every frame type but Command (InfoRequest is answered, never applied)
        for msg, reason in ((state(), Reject.BAD_TYPE), (info(), Reject.BAD_TYPE),
                            (info_request(), None), (state(DEV + 1), Reject.BAD_TYPE),
                            (command(1003, dev=DEV + 1), Reject.WRONG_DEVICE)):
            os.write(pty.master, serial_frame(msg))
            if reason is not None:
                want[reason] += 1
        os.write(pty.master, b"\x00\x05garbage\x00")  # a damaged frame
        want[Reject.BAD_CRC] += 1
        # -- CAN: STATE and INFO kinds, a standard-id frame, another device's command
        st_frames = [(can_id(2, 9, 0), struct.pack("<Ii", 9, 0))] + [
            (can_id(2, 9, i), bytes(8)) for i in range(1, 6)]
        raw_info = info() + bytes(6)
        info_frames = [(can_id(3, 1, i), raw_info[8 * i:8 * i + 8]) for i in range(13)]
        for arb, data in st_frames + info_frames:
            bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=True))
        want[Reject.BAD_TYPE] += 2  # a device link receives no State, no Info
        # a standard-id frame and another thimble's command: the link's filter drops them
        bus.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
        for arb, data in can_command(7, dev=DEV + 1):
            bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=True))

        def got_now() -> dict:
            after = svc.rejected_totals()
            return {r: after[r] - before[r] for r in Reject}

        wait_until(lambda: got_now() == want, 15.0)  # a busy machine may take a while
        time.sleep(0.3)  # anything late would still show
        got = got_now()
        print({link.describe(): link.stats.rejected_by_name() for link in links})
        _untouched(svc)
        assert svc.state(time.monotonic()).pulses_us == rest
        assert got == want, (got, want)
        assert not any(any(v) for v in answers.values()), answers  # error replies only
        assert ok == [True]  # a proper InfoRequest is answered with an Info
        token.undeclare()

        # -- the positive control: a Command on each link's command path moves the platform
        for i, send in enumerate((
                lambda s: peer.put(f"{key}/cmd", command(s)),
                lambda s: os.write(pty.master, serial_frame(command(s))),
                lambda s: [bus.send(can.Message(arbitration_id=a, data=d, is_extended_id=True))
                           for a, d in can_command(s)])):
            n0 = svc.stats().commands_applied
            deadline = time.monotonic() + 5.0
            seq = 10 + 100 * i
            while svc.stats().commands_applied == n0:
                assert time.monotonic() < deadline, f"link {i}: no command applied"
                seq += 1
                send(seq)
                time.sleep(0.01)
        assert svc.state(time.monotonic()).mode == Mode.ACTIVE
    finally:
        peer.close()
    print("input paths: rejected", {r.name: n for r, n in got.items() if n},
          "info query answers", answers)
