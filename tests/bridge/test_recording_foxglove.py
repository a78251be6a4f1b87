"""A real session's recording, read by a second, independent MCAP reader (@mcap/core, the
TypeScript library Foxglove uses; tests/mcap_node, installed by `make mcap-node`): wall-clock
log times, the session's start, host and versions in the metadata, enums by name, the team
and the object on foxglove.FrameTransforms / foxglove.SceneUpdate; and `replay` still reads
both this file and one in the old format (log time = session time)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
NODE_DIR = REPO / "tests" / "mcap_node"


def node_read(path: Path) -> dict:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (the second MCAP reader runs on Node.js)")
    if not (NODE_DIR / "node_modules" / "@mcap" / "core").is_dir():
        pytest.fail("tests/mcap_node/node_modules is missing: run `make mcap-node`")
    r = subprocess.run([node, str(NODE_DIR / "check.mjs"), str(path)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> tuple[Path, int, int]:
    """`thimble-host run` with two emulated thimbles for 2 s (a real process tree)."""
    d = tmp_path_factory.mktemp("fox")
    rec = d / "s.mcap"
    t0 = time.time_ns()
    proc = subprocess.Popen(
        [sys.executable, "-m", "host.cli.main", "run", "--emulated-thimbles",
         "--duration", "2", "--no-progress", "--record", str(rec), "--json"],
        cwd=d, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "HOME": str(d)})
    try:
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    return rec, t0, time.time_ns()


def test_second_reader_sees_wall_clock_metadata_enums_and_foxglove_schemas(session) -> None:
    rec, t0, t1 = session
    f = node_read(rec)
    start, end = int(f["message_start_ns"]), int(f["message_end_ns"])
    assert t0 <= start <= end <= t1, (t0, start, end, t1)  # wall clock, not 1970
    meta = f["metadata"]["session"]
    assert int(meta["time_origin_ns"]) == start
    assert meta["start_time_utc"].startswith(time.strftime("%Y-", time.gmtime(start / 1e9)))
    assert meta["host"] == socket.gethostname()
    versions = json.loads(meta["versions"])
    assert versions["thimble-host"] and versions["pi-thimble"] and versions["mujoco"]
    assert meta["command"] == "run"
    ch = {c["topic"]: c for c in f["channels"]}
    for topic in ("/operator", "/robots/state", "/thimble/thumb/state",
                  "/thimble/index/command", "/tf", "/scene"):
        assert ch[topic]["count"] > 0 and ch[topic]["message_encoding"] == "json", topic
        assert ch[topic]["schema_encoding"] == "jsonschema", topic
        assert t0 <= int(ch[topic]["first_ns"]) <= t1
    # enums by name
    st = ch["/thimble/thumb/state"]["first"]
    assert isinstance(st["mode"], str) and st["mode"].isupper(), st["mode"]
    assert isinstance(st["reason"], str), st["reason"]
    assert isinstance(ch["/thimble/index/command"]["first"]["mode"], str)
    # Foxglove's well-known schemas
    tf = ch["/tf"]
    assert tf["schema_name"] == "foxglove.FrameTransforms"
    frames = {t["child_frame_id"]: t for t in tf["first"]["transforms"]}
    assert {"object", "r0_base", "r0_link7", "r1_pad_body"} <= set(frames)
    tr = frames["object"]
    assert tr["parent_frame_id"] == "world" and set(tr["translation"]) == set("xyz")
    assert set(tr["rotation"]) == set("xyzw")
    assert t0 // 10**9 <= tr["timestamp"]["sec"] <= t1 // 10**9
    scene = ch["/scene"]
    assert scene["schema_name"] == "foxglove.SceneUpdate"
    ents = {e["id"]: e for e in scene["first"]["entities"]}
    assert {"r0", "r1", "object", "table"} <= set(ents)
    assert ents["object"]["cubes"] and ents["r0"]["cylinders"]
    assert ents["r0"]["frame_id"] == "world"
    assert scene["schema"]["title"] == "foxglove.SceneUpdate"


def test_replay_reads_the_new_and_the_old_time_base(session, tmp_path, monkeypatch) -> None:
    from host.recording import recorder as recording
    from host.recording.recorder import Recorder, read_metadata, read_recording

    rec, _, _ = session
    data = read_recording(rec)
    t_first = min(t for msgs in data.values() for t, _ in msgs)
    assert 0.0 <= t_first < 0.05  # session time, not 1.8e9 s
    r = subprocess.run([sys.executable, "-m", "host.cli.main", "replay", str(rec),
                        "--out", str(tmp_path / "new"), "--json"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    new = json.loads(r.stdout)
    assert new["complete"] is True
    # where the haptic path's latency goes, per thimble, from the recorded time stamps
    for name in ("thumb", "index"):
        lat = new["latency"][name]
        assert lat["clock"] == "shared"
        for stage in ("sample_to_receive", "receive_to_use", "command_to_apply"):
            assert 0 <= lat[stage]["median_ms"] < 100, (name, stage, lat)
        assert lat["sample_to_apply"]["median_ms"] > 0
    # a format-1 file: no time origin, log time = session time
    monkeypatch.setattr(recording, "session_metadata", lambda _ns: {})
    old = tmp_path / "old.mcap"
    with Recorder(old, time_origin_ns=0) as w:
        for topic, msgs in data.items():
            for t, m in msgs:
                w.write(topic, t, m)
    assert "time_origin_ns" not in read_metadata(old)["session"]
    again = read_recording(old)
    assert again["/subtask/state"][5][0] == pytest.approx(data["/subtask/state"][5][0],
                                                          abs=1e-9)
    r = subprocess.run([sys.executable, "-m", "host.cli.main", "replay", str(old),
                        "--out", str(tmp_path / "old"), "--json"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    a, b = json.loads(r.stdout), json.loads((tmp_path / "new" / "s.json").read_text())
    assert a["velocity_error_max"] == pytest.approx(b["velocity_error_max"])
