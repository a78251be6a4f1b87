"""Rules of the whole test suite (`tests/` and `hil_tests/`), in one place.

- **Real-time tests run alone.** The tests listed in ``REALTIME`` hold timing bounds that are
  requirements (SAFE within 100 ms, back within 2 s, a watchdog fed every 0.2 s, memory per
  second over a soak, no State lost while the host keeps up with real time). They get the
  ``realtime`` marker here, and `make test` runs them in a phase of their own, one at a time
  with nothing else of the suite beside them, after the parallel phase (``-m "not
  realtime"`` on 2 xdist workers). Every test that starts the 1 kHz host with its MuJoCo
  team is in this set too: on 2 cores it needs one of them for itself.
- **Under CI nothing skips for a missing tool or privilege.** With ``CI=true`` in the
  environment a skipped test fails the run and names what was missing, except the tests that
  need a real Pi (``MAY_SKIP``, by name, for the reasons given there). Outside CI a skip still
  prints its reason (``-ra``).
"""

from __future__ import annotations

import os
from collections.abc import Generator

import pytest

#: node-id prefixes of the real-time tests (a file, or a file::test), and why each is one
REALTIME: dict[str, str] = {
    "hil_tests/test_teleop_hil.py": "the 1 kHz host; SIGKILL → SAFE ≤ 100 ms; back ≤ 2 s",
    "hil_tests/test_network_faults.py::test_router": "the 1 kHz host; back ≤ 5 s",
    "hil_tests/test_network_faults.py::test_fault_link_no_drop":
        "the 1 kHz host; SAFE ≤ 100 ms in the blackout, ACTIVE within one resync period",
    "hil_tests/test_soak.py": "the 1 kHz host; memory per second, no State lost in real time",
    "hil_tests/test_session_e2e.py": "the 1 kHz session with its thimbles",
    "hil_tests/test_haptic_rendering.py": "the 1 kHz session with its thimbles",
    "hil_tests/test_device_service.py::test_safe_within_100ms":
        "SAFE ≤ 100 ms on the device clock",
    "hil_tests/test_device_service.py::test_state_at_configured_rate": "the State rate",
    "hil_tests/test_multi_thimble.py::test_one_process_serves":
        "the State period, and ACTIVE all along (a 50 ms watchdog)",
    "hil_tests/test_one_frame_attacks.py": "every State ACTIVE all along (a 50 ms watchdog)",
    "tests/firmware/test_sdnotify.py::test_pi_thimble_run_notifies_systemd":
        "a watchdog ping every 0.2 s",
}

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


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "realtime: holds a real-time bound; `make test` runs it alone (conftest.py)")


def _matches(nodeid: str, prefix: str) -> bool:
    return nodeid == prefix or nodeid.startswith(prefix + "::") or (
        "::" in prefix and nodeid.startswith(prefix))


@pytest.hookimpl(tryfirst=True)  # before ``-m`` selects by marker
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if any(_matches(item.nodeid, p) for p in REALTIME):
            item.add_marker(pytest.mark.realtime)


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
