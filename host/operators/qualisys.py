"""Operator input from Qualisys Track Manager (QTM) through the qtm-rt package.

QTM's real-time server (TCP port 22223, little-endian) streams 6-DoF bodies and labelled 3D
markers. Facts this module relies on (qtm-rt 3.1, RT protocol 1.25):
- 6-DoF body: position x, y, z [mm] and a 3×3 rotation matrix as 9 floats in column-major
  order (the first three are the first column); every value NaN when the body is not tracked.
- 3D marker: x, y, z [mm], NaN when not tracked. Labels and bodies come in the order of the
  "getparameters 3d 6d" XML (The_3D/Label/Name, The_6D/Body/Name), which maps names to indices.

`QualisysOperator` runs qtm-rt's asyncio loop in a background thread: connect, read the
parameters, map the configured names to indices, stream frames (reconnecting after a lost
connection every `reconnect_s`). Each frame becomes an OperatorSample in metres with NaN
rows marked invalid; t = t_rx = host time.monotonic() at receipt (QTM's own timestamp is a
capture clock, not ours), seq = QTM's frame number.
The conversions are pure functions below, tested against packets built with qtm-rt's own
packet classes and against a byte-exact fake QTM server in the tests.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
import xml.etree.ElementTree as ElementTree
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from host.operators.backends import OperatorContext, QualisysSpec
from host.operators.base import (
    HandPose,
    OperatorConfigError,
    OperatorError,
    OperatorSample,
    OperatorSource,
)

log = logging.getLogger(__name__)

MM = 1e-3  # [m per mm]


# ---------------------------------------------------------------- configuration

@dataclass(frozen=True)
class FingertipSource:
    """Where a fingertip comes from: a 6-DoF body's origin or a labelled 3D marker.

    name: the fingertip name in samples ("thumb"); kind: "6d" or "3d";
    label: the QTM body name / marker label, or its index (int) in QTM's order.
    """

    name: str
    kind: Literal["6d", "3d"] = "6d"
    label: str | int = ""

    def __post_init__(self) -> None:
        if self.kind not in ("6d", "3d"):
            raise OperatorConfigError("kind", self.kind, "'6d' (body) or '3d' (marker)")
        if self.label == "":
            object.__setattr__(self, "label", self.name)


@dataclass(frozen=True)
class QualisysConfig:
    """Connection and name mapping for QTM."""

    host: str = "127.0.0.1"  # QTM computer (loopback by default)
    port: int = 22223  # little-endian RT port
    version: str = "1.25"  # RT protocol version
    fingertips: tuple[FingertipSource, ...] = (FingertipSource("thumb", "6d", "thumb"),
                                               FingertipSource("index", "6d", "index"))
    hand_body: str | int | None = None  # optional 6-DoF body of the hand (back of the hand)
    frames: str = "allframes"  # or "frequency:100", "frequencydivisor:2"
    timeout_s: float = 5.0  # [s] qtm-rt command timeout
    reconnect_s: float = 1.0  # [s] wait between connection attempts

    def __post_init__(self) -> None:
        if not self.fingertips:
            raise OperatorConfigError("fingertips", self.fingertips, "at least one fingertip")
        if not 0 < self.port < 65536:
            raise OperatorConfigError("port", self.port, "1..65535")

    @property
    def components(self) -> list[str]:
        """The qtm-rt components to stream ("6d", "3d")."""
        need6 = any(f.kind == "6d" for f in self.fingertips) or self.hand_body is not None
        need3 = any(f.kind == "3d" for f in self.fingertips)
        return [c for c, n in (("6d", need6), ("3d", need3)) if n]


# ---------------------------------------------------------------- conversions (pure)

def rotation_from_qtm(matrix: Sequence[float] | np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix from QTM's 9 floats in column-major order."""
    m = np.asarray(matrix, dtype=float).reshape(-1)
    if m.size != 9:
        raise OperatorError(f"QTM rotation has {m.size} values, expected 9")
    return m.reshape(3, 3, order="F")


def quat_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (4,) [w, x, y, z], w >= 0, of a rotation matrix (3, 3) (Shepperd)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cands = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    i = int(np.argmax(cands))
    if i == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif i == 1:
        s = 2.0 * math.sqrt(max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif i == 2:
        s = 2.0 * math.sqrt(max(1.0 - R[0, 0] + R[1, 1] - R[2, 2], 0.0))
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 - R[0, 0] - R[1, 1] + R[2, 2], 0.0))
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    qa = np.array(q)
    qa /= np.linalg.norm(qa)
    return -qa if qa[0] < 0 else qa


