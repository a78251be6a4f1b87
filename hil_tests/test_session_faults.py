"""The session's own faults, in real processes, judged by what the devices say.

- The recorder process stopped (SIGSTOP) and then killed mid-grasp, under `thimble-host run`:
  the loop never waits for it (the thimbles stay ACTIVE throughout, by their own States seen
  by an independent observer), the frames it could not take are dropped and counted, the
  summary says so and the command exits 1.
- The session loop hung while its process lives (the operator source blocks the loop for
  0.5 s): the keep-alive stops within its 50 ms, so each thimble goes SAFE within 150 ms of the
  loop's last command (the devices' recorded States, their clock, against the recorded
  commands' send times; one machine: both CLOCK_MONOTONIC), and the summary's time in SAFE
  agrees with the recorded States within 20 ms.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import psutil
import pytest
from pi_thimble.protocol import Mode

from host.experiments.iv import PickPlaceConfig, PickPlaceHooks, run_pick_and_place
from host.operators.base import OperatorSample, OperatorSource, SteppedSource
from host.operators.scripted import PhaseDurations
from host.recording.recorder import read_recording

pytestmark = [pytest.mark.timeout(240), pytest.mark.realtime]

#: the SAFE deadline after the loop's last command [s]: keep-alive 50 ms + watchdog 50 ms +
#: one device period 10 ms = 110 ms, and 40 ms for the scheduling of a busy 2-core machine
SAFE_AFTER_HANG_S = 0.150
PRESSING_M = 1e-3  # applied d above this: the thimble renders the grasp [m]


def _recorder_of(host_pid: int, timeout: float = 30.0) -> psutil.Process:
    """The recorder process the host started (``python -m host.recording.process``)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for p in psutil.Process(host_pid).children(recursive=True):
            try:
                if "host.recording.process" in " ".join(p.cmdline()):
                    return p
            except psutil.NoSuchProcess:
                continue
        time.sleep(0.05)
    raise AssertionError(f"no recorder process under the host (pid {host_pid})")


def test_a_stopped_then_killed_recorder_costs_control_nothing_and_fails_the_run(
        team_factory, host_run_factory, observer_factory) -> None:
    team = team_factory()
    obs = observer_factory([t.endpoint for t in team])
    run = host_run_factory(team, duration=8.0)
    recorder = _recorder_of(run.proc.pid)
    for th in team:  # mid-grasp: every thimble presses
        obs.wait_for(th.device_id, lambda s: s.mode == Mode.ACTIVE and s.d > PRESSING_M,
                     timeout=60.0)
    t_stop = time.monotonic()
    os.kill(recorder.pid, signal.SIGSTOP)
    time.sleep(1.5)
    os.kill(recorder.pid, signal.SIGKILL)
    t_kill = time.monotonic()
    time.sleep(1.5)  # the session goes on without its recorder
    t_end = time.monotonic()
    rc = run.proc.wait(120.0)
    out = run.out_path.read_text(errors="replace")
    log = run.log()
    summary = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
    rec = summary["recording"]
    assert rc == 1, f"exit {rc}, expected 1 (data lost):\n{log[-2000:]}"
    assert "FAILED: the recording is incomplete" in log, log[-2000:]
    assert rec["dropped_total"] > 0 and rec["complete"] is False, rec
    # the devices' own States: ACTIVE from the stop through the kill and after it
    for th in team:
        seen = [s for t_rx, s in obs.of(th.device_id, since=t_stop) if t_rx <= t_end]
        modes = {s.mode for s in seen}
        assert seen and modes == {Mode.ACTIVE}, (
            f"{th.name}: modes {modes} while the recorder was stopped/killed "
            f"(stop {t_stop:.3f}, kill {t_kill:.3f}); loop figures: "
            f"{summary.get('loop_busy')}, longest stall {summary.get('longest_stall_s')} s")
        assert summary["thimbles"][th.name]["safe_s"] == 0.0, summary["thimbles"][th.name]


