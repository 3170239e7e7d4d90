"""The virtual participant's ratings: every end that stopped the dressing early costs a level of freedom."""

from __future__ import annotations

import pytest

from studyapp.attempt import END_REASONS
from studyapp.runner.virtual_participant import EARLY_END_REASONS, TrialMeasures, rate


def _rated(reason: str, **kw) -> dict[str, int]:
    m = dict(mean_force_motion_n=7.0, peak_force_n=15.0, termination_reason=reason, dressing_ratio=0.4)
    return rate(TrialMeasures(**{**m, **kw}))


@pytest.mark.parametrize("reason", EARLY_END_REASONS)
def test_an_early_end_costs_a_level_of_freedom(reason) -> None:
    done = _rated("dressing_complete", dressing_ratio=1.0)
    assert _rated(reason)["freedom_of_movement"] == done["freedom_of_movement"] + 1


def test_the_robots_stops_are_early_ends() -> None:
    # the controller's own protective stop (120 N / 20 kg m/s in the simulator) stops the dressing as the
    # supervisor's limits do
    assert {"safety_force", "safety_momentum", "protective_stop", "stall"} <= set(EARLY_END_REASONS)
    assert set(EARLY_END_REASONS) <= set(END_REASONS)


def test_levels_follow_the_forces_and_stay_in_range() -> None:
    assert _rated("dressing_complete", mean_force_motion_n=0.0, peak_force_n=0.0) == {
        "freedom_of_movement": 0,
        "comfort": 0,
    }
    worst = _rated("invalid_contact", mean_force_motion_n=500.0, peak_force_n=500.0, invalid_contacts=3)
    assert worst == {"freedom_of_movement": 5, "comfort": 5}
    assert _rated("dressing_complete", peak_force_n=45.0)["comfort"] == 3
    assert _rated("dressing_complete", peak_force_n=45.0, invalid_contacts=1)["comfort"] == 5
