"""Qualisys QTM input: conversions on qtm-rt's own packets, and a live link to a fake QTM.

The fake QTM speaks the RT protocol byte for byte as qtm-rt 3.1 parses it (qtm_rt/packet.py,
receiver.py, protocol.py): every packet is <u32 size incl. header, u32 type> + body, little
endian; commands/XML/errors end with NUL; a data packet is <i64 timestamp [us], u32 frame,
u32 component count> then components <u32 size incl. this header, u32 type> + payload.
6-DoF (type 5): <i32 body count, i16 drop rate, i16 out-of-sync> + per body 3 f32 position
[mm] and 9 f32 rotation (column-major). 3D (type 1): <u32 marker count, i16, i16> + 3 f32.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from qtm_rt.packet import QRTPacket

from host.operators import OperatorConfigError
from host.operators.qualisys import (
    FingertipSource,
    QualisysConfig,
    QualisysOperator,
    body_pose_m,
    frame_from_packet,
    parse_body_names,
    parse_marker_labels,
    quat_from_rotation,
    resolve_indices,
    rotation_from_qtm,
    sample_from_frame,
)

NAN = float("nan")
XML = """<QTM_Parameters_Ver_1.25>
  <The_3D><AxisUpwards>+Z</AxisUpwards><Label><Name>tip_thumb</Name></Label>
    <Label><Name>tip_index</Name></Label></The_3D>
  <The_6D><Body><Name>hand</Name><Enabled>true</Enabled></Body>
    <Body><Name>thumb</Name><Enabled>true</Enabled></Body>
    <Body><Name>index</Name><Enabled>true</Enabled></Body></The_6D>
