"""`thimble-host run --phases`: the scripted plan's phase durations from the command line."""

from __future__ import annotations

import pytest
from pi_thimble.errors import ConfigError

from host.cli.run import parse_phases
from host.operators.scripted import PhaseDurations


def test_named_phases_replace_the_defaults_and_the_rest_stay() -> None:
    got = parse_phases("approach=0.5, carry=2")
    assert got == PhaseDurations(approach=0.5, carry=2.0)
    assert got.close == PhaseDurations().close and got.open == PhaseDurations().open
    assert sum(parse_phases("approach=0.5,close=2.5,lift=1.5,carry=2,place=1.5,open=0.5")
               .as_tuple()) == pytest.approx(8.5)


@pytest.mark.parametrize("text", ["", "carry", "carry=", "carry=-1", "carry=inf", "carry=61",
                                  "Carry=1", "carry=1,carry=2", "carry=1;lift=2"])
def test_a_bad_plan_names_the_flag_and_what_is_allowed(text: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_phases(text)
    assert "--phases" in str(err.value) and "approach, close, lift" in str(err.value)