def body_pose_m(position_mm: Sequence[float], matrix: Sequence[float]
                ) -> tuple[np.ndarray, np.ndarray] | None:
    """(position (3,) [m], quat (4,) wxyz) of a QTM body, or None when untracked (NaN)."""
    p = np.asarray(position_mm, dtype=float).reshape(3)
    m = np.asarray(matrix, dtype=float).reshape(-1)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(m))):
        return None
    return p * MM, quat_from_rotation(rotation_from_qtm(m))


def marker_m(xyz_mm: Sequence[float]) -> np.ndarray | None:
    """Marker position (3,) [m], or None when untracked (NaN)."""
    p = np.asarray(xyz_mm, dtype=float).reshape(-1)[:3]
    return p * MM if np.all(np.isfinite(p)) else None


def _xml_root(xml: str | bytes) -> ElementTree.Element:
    if isinstance(xml, bytes):
        xml = xml.decode("utf-8", errors="replace")
    try:
        return ElementTree.fromstring(xml.strip().rstrip("\0"))
    except ElementTree.ParseError as exc:
        raise OperatorError(f"QTM parameters XML does not parse: {exc}") from exc


def parse_body_names(xml: str | bytes) -> list[str]:
    """6-DoF body names in streaming order (The_6D/Body/Name)."""
    root = _xml_root(xml)
    out: list[str] = []
    for sec in root.iter("The_6D"):
        out += [(b.findtext("Name") or "").strip() for b in sec.findall("Body")]
    return out


def parse_marker_labels(xml: str | bytes) -> list[str]:
    """3D marker labels in streaming order (The_3D/Label/Name)."""
    root = _xml_root(xml)
    out: list[str] = []
    for sec in root.iter("The_3D"):
        out += [(lb.findtext("Name") or "").strip() for lb in sec.findall("Label")]
    return out


@dataclass(frozen=True)
class IndexMap:
    """Resolved indices: per fingertip (kind, index), and the hand body index or None."""

    names: tuple[str, ...]
    sources: tuple[tuple[str, int], ...]
    hand: int | None


def _resolve(label: str | int, names: list[str], what: str) -> int:
    if isinstance(label, int):
        return label
    try:
        return names.index(label)
    except ValueError:
        raise OperatorConfigError(what, label, f"one of QTM's names {names}") from None


def resolve_indices(cfg: QualisysConfig, body_names: list[str], marker_labels: list[str]
                    ) -> IndexMap:
    """Map configured body/marker names to stream indices; raises OperatorConfigError."""
    srcs = tuple((f.kind, _resolve(f.label, body_names if f.kind == "6d" else marker_labels,
                                   f"fingertip {f.name!r} {f.kind} label"))
                 for f in cfg.fingertips)
    hand = None if cfg.hand_body is None else _resolve(cfg.hand_body, body_names, "hand_body")
    return IndexMap(tuple(f.name for f in cfg.fingertips), srcs, hand)


def sample_from_frame(bodies: Sequence[tuple[Sequence[float], Sequence[float]]] | None,
                      markers: Sequence[Sequence[float]] | None, index: IndexMap, *,
                      t_rx: float, seq: int) -> OperatorSample:
    """One OperatorSample from a frame's bodies [(pos_mm (3,), matrix (9,))] and markers
    [(x, y, z) mm]; a missing, out-of-range or NaN source is an invalid (NaN) fingertip."""
    m = len(index.sources)
    tips = np.full((m, 3), np.nan)  # (M, 3)
    for i, (kind, k) in enumerate(index.sources):
        if kind == "6d":
            if bodies is not None and 0 <= k < len(bodies):
                pose = body_pose_m(bodies[k][0], bodies[k][1])
                if pose is not None:
                    tips[i] = pose[0]
        elif markers is not None and 0 <= k < len(markers):
            p = marker_m(markers[k])
            if p is not None:
                tips[i] = p
    hand = None
    if index.hand is not None and bodies is not None and 0 <= index.hand < len(bodies):
        pose = body_pose_m(bodies[index.hand][0], bodies[index.hand][1])
        if pose is not None:
            hand = HandPose(*pose)
    return OperatorSample(t=t_rx, fingertips=tips, fingertip_names=index.names,
                          valid_mask=np.all(np.isfinite(tips), axis=1), seq=seq,
                          hand_pose=hand, t_rx=t_rx)


def frame_from_packet(packet: Any) -> tuple[list[tuple[tuple[float, ...], tuple[float, ...]]]
                                            | None, list[tuple[float, ...]] | None]:
    """(bodies, markers) of a qtm_rt.QRTPacket (None for a component not in the packet)."""
    bodies = markers = None
    got6 = packet.get_6d()
    if got6 is not None:
        bodies = [(tuple(pos), tuple(rot.matrix)) for pos, rot in got6[1]]
    got3 = packet.get_3d_markers()
    if got3 is not None:
        markers = [tuple(mk) for mk in got3[1]]
    return bodies, markers


# ---------------------------------------------------------------- the source

