"""What the trial runner tells its faces (the CLI, the TUI, a test), all in one place.

The runner never touches a face: it calls ``on_event(event)`` with one of the frozen dataclasses below, from
its control thread, and the face renders it (the TUI posts it on as a Textual message). Each event carries
what a live view needs without asking the runner anything back. Times ``t_s`` are the trial's own clock
(simulated time in simulation, monotonic time on the rig), seconds since the trial started; every rate is
measured with the wall clock (``time.perf_counter_ns``). Method keys never appear here: a participant may see
the screen, so a running trial is named by its blinded code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

Phase = Literal["static_insertion", "motion"]
# How the adaptation's correction of this tick came about:
#   fresh     a correction computed from a cloud newer than the last one, trusted
#   held      the registration was not trusted (speed, RMS, inliers, too few points): the chunk's last
#             trusted correction is held
#   repeated  no new result since the last tick (the adaptation process is still computing): the last one
#   off       the method runs without trajectory adaptation
#   stale     no action to command (the chunk ran out): the robot holds its target
CorrectionState = Literal["fresh", "held", "repeated", "off", "stale"]
# The recording's telemetry keeps a tick's correction state as its index here (``correction_state``).
CORRECTION_CODES: tuple[CorrectionState, ...] = ("fresh", "held", "repeated", "off", "stale")


@dataclass(frozen=True, kw_only=True)
class Limits:
    """The safety limits the supervisor checks, as a live view draws them beside the measured values."""

    max_tool_force_n: float
    max_joint_momentum_kgms: float
    stall_timeout_s: float


@dataclass(frozen=True, kw_only=True)
class LoopRates:
    """Wall-clock figures of the control loop over the last second or so (a live view's 'achieved rates')."""

    tick_hz: float | None  # control ticks per wall-clock second
    fresh_correction_hz: float | None  # fresh adaptation corrections per wall-clock second
    chunk_hz: float | None  # chunks installed per wall-clock second
    late_ticks: int  # since the trial started
    stale_commands: int  # since the trial started
    ticks: int  # since the trial started
    # real time: the protocol's [timing] rates the loop has missed so far (empty: held; None: lockstep, not judged)
    timing_problems: tuple[str, ...] | None = None


@dataclass(frozen=True, kw_only=True)
class TrialStarted:
    kind: ClassVar[str] = "trial_started"
    trial_id: int
    attempt_id: int
    method_code: str | None  # blinded code (A-G); the method key is never shown while a participant can see
    pacing: str  # lockstep | realtime
    control_rate_hz: float
    limits: Limits
    t_s: float = 0.0


@dataclass(frozen=True, kw_only=True)
class PhaseChanged:
    kind: ClassVar[str] = "phase"
    trial_id: int
    t_s: float
    phase: Phase


@dataclass(frozen=True, kw_only=True)
class Telemetry:
    """A sample of the running trial, every ``LoopSettings.telemetry_every`` ticks."""

    kind: ClassVar[str] = "telemetry"
    trial_id: int
    t_s: float
    phase: Phase
    dressing_ratio: float | None  # simulation's ground truth; None on the rig (the experimenter measures)
    tool_force_n: float
    joint_momentum_kgms: float
    limits: Limits
    stall_s: float  # how long the TCP has stayed within the stall distance (ends the trial at the limit)
    correction: CorrectionState
    correction_mm: float  # the applied correction's translation
    correction_deg: float  # and rotation
    rates: LoopRates
    tcp_m: tuple[float, float, float]


@dataclass(frozen=True, kw_only=True)
class SafetyStop:
    """The supervisor stopped the robot in this cycle (limits, stall, protective stop, device fault)."""

    kind: ClassVar[str] = "safety"
    trial_id: int
    t_s: float
    reason: str  # the termination reason code: safety_force | safety_momentum | stall | ...
    value: float | None
    limit: float | None
    message: str

    @classmethod
    def of(cls, trial_id: int, record: Any) -> SafetyStop:
        """The event of a safety record (studyapp.attempt.SafetyRecord: the verdict's fields, copied once)."""
        return cls(
            trial_id=trial_id,
            t_s=record.t_s,
            reason=record.kind,
            value=record.value,
            limit=record.limit,
            message=record.message,
        )


@dataclass(frozen=True, kw_only=True)
class TrialFinished:
    kind: ClassVar[str] = "trial_finished"
    trial_id: int
    attempt_id: int
    t_s: float
    reason: str  # one of studyapp.attempt.END_REASONS
    inserted: bool
    dressing_ratio: float | None  # simulation's ground truth at the end; None on the rig
    loop: dict[str, Any] = field(default_factory=dict)  # the attempt's loop figures (LoopStats.as_dict())


@dataclass(frozen=True, kw_only=True)
class PreflightFailed:
    """The trial could not start; nothing was written and it stays pending."""

    kind: ClassVar[str] = "preflight_failed"
    trial_id: int
    reason: str
    t_s: float = 0.0


RunnerEvent = TrialStarted | PhaseChanged | Telemetry | SafetyStop | TrialFinished | PreflightFailed
