"""Rules of the whole test suite (`tests/` and `hil_tests/`), in one place.

- **Real-time tests are never starved.** The tests listed here hold timing bounds that are
  requirements (SAFE within 100 ms, back within 2 s or 5 s, a watchdog fed every 0.2 s,
  memory per second over a soak, no State lost while the host keeps up with real time). They
  get the ``realtime`` marker and form one xdist group (``realtime``), so they run one at a
  time on one worker: those that start the 1 kHz host with its MuJoCo team
  (``REALTIME_HOST``, about one core each) and the light ones (``REALTIME_DEVICE``: device
  services at 100 Hz and the test's own host link) alike, since beside a host session the
  light ones and the flood test missed their bounds now and then on this 2-core machine.
- **The rest runs beside them only on the CPU they leave.** Under `make test`
  (``THIMBLE_TEST_REST_IDLE=1``, 3 workers) the real-time group is handed out first, and a
  worker runs every other test under the Linux ``SCHED_IDLE`` policy, which every process
  that test starts inherits: whenever a real-time test's process (the host, a device
  service, the test itself) wants a CPU it preempts them at once, and the rest of the suite
  fills the CPU the real-time tests leave idle (about one core of this 2-core machine beside a
  host session) instead of waiting for a phase of its own. Without the variable every test
  runs at the normal policy.
- **The browser goes first, apart.** The scheduler cannot keep everything off the real-time
  tests' CPU: beside the live view's headless browser at SCHED_IDLE a paced session's stages
  cost 3.5× (measured: a 1 kHz tick's team stage 220 → 767 µs, real-time factor 1.00 →
  0.42), while beside the deploy over SSH, the venv builds, mypy, the security and export
  tests at SCHED_IDLE they stayed within the day's noise (real-time factor 0.99-1.00). The
  tests in ``HEAVY`` (the live view, and long tests that fill the other workers meanwhile)
  get the ``heavy`` marker; `make test` runs them first (``-m heavy``), then the real-time
  group with the rest beside it.
- **Shared set-up stays shared.** The modules in ``WHOLE_MODULES`` run whole on one worker.
  The longest tests (``LONG_FIRST``) are handed out first after the real-time group.
- **Under CI nothing skips for a missing tool or privilege.** With ``CI=true`` in the
  environment a skipped test fails the run and names what was missing, except the tests that
  need a real Pi (``MAY_SKIP``, by name, for the reasons given there). Outside CI a skip still
  prints its reason (``-ra``).
"""

from __future__ import annotations

import os
from collections.abc import Generator

import pytest