class QualisysOperator(OperatorSource):
    """Streams fingertips (and an optional hand frame) from QTM (see the module docstring)."""

    def __init__(self, config: QualisysConfig | None = None) -> None:
        super().__init__()
        self.config = config or QualisysConfig()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_ev: asyncio.Event | None = None
        self._connected = threading.Event()
        self._index: IndexMap | None = None
        self.error: Exception | None = None  # a configuration error that stopped the loop
        self.connections = 0

    def describe(self) -> str:
        c = self.config
        tips = ", ".join(f"{f.name}={f.kind}:{f.label}" for f in c.fingertips)
        return f"Qualisys QTM {c.host}:{c.port} (RT {c.version}), {tips}, hand={c.hand_body}"

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout: float) -> bool:
        """Block until streaming started (True) or timeout [s] (False)."""
        return self._connected.wait(timeout)

    def _start(self) -> None:
        ready = threading.Event()
        self._thread = threading.Thread(target=self._thread_main, args=(ready,),
                                        name="qualisys", daemon=True)
        self._thread.start()
        ready.wait(5.0)

    def _thread_main(self, ready: threading.Event) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            asyncio.set_event_loop(loop)
            self._stop_ev = asyncio.Event()
            ready.set()
            loop.run_until_complete(self._main())
        except Exception as exc:  # noqa: BLE001 - report, never crash the host
            log.exception("Qualisys loop failed")
            self.error = exc
        finally:
            ready.set()
            self._connected.clear()
            loop.close()

    async def _main(self) -> None:
        import qtm_rt  # lazy: only a mocap setup needs it

        c = self.config
        assert self._stop_ev is not None
        while not self._stop_ev.is_set():
            lost = asyncio.Event()
            conn = await qtm_rt.connect(c.host, c.port, version=c.version,
                                        on_disconnect=lambda _exc, ev=lost: ev.set(),
                                        timeout=c.timeout_s)
            if conn is None:
                log.warning("QTM at %s:%d not reachable; retrying in %.1f s", c.host, c.port,
                            c.reconnect_s)
                await self._sleep(c.reconnect_s)
                continue
            self.connections += 1
            try:
                xml = await conn.get_parameters(c.components)
                self._index = resolve_indices(c, parse_body_names(xml),
                                              parse_marker_labels(xml))
                await conn.stream_frames(frames=c.frames, components=c.components,
                                         on_packet=self._on_packet)
                self._connected.set()
                log.info("streaming %s from QTM %s:%d", c.components, c.host, c.port)
                stop_task = asyncio.ensure_future(self._stop_ev.wait())
                lost_task = asyncio.ensure_future(lost.wait())
                await asyncio.wait({stop_task, lost_task}, return_when=asyncio.FIRST_COMPLETED)
                stop_task.cancel()
                lost_task.cancel()
            except OperatorConfigError as exc:
                log.error("QTM name mapping failed: %s", exc)
                self.error = exc
                self._stop_ev.set()
            except (TimeoutError, qtm_rt.QRTCommandException, OSError) as exc:
                log.warning("QTM connection problem: %s", exc)
            finally:
                self._connected.clear()
                if conn.has_transport():
                    try:
                        await conn.stream_frames_stop()
                    except Exception as exc:  # noqa: BLE001 - closing anyway
                        log.debug("stream_frames_stop failed: %r", exc)
                    conn.disconnect()
            if not self._stop_ev.is_set():
                await self._sleep(c.reconnect_s)

    async def _sleep(self, s: float) -> None:
        assert self._stop_ev is not None
        try:
            await asyncio.wait_for(self._stop_ev.wait(), timeout=s)
        except TimeoutError:
            pass

    def _on_packet(self, packet: Any) -> None:
        t_rx = time.monotonic()
        try:
            bodies, markers = frame_from_packet(packet)
            assert self._index is not None
            s = sample_from_frame(bodies, markers, self._index, t_rx=t_rx,
                                  seq=int(packet.framenumber))
        except Exception as exc:  # noqa: BLE001 - never raise into the protocol
            self._count_bad()
            log.debug("bad QTM packet: %r", exc)
            return
        self._publish(s)

    def _close(self) -> None:
        loop, ev = self._loop, self._stop_ev
        if loop is not None and ev is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(ev.set)
            except RuntimeError:  # loop closed meanwhile
                pass
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                log.warning("Qualisys thread did not stop within 5 s")
            self._thread = None


def open_qualisys(spec: QualisysSpec, ctx: OperatorContext) -> QualisysOperator:
    """The ``qualisys:HOST[:PORT]`` back end (host.operators.backends)."""
    cfg = (QualisysConfig(host=spec.host) if spec.port is None
           else QualisysConfig(host=spec.host, port=spec.port))
    return QualisysOperator(cfg)
