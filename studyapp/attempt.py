"""What an attempt is, as the runner ends it and the store keeps it: the end reasons, a safety event's record,
the simulator's outcome and the attempt's end. A leaf: it imports nothing of the app, so the store (which
commits an end) and the runner (which produces one) both stand on it without knowing each other."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

END_REASONS = (
    "dressing_complete",
    "invalid_contact",
    "stall",
    "safety_force",
    "safety_momentum",
    "protective_stop",
    "operator_stop",
    "step_cap",
    "device_fault",
    "simulator_fault",
    "garment_dislodged",  # simulation: the sleeve came off the arm after insertion (hand back out, slid off)
)


# Why the operator stopped the robot (asked after every operator stop), and what the stop means for the trial.
STOP_REASONS: dict[str, str] = {
    "participant_asked": "the participant asked to stop",
    "safety_concern": "a safety concern",
    "technical_problem": "a technical problem",
    "mistake": "pressed by mistake",
}
STOP_DECISIONS: dict[str, str] = {
    "counts": "the stopped attempt counts as the trial's result",
    "rerun": "the trial runs again (a new attempt; the stopped one is kept)",
}


@dataclass(frozen=True, kw_only=True)
class SafetyRecord:
    """A safety event of an attempt, as the supervisor reported it: the one copy of a verdict's fields that the
    recording's event, the runner's SafetyStop and the store's row are all made from."""

    t_s: float
    kind: str
    value: float | None
    limit: float | None
    message: str

    @classmethod
    def of(cls, verdict: Any) -> SafetyRecord:
        """The record of a supervisor's verdict (studyapp.runner.safety.SafetyVerdict, or anything with its
        fields)."""
        return cls(
            t_s=float(verdict.t_s),
            kind=str(verdict.kind),
            value=verdict.value,
            limit=verdict.limit,
            message=str(verdict.message),
        )

    def event_data(self) -> dict[str, Any]:
        """The recording's ``safety`` event besides its time (the event's own ``kind`` is "safety")."""
        return {"safety_kind": self.kind, "value": self.value, "limit": self.limit, "message": self.message}


@dataclass(frozen=True, kw_only=True)
class SimulatedOutcome:
    """The simulator's measurement of a trial and the virtual participant's ratings (flagged simulated)."""

    covered_arm_length_cm: float
    insertion_success: bool
    ratings: dict[str, int]


@dataclass(frozen=True, kw_only=True)
class AttemptEnd:
    """Everything the runner knows when an attempt ends."""

    termination_reason: str
    recording_path: str | None = None
    recording_sha256: str | None = None
    checkpoint: tuple[str, str, str] | None = None  # (method whose weights, path, sha256) that ran
    safety_events: tuple[SafetyRecord, ...] = ()
    outcome: SimulatedOutcome | None = None  # None: it waits for the experimenter's measurement
    # real time only: the protocol's [timing] rates the loop missed ((): held them; None: not judged, lockstep)
    timing_problems: tuple[str, ...] | None = None
    timing_figures: dict[str, Any] | None = None  # what they were judged on