</QTM_Parameters_Ver_1.25>"""


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def col_major(R: np.ndarray) -> list[float]:
    return R.reshape(-1, order="F").tolist()


def data_body(frame: int, bodies: list[tuple[list[float], list[float]]],
              markers: list[list[float]]) -> bytes:
    """The body of a QTM data packet (after the 8-byte packet header)."""
    comps = []
    b6 = struct.pack("<ihh", len(bodies), 0, 0) + b"".join(
        struct.pack("<3f", *p) + struct.pack("<9f", *m) for p, m in bodies)
    comps.append(struct.pack("<II", 8 + len(b6), 5) + b6)
    b3 = struct.pack("<Ihh", len(markers), 0, 0) + b"".join(struct.pack("<3f", *m)
                                                            for m in markers)
    comps.append(struct.pack("<II", 8 + len(b3), 1) + b3)
    return struct.pack("<qII", frame * 10_000, frame, len(comps)) + b"".join(comps)


def frame_content(frame: int):
    """Frame k: hand at 100 mm, thumb rotating about z, index untracked on odd frames."""
    R = rot_z(0.01 * frame)
    bodies = [([100.0, 0.0, 250.0], col_major(np.eye(3))),
              ([100.0 + frame, -40.0, 200.0], col_major(R)),
              ([NAN, NAN, NAN] if frame % 2 else [110.0, 40.0, 200.0],
               [NAN] * 9 if frame % 2 else col_major(np.eye(3)))]
    markers = [[1.0, 2.0, 3.0], [NAN, NAN, NAN]]
    return bodies, markers


# ---------------------------------------------------------------- pure conversions

def test_rotation_is_column_major_and_quaternion_correct():
    R = rot_z(0.3) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)
    np.testing.assert_allclose(rotation_from_qtm(col_major(R)), R)
    q = quat_from_rotation(rot_z(0.5))
    np.testing.assert_allclose(q, [math.cos(0.25), 0, 0, math.sin(0.25)], atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):  # quaternion -> matrix -> quaternion
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        got = quat_from_rotation(R)
        np.testing.assert_allclose(got, q if q[0] >= 0 else -q, atol=1e-9)


def test_packet_built_bytes_parse_with_qtm_rt_and_convert():
    bodies, markers = frame_content(1)
    packet = QRTPacket(data_body(1, bodies, markers))
    got_bodies, got_markers = frame_from_packet(packet)
    assert len(got_bodies) == 3 and len(got_markers) == 2
    index = resolve_indices(
        QualisysConfig(fingertips=(FingertipSource("thumb", "6d", "thumb"),
                                   FingertipSource("index", "6d", "index"),
                                   FingertipSource("marker", "3d", "tip_thumb")),
                       hand_body="hand"),
        parse_body_names(XML), parse_marker_labels(XML))
    assert index.sources == (("6d", 1), ("6d", 2), ("3d", 0)) and index.hand == 0
    s = sample_from_frame(got_bodies, got_markers, index, t_rx=5.0, seq=packet.framenumber)
    np.testing.assert_allclose(s.fingertips[0], [0.101, -0.040, 0.200], atol=1e-6)  # mm -> m
    np.testing.assert_allclose(s.fingertips[2], [0.001, 0.002, 0.003], atol=1e-9)
    assert s.valid_mask.tolist() == [True, False, True]  # NaN body -> invalid
    np.testing.assert_allclose(s.hand_pose.position, [0.1, 0.0, 0.25], atol=1e-6)
    np.testing.assert_allclose(s.hand_pose.quat, [1, 0, 0, 0], atol=1e-6)
    assert s.seq == 1 and s.t == 5.0
    assert body_pose_m([NAN, 0, 0], col_major(np.eye(3))) is None


def test_name_mapping_errors_name_the_field():
    with pytest.raises(OperatorConfigError, match="pinky"):
        resolve_indices(QualisysConfig(fingertips=(FingertipSource("x", "6d", "pinky"),)),
                        parse_body_names(XML), [])
    with pytest.raises(OperatorConfigError):
        FingertipSource("x", "2d")
    assert QualisysConfig(hand_body="hand").components == ["6d"]


# ---------------------------------------------------------------- a fake QTM over TCP

class FakeQtm:
    """A minimal QTM RT server on 127.0.0.1 (see the module docstring)."""

    def __init__(self, rate_hz: float = 100.0) -> None:
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(2)
        self.port = self.sock.getsockname()[1]
        self.rate_hz = rate_hz
        self.commands: list[str] = []
        self.frames_sent = 0
        self._stop = threading.Event()
        self._streaming = threading.Event()
        self._conn: socket.socket | None = None
        self._send_lock = threading.Lock()
        self._threads = [threading.Thread(target=self._serve, daemon=True),
                         threading.Thread(target=self._stream, daemon=True)]
        for t in self._threads:
            t.start()

    def _send(self, ptype: int, body: bytes) -> None:
        with self._send_lock:
            if self._conn is not None:
                self._conn.sendall(struct.pack("<II", 8 + len(body), ptype) + body)

    def _recv_exact(self, conn: socket.socket, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = conn.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("client gone")
            buf += chunk
        return buf

    def _serve(self) -> None:
        self.sock.settimeout(0.1)
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(0.1)
            self._conn = conn
            self._send(1, b"QTM RT Interface connected\0")
            try:
                self._handle(conn)
            except (ConnectionError, OSError):
                pass
            finally:
                self._streaming.clear()
                with self._send_lock:
                    self._conn = None
                conn.close()

    def _handle(self, conn: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                head = self._recv_exact(conn, 8)
            except TimeoutError:
                continue
            size, ptype = struct.unpack("<II", head)
            body = self._recv_exact(conn, size - 8)
            cmd = body.rstrip(b"\0").decode()
            self.commands.append(cmd)
            if cmd.startswith("version"):
                self._send(1, f"Version set to {cmd.split()[1]}\0".encode())
            elif cmd.startswith("getparameters"):
                self._send(2, XML.encode() + b"\0")
            elif cmd == "streamframes stop":
                self._streaming.clear()
            elif cmd.startswith("streamframes"):
                self._streaming.set()
            else:
                self._send(0, b"Parse error\0")

    def _stream(self) -> None:
        frame = 0
        while not self._stop.is_set():
            if self._streaming.wait(0.05):
                frame += 1
                bodies, markers = frame_content(frame)
                try:
                    self._send(3, data_body(frame, bodies, markers))
                    self.frames_sent += 1
                except OSError:
                    pass
                time.sleep(1.0 / self.rate_hz)

    def drop_client(self) -> None:
        with self._send_lock:
            if self._conn is not None:
                self._conn.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self._stop.set()
        self.drop_client()
        for t in self._threads:
            t.join(timeout=2.0)
        self.sock.close()


def test_live_link_to_a_fake_qtm():
    server = FakeQtm()
    cfg = QualisysConfig(port=server.port, hand_body="hand", reconnect_s=0.2,
                         fingertips=(FingertipSource("thumb", "6d", "thumb"),
                                     FingertipSource("index", "6d", "index")))
    op = QualisysOperator(cfg)
    try:
        op.start()
        assert op.wait_connected(10.0), op.error
        deadline = time.monotonic() + 10.0
        while op.stats.samples < 30 and time.monotonic() < deadline:
            time.sleep(0.02)
        st = op.stats
        assert st.samples >= 30 and st.bad_payloads == 0
        assert 0.3 * st.samples <= st.invalid <= 0.7 * st.samples  # index lost on odd frames
        s = op.latest()
        k = s.seq
        np.testing.assert_allclose(s.fingertips[0], [(100.0 + k) / 1000, -0.04, 0.2],
                                   atol=1e-6)
        assert s.valid_mask.tolist() == [True, k % 2 == 0]
        np.testing.assert_allclose(s.hand_pose.position, [0.1, 0.0, 0.25], atol=1e-6)
        assert op.age() < 1.0
        assert server.commands[0] == "version 1.25"
        assert server.commands[1] == "getparameters 6d"
        assert server.commands[2] == "streamframes allframes 6d"

        # QTM goes away and comes back: the source reconnects
        server.drop_client()
        assert op.connections == 1
        deadline = time.monotonic() + 10.0
        while op.connections < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert op.connections >= 2 and op.wait_connected(10.0)
        n = op.stats.samples
        deadline = time.monotonic() + 10.0
        while op.stats.samples < n + 10 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert op.stats.samples >= n + 10
    finally:
        op.close()
        op.close()
        server.close()
    assert "streamframes stop" in server.commands


def test_unreachable_qtm_retries_and_closes_quickly():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    op = QualisysOperator(QualisysConfig(port=port, reconnect_s=0.1))
    op.start()
    time.sleep(0.3)
    assert not op.connected and op.latest() is None
    t0 = time.monotonic()
    op.close()
    assert time.monotonic() - t0 < 3.0


def test_unknown_body_stops_with_the_error():
    server = FakeQtm()
    op = QualisysOperator(QualisysConfig(
        port=server.port, fingertips=(FingertipSource("thumb", "6d", "no_such_body"),)))
    try:
        op.start()
        deadline = time.monotonic() + 10.0
        while op.error is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert isinstance(op.error, OperatorConfigError)
    finally:
        op.close()
        server.close()
