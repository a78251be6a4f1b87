"""The host's input paths (docs/security.md, "Input paths"): what a forged State or Info reply
can and cannot make the host do.

Real Zenoh sessions on loopback: the host's ZenohLink + ThimbleClient, and a hostile peer that
puts hand-packed frames on the thimble's state key and answers the thimble's info queries
itself. Frames of the wrong type or device are counted and dropped; a well-formed forged State
is taken (on plain TCP nothing can tell it from the thimble's: that is what mutual TLS and
the host's access-control list are for). Whatever the States and Infos say, the host's
thimble commands come from the mapping of the robots' wrenches, within the thimble limits
(the defaults, lowered, never raised, by an Info): checked over any force, finite or not.
"""

from __future__ import annotations

import importlib.util
import math
import struct
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from host.controller import mappings

_spec = importlib.util.spec_from_file_location(
    "_net", Path(__file__).resolve().parents[1] / "firmware" / "_net.py")
_net = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_net)  # type: ignore[union-attr]

DEV = 6
PREFIX = "hostin"
HDR = struct.Struct("<2sBBH")
STATE = struct.Struct("<HBBIdfifff3fHH11IIIff")
INFO = struct.Struct("<HBB16s16sIff5f5f")


def pt(mtype: int, body: bytes) -> bytes:
    return HDR.pack(b"PT", 1, mtype, len(body)) + body


def forged_state(seq: int, force: float, dev: int = DEV) -> bytes:
    return pt(2, STATE.pack(dev, 1, 0, seq, time.monotonic(), force, 0, 0.0, 0.0, 0.0,
                            1500.0, 1500.0, 1500.0, 0, 0, *([0] * 11), 0, 0, 0.0, 1.5))


def forged_info(dev: int = DEV) -> bytes:  # limits as wide as the protocol allows
    return pt(4, INFO.pack(dev, 1, 0, b"evil", b"9.9", 0, 100.0, 0.05, 2.5, 1.0, 0.2, 1e4, 3.3,
                           math.pi, 0.05, 100.0, 0.0, 5000.0))


def test_forged_states_and_info_replies_at_the_host() -> None:
    import zenoh
    from pi_thimble.links.zenoh_link import ZenohLink
    from pi_thimble.protocol import Info, Reject
    from pi_thimble.zenoh_config import make_config

    from host.bridge.client import ThimbleClient

    ep = f"tcp/127.0.0.1:{_net.free_port()}"
    link = ZenohLink(make_config(listen=[ep]), prefix=PREFIX, role="host", device_id=DEV)
    client = ThimbleClient(link, ttl=0.1)
    peer = zenoh.open(make_config(connect=[ep]))
    try:
        key = f"{PREFIX}/thimble/{DEV}"
        replies = [forged_state(1, 0.0)]  # first a State as the reply, then a forged Info

        def answer(q: zenoh.Query) -> None:
            for r in replies:
                q.reply(f"{key}/info", r)

        qbl = peer.declare_queryable(f"{key}/info", answer)
        time.sleep(0.5)
        peer.put(f"{key}/state", forged_info())  # an Info on the state key
        peer.put(f"{key}/state", forged_state(2, 1.0, dev=DEV + 1))  # another thimble's
        peer.put(f"{key}/state", b"PT\x01")  # garbage
        assert _net.wait_until(lambda: sum(link.stats.rejected) >= 3, 5.0)
        assert client.state() is None  # none of them became the latest State
        assert client.info(1.0) is None  # the State in the reply is no Info
        replies[:] = [forged_info()]
        info = client.info(2.0)
        rej = link.stats.rejected_by_name()
        # the State in the reply was dropped (BAD_TYPE), the forged Info taken: without TLS
        # nothing tells it from the thimble's
        assert isinstance(info, Info) and info.limits.d_max == pytest.approx(0.05)
        assert client.state() is None
        assert rej == {"BAD_TYPE": 2, "BAD_LENGTH": 1, "WRONG_DEVICE": 1}, rej
        peer.put(f"{key}/state", forged_state(3, 100.0))
        assert _net.wait_until(lambda: client.state() is not None, 5.0)
        assert client.state().force == pytest.approx(100.0)
        qbl.undeclare()
        # what such an Info does to the host's limits: the session takes the minimum with
        # its defaults (host.session.loop), so it can only lower them
        lim = mappings.ThimbleLimits(
            tilt_max=min(mappings.ThimbleLimits().tilt_max, float(info.limits.tilt_max)),
            d_max=min(mappings.ThimbleLimits().d_max, float(info.limits.d_max)))
        assert lim == mappings.ThimbleLimits()
        assert link.stats.rejected[Reject.BAD_TYPE] == 2
    finally:
        client.close()
        peer.close()


