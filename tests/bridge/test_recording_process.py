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
from host.recording.recorder import Recorder, RecordingError, read_metadata, read_recording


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
        with pytest.raises(RecordingError, match="/a: .*cannot be recorded as JSON"):
            while time.monotonic() < deadline:  # raised by a later call once reported
                rp.write("/a", 0.2, {"x": 2})
                time.sleep(0.01)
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
        print(rp._proc.pid, flush=True)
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
