"""What a live trial view shows, kept headless: the runner's events folded into one state (phase, progress,
force and momentum against their limits with a short history, stall timer, correction, loop rates, an event
log), a throttle that turns the runner's event stream into at most ~10 batches a second without ever blocking
the control thread, and the participant's motion cue, which depends on the condition and the clock only (so it
is the same for every method of the condition).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from studyapp.runner.events import (
    PhaseChanged,
    PreflightFailed,
    RunnerEvent,
    SafetyStop,
    Telemetry,
    TrialFinished,
    TrialStarted,
)

HISTORY = 120  # telemetry samples kept for the plots (12 s at the runner's 10 Hz telemetry)


@dataclass
class LiveState:
    trial_id: int | None = None
    attempt_id: int | None = None
    method_code: str | None = None
    pacing: str | None = None
    phase: str = "preflight"  # preflight | static_insertion | motion | ended
    t_s: float = 0.0
    t_motion_s: float | None = None
    dressing_ratio: float | None = None
    force_n: float | None = None
    momentum_kgms: float | None = None
    max_force_n: float | None = None
    max_momentum_kgms: float | None = None
    stall_s: float | None = None
    stall_timeout_s: float | None = None
    correction: str | None = None
    correction_mm: float | None = None
    correction_deg: float | None = None
    tick_hz: float | None = None
    fresh_correction_hz: float | None = None
    chunk_hz: float | None = None
    late_ticks: int | None = None
    stale_commands: int | None = None
    ticks: int | None = None
    timing_problems: tuple[str, ...] | None = (
        None  # real time: the protocol's rates missed so far (None: lockstep)
    )
    end_reason: str | None = None
    safety: str | None = None
    preflight_error: str | None = None
    loop: dict[str, Any] = field(default_factory=dict)
    force_history: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=HISTORY))
    momentum_history: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=HISTORY)
    )
    log: list[str] = field(default_factory=list)
    telemetry_samples: int = 0

    @property
    def running(self) -> bool:
        return self.phase in ("preflight", "static_insertion", "motion")

    def apply(self, e: RunnerEvent) -> None:
        """Fold one runner event (studyapp.runner.events) into the state."""
        t = float(e.t_s)
        if isinstance(e, TrialStarted):
            self.trial_id, self.attempt_id = e.trial_id, e.attempt_id
            self.method_code, self.pacing = e.method_code, e.pacing
            self.phase = "static_insertion"
            self._limits(e.limits)
            self._log(t, f"started (method {self.method_code or '?'}, attempt id {self.attempt_id})")
        elif isinstance(e, PhaseChanged):
            self.phase = e.phase
            if self.phase == "motion":
                self.t_motion_s = t
                self._log(t, "sleeve inserted: the motion phase begins (on the cue's count)")
        elif isinstance(e, Telemetry):
            self.telemetry_samples += 1
            self.t_s, self.phase, self.dressing_ratio = t, e.phase, e.dressing_ratio
            self.force_n, self.momentum_kgms = float(e.tool_force_n), float(e.joint_momentum_kgms)
            self.force_history.append(self.force_n)
            self.momentum_history.append(self.momentum_kgms)
            self._limits(e.limits)
            self.stall_s = e.stall_s
            self.correction, self.correction_mm, self.correction_deg = (
                e.correction,
                e.correction_mm,
                e.correction_deg,
            )
            r = e.rates
            self.tick_hz, self.fresh_correction_hz, self.chunk_hz = (
                r.tick_hz,
                r.fresh_correction_hz,
                r.chunk_hz,
            )
            self.late_ticks, self.stale_commands, self.ticks = r.late_ticks, r.stale_commands, r.ticks
            self.timing_problems = r.timing_problems
        elif isinstance(e, SafetyStop):
            self.safety = f"{e.reason.replace('_', ' ')}: {e.message}"
            # the panel shows the value that tripped the stop, not the last telemetry sample before it
            if e.value is not None and e.reason == "safety_force":
                self.force_n = float(e.value)
            elif e.value is not None and e.reason == "safety_momentum":
                self.momentum_kgms = float(e.value)
            elif e.reason == "stall" and self.stall_timeout_s is not None:
                self.stall_s = self.stall_timeout_s
            self._log(t, f"SAFETY STOP {self.safety}")
        elif isinstance(e, TrialFinished):
            self.t_s, self.phase, self.end_reason = t, "ended", e.reason
            if e.dressing_ratio is not None:
                self.dressing_ratio = e.dressing_ratio
            self.loop = dict(e.loop)
            self._log(t, f"ended: {self.end_reason}")
        elif isinstance(e, PreflightFailed):
            self.phase, self.preflight_error = "ended", e.reason
            self._log(t, f"preflight failed: {self.preflight_error}")

    def _limits(self, limits: Any) -> None:
        if limits is not None:
            self.max_force_n = limits.max_tool_force_n
            self.max_momentum_kgms = limits.max_joint_momentum_kgms
            self.stall_timeout_s = limits.stall_timeout_s

    def _log(self, t: float, text: str) -> None:
        self.log.append(f"{t:6.2f} s  {text}")


class Batch(list):
    """A batch of runner events, numbered in the order the throttle took it (``seq`` from 0)."""

    seq: int = 0


class InOrder:
    """Hands batches on in the order they were taken. Batches are posted from two threads (the runner's, and the
    UI's flush timer), and Textual queues a post from another thread later than one from its own, so a later
    batch can arrive first; it waits here until the ones before it have come."""

    def __init__(self) -> None:
        self._next = 0
        self._early: dict[int, Batch] = {}

    def accept(self, batch: Batch) -> list[Batch]:
        self._early[batch.seq] = batch
        ready = []
        while self._next in self._early:
            ready.append(self._early.pop(self._next))
            self._next += 1
        return ready


class EventThrottle:
    """Called on the runner's thread: passes events on in batches, telemetry at most every ``interval_s``.

    Never blocks the caller beyond a short lock: ``emit`` must itself be non-blocking (Textual's
    ``post_message`` is; ``call_from_thread`` waits for the UI and must not be used here). Telemetry between two
    emits is kept, not dropped, so plots see every sample; any other event flushes at once.
    """

    def __init__(self, emit: Callable[[list[Any]], None], interval_s: float = 0.1) -> None:
        self.emit = emit
        self.interval_s = interval_s
        self._buffer: list[Any] = []
        self._last = 0.0
        self._taken = 0
        self._lock = threading.Lock()

    def _take(self) -> Batch:
        batch = Batch(self._buffer)
        batch.seq, self._taken, self._buffer = self._taken, self._taken + 1, []
        return batch

    def __call__(self, event: Any) -> None:
        now = time.monotonic()
        with self._lock:
            self._buffer.append(event)
            if event.kind == "telemetry" and now - self._last < self.interval_s:
                return
            batch, self._last = self._take(), now
        self.emit(batch)

    def flush(self) -> None:
        with self._lock:
            batch = self._take() if self._buffer else None
        if batch is not None:
            self.emit(batch)


# ---------------------------------------------------------------------------------------------------------------
# The participant's cue: what to do now, from the condition's motion and the trial clock only.

MOTION_CUES: dict[str, tuple[str, tuple[str, str]]] = {
    # motion -> (instruction, the two halves of its beat)
    "up_and_down": ("Raise and lower your arm, keeping it straight", ("up", "down")),
    "side_to_side": ("Swing your arm from side to side", ("out", "in")),
    "back_and_forth": ("Bend and straighten your elbow", ("bend", "straighten")),
    "waving": ("Wave your forearm", ("left", "right")),
    "phone_use": ("Bring your hand to your ear as if taking a call, then back", ("to ear", "back")),
    "object_receiving": ("Reach forward as if taking an object, then back", ("reach", "back")),
}
BEAT_S = 2.0  # one there-and-back per two seconds, shown as a beat of two halves


@dataclass(frozen=True)
class Cue:
    headline: str
    detail: str
    beat: str  # "" outside the motion phase


def motion_cue(
    motion: str | None, phase: str, t_s: float, t_motion_s: float | None, delay_s: float = 0.0
) -> Cue:
    """``t_motion_s``: when the motion phase began (the hand went through); ``delay_s``: the protocol's
    [phases] motion_delay_s, counted down before the participant starts moving."""
    if phase == "preflight":
        return Cue("Get ready", "Sit still, arm relaxed at your side; the trial is about to start.", "")
    if phase == "static_insertion":
        return Cue(
            "Hold your arm still",
            "Hand open, pointing at the sleeve; the robot brings the sleeve to your hand.",
            f"still for {int(t_s)} s",  # whole seconds: the cue redraws once a second
        )
    if phase == "motion":
        text, halves = MOTION_CUES.get(motion or "", ("Move as instructed", ("now", "now")))
        since = max(0.0, t_s - (t_motion_s or 0.0)) - delay_s
        if since < 0.0:
            return Cue(
                f"Get ready: {text.lower()}",
                "Keep your arm still until the count reaches zero.",
                f"start in {math.ceil(-since)} s",  # whole seconds, like the still-arm count
            )
        n = int(since // (BEAT_S / 2))
        half = halves[n % 2]
        dots = "●○" if n % 2 == 0 else "○●"
        return Cue(
            f"Now: {text.lower()}", "Keep the rhythm of the beat; stop if anything hurts.", f"{dots} {half}"
        )
    return Cue("Relax", "The trial has ended; you may lower your arm.", "")


# ---------------------------------------------------------------------------------------------------------------
# The trial session a face runs trials through.


def open_trial_session(
    study: Any,
    *,
    operator: str,
    on_event: Callable[[Any], None],
    backend_name: str = "sim",
    tier: str = "fast",
    realtime: bool = True,
) -> Any:
    """The runner's TrialSession on the study, real-time paced (what the app runs its trials through)."""
    from studyapp.runner.executor import LoopSettings
    from studyapp.runner.session import TrialSession

    settings = LoopSettings(pacing="realtime" if realtime else "lockstep")
    return TrialSession(
        study, backend_name=backend_name, tier=tier, settings=settings, on_event=on_event, operator=operator
    )


def session_preflight(session: Any, trial_id: int) -> None:
    """Connect the backend and load the trial's checkpoint now (raises PreflightError with the reason)."""
    for owner in (session, getattr(session, "runner", None)):
        check = getattr(owner, "preflight", None)
        if check is not None:
            check(trial_id)
            return
