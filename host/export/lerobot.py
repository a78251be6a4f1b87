"""A recording as a LeRobot dataset (format v3.0): ``thimble-host export RECORDING --to lerobot
OUT [--fps 50]``.

One recording is one episode, sampled at a fixed rate ``fps`` (each stream held at its newest
sample at or before the frame's time: the team state is recorded at 200 Hz, the operator
commands and the thimbles at 100 Hz), from the first time every stream has a sample to the
recording's end. Layout (what LeRobot 0.4's ``LeRobotDataset`` reads):

- ``meta/info.json``: ``codebase_version`` "v3.0", ``fps``, the counts, the paths, and per
  feature its dtype, shape and names;
- ``meta/stats.json``: per feature min, max, mean, std, count and the 1/10/50/90/99 %
  quantiles;
- ``meta/tasks.parquet``: the task (index) and its ``task_index`` (pandas' layout);
- ``meta/episodes/chunk-000/file-000.parquet``: the episode's length, task, where its frames
  are, and its stats;
- ``data/chunk-000/file-000.parquet``: one row per frame.

Features (float32; LeRobot has no force type, so forces are named arrays; N arms, K
thimbles, names in info.json):

| feature | shape | what |
|---|---|---|
| ``observation.state`` | 7N | joint positions q [rad] |
| ``observation.velocity`` | 7N | joint velocities [rad/s] |
| ``observation.ee_pose`` | 7N | per arm x, y, z [m], qw, qx, qy, qz |
| ``observation.wrist_wrench`` | 6N | per arm fx, fy, fz [N], tx, ty, tz [N m] (world axes) |
| ``observation.internal_force`` | 1 | σ, the load-free squeeze rendered [N] |
| ``observation.thimble_force`` | K | each thimble's FSR force, measured [N] |
| ``observation.thimble_force_asked`` | K | the force asked of each thimble, unclipped [N] |
| ``action`` | 6 + 6(N−1) + K | v_c^d [m/s, rad/s], v_r^d per pair, each thimble's set point [N] |

plus LeRobot's own ``timestamp`` (k / fps [s], float32), ``frame_index``, ``episode_index``,
``index``, ``task_index`` (int64).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, SupportsFloat, TypedDict

import numpy as np
import numpy.typing as npt
import pyarrow as pa  # type: ignore[import-untyped]  # pyarrow ships no type hints
import pyarrow.parquet as pq  # type: ignore[import-untyped]  # the same

from host.export.common import Recording, staged_output
from host.ros2.topics import joint_names

__all__ = ["export_lerobot", "features_of", "Feature", "frames_of", "CODEBASE_VERSION", "QUANTILES"]

CODEBASE_VERSION = "v3.0"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASK = "cooperative pick and place with a robot team, teleoperated with fingertip haptics"
_TWIST = ("vx", "vy", "vz", "wx", "wy", "wz")


def _f(x: SupportsFloat | str | None) -> float:
    return math.nan if x is None else float(x)


def _flat(x: npt.ArrayLike) -> list[float]:
    a = np.asarray([_f(v) for v in np.asarray(x, dtype=object).reshape(-1)], dtype=float)
    return a.tolist()


class Feature(TypedDict):
    """One feature of info.json: its values' type, their shape and their names."""

    dtype: str
    shape: list[int]
    names: list[str] | None


def features_of(n: int, thimbles: list[str]) -> dict[str, Feature]:
    """The dataset's features for N arms and these thimbles (info.json's ``features``)."""
    names: dict[str, list[str]] = {
        "observation.state": joint_names(n),
        "observation.velocity": [f"{j}_vel" for j in joint_names(n)],
        "observation.ee_pose": [f"r{i}_{c}" for i in range(n)
                                for c in ("x", "y", "z", "qw", "qx", "qy", "qz")],
        "observation.wrist_wrench": [f"r{i}_{c}" for i in range(n)
                                     for c in ("fx", "fy", "fz", "tx", "ty", "tz")],
        "observation.internal_force": ["sigma"],
    }
    if thimbles:
        names["observation.thimble_force"] = list(thimbles)
        names["observation.thimble_force_asked"] = list(thimbles)
    names["action"] = ([f"v_c_{c}" for c in _TWIST]
                       + [f"v_r{j}_{c}" for j in range(n - 1) for c in _TWIST]
                       + [f"{t}_force_target" for t in thimbles])
    feats: dict[str, Feature] = {k: {"names": v, "dtype": "float32", "shape": [len(v)]}
                                 for k, v in names.items()}
    for k in ("timestamp",):
        feats[k] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


def _stream(rec: Recording, channel: str, fn: Callable[[Any], list[float] | None]
            ) -> tuple[np.ndarray, list[list[float]]]:
    ts, vals = [], []
    for t, m in rec.channels.get(channel, []):
        v = fn(m)
        if v is not None:
            ts.append(t)
            vals.append(v)
    return np.asarray(ts, dtype=float), vals


def _held(ts: np.ndarray, vals: list[list[float]], times: np.ndarray) -> np.ndarray:
    """Each frame's newest value at or before its time (zero-order hold)."""
    idx = np.searchsorted(ts, times + 1e-9, side="right") - 1
    return np.asarray(vals, dtype=float)[idx]