#: node-id prefixes (a file, or a file::test) of the real-time tests that run the 1 kHz host
#: and its MuJoCo team, and the bounds they hold: one at a time
REALTIME_HOST: dict[str, str] = {
    "hil_tests/test_teleop_hil.py": "SIGKILL → SAFE ≤ 100 ms; feedback back ≤ 2 s",
    "hil_tests/test_network_faults.py::test_router": "data flows again ≤ 5 s",
    "hil_tests/test_network_faults.py::test_fault_link_no_drop":
        "SAFE ≤ 100 ms in the blackout, only there; ACTIVE ≤ 150 ms after it",
    "hil_tests/test_soak.py": "memory per second, no State lost while the host keeps up",
    "tests/bridge/test_recording_foxglove.py": "the haptic path's latency per stage",
    "hil_tests/test_session_e2e.py": "the session's faults and its timing",
    "hil_tests/test_session_faults.py":
        "thimbles ACTIVE throughout a recorder stall; SAFE ≤ 150 ms after a hung loop",
    "hil_tests/test_haptic_rendering.py": "rendering while the host keeps real time",
    # not a host session, but a 5,000 frames/s flood needs this machine's spare core: with
    # another job beside it the neighbour's State rate fell to 88-93 Hz (bound 98 Hz)
    "hil_tests/test_multi_thimble.py::test_a_flood_on_one_thimble_leaves_the_other_alone":
        "the neighbour's State rate within 2 % under a flood",
}
#: the light real-time tests (device services at 100 Hz, the test's host link)
REALTIME_DEVICE: dict[str, str] = {
    "hil_tests/test_device_service.py::test_safe_within_100ms":
        "SAFE ≤ 100 ms on the device clock",
    "hil_tests/test_device_service.py::test_state_at_configured_rate": "the State rate",
    "hil_tests/test_device_service.py::test_bad_commands_rejected":
        "a duplicate and a stale command sent while good ones flow (DROP: none may be lost)",
    "hil_tests/test_multi_thimble.py::test_one_process_serves":
        "the State period, and ACTIVE all along (a 50 ms watchdog)",
    "hil_tests/test_one_frame_attacks.py": "every State ACTIVE all along (a 50 ms watchdog)",
    "tests/firmware/test_sdnotify.py::test_pi_thimble_run_notifies_systemd":
        "a watchdog ping every 0.2 s",
    # a starved bridge loses a pty's frames (7 of 65 seen under SCHED_IDLE): the count of
    # a 100 Hz stream's gaps is only exact with the CPU it needs
    "tests/bridge/test_bridge_serial.py::test_serial_thimble_appears_like_a_native_one":
        "the loss count of a 100 Hz stream through the bridge",
    "tests/bridge/test_bridge_can.py::test_can_thimble_appears_like_a_native_one":
        "the loss count of a 100 Hz stream through the bridge",
}

#: modules whose tests share an expensive module-scoped fixture (a venv, a recorded session,
#: an sshd, a fork server, keys) or a machine-wide resource (the deploy's staging folders in
#: /tmp): each runs whole on one xdist worker (``--dist loadgroup``), its fixture made once
WHOLE_MODULES = (
    "tests/firmware/test_wheel.py",
    "tests/cli/test_cli_errors.py",
    "tests/test_architecture.py",
    "hil_tests/test_deploy_ssh.py",
    "hil_tests/test_security.py",
)

#: part 1 of `make test` (module doc), by node-id prefix: the live view's browser, which no
#: real-time test may run beside, and long tests that fill the other workers meanwhile (each
#: measured harmless beside a paced session at SCHED_IDLE, as are all other tests)
HEAVY = (
    "tests/test_live_view.py",  # headless Chromium, Tesseract and a session: the reason
    "tests/firmware/test_wheel.py",  # a clean venv built by pip
    "tests/firmware/test_builder.py",
    "tests/test_types.py",  # mypy over the three packages
)

#: the longest tests (20-50 s each, measured), by node-id prefix: handed out first among the
#: others of their part, so that no worker starts one when the rest is nearly done
LONG_FIRST = (
    "tests/test_live_view.py",
    "hil_tests/test_deploy_ssh.py",
)

#: the only tests that may skip under CI=true: they need a real Pi (THIMBLE_HIL=pi, or the
#: buses of one), by node-id prefix, with the reason their skip gives
MAY_SKIP: dict[str, str] = {
    "hil_tests/test_network_faults.py::test_router_killed_and_restarted":
        "THIMBLE_HIL=pi",  # the Pi's own config would have to connect to the test's router
    "hil_tests/test_teleop_hil.py::test_device_killed_host_keeps_grasp":
        "THIMBLE_HIL=pi",  # the index thimble is not emulated
    "tests/firmware/test_buses.py::test_spidev_without_a_device_node": "this machine has SPI",
    "tests/firmware/test_buses.py::test_smbus2_without_a_device_node": "this machine has I2C",
    "tests/firmware/test_buses.py::test_lgpio_without_a_device_node": "this machine has GPIO",
}

CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")
#: `make test` sets it: every test but the real-time ones runs under SCHED_IDLE (module doc)
REST_IDLE = os.environ.get("THIMBLE_TEST_REST_IDLE", "").strip() == "1"


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "realtime: holds a real-time bound; `make test` runs it alone (conftest.py)")
    config.addinivalue_line(
        "markers", "soak: a long run of the whole system; `make soak` runs it, `make test` not")
    config.addinivalue_line(
        "markers", "heavy: loads the whole machine; `make test` runs it first (conftest.py)")