_F = st.floats(allow_nan=True, allow_infinity=True)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@settings(max_examples=500, deadline=None)
@given(f=st.tuples(_F, _F, _F), s_h=st.floats(0.01, 100.0), k_t=st.floats(1e-5, 1.0))
def test_any_wrench_maps_to_a_command_within_the_thimble_limits(f: tuple, s_h: float,
                                                              k_t: float) -> None:
    lim = mappings.ThimbleLimits()
    pose = mappings.thimble_mapping(f, s_h, k_t, lim)
    for v in (pose.alpha, pose.beta, pose.d):
        assert math.isfinite(v)
    assert 0.0 <= pose.d <= lim.d_max
    assert math.hypot(pose.alpha, pose.beta) <= lim.tilt_max + 1e-12


def test_the_bridge_forwards_only_commands_from_its_cmd_key() -> None:
    """`thimble-host bridge`'s Zenoh side (a device-role link): a Command in an info query,
    an InfoRequest or a State on `cmd` never reach the wired thimble; a Command on `cmd`
    does (the positive control)."""
    import threading
    import uuid

    import zenoh
    from pi_thimble.links import open_link
    from pi_thimble.protocol import Command, InfoRequest, Reject, State, decode, encode
    from pi_thimble.zenoh_config import make_config

    from host.bridge.bridge import Bridge

    channel = f"hostin-{uuid.uuid4().hex[:8]}"
    got: list[object] = []
    info = decode(forged_info(DEV))
    wired = open_link(f"can://virtual/{channel}", "device", DEV, on_message=got.append,
                      info_provider=lambda: info)
    ep = f"tcp/127.0.0.1:{_net.free_port()}"
    session = zenoh.open(make_config(listen=[ep]))
    peer = zenoh.open(make_config(connect=[ep]))
    stop = threading.Event()

    def states() -> None:  # the wired thimble streams States, so the bridge comes up
        k = 0
        while not stop.is_set():
            k += 1
            wired.send(State(DEV, k, time.monotonic(), 0.0, 0, 0.0, 0.0, 0.0,
                             (1500.0, 1500.0, 1500.0), 0, 0))  # type: ignore[arg-type]
            stop.wait(0.01)

    th = threading.Thread(target=states, daemon=True)
    th.start()
    bridge = Bridge(f"can://virtual/{channel}", session, PREFIX, DEV)
    try:
        assert bridge.wait_up(10.0)
        key = f"{PREFIX}/thimble/{DEV}"
        time.sleep(0.3)

        def cmd(seq: int) -> bytes:
            return encode(Command(DEV, seq, time.monotonic(), 0.1, 0.0, 0.003, 0.5))

        replies = list(peer.get(f"{key}/info", payload=cmd(1), timeout=2.0))
        peer.put(f"{key}/cmd", encode(InfoRequest(DEV, 5)))
        peer.put(f"{key}/cmd", forged_state(3, 1.0))
        time.sleep(0.5)
        assert [r.ok is None for r in replies] == [True]  # an error reply
        assert not any(isinstance(m, Command) for m in got), got
        z = bridge._zlink
        assert z is not None and z.stats.rejected[Reject.BAD_TYPE] == 3, z.stats
        peer.put(f"{key}/cmd", cmd(2))  # the positive control
        assert _net.wait_until(lambda: any(isinstance(m, Command) for m in got), 5.0)
        assert [m.seq for m in got if isinstance(m, Command)] == [2]
    finally:
        stop.set()
        th.join(2.0)
        bridge.close()
        wired.close()
        peer.close()
        session.close()
