"""The MCAP recorder: round trip, schemas for Foxglove, thread safety, robustness."""

from __future__ import annotations

import json
import shutil
import threading
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import pytest
from mcap.reader import make_reader

from host.operators.scripted import ScriptedOperator, ScriptedParams
from host.recording.recorder import (
    OPERATOR_CHANNEL,
    Recorder,
    RecordingError,
    encode_json_message,
    encode_message,
    read_metadata,
    read_recording,
    read_schemas,
    to_jsonable,
)


class Mode(IntEnum):
    ACTIVE = 1


@dataclass
class Wrench:
    force: np.ndarray
    mode: Mode


def test_round_trip_and_mcap_reader(tmp_path):
    path = tmp_path / "session.mcap"
    op = ScriptedOperator(ScriptedParams(), threaded=False)
    with Recorder(path, metadata={"robots": 2, "config": {"k_c": 500}}) as rec:
        for k in range(50):
            t = 1.0 + 0.01 * k
            rec.write_operator(op.step(t))
            rec.write("/robots/wrench", t, {"h_m": np.arange(12.0).reshape(2, 6) * k})
            rec.write("/thimble/index/state", t, Wrench(np.array([0.0, np.nan, 1.5]),
                                                        Mode.ACTIVE))
        assert rec.counts == {OPERATOR_CHANNEL: 50, "/robots/wrench": 50,
                              "/thimble/index/state": 50}
    data = read_recording(path)
    assert set(data) == {OPERATOR_CHANNEL, "/robots/wrench", "/thimble/index/state"}
    t, msg = data["/robots/wrench"][10]
    assert t == pytest.approx(1.10, abs=1e-9)
    assert msg["h_m"] == (np.arange(12.0).reshape(2, 6) * 10).tolist()
    assert data["/thimble/index/state"][0][1] == {"force": [0.0, None, 1.5], "mode": "ACTIVE"}
    ops = data[OPERATOR_CHANNEL]
    assert len(ops) == 50 and ops[0][1]["names"] == ["thumb", "index"]
    assert ops[0][1]["phase"] == "approach"
    assert read_metadata(path)["session"]["robots"] == "2"
    assert json.loads(read_metadata(path)["session"]["config"]) == {"k_c": 500}

    # what a viewer sees: JSON messages with a JSON schema on every channel
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 150
        for ch in summary.channels.values():
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            json.loads(schema.data)
        n = sum(1 for _ in reader.iter_messages(topics=["/robots/wrench"]))
        assert n == 50
    schemas = read_schemas(path)
    assert schemas[OPERATOR_CHANNEL]["title"] == "OperatorSample"
    assert schemas["/robots/wrench"]["properties"]["h_m"]["type"] == "array"


def test_concurrent_writers(tmp_path):
    path = tmp_path / "threads.mcap"
    with Recorder(path, compression="lz4", chunk_size=4096) as rec:
        def writer(name: str) -> None:
            for k in range(300):
                rec.write(f"/thimble/{name}/command", 0.001 * k, {"seq": k, "d": 0.001 * k})

        threads = [threading.Thread(target=writer, args=(n,)) for n in ("thumb", "index", "x")]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    data = read_recording(path)
    for name in ("thumb", "index", "x"):
        msgs = data[f"/thimble/{name}/command"]
        assert [m["seq"] for _, m in msgs] == list(range(300))


def test_closes_cleanly_on_error_and_rejects_bad_input(tmp_path):
    path = tmp_path / "err.mcap"
    with pytest.raises(RuntimeError), Recorder(path) as rec:
        rec.write("/a", 0.5, {"x": 1})
        raise RuntimeError("session failed")
    assert rec.closed
    assert read_recording(path) == {"/a": [(0.5, {"x": 1})]}
    rec.close()  # idempotent
    with pytest.raises(RecordingError, match="closed"):
        rec.write("/a", 1.0, {"x": 2})
    with Recorder(tmp_path / "bad.mcap") as rec2:
        for channel, t, msg in [("nope", 0.0, {}), ("/a", -1.0, {}), ("/a", float("nan"), {}),
                                ("/a", 0.0, {"x": object()})]:
            with pytest.raises(RecordingError):
                rec2.write(channel, t, msg)
    with pytest.raises(RecordingError):
        Recorder(tmp_path / "c.mcap", compression="bz2")
    with pytest.raises(RecordingError):
        read_recording(tmp_path / "missing.mcap")


def test_unfinished_file_is_read_as_far_as_it_goes(tmp_path):
    path = tmp_path / "live.mcap"
    rec = Recorder(path, compression="none", chunk_size=1024)
    for k in range(200):
        rec.write("/robots/state", 0.01 * k, {"k": k, "q": list(range(7))})
    # a copy taken while the writer is still open: no summary, no footer
    partial = tmp_path / "partial.mcap"
    shutil.copy(path, partial)
    rec.close()
    got = read_recording(partial)["/robots/state"]
    assert 50 < len(got) <= 200
    assert [m["k"] for _, m in got] == list(range(len(got)))
    assert len(read_recording(path)["/robots/state"]) == 200


def test_to_jsonable():
    assert to_jsonable({"a": np.float32(1.5), 2: (np.int64(3), float("inf"))}) == \
        {"a": 1.5, "2": [3, None]}
    assert to_jsonable(b"\x01\xff") == "01ff"
    # the fast paths: exact JSON types, finite float arrays, and arrays with a NaN or of ints
    assert to_jsonable({"m": Mode.ACTIVE, "k": [Mode.ACTIVE, True, 1, "s"]}) == \
        {"m": "ACTIVE", "k": ["ACTIVE", True, 1, "s"]}
    assert to_jsonable(np.array([[1.0, 2.0]], dtype=np.float32)) == [[1.0, 2.0]]
    assert to_jsonable(np.array([1.0, np.nan, -np.inf])) == [1.0, None, None]
    assert to_jsonable(np.array([1e308, 1e308])) == [1e308, 1e308]
    assert to_jsonable(np.arange(3)) == [0, 1, 2]


def test_json_message_bytes_equal_the_converted_ones():
    """A message of plain JSON types is encoded without the conversion walk, to the same
    bytes; one with a NaN or an array falls back to the walk (enums are the caller's to
    avoid: an IntEnum is an int to json)."""
    scene = {"transforms": [{"timestamp": {"sec": 1, "nsec": 5}, "child_frame_id": f"b{i}",
                             "translation": {"x": 0.1 * i, "y": -2.0, "z": 1e-9}}
                            for i in range(5)], "ok": True, "none": None}
    assert encode_json_message(scene) == encode_message(scene)
    for odd in ({"x": float("nan")}, {"x": np.zeros(2)}):
        assert encode_json_message(odd) == encode_message(odd)
