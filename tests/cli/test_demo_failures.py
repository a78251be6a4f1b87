"""`thimble-host demo`'s failures: printed loudly, and the exit code with ``--check``."""

from __future__ import annotations

import pytest

from host.cli.demo import _exit_code


def test_each_failure_is_printed_and_check_makes_it_exit_1(capsys) -> None:
    m = {"failures": ["real time lost: real-time factor 0.8", "goal x missed"]}
    assert _exit_code(m, check=False, lost=None) == 0
    err = capsys.readouterr().err
    assert "FAILED: demo: real time lost" in err and "FAILED: demo: goal x missed" in err
    assert _exit_code(m, check=True, lost=None) == 1


@pytest.mark.parametrize("check", [False, True])
def test_a_clean_run_says_ok_and_exits_0(capsys, check: bool) -> None:
    assert _exit_code({"failures": []}, check=check, lost=None) == 0
    assert "demo: ok" in capsys.readouterr().err


@pytest.mark.parametrize("check", [False, True])
def test_lost_data_is_said_once_and_exits_1_always(capsys, check: bool) -> None:
    lost = "the recording is incomplete: 3 messages dropped"
    assert _exit_code({"failures": [lost]}, check=check, lost=lost) == 1
    assert capsys.readouterr().err.count(lost) == 1
