"""host.recording.process: the Recorder in a child process writes the same file, reports
what fails, and finishes the file when its parent dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from host.operators.scripted import ScriptedOperator, ScriptedParams
from host.recording.process import RecorderProcess
from host.recording.recorder import (
    DROPPED_CHANNEL,
    Recorder,
    RecordingError,
    is_complete,
    read_metadata,
    read_recording,
)


def _session_like(rec: Recorder | RecorderProcess) -> None:
    op = ScriptedOperator(ScriptedParams(), threaded=False)
    rec.register("/scene", {"type": "object", "title": "scene"}, schema_name="foxglove.X")
    buf = np.zeros((3, 6))
    for k in range(300):
        t = 0.005 * k
        rec.write_operator(op.step(t))
        buf[...] = k  # a buffer the caller reuses: the message holds what it was at write
        rec.write("/subtask/state", t, {"h_r_m": buf, "sigma": np.nan if k == 7 else k / 10,
                                        "engaged": k > 100, "phase": "close"})
        if k % 50 == 0:
            rec.write_json("/scene", t, {"entities": [{"id": k, "pose": [0.0, 1.0]}]})


def test_the_child_writes_what_the_recorder_writes(tmp_path) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    with Recorder(a, metadata={"robots": 3}, time_origin_ns=1_000) as rec:
        _session_like(rec)
        counts = rec.counts
    with RecorderProcess(b, metadata={"robots": 3}, time_origin_ns=1_000) as rp:
        _session_like(rp)
        assert rp.counts == counts
    assert rp.closed
    da, db = read_recording(a), read_recording(b)
    assert da == db
    assert db["/subtask/state"][42][1]["h_r_m"] == [[42.0] * 6] * 3
    assert db["/subtask/state"][7][1]["sigma"] is None  # NaN -> null, as in-process
    assert read_metadata(b)["session"]["robots"] == "3"
    with open(b, "rb") as f:  # a finished file: summary and footer
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == sum(counts.values())


def test_errors_are_named_and_raised(tmp_path) -> None:
    with pytest.raises(RecordingError, match=r"could not be opened: .*No such file"):
        RecorderProcess("/proc/no-such-dir/x.mcap")
    rp = RecorderProcess(tmp_path / "c.mcap")
    try:
        with pytest.raises(RecordingError, match="channel 'bad' is not allowed"):
            rp.write("bad", 0.0, {})
        with pytest.raises(RecordingError, match="time stamp"):
            rp.write("/a", -1.0, {})
        rp.write("/a", 0.0, {"x": 1})
        rp.write("/a", 0.1, {"x": object()})  # pickles, but cannot be recorded as JSON
        deadline = time.monotonic() + 30.0
        while rp.error is None and time.monotonic() < deadline:  # reported by the child
            rp.write("/a", 0.2, {"x": 2})
            rp.flush()
            time.sleep(0.01)
        assert rp.error is not None and "/a: " in rp.error and "recorded as JSON" in rp.error
    finally:
        with pytest.raises(RecordingError, match="cannot be recorded as JSON"):
            rp.close()
    rp.close()  # idempotent
    with pytest.raises(RecordingError, match="closed"):
        rp.write("/a", 1.0, {"x": 3})
    assert [m for _, m in read_recording(tmp_path / "c.mcap")["/a"]][0] == {"x": 1}


def test_the_child_finishes_the_file_when_the_parent_is_killed(tmp_path) -> None:
    path = tmp_path / "d.mcap"
    script = textwrap.dedent(f"""
        import sys, time
        from host.recording.process import RecorderProcess
        rp = RecorderProcess({str(path)!r})
        for k in range(200):
            rp.write("/a", 0.01 * k, {{"k": k}})
        rp.flush()
        print(rp.pid, flush=True)
        time.sleep(60)
    """)
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                              text=True)
    child = None
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and os.path.exists(f"/proc/{child}"):
            try:  # reaped by init once it exits; a zombie counts as ended
                with open(f"/proc/{child}/stat") as f:
                    if f.read().split()[2] == "Z":
                        break
            except FileNotFoundError:
                break
            time.sleep(0.05)
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics.message_count == 200
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if child is not None:
            try:
                os.kill(child, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _big(k: int) -> dict:
    return {"k": k, "blob": np.arange(128, dtype=float) + k}  # ≈ 1.3 kB pickled


@pytest.mark.timeout(120)  # a writer that blocked on the stopped child would hang here
def test_a_stopped_recorder_never_blocks_the_writer_and_its_losses_are_counted(tmp_path) -> None:
    """SIGSTOP the child: the pipe fills, the hand-over holds up to max_pending_bytes, then
    drops and counts; every write returns at once; close names the loss and the file says it
    is incomplete."""
    path = tmp_path / "s.mcap"
    rp = RecorderProcess(path, max_pending_bytes=1 << 20, close_timeout_s=30.0)
    n = 4000  # ≈ 5 MB: more than the pipe and the 1 MiB hand-over hold
    try:
        for k in range(50):
            rp.write("/a", 0.001 * k, _big(k))
        rp.flush()
        os.kill(rp.pid, signal.SIGSTOP)
        slowest = 0.0
        for k in range(50, n):
            t0 = time.perf_counter()
            rp.write("/a", 0.001 * k, _big(k))
            slowest = max(slowest, time.perf_counter() - t0)
        rp.flush()
        fig = rp.handover()
        assert fig["dropped_total"] > 0, fig
        assert fig["pending_bytes"] <= 1 << 20, fig
        assert rp.counts["/a"] + rp.dropped["/a"] == n
    finally:
        os.kill(rp.pid, signal.SIGCONT)
        with pytest.raises(RecordingError, match=r"message\(s\) dropped in the hand-over"):
            rp.close()
    # what was taken is in the file; the loss is written into it, and it reads incomplete
    rec = read_recording(path)
    assert len(rec["/a"]) == rp.counts["/a"]
    assert rec[DROPPED_CHANNEL][0][1]["total"] == sum(rp.dropped.values())
    complete, why = is_complete(path)
    assert not complete and "dropped" in why
    print(f"slowest write while the recorder was stopped: {1e3 * slowest:.2f} ms")


@pytest.mark.timeout(120)
def test_a_killed_recorder_costs_the_writer_nothing_and_is_named(tmp_path) -> None:
    path = tmp_path / "k.mcap"
    rp = RecorderProcess(path)
    for k in range(20):
        rp.write("/a", 0.001 * k, _big(k))
    rp.flush()
    os.kill(rp.pid, signal.SIGKILL)
    deadline = time.monotonic() + 30.0
    k = 20
    while rp.handover()["recorder_gone"] is None and time.monotonic() < deadline:
        rp.write("/a", 0.001 * k, _big(k))  # never raises: the session goes on
        rp.flush()
        k += 1
    fig = rp.handover()
    assert fig["recorder_gone"] is not None and "gone" in fig["recorder_gone"], fig
    rp.write("/a", 0.001 * k, _big(k))
    assert rp.dropped["/a"] >= 1
    with pytest.raises(RecordingError, match="dropped in the hand-over.*gone"):
        rp.close()
    assert not is_complete(path)[0]