class HangOnce(OperatorSource):
    """Blocks the session loop for ``hang_s`` the first time it is stepped at ``at`` or later
    (the session's process and its other threads go on)."""

    def __init__(self, inner: OperatorSource, at: float, hang_s: float) -> None:
        super().__init__()
        self.inner, self.at, self.hang_s = inner, at, hang_s
        self.hung_at: float | None = None  # monotonic time the hang began

    def describe(self) -> str:
        return f"{self.inner.describe()}, the loop hung {self.hang_s:g} s at t = {self.at:g} s"

    def _start(self) -> None:
        self.inner.start()

    def _close(self) -> None:
        self.inner.close()

    def step(self, t: float) -> OperatorSample | None:
        if self.hung_at is None and t >= self.at:
            self.hung_at = time.monotonic()
            time.sleep(self.hang_s)
        assert isinstance(self.inner, SteppedSource)
        return self.inner.step(t)

    def latest(self) -> OperatorSample | None:
        return self.inner.latest()

    def __getattr__(self, name: str) -> Any:  # phase, done, feedback, ...
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


def _safe_time(states: list[dict[str, Any]]) -> float:
    """Time in SAFE or FAULT after the first ACTIVE State, by the device's clock, leaving out a
    last spell that never came back to ACTIVE (the session's end): each interval counted in
    the mode of the State that opens it."""
    order = sorted(states, key=lambda m: m["t_device"])
    first = next((i for i, m in enumerate(order) if m["mode"] == "ACTIVE"), None)
    last_active = max((i for i, m in enumerate(order) if m["mode"] == "ACTIVE"), default=None)
    if first is None or last_active is None:
        return 0.0
    total = 0.0
    for a, b in zip(order[first:last_active], order[first + 1:last_active + 1], strict=True):
        if a["mode"] in ("SAFE", "FAULT"):
            total += b["t_device"] - a["t_device"]
    return total


def test_a_hung_loop_lets_the_thimbles_go_safe_within_150ms_and_the_summary_counts_it(
        tmp_path: Path) -> None:
    hang: dict[str, HangOnce] = {}

    def wrap(op: OperatorSource) -> OperatorSource:
        hang["op"] = HangOnce(op, at=3.5, hang_s=0.5)  # mid-grasp: squeezing, about to lift
        return hang["op"]

    res = run_pick_and_place(PickPlaceConfig(
        2, tmp_path, seed=2, stem="hang", services_dir=tmp_path / "devices", figures=False,
        operator_params={"durations": PhaseDurations(approach=0.3, close=2.5, lift=1.2,
                                                     carry=1.5, place=0.8, open=0.8)},
        session_overrides={"duration_s": 6.0}), PickPlaceHooks(operator_wrapper=wrap))
    t_hang = hang["op"].hung_at
    assert t_hang is not None, "the loop never hung"
    rec = read_recording(res.recording)
    figures = {}
    for name in ("thumb", "index"):
        cmds = [m["t_host"] for _, m in rec[f"/thimble/{name}/command"]]
        last = max(t for t in cmds if t <= t_hang + 0.001)  # the loop's last before the hang
        states = [m for _, m in rec[f"/thimble/{name}/device"]]
        safe = [m["t_device"] for m in states
                if m["mode"] == "SAFE" and last < m["t_device"] < t_hang + 0.5]
        assert safe, f"{name}: no SAFE State during the 0.5 s hang"
        went_safe = min(safe) - last
        own = _safe_time(states)
        said = res.summary["thimbles"][name]["safe_s"]
        figures[name] = {"safe_after_last_command_s": round(went_safe, 4),
                         "safe_s_from_states": round(own, 4), "safe_s_summary": said}
        assert went_safe <= SAFE_AFTER_HANG_S, figures
        assert abs(said - own) <= 0.020, figures
    assert res.summary["device_safe_s"] >= 0.2, (res.summary["device_safe_s"], figures)
    print("hung loop:", figures)
