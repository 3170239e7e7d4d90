"""The virtual participant of simulated dry-runs: two 6-level ratings derived from what the simulator measured.

A documented, deterministic model — not a person — so the analysis can run end to end. Its ratings are always
stored flagged ``simulated`` and never enter the human statistics.

Freedom of movement falls with how much the robot restricted the arm: the mean tool force while the arm was
moving (a pulling sleeve resists the motion) and any trial end that stopped the dressing early. Comfort falls
with the peak force and with invalid contact. Each cut-point list maps a measurement onto levels 0 (best) .. 5.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

FREEDOM_MEAN_FORCE_CUTS_N = (5.0, 10.0, 20.0, 35.0, 55.0)
COMFORT_PEAK_FORCE_CUTS_N = (10.0, 20.0, 40.0, 70.0, 100.0)
# the robot stopped the dressing early: the supervisor's limits, the controller's own protective stop, a stall, a contact
EARLY_END_REASONS = ("stall", "safety_force", "safety_momentum", "protective_stop", "invalid_contact")


@dataclass(frozen=True, kw_only=True)
class TrialMeasures:
    mean_force_motion_n: float  # mean tool-force magnitude during the motion phase (0 if there was none)
    peak_force_n: float
    termination_reason: str
    dressing_ratio: float
    invalid_contacts: int = 0  # onsets of invalid contact (a protocol may let the trial go on after one)


def rate(m: TrialMeasures) -> dict[str, int]:
    """Levels 0 (best) .. 5 for freedom_of_movement and comfort."""
    freedom = bisect.bisect_right(FREEDOM_MEAN_FORCE_CUTS_N, m.mean_force_motion_n)
    comfort = bisect.bisect_right(COMFORT_PEAK_FORCE_CUTS_N, m.peak_force_n)
    if m.termination_reason in EARLY_END_REASONS:
        freedom += 1
    if m.termination_reason == "invalid_contact" or m.invalid_contacts > 0:
        comfort += 2
    return {"freedom_of_movement": min(freedom, 5), "comfort": min(comfort, 5)}
