"""`thimble-host bench control` prints one JSON object with the issue's keys."""

import json
import subprocess
import sys


def test_bench_control_json():
    out = subprocess.run(
        [sys.executable, "-m", "host.cli.main", "bench", "control", "--robots", "2,3",
         "--steps", "20", "--ticks", "0", "--json"],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    res = json.loads(out.stdout)
    assert res["robots"] == [2, 3]
    for key in ("control_step_us_median", "tick_us_median", "realtime_factor"):
        assert len(res[key]) == 2
    assert all(t > 0 for t in res["control_step_us_median"])
    assert res["tick_us_median"] == [None, None] and res["notes"]


def test_bench_rejects_bad_robots():
    out = subprocess.run(
        [sys.executable, "-m", "host.cli.main", "bench", "control", "--robots", "1"],
        capture_output=True, text=True, timeout=120,
    )
    assert out.returncode == 2 and "--robots" in out.stderr
