"""docs/protocol.md's golden vectors decoded by a second, independent decoder.

Nothing of ``pi_thimble`` is imported here: the layouts below are plain ``struct`` strings
written from the doc's tables, the expected values are those the doc states for each vector
(its "Golden vectors" list), and the serial and CAN framings are decoded from the doc's
prose (COBS, CRC-16/CCITT-FALSE, the CAN identifier's bits and its frame table). So a change
of the code that the doc does not describe fails here even when the doc's golden block is
regenerated from the code (``test_protocol.py`` checks that the block is what the code
produces).

A new protocol version is a matter of editing the data at the top: ``VERSION``, the field
lists in ``LAYOUTS`` and ``CAN_FRAMES``, and the values in ``EXPECTED``. The tests first
check that each layout string agrees with the doc's tables (offsets, fields, types, sizes),
so a doc that changed and a layout that did not name each other in the failure.
"""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path
from typing import Any

import pytest

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"

# ------------------------------------------------------------------ written from the doc

VERSION = 2
MAGIC = b"PT"
#: message type number → name (the header table)
TYPES = {1: "Command", 2: "State", 3: "InfoRequest", 4: "Info"}
#: every message's payload after the 6-byte header: "field:type", in the doc's order; a
#: type is u8/u16/u32/i32/f32/f64, "Nxu32" an array of N, "Ns" N bytes of text
LAYOUTS: dict[str, str] = {
    "header": "magic:2s version:u8 type:u8 length:u16",
    "Command": "device_id:u16 mode:u8 reserved:u8 seq:u32 t_host:f64 alpha:f32 beta:f32 d:f32"
               " ttl:f32 force_target:f32 epoch:u32",
    "State": "device_id:u16 mode:u8 reason:u8 seq:u32 t_device:f64 force:f32 adc_raw:i32"
             " alpha:f32 beta:f32 d:f32 pulses_us:3xf32 flags:u16 reserved:u16"
             " rejected:12xu32 watchdog_trips:u32 overruns:u32 force_target:f32 force_max:f32"
             " epoch:u32",
    "InfoRequest": "device_id:u16 reserved:u16 seq:u32",
    "Info": "device_id:u16 protocol_version:u8 reserved:u8 name:16s firmware_version:16s"
            " geometry_hash:u32 rate_hz:f32 watchdog_s:f32 calibration.a:f32"
            " calibration.n:f32 calibration.break_force:f32 calibration.r_m:f32"
            " calibration.v_supply:f32 limits.tilt_max:f32 limits.d_max:f32"
            " limits.force_cap:f32 limits.pulse_min_us:f32 limits.pulse_max_us:f32 epoch:u32",
}
#: the CAN mapping's frames per kind: "field:type" or "field:type*quantum" (fixed point)
CAN_KINDS = {0: "COMMAND", 1: "INFO_REQUEST", 2: "STATE", 3: "INFO"}
CAN_FRAMES: dict[str, list[str]] = {
    "COMMAND": ["seq:u32 ttl:u16*1e-3 mode:u8 reserved:u8", "t_host:f64",
                "alpha:i16*1e-4 beta:i16*1e-4 d:u16*1e-6 force_target:u16*1e-3",
                "epoch:u32 reserved:u32"],
    "INFO_REQUEST": ["seq:u32 reserved:u32"],
    "STATE": ["seq:u32 adc_raw:i32", "t_device:f64", "force:f32 alpha:i16*1e-4 beta:i16*1e-4",
              "d:u16*1e-6 pulse0:u16*0.1 pulse1:u16*0.1 pulse2:u16*0.1",
              "mode:u8 reason:u8 flags:u8 counter_slot:u8 counter_value:u32",
              "force_target:u16*1e-3 force_max:u16*1e-3 epoch:u32"],
}
#: the State counters a CAN State group's counter slot k stands for
CAN_COUNTERS = [f"rejected[{k}]" for k in range(12)] + ["watchdog_trips", "overruns"]
N_COUNTERS = len(CAN_COUNTERS)

