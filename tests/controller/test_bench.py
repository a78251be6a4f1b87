"""`thimble-host bench control` prints one JSON object whose figures are what its docstring
says they are (no bound on the times: a benchmark measures)."""

import json
import subprocess
import sys

import pytest


def test_bench_control_json():
    out = subprocess.run(
        [sys.executable, "-m", "host.cli.main", "bench", "control", "--robots", "2,9",
         "--steps", "20", "--ticks", "20", "--json"],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    res = json.loads(out.stdout)  # the whole of stdout is one JSON object
    assert res["robots"] == [2, 9]
    for key in ("control_step_us_median", "control_step_full_us_median",
                "reference_step_us_median", "tick_us_median", "realtime_factor",
                "ratio_to_first"):
        assert len(res[key]) == 2, key
    steps, full = res["control_step_us_median"], res["control_step_full_us_median"]
    assert all(t > 0 for t in steps + full + res["reference_step_us_median"])
    # the ratio is each N's step over the first N's, from the figures printed beside it
    assert res["ratio_to_first"] == pytest.approx([1.0, steps[1] / steps[0]], rel=0.01)
    # the MuJoCo team has 2..8 arms: N = 2 is ticked, with its real-time factor = 1 ms / tick;
    # N = 9 has no tick and says why
    tick, rtf = res["tick_us_median"], res["realtime_factor"]
    assert tick[0] > 0 and rtf[0] == pytest.approx(1000.0 / tick[0], rel=0.01)
    assert tick[1] is None and rtf[1] is None
    assert any(n.startswith("N=9") for n in res["notes"]), res["notes"]


def test_bench_rejects_bad_robots():
    out = subprocess.run(
        [sys.executable, "-m", "host.cli.main", "bench", "control", "--robots", "1"],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 2 and "--robots" in out.stderr
