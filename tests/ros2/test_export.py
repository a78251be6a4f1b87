"""`thimble-host export` (here beside the ROS 2 tests to share their demo run): a demo
recording into a rosbag2 bag and a LeRobot v3.0 dataset, each read back by a reader that did
not write it (mcap-ros2-support's decoder for the bag, which decodes with the message
definitions stored in the bag; pyarrow and json for the dataset), with the same counts, times
and values; bad input refused with exit 2 and nothing changed."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from host.recording.recorder import read_recording, time_origin_ns


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "host.cli.main", *args], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def demo(demo_ros2) -> Path:
    """The recording of `thimble-host demo --ros2 --duration 4` (conftest: shared with the
    bridge's test; real thimble services, MuJoCo)."""
    return Path(demo_ros2["recording"])


def _ns(origin: int, t: float) -> int:
    return origin + int(round(t * 1e9))


def test_rosbag2_read_back_by_an_independent_decoder(demo, tmp_path) -> None:
    with warnings.catch_warnings():  # its module warns of its own deprecation on import
        warnings.simplefilter("ignore", DeprecationWarning)
        from mcap_ros2.reader import read_ros2_messages

    out = tmp_path / "bag"
    r = cli("export", str(demo), "--to", "rosbag2", str(out), "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    rec = read_recording(demo)
    origin = time_origin_ns(demo)
    mcaps = sorted(out.glob("*.mcap"))
    assert len(mcaps) == 1 and (out / "metadata.yaml").is_file()
    meta = (out / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta and "version: 9" in meta
    got: dict[str, list] = {}
    for m in read_ros2_messages(mcaps[0]):
        assert m.schema is not None and m.schema.encoding == "ros2msg"
        got.setdefault(m.channel.topic, []).append((m.log_time_ns, m.schema.name, m.ros_msg))
    assert {t: len(v) for t, v in got.items()} == res["topics"]
    # counts and times: one message per recorded sample, at its log time
    state = rec["/robots/state"]
    js = got["/joint_states"]
    assert len(js) == len(state)
    assert all(s == "sensor_msgs/msg/JointState" for _, s, _ in js)
    for (t, m), (ns, _, msg) in zip(state, js, strict=True):
        assert ns == _ns(origin, t)
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == ns
        assert np.allclose(msg.position, np.asarray(m["q"], float).reshape(-1), atol=0)
        assert np.allclose(msg.effort, np.asarray(m["tau"], float).reshape(-1), atol=0)
    for i in range(2):
        poses = got[f"/r{i}/ee_pose"]
        assert poses[0][1] == "geometry_msgs/msg/PoseStamped"
        p = poses[-1][2].pose.position
        assert np.allclose([p.x, p.y, p.z], state[-1][1]["p"][i], atol=0)
        w = got[f"/r{i}/wrench"][-1][2].wrench.force
        h = rec["/robots/wrench"][-1][1]["h_m"][i]
        assert np.allclose([w.x, w.y, w.z], h[:3], atol=0)
    for name in ("thumb", "index"):
        st = rec[f"/thimble/{name}/state"]
        fo = got[f"/thimble/{name}/force"]
        assert len(fo) == len(st) and fo[0][1] == "geometry_msgs/msg/WrenchStamped"
        assert [x[2].wrench.force.z for x in fo] == [m["force"] for _, m in st]
        assert fo[0][2].header.frame_id == f"thimble_{name}"
        modes = [x[2].data for x in got[f"/thimble/{name}/mode"]]
        assert modes[-1] == st[-1][1]["mode"]
    sig = [m["sigma"] for _, m in rec["/subtask/state"] if m["sigma"] is not None]
    assert [x[2].data for x in got["/internal_force"]] == pytest.approx(sig, abs=0)
    tf = got["/tf"]
    assert tf[0][1] == "tf2_msgs/msg/TFMessage" and len(tf) == len(rec["/tf"])
    names = {t.child_frame_id for t in tf[0][2].transforms}
    assert {"object", "r0_link7", "r1_link7"} <= names


def test_lerobot_read_back_by_pyarrow_with_the_same_frames_times_and_values(demo,
                                                                             tmp_path) -> None:
    out = tmp_path / "ds"
    fps = 50.0
    r = cli("export", str(demo), "--to", "lerobot", str(out), "--fps", str(fps), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads((out / "meta" / "info.json").read_text())
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == fps
    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    n = data.num_rows
    assert info["total_frames"] == n and info["total_episodes"] == 1
    assert eps.column("length").to_pylist() == [n]
    assert eps.column("dataset_to_index").to_pylist() == [n]
    assert tasks.column("task_index").to_pylist() == [0]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert eps.column("tasks").to_pylist() == [tasks.column("__index_level_0__").to_pylist()]
    # every feature: the declared dtype and width, float32 vectors with names
    for k, f in info["features"].items():
        col = data.column(k)
        if f["shape"] == [1] and f["names"] is None:
            assert str(col.type) == {"float32": "float", "int64": "int64"}[f["dtype"]], k
        else:
            assert pa.types.is_fixed_size_list(col.type), (k, col.type)
            assert col.type.list_size == f["shape"][0] and col.type.value_type == pa.float32()
            assert len(f["names"]) == f["shape"][0]
        assert k in stats and stats[k]["count"] == [n]
    # times: a fixed rate from 0
    ts = np.asarray(data.column("timestamp").to_pylist())
    assert np.allclose(ts, np.arange(n) / fps, atol=1e-6)
    assert data.column("frame_index").to_pylist() == list(range(n))
    # values: each frame holds the newest recorded sample at its time (recomputed here)
    rec = read_recording(demo)
    t0 = float(json.loads(r.stdout)["t_start_s"])
    times = t0 + np.arange(n) / fps

    def held(channel: str, key: str) -> np.ndarray:
        tt = np.array([t for t, _ in rec[channel]])
        idx = np.searchsorted(tt, times + 1e-9, side="right") - 1
        assert idx.min() >= 0
        return np.array([np.asarray(rec[channel][i][1][key], float).reshape(-1) for i in idx])

    q = np.asarray(data.column("observation.state").to_pylist())
    assert np.allclose(q, held("/robots/state", "q").astype(np.float32), atol=0)
    ww = np.asarray(data.column("observation.wrist_wrench").to_pylist())
    assert np.allclose(ww, held("/robots/wrench", "h_m").astype(np.float32), atol=0)
    tf = np.asarray(data.column("observation.thimble_force").to_pylist())
    for k, name in enumerate(info["features"]["observation.thimble_force"]["names"]):
        assert np.allclose(tf[:, k], held(f"/thimble/{name}/state", "force")[:, 0]
                           .astype(np.float32), atol=0)
    act = np.asarray(data.column("action").to_pylist())
    names = info["features"]["action"]["names"]
    assert names[:6] == ["v_c_vx", "v_c_vy", "v_c_vz", "v_c_wx", "v_c_wy", "v_c_wz"]
    assert np.allclose(act[:, :6], held("/subtask/command", "v_c_d").astype(np.float32),
                       atol=0)
    thumb = names.index("thumb_force_target")
    assert np.allclose(act[:, thumb], held("/thimble/thumb/command", "force_target")[:, 0]
                       .astype(np.float32), atol=0)
    assert math.isclose(stats["observation.state"]["mean"][0], float(q[:, 0].mean()),
                        rel_tol=1e-5, abs_tol=1e-7)


def test_bad_input_is_refused_and_changes_nothing(demo, tmp_path) -> None:
    out = tmp_path / "out"
    cases = {
        "missing file": [str(tmp_path / "nope.mcap"), "--to", "rosbag2", str(out)],
        "unknown format": [str(demo), "--to", "csv", str(out)],
        "bad fps": [str(demo), "--to", "lerobot", str(out), "--fps", "0"],
    }
    cut = tmp_path / "cut.mcap"
    raw = demo.read_bytes()
    cut.write_bytes(raw[: len(raw) * 2 // 3])
    cases["truncated recording"] = [str(cut), "--to", "lerobot", str(out)]
    notmcap = tmp_path / "x.mcap"
    notmcap.write_text("not a recording")
    cases["not MCAP"] = [str(notmcap), "--to", "rosbag2", str(out)]
    for what, args in cases.items():
        r = cli("export", *args)
        assert r.returncode == 2, (what, r.stderr)
        assert r.stderr.strip() and "Traceback" not in r.stderr, (what, r.stderr)
        assert not out.exists(), what
    assert "truncated" in cli("export", str(cut), "--to", "lerobot", str(out)).stderr
    # an existing output: refused without --force, its content untouched; --force replaces it
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    r = cli("export", str(demo), "--to", "rosbag2", str(out))
    assert r.returncode == 2 and "--force" in r.stderr, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    r = cli("export", str(demo), "--to", "rosbag2", str(out), "--force")
    assert r.returncode == 0, r.stderr
    assert not (out / "keep.txt").exists() and (out / "metadata.yaml").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no stage left