def _matches(nodeid: str, prefix: str) -> bool:
    return nodeid == prefix or nodeid.startswith(prefix + "::") or (
        "::" in prefix and nodeid.startswith(prefix))


@pytest.hookimpl(tryfirst=True)  # before ``-m`` selects by marker
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if any(_matches(item.nodeid, p) for p in (*REALTIME_HOST, *REALTIME_DEVICE)):
            item.add_marker(pytest.mark.realtime)
        if any(_matches(item.nodeid, p) for p in HEAVY):
            item.add_marker(pytest.mark.heavy)
        # (the first xdist_group mark an item gets is the one xdist reads)
        if item.get_closest_marker("realtime") is not None:
            item.add_marker(pytest.mark.xdist_group(name="realtime"))
        module = item.nodeid.split("::")[0]
        if module in WHOLE_MODULES:
            item.add_marker(pytest.mark.xdist_group(name=module))
    items.sort(key=_order)


def _order(item: pytest.Item) -> int:
    """The real-time group first, then ``LONG_FIRST``, then the rest (a stable sort: each
    part in the collection's order, the same on every worker; `make test` passes
    ``--no-loadscope-reorder`` so that xdist keeps it)."""
    if item.get_closest_marker("realtime") is not None:
        return 0
    return 1 + next((i for i, p in enumerate(LONG_FIRST) if _matches(item.nodeid, p)),
                    len(LONG_FIRST))


_idle = {"now": False, "warned": False}


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    """Under ``REST_IDLE``: a real-time test at the normal policy, any other at SCHED_IDLE
    (this thread, and what it starts from now on)."""
    if not REST_IDLE or not hasattr(os, "sched_setscheduler"):
        return
    realtime = item.get_closest_marker("realtime") is not None
    if realtime == (not _idle["now"]):
        return
    policy = os.SCHED_OTHER if realtime else os.SCHED_IDLE
    try:
        os.sched_setscheduler(0, policy, os.sched_param(0))
    except OSError as exc:  # leaving SCHED_IDLE needs root (or RLIMIT_NICE): said once
        if not _idle["warned"]:
            _idle["warned"] = True
            item.warn(pytest.PytestWarning(
                f"scheduling policy unchanged ({exc}): a real-time test may run under "
                "SCHED_IDLE after other tests on this worker (returning to the normal policy "
                "needs root), or the rest beside the real-time tests at the normal policy"))
        return
    _idle["now"] = not realtime


def skip_allowed(nodeid: str, reason: str) -> bool:
    """Whether a skip with ``reason`` is one of the real-Pi skips of ``MAY_SKIP``."""
    return any(_matches(nodeid, p) and why in reason for p, why in MAY_SKIP.items())


def _skip_reason(rep: pytest.TestReport | pytest.CollectReport) -> str:
    lr = rep.longrepr
    if isinstance(lr, tuple) and len(lr) == 3:
        return str(lr[2])
    return str(lr)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]
                              ) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    rep = yield
    if CI and rep.skipped and not hasattr(rep, "wasxfail"):
        reason = _skip_reason(rep)
        if not skip_allowed(item.nodeid, reason):
            rep.outcome = "failed"
            rep.longrepr = (f"skipped under CI=true: {reason}\n(a test may skip under CI only "
                            "when it needs a real Pi, conftest.py MAY_SKIP; `make test` as root "
                            "installs every tool the suite needs)")
    return rep


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector: pytest.Collector
                               ) -> Generator[None, pytest.CollectReport, pytest.CollectReport]:
    rep = yield
    if CI and rep.skipped:
        reason = _skip_reason(rep)
        rep.outcome = "failed"
        rep.longrepr = f"{collector.nodeid} skipped whole under CI=true: {reason}"
    return rep