def frames_of(rec: Recording, fps: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The frames' session times and each feature's values (float64, before the cast)."""
    n, thimbles = rec.n_robots(), rec.thimbles()
    streams: dict[str, tuple[np.ndarray, list[list[float]]]] = {
        "observation.state": _stream(rec, "/robots/state", lambda m: _flat(m["q"])),
        "observation.velocity": _stream(rec, "/robots/state", lambda m: _flat(m["dq"])),
        "observation.ee_pose": _stream(rec, "/robots/state", lambda m: [
            x for p, q in zip(m["p"], m["quat"], strict=True) for x in _flat(p) + _flat(q)]),
        "observation.wrist_wrench": _stream(rec, "/robots/wrench", lambda m: _flat(m["h_m"])),
        "observation.internal_force": _stream(
            rec, "/subtask/state", lambda m: [_f(m.get("sigma"))]),
    }
    cmd = _stream(rec, "/subtask/command", lambda m: _flat(m["v_c_d"]) + (
        _flat(m["v_r_d"]) if n > 1 else []))
    per_thimble = {}
    for name in thimbles:
        per_thimble[name] = (
            _stream(rec, f"/thimble/{name}/state", lambda m: [_f(m["force"])]),
            _stream(rec, f"/thimble/{name}/command", lambda m: [_f(m.get("force_asked"))]),
            _stream(rec, f"/thimble/{name}/command", lambda m: [_f(m.get("force_target"))]))
    every = [s for s in streams.values()] + [cmd] + [s for v in per_thimble.values() for s in v]
    if any(len(ts) == 0 for ts, _ in every):
        empty = [k for k, (ts, _) in streams.items() if len(ts) == 0]
        raise ValueError(f"the recording lacks samples for {empty or 'a thimble or command'}")
    t0 = max(float(ts[0]) for ts, _ in every)
    t1 = max(float(ts[-1]) for ts, _ in streams.values())
    count = int(math.floor((t1 - t0) * fps + 1e-9)) + 1
    times = t0 + np.arange(count) / fps
    out = {k: _held(ts, v, times) for k, (ts, v) in streams.items()}
    parts = [_held(*cmd, times)]
    if thimbles:
        out["observation.thimble_force"] = np.hstack(
            [_held(*per_thimble[t][0], times) for t in thimbles])
        out["observation.thimble_force_asked"] = np.hstack(
            [_held(*per_thimble[t][1], times) for t in thimbles])
        parts += [_held(*per_thimble[t][2], times) for t in thimbles]
    out["action"] = np.hstack(parts)
    return times, out


def _stats(a: np.ndarray) -> dict[str, list[float]]:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    s = {"min": np.nanmin(a, axis=0), "max": np.nanmax(a, axis=0),
         "mean": np.nanmean(a, axis=0), "std": np.nanstd(a, axis=0),
         "count": np.array([a.shape[0]])}
    for q in QUANTILES:
        s[f"q{round(q * 100):02d}"] = np.nanquantile(a, q, axis=0)
    return {k: [float(x) for x in v] for k, v in s.items()}


def _tasks_table() -> pa.Table:
    """meta/tasks.parquet as pandas writes a DataFrame indexed by the task."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"], "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3"}
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.table({"task_index": [0], "__index_level_0__": [TASK]}, schema=schema)


def export_lerobot(rec: Recording, out: Path, fps: float = 50.0) -> dict[str, Any]:
    """Write the dataset folder ``out`` (replaced whole at the end); returns its figures."""
    n, thimbles = rec.n_robots(), rec.thimbles()
    feats = features_of(n, thimbles)
    times, values = frames_of(rec, fps)
    count = len(times)
    ts = (np.arange(count) / fps).astype(np.float32)
    ints = {"frame_index": np.arange(count, dtype=np.int64),
            "episode_index": np.zeros(count, dtype=np.int64),
            "index": np.arange(count, dtype=np.int64),
            "task_index": np.zeros(count, dtype=np.int64)}
    cols: dict[str, pa.Array] = {}
    for k, v in values.items():
        width = feats[k]["shape"][0]
        flat = pa.array(v.astype(np.float32).reshape(-1), type=pa.float32())
        # as Hugging Face datasets writes a Sequence(length=width) of float32
        cols[k] = pa.FixedSizeListArray.from_arrays(flat, type=pa.list_(pa.float32(), width))
    cols["timestamp"] = pa.array(ts, type=pa.float32())
    cols.update({k: pa.array(v, type=pa.int64()) for k, v in ints.items()})
    stats = {k: _stats(v.astype(np.float32)) for k, v in values.items()}
    stats["timestamp"] = _stats(ts)
    stats.update({k: _stats(v) for k, v in ints.items()})
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": f"kuka_lwr4_team_{n}",
        "total_episodes": 1, "total_frames": count, "total_tasks": 1, "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
        "splits": {"train": "0:1"}, "data_path": DATA_PATH, "video_path": None,
        "features": feats,
    }
    episode: dict[str, list[object]] = {
        "episode_index": [0], "tasks": [[TASK]], "length": [count],
        "data/chunk_index": [0], "data/file_index": [0],
        "dataset_from_index": [0], "dataset_to_index": [count],
        "meta/episodes/chunk_index": [0], "meta/episodes/file_index": [0],
    }
    for k, st in stats.items():
        for name, vals in st.items():
            episode[f"stats/{k}/{name}"] = [vals]
    with staged_output(out) as tmp:
        (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)  # creates tmp too
        (tmp / "data" / "chunk-000").mkdir(parents=True)
        pq.write_table(pa.table(cols), tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        pq.write_table(pa.table(episode), tmp / EPISODES_PATH)
        pq.write_table(_tasks_table(), tmp / "meta" / "tasks.parquet")
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=2) + "\n")
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=2) + "\n")
    return {"format": "lerobot", "path": str(out), "codebase_version": CODEBASE_VERSION,
            "fps": fps, "frames": count, "episodes": 1, "t_start_s": round(float(times[0]), 6),
            "features": {k: v["shape"][0] for k, v in feats.items()}}
