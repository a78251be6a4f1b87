"""The Zenoh operator topic: payload layouts, and end to end from a tracker in its own process."""

from __future__ import annotations

import struct
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from pi_thimble.net import free_port

from host.operators import OperatorPayloadError, OperatorSample
from host.operators.zenoh_topic import (
    HEADER,
    ZenohOperatorSource,
    decode_payload,
    encode_binary,
    encode_json,
    make_zenoh_config,
    operator_key,
)

PREFIX = "rtt-optest"


def sample(seq: int = 3, hand: bool = True) -> OperatorSample:
    return OperatorSample(
        t=12.5, fingertips=np.array([[0.1, -0.04, 0.2], [0.1, 0.04, 0.2]]),
        fingertip_names=("thumb", "index"), valid_mask=np.array([True, False]), seq=seq,
        hand_pose=(np.array([0.1, 0.0, 0.25]), np.array([1.0, 0.0, 0.0, 0.0])) if hand
        else None)


def test_binary_layout_is_as_documented():
    b = encode_binary(sample())
    assert len(b) == 20 + 24 * 2 + 56 + 2
    assert b[:4] == b"OP\x01\x01"
    assert struct.unpack_from("<IdHH", b, 4) == (3, 12.5, 2, 0)
    assert struct.unpack_from("<6d", b, 20) == (0.1, -0.04, 0.2, 0.1, 0.04, 0.2)
    assert struct.unpack_from("<7d", b, 68) == (0.1, 0.0, 0.25, 1.0, 0.0, 0.0, 0.0)
    assert b[-2:] == b"\x01\x00"
    assert len(encode_binary(sample(hand=False))) == 20 + 48 + 2
    assert HEADER.size == 20


@pytest.mark.parametrize("enc", [encode_binary, encode_json])
def test_round_trip(enc):
    s = decode_payload(enc(sample()), t_rx=99.0, names=("a", "b"))
    assert s.seq == 3 and s.t == 12.5 and s.t_rx == 99.0
    assert s.valid_mask.tolist() == [True, False]
    np.testing.assert_array_equal(s.fingertips, sample().fingertips)
    np.testing.assert_array_equal(s.hand_pose.quat, [1, 0, 0, 0])
    # binary carries no names: the receiver's; JSON carries its own
    assert s.fingertip_names == (("a", "b") if enc is encode_binary else ("thumb", "index"))


def _bad_payloads() -> list[bytes]:
    good = encode_binary(sample(hand=False))
    return [
        b"", b"OP", b"XX" + good[2:], good[:2] + b"\x02" + good[3:],
        good[:3] + b"\x80" + good[4:], good[:-1], good + b"\x00",
        good[:16] + b"\x00\x00" + good[18:], good[:8] + struct.pack("<d", float("nan")) + good[16:],
        good[:-1] + b"\x02", b"{not json", b'{"fingertips": [[1, 2]]}', b"[1, 2, 3]",
        b'{"fingertips": [[0, 0, 0]], "valid": "yes"}', b"\xff\xfe{",
    ]


@pytest.mark.parametrize("payload", _bad_payloads())
def test_bad_payloads_raise_payload_error_only(payload):
    with pytest.raises(OperatorPayloadError):
        decode_payload(payload)


def test_key():
    assert operator_key("rtt") == "rtt/operator/fingertips"
    with pytest.raises(ValueError):
        operator_key("a/*")


TRACKER = textwrap.dedent("""
    import sys, time
    import numpy as np
    import zenoh
    from host.operators import OperatorSample
    from host.operators.zenoh_topic import make_zenoh_config, publish_operator_sample

    ep, prefix = sys.argv[1], sys.argv[2]
    key = prefix + "/operator/fingertips"
    with zenoh.open(make_zenoh_config(connect=(ep,))) as session:
        seq = 0
        end = time.monotonic() + 30.0
        while time.monotonic() < end:
            x = 0.001 * seq
            s = OperatorSample(t=time.monotonic(),
                               fingertips=np.array([[x, -0.04, 0.1], [x, 0.04, 0.1]]),
                               fingertip_names=("thumb", "index"),
                               valid_mask=np.array([True, seq % 7 != 3]), seq=seq)
            publish_operator_sample(session, prefix, s,
                                    encoding="json" if seq % 5 == 0 else "binary")
            if seq % 10 == 9:
                session.put(key, b"\\x00 not a payload")
            seq += 1
            time.sleep(0.01)
""")


def test_end_to_end_from_a_tracker_process():
    ep = f"tcp/127.0.0.1:{free_port()}"
    src = ZenohOperatorSource(make_zenoh_config(listen=(ep,)), PREFIX,
                              fingertip_names=("thumb", "index"))
    proc = None
    try:
        src.start()
        proc = subprocess.Popen([sys.executable, "-c", TRACKER, ep, PREFIX])
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            st = src.stats
            if st.samples >= 60 and st.bad_payloads >= 3 and st.invalid >= 3:
                break
            time.sleep(0.05)
        st = src.stats
        assert st.samples >= 60 and st.bad_payloads >= 3 and st.invalid >= 3, st
        s = src.latest()
        assert s is not None and s.fingertip_names == ("thumb", "index")
        np.testing.assert_allclose(s.fingertips[:, 0], 0.001 * s.seq)
        assert s.valid_mask.tolist() == [True, s.seq % 7 != 3]
        assert src.age() < 1.0  # stamped on receipt
        assert st.gaps <= st.samples // 2  # loopback: little or nothing lost
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
        src.close()
        src.close()