#: the doc's list of golden messages, field by field (enums and flags by their numbers in
#: the doc's tables: Command mode 0 POSE / 1 FORCE; State mode 1 ACTIVE, 2 SAFE; reason 0
#: NONE, 2 WATCHDOG; flags 1 SATURATED, 4 FEEDBACK_STALE, 8 CALIBRATED); a field the doc's
#: list leaves out is 0
EXPECTED: dict[str, tuple[str, dict[str, Any]]] = {
    "command-pose": ("Command", dict(
        device_id=1, seq=42, t_host=1234.5, alpha=0.25, beta=-0.125, d=0.002, ttl=0.1,
        mode=0, force_target=0.0, epoch=0x5EED1234)),
    "command-force": ("Command", dict(
        device_id=2, seq=0xDEADBEEF, t_host=0.0, alpha=0.0, beta=0.1, d=0.0, ttl=0.05, mode=1,
        force_target=1.5, epoch=0xCAFEF00D)),
    "state-active": ("State", dict(
        device_id=1, seq=1000, t_device=567.25, force=1.25, adc_raw=312, alpha=0.25,
        beta=-0.125, d=0.002, pulses_us=(1500.0, 1437.5, 1562.5), mode=1, reason=0,
        rejected=(0, 0, 0, 0, 0, 2, 1, 0, 3, 0, 0, 5), watchdog_trips=1, overruns=4,
        flags=1 | 8, force_target=1.5, force_max=2.25, epoch=0x5EED1234)),
    "state-safe-watchdog": ("State", dict(
        device_id=1, seq=1001, t_device=567.3, force=0.0, adc_raw=0, alpha=0.0, beta=0.0,
        d=0.0, pulses_us=(1366.6666,) * 3, mode=2, reason=2, rejected=(0,) * 12,
        watchdog_trips=2, overruns=0, flags=4 | 8, force_target=0.0, force_max=0.0,
        epoch=0x5EED1234)),
    "info-request": ("InfoRequest", dict(device_id=1, seq=7)),
    "info": ("Info", {
        "device_id": 1, "name": "index", "firmware_version": "0.1.0", "protocol_version": 2,
        "calibration.a": 2.5, "calibration.n": 1.0, "calibration.break_force": 0.2,
        "calibration.r_m": 10000.0, "calibration.v_supply": 3.3, "limits.tilt_max": 0.5236,
        "limits.d_max": 0.004, "limits.force_cap": 8.0, "limits.pulse_min_us": 1000.0,
        "limits.pulse_max_us": 2000.0, "geometry_hash": 0x1234ABCD, "rate_hz": 100.0,
        "watchdog_s": 0.05, "epoch": 0x5EED1234}),
}
#: the serial frames and CAN groups of the block: the message each one carries
SERIAL = {"serial-command-pose": "command-pose", "serial-state-active": "state-active"}
CAN = {"can-command-pose": "command-pose", "can-info-request": "info-request",
       "can-state-active": "state-active"}

# ------------------------------------------------------------------ the decoder

STRUCT = {"u8": "B", "u16": "H", "u32": "I", "i16": "h", "i32": "i", "f32": "f", "f64": "d"}
SIZES = {"B": 1, "H": 2, "I": 4, "h": 2, "i": 4, "f": 4, "d": 8}


def fields(layout: str) -> list[tuple[str, int, str]]:
    """(name, count, struct code) of each "name:type" of a layout ("Ns": one field of N
    bytes, count 1)."""
    out = []
    for tok in layout.split():
        name, _, typ = tok.partition(":")
        typ = typ.split("*")[0]
        m = re.fullmatch(r"(\d+)s", typ)
        if m:
            out.append((name, 1, f"{m.group(1)}s"))
            continue
        n, _, t = typ.rpartition("x")
        out.append((name, int(n) if n else 1, STRUCT[t]))
    return out


def struct_of(layout: str) -> struct.Struct:
    return struct.Struct("<" + "".join(f"{n if n > 1 else ''}{c}" for _, n, c in
                                       fields(layout)))


def decode_fields(layout: str, buf: bytes) -> dict[str, Any]:
    vals = list(struct_of(layout).unpack(buf))
    out: dict[str, Any] = {}
    for name, n, code in fields(layout):
        if n > 1:
            out[name] = tuple(vals[:n])
            del vals[:n]
        else:
            v = vals.pop(0)
            out[name] = v.rstrip(b"\0").decode("utf-8") if code.endswith("s") and \
                name not in ("magic",) else v
    return out


def decode(buf: bytes) -> tuple[str, dict[str, Any]]:
    """(message type name, fields) of one message's bytes; AssertionError if it breaks a
    rule of the doc (magic, version, type, length, reserved bytes)."""
    hdr = struct_of(LAYOUTS["header"])
    h = decode_fields(LAYOUTS["header"], buf[:hdr.size])
    assert h["magic"] == MAGIC and h["version"] == VERSION, h
    name = TYPES[h["type"]]
    body = buf[hdr.size:]
    assert h["length"] == len(body) == struct_of(LAYOUTS[name]).size, (name, h, len(body))
    f = decode_fields(LAYOUTS[name], body)
    assert all(v == 0 for k, v in f.items() if k.startswith("reserved")), f
    return name, f


def f32(x: float) -> float:
    """x rounded to binary32, as the doc says non-time floats travel."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def same(got: Any, want: Any, code: str) -> bool:
    if isinstance(want, tuple):
        return len(got) == len(want) and all(same(g, w, code) for g, w in
                                              zip(got, want, strict=True))
    if isinstance(want, float):
        return got == (want if code == "d" else f32(want))
    return bool(got == want)


def doc_text() -> str:
    return DOC.read_text(encoding="utf-8")


def golden() -> dict[str, str]:
    m = re.search(r"<!-- golden:begin -->\s*```text\n(.*?)```", doc_text(), re.S)
    assert m, "docs/protocol.md has no golden block"
    return dict(ln.strip().split(" ", 1) for ln in m.group(1).splitlines() if ln.strip())


def doc_table(title: str) -> list[tuple[int, str, str]]:
    """(offset, field, type) rows of the table under the doc's heading that starts with
    ``title``."""
    text = doc_text()
    m = re.search(rf"^## {re.escape(title)}.*?\n\n(\|.*?)\n\n", text, re.S | re.M)
    assert m, f"no table under '## {title}' in docs/protocol.md"
    rows = []
    for line in m.group(1).splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows.append((int(cells[0]), cells[1], cells[2]))
    return rows


def doc_type(t: str) -> str:
    """The doc's type column in this file's notation ("3 × f32" → "3xf32", "16 bytes" →
    "16s")."""
    t = t.replace("`", "")
    m = re.fullmatch(r"(\d+) bytes", t)
    if m:
        return f"{m.group(1)}s"
    m = re.fullmatch(r"(\d+) × (\w+)", t)
    return f"{m.group(1)}x{m.group(2)}" if m else t


# ------------------------------------------------------------------ the layouts are the doc's


@pytest.mark.parametrize("name", ["header", "Command", "State", "InfoRequest", "Info"])
def test_each_layout_string_is_the_docs_table(name: str) -> None:
    title = "Header" if name == "header" else f"{name} (type"
    want = [(off, field.split("[")[0], doc_type(typ)) for off, field, typ in doc_table(title)]
    got, off = [], 0 if name == "header" else 6
    for tok in LAYOUTS[name].split():
        field, _, typ = tok.partition(":")
        got.append((off, field, typ))
        n, c = fields(tok)[0][1:]
        off += n * (int(c[:-1]) if c.endswith("s") else SIZES[c])
    assert got == want, f"{name}: this file's layout vs the doc's table"


def test_sizes_are_the_docs() -> None:
    text = doc_text()
    sizes = {name: 6 + struct_of(LAYOUTS[name]).size for name in TYPES.values()}
    for name, size in sizes.items():
        assert re.search(rf"^## {name} \(type \d,[^)]*\b{size} bytes", text, re.M), (name, size)
    m = re.search(r"fixed per type: ([\d, ]+)", text)
    assert m, "the header table gives no payload lengths"
    assert [int(x) for x in m.group(1).split(",")] == [sizes[n] - 6 for n in TYPES.values()]


def test_can_frame_strings_are_the_docs_table() -> None:
    """Field names and types of each CAN frame (the quanta are checked by decoding)."""
    text = doc_text()
    m = re.search(r"\| group \| frame \| bytes \|\n\|[-|: ]+\|\n(.*?)\n\n", text, re.S)
    assert m, "no CAN frame table"
    doc: dict[str, list[list[tuple[str, str]]]] = {}
    kind = ""
    for line in m.group(1).splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0]:
            kind = cells[0].split()[0]
        if kind == "INFO":  # the canonical Info bytes, zero padded: no field table
            continue
        items = []
        for part in cells[2].split("·"):
            words = re.sub(r"\[.*?\]", "", part).replace(",", " ").split()
            names, typ = words[:-1], words[-1]
            items += [(n, typ) for n in names]
        doc.setdefault(kind, []).append(items)
    mine = {k: [[(t.split(":")[0], t.split(":")[1].split("*")[0]) for t in fr.split()]
                for fr in frames] for k, frames in CAN_FRAMES.items()}
    # the doc writes "counter slot u8 · counter value u32" and "pulse0, pulse1, pulse2 u16"
    for frames in doc.values():
        for items in frames:
            items[:] = [(n, t) for n, t in items if n != "counter"]
    for frames in mine.values():
        for items in frames:
            items[:] = [(n.replace("counter_", ""), t) for n, t in items]
    assert mine == doc


# ------------------------------------------------------------------ the vectors


@pytest.mark.parametrize("name", list(EXPECTED))
def test_golden_vector_decodes_to_the_docs_values(name: str) -> None:
    buf = bytes.fromhex(golden()[name])
    kind, got = decode(buf)
    want_kind, want = EXPECTED[name]
    assert kind == want_kind
    codes = {f: c for f, _, c in fields(LAYOUTS[kind])}
    bad = {k: (got[k], v) for k, v in want.items() if not same(got[k], v, codes[k])}
    assert not bad, f"{name}: field: (decoded, the doc's)"
    # every field the doc's list leaves out is 0
    rest = {k: v for k, v in got.items() if k not in want and not k.startswith("reserved")}
    assert all(v == 0 for v in rest.values()), rest


def crc16_ccitt_false(data: bytes) -> int:
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def uncobs(data: bytes) -> bytes:
    out, i = bytearray(), 0
    while i < len(data):
        code = data[i]
        assert code != 0
        out += data[i + 1:i + code]
        i += code
        if code < 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


def test_crc_check_value_is_the_docs() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1


@pytest.mark.parametrize("name", list(SERIAL))
def test_serial_frame_is_the_message_with_its_crc(name: str) -> None:
    frame = bytes.fromhex(golden()[name])
    assert frame[0] == 0 and frame[-1] == 0 and 0 not in frame[1:-1]
    body = uncobs(frame[1:-1])
    msg, crc = body[:-2], struct.unpack("<H", body[-2:])[0]
    assert crc == crc16_ccitt_false(msg)
    assert msg == bytes.fromhex(golden()[SERIAL[name]])


def can_id(arb: int) -> dict[str, int]:
    return {"version": arb >> 26 & 0x7, "kind": arb >> 24 & 0x3, "tag": arb >> 20 & 0xF,
            "index": arb >> 16 & 0xF, "device_id": arb & 0xFFFF}


def decode_can_frame(layout: str, data: bytes) -> dict[str, Any]:
    assert len(data) == 8
    raw = decode_fields(" ".join(t.split("*")[0] for t in layout.split()), data)
    scale = {t.split(":")[0]: float(t.split("*")[1]) for t in layout.split() if "*" in t}
    return {k: v * scale[k] if k in scale else v for k, v in raw.items()}


@pytest.mark.parametrize("name", list(CAN))
def test_can_group_carries_the_message(name: str) -> None:
    frames = [f.split("#") for f in golden()[name].split()]
    ids = [can_id(int(a, 16)) for a, _ in frames]
    kinds = {i["kind"] for i in ids}
    assert len(kinds) == 1
    kind = CAN_KINDS[kinds.pop()]
    assert len(frames) == len(CAN_FRAMES[kind])
    msg_kind, want = EXPECTED[CAN[name]]
    got: dict[str, Any] = {}
    for k, ((_, data), i, layout) in enumerate(zip(frames, ids, CAN_FRAMES[kind],
                                                   strict=True)):
        assert (i["version"], i["index"], i["device_id"]) == (VERSION, k, want["device_id"])
        assert i["tag"] == want["seq"] & 0xF
        got.update(decode_can_frame(layout, bytes.fromhex(data)))
    assert all(v == 0 for k, v in got.items() if k.startswith("reserved"))
    quanta = {t.split(":")[0]: float(t.split("*")[1]) for fr in CAN_FRAMES[kind]
              for t in fr.split() if "*" in t}
    if kind == "STATE":  # one counter per group: slot seq % 14
        slot = got.pop("counter_slot")
        assert slot == want["seq"] % N_COUNTERS
        counters = list(want["rejected"]) + [want["watchdog_trips"], want["overruns"]]
        assert got.pop("counter_value") == counters[slot], CAN_COUNTERS[slot]
        for j in range(3):
            got[f"pulses_us[{j}]"] = got.pop(f"pulse{j}")
        want = {**want, **{f"pulses_us[{j}]": p for j, p in enumerate(want["pulses_us"])}}
        quanta.update({f"pulses_us[{j}]": 0.1 for j in range(3)})
    for k, v in got.items():
        if k.startswith("reserved"):
            continue
        q = quanta.get(k.replace("pulses_us", "pulse").split("[")[0], 0.0)
        assert math.isclose(v, want[k], abs_tol=q / 2 + 1e-9, rel_tol=1e-6), (msg_kind, k, v)


def _prose(name: str) -> str:
    """The doc's bullet describing the golden vector ``name`` (up to the next bullet)."""
    m = re.search(rf"^- `{re.escape(name)}`: (.*?)(?=^- `|^\s*$)", doc_text(), re.M | re.S)
    assert m, f"docs/protocol.md has no bullet for {name}"
    return " ".join(m.group(1).split()).replace("−", "-")


@pytest.mark.parametrize("name", list(EXPECTED))
def test_the_docs_prose_names_the_values_of_each_vector(name: str) -> None:
    """``EXPECTED`` is the doc's list of values, written out: every plain number the doc's
    bullet gives for a field (``key=number``) is the one ``EXPECTED`` holds, so a changed
    number in the doc's prose fails here as a changed hex fails above."""
    _, want = EXPECTED[name]
    said = dict(re.findall(r"\b(\w+)=(0x[0-9A-Fa-f]+|-?[0-9.]+)(?=[,)\s])", _prose(name)))
    checked = 0
    for k, text in said.items():
        if k not in want or isinstance(want[k], tuple | str):
            continue
        v = int(text, 16) if text.startswith("0x") else float(text)
        assert v == pytest.approx(want[k], rel=1e-4, abs=1e-9), (name, k, text, want[k])
        checked += 1
    assert checked >= 2, (name, said)
