"""The attempt life-cycle: opened with its lock (never visible running without one), concluded in one
transaction, interrupted when its runner is lost, and recovered when a runner died."""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from studyapp.attempt import STOP_DECISIONS, STOP_REASONS, AttemptEnd
from studyapp.errors import FieldError, StateError
from studyapp.store.models import Attempt, Condition, ParticipantSlot, PolicyCheckpoint, SafetyEvent, Trial
from studyapp.study.folders import check_protocol_file, rig_of
from studyapp.study.handle import StudyHandle, default_actor
from studyapp.study.locks import attempt_alive, forget_attempt_lock, hold_attempt_lock
from studyapp.study.notes import write_note
from studyapp.study.outcomes import accept_outcome, set_outcome
from studyapp.study.rows import attempt_row, trial_row


def start_attempt(
    study: StudyHandle,
    trial_id: int,
    *,
    backend: str,
    tier: str | None = None,
    simulated: bool = False,
    rerun: bool = False,
    actor: str | None = None,
) -> int:
    """Open a new attempt of a trial; returns the attempt id. No lock is taken: a caller that runs the attempt
    should use :func:`open_attempt`, which takes the attempt's lock before the attempt is committed as running.

    A completed trial (or one still waiting for its outcome) is only run again with ``rerun=True``; every
    earlier attempt is kept, and one left waiting for an outcome is marked aborted. Safe against concurrent
    writers: two processes never open attempts of one trial at once (the second gets StateError "running
    right now", or the trial's new status).
    """
    attempt_id, _ = _open_attempt(
        study, trial_id, backend=backend, tier=tier, simulated=simulated, rerun=rerun, actor=actor, lock=False
    )
    return attempt_id


def open_attempt(
    study: StudyHandle,
    trial_id: int,
    *,
    backend: str,
    tier: str | None = None,
    simulated: bool = False,
    rerun: bool = False,
    actor: str | None = None,
) -> tuple[int, Any]:
    """Open a new attempt of a trial holding its lock: returns ``(attempt_id, lock)``. Close the lock once the
    attempt is concluded (or interrupted); a runner that dies drops it, and recovery then finds the attempt dead.

    The lock is taken before the attempt commits as running, so no recovery or ``status`` ever sees this live
    attempt without its lock (as it could between :func:`start_attempt` and :func:`hold_attempt_lock`).
    Refusals as for :func:`start_attempt`.
    """
    attempt_id, lock = _open_attempt(
        study, trial_id, backend=backend, tier=tier, simulated=simulated, rerun=rerun, actor=actor, lock=True
    )
    return attempt_id, lock


def _open_attempt(
    study: StudyHandle,
    trial_id: int,
    *,
    backend: str,
    tier: str | None,
    simulated: bool,
    rerun: bool,
    actor: str | None,
    lock: bool,
) -> tuple[int, Any]:
    check_protocol_file(study)  # the one gate every trial passes: never run against an edited protocol
    held = None
    try:
        with study.session(actor=actor, reason="attempt started") as s:
            # The trial's row is locked before its status is read: a second writer waits here, then sees
            # "running" (or what the first made of it), so two never open attempts of one trial at once.
            t = trial_row(s, study, trial_id, for_update=True)
            participant = t.condition.slot.participant
            if participant is None:
                raise StateError(
                    f"trial {trial_id} belongs to slot {t.condition.slot.slot}, which nobody is enrolled in"
                )
            if participant.withdrawn_at is not None:
                raise StateError(f"{participant.pseudonym} is withdrawn; no new attempts")
            if t.status == "running":
                raise StateError(f"trial {trial_id} is running right now")
            if t.status == "stopped":
                raise StateError(
                    f"trial {trial_id} was stopped by the operator and waits for their word: why, and whether it "
                    "counts or runs again (the app asks; or `studyapp outcome stop`)"
                )
            if t.status in ("completed", "awaiting_outcome"):
                if not rerun:
                    # No command reruns a finished trial (its attempts are all kept); say what can be done instead.
                    what = (
                        "enter its measured outcome with `studyapp outcome enter`"
                        if t.status == "awaiting_outcome"
                        else "correct its outcome with `studyapp outcome edit` (audited)"
                    )
                    raise StateError(f"trial {trial_id} is {t.status} and is not run again; {what}")
                for other in t.attempts:
                    if other.status == "awaiting_outcome":
                        other.status = "aborted"
            number = 1 + max((a.number for a in t.attempts), default=0)
            a = Attempt(
                trial_id=t.id,
                number=number,
                status="running",
                backend=backend,
                tier=tier,
                simulated=simulated,
                operator=actor or default_actor(),
                recording_rig=rig_of(
                    study.path
                ),  # several rigs may share one study: this one holds the files
            )
            s.add(a)
            t.status = "running"
            s.flush()
            # Known before the first sample is written, so an interrupted attempt still points at its partial data.
            a.recording_path = f"recordings/a{a.id:06d}"
            if lock:
                held = hold_attempt_lock(study, a.id)  # before the commit: never visible running and unlocked
            attempt_id = a.id
    except BaseException:
        if held is not None:
            held.close()
        raise
    return attempt_id, held


def finish_attempt(
    study: StudyHandle,
    attempt_id: int,
    *,
    termination_reason: str,
    recording_path: str | None = None,
    recording_sha256: str | None = None,
    actor: str | None = None,
) -> None:
    """The trial ended (any reason); it now waits for the measured outcome and the ratings."""
    conclude_attempt(
        study,
        attempt_id,
        AttemptEnd(
            termination_reason=termination_reason,
            recording_path=recording_path,
            recording_sha256=recording_sha256,
        ),
        actor=actor,
    )


@dataclass(frozen=True)
class Concluded:
    """What an attempt's end left: its status (completed, stopped, awaiting_outcome, aborted) and, once an
    outcome is committed, its dressing ratio."""

    status: str
    dressing_ratio: float | None


def conclude_attempt(
    study: StudyHandle, attempt_id: int, end: AttemptEnd, *, actor: str | None = None
) -> Concluded:
    """End a running attempt in one transaction: its reason and sealed recording, the checkpoint it ran (the
    store knows every checkpoint any of its trials ran; reports list them), its safety events, whether the loop
    held the protocol's rates, and then what comes next.

    What comes next: the simulated outcome committed with it (ratings flagged simulated), or the wait for the
    measured one (the rig, and rehearsal participants, whose outcomes are entered by hand). An operator stop
    first waits for the operator's word (``stopped``; :func:`record_stop`) where the protocol's
    ``[trials] operator_stop`` is ``ask``; ``rerun`` sends the trial back to pending at once (the stopped
    attempt kept), ``counts`` goes on as any other end."""
    with study.session(actor=actor, reason=f"attempt ended: {end.termination_reason}") as s:
        a = attempt_row(s, study, attempt_id)
        if a.status != "running":
            raise StateError(f"attempt {attempt_id} is {a.status}, not running")
        _record_end(s, a, end)
        participant = a.trial.condition.slot.participant
        outcome = None if participant is None or participant.rehearsal else end.outcome
        if outcome is not None:
            protocol_scales = {r.key for r in study.protocol.spec.ratings}
            ratio = set_outcome(
                study,
                a,
                covered_arm_length_cm=outcome.covered_arm_length_cm,
                insertion_success=outcome.insertion_success,
                ratings={k: v for k, v in outcome.ratings.items() if k in protocol_scales},
                simulated_ratings=True,
            )
        if end.termination_reason == "operator_stop":
            rule = study.protocol.spec.trials.operator_stop
            if rule == "ask":
                a.status = a.trial.status = "stopped"
                return Concluded(a.status, None)
            a.stop_decision = rule
            if rule == "rerun":
                _send_back(a)
                return Concluded(a.status, None)
        if outcome is None:
            a.status = a.trial.status = "awaiting_outcome"
            return Concluded(a.status, None)
        accept_outcome(a)
        return Concluded(a.status, ratio)


def _record_end(s: Session, a: Attempt, end: AttemptEnd) -> None:
    a.ended_at = datetime.now(UTC)
    a.termination_reason = end.termination_reason
    a.recording_path = end.recording_path
    a.recording_sha256 = end.recording_sha256
    if end.timing_problems is not None:
        a.timing_degraded = bool(end.timing_problems)
        a.timing_json = json.dumps({"problems": list(end.timing_problems), **(end.timing_figures or {})})
    if end.checkpoint is not None:
        method, path, sha = end.checkpoint
        if s.scalar(select(PolicyCheckpoint.id).where(PolicyCheckpoint.sha256 == sha)) is None:
            s.add(PolicyCheckpoint(method=method, path=path, sha256=sha))
    for v in end.safety_events:
        s.add(
            SafetyEvent(
                attempt_id=a.id,
                t_s=v.t_s,
                kind=v.kind,
                value=v.value,
                limit_value=v.limit,
                details_json=json.dumps({"message": v.message}),
            )
        )


def _send_back(a: Attempt) -> None:
    """The stopped attempt is kept (aborted, unaccepted) and its trial runs again as a new attempt."""
    a.status = "aborted"
    a.accepted = False
    a.trial.status = "pending"


def record_stop(
    study: StudyHandle,
    attempt_id: int,
    *,
    why: str,
    decision: str | None = None,
    note: str | None = None,
    actor: str | None = None,
) -> str:
    """The operator's word on an operator stop: why the robot was stopped (``STOP_REASONS``) and, where the
    protocol asks, whether the stopped attempt counts as the trial's result or the trial runs again
    (``STOP_DECISIONS``). One transaction with the note; the audit trail keeps who, when and why. Returns what
    happens now: ``"completed"`` (the simulated outcome counts), ``"awaiting_outcome"`` (measure it) or
    ``"pending"`` (the trial runs again)."""
    if why not in STOP_REASONS:
        raise FieldError(
            "why", f"why the robot was stopped must be one of {', '.join(STOP_REASONS)}, got {why!r}"
        )
    if decision is not None and decision not in STOP_DECISIONS:
        raise FieldError(
            "decision", f"the decision must be one of {', '.join(STOP_DECISIONS)}, got {decision!r}"
        )
    text = f"operator stop: {STOP_REASONS[why]}" + (f"; {STOP_DECISIONS[decision]}" if decision else "")
    with study.session(actor=actor, reason=text) as s:
        a = attempt_row(s, study, attempt_id)
        if a.termination_reason != "operator_stop":
            raise StateError(
                f"attempt {attempt_id} ended by {a.termination_reason or 'nothing yet'}, not an operator stop"
            )
        if a.stop_reason is not None:
            raise StateError(
                f"attempt {attempt_id}'s stop was already explained ({STOP_REASONS.get(a.stop_reason, a.stop_reason)})"
            )
        a.stop_reason = why
        if a.status == "stopped":
            if decision is None:
                raise FieldError(
                    "decision",
                    "the protocol asks the operator: say whether the attempt counts or the trial runs again",
                )
            a.stop_decision = decision
            if decision == "rerun":
                _send_back(a)
            elif (
                a.covered_arm_length_cm is not None
            ):  # the simulator measured it: the outcome counts as it is
                accept_outcome(a)
            else:
                a.status = a.trial.status = "awaiting_outcome"
        elif decision is not None and decision != a.stop_decision:
            raise StateError(
                f"attempt {attempt_id}: the protocol decided already ({STOP_DECISIONS.get(a.stop_decision or '', '?')})"
            )
        if note and note.strip():
            write_note(s, study, note, attempt_id=a.id, trial_id=a.trial_id, author=s.info["actor"])
        return a.trial.status


def recover_interrupted(study: StudyHandle, *, actor: str | None = None) -> list[int]:
    """Mark attempts whose runner died (killed, crashed, power lost) as interrupted; their trials are pending again.

    An attempt is only taken for dead when nobody holds its lock, so a runner still at work elsewhere (another
    process, or on PostgreSQL another machine) is left alone. The interrupted attempt and its partial recording are kept. Returns the recovered attempt ids.
    """
    recovered = []
    with study.session(actor=actor or "recovery", reason="runner died mid-attempt; marked interrupted") as s:
        running = s.scalars(
            select(Attempt)
            .join(Trial)
            .join(Condition)
            .join(ParticipantSlot)
            .where(ParticipantSlot.study_id == study.study_id, Attempt.status == "running")
            # Locked, so a runner concluding one of them meanwhile waits (it is alive, holding its lock) or has
            # finished first (its row no longer matches): never an ended attempt marked interrupted over.
            .with_for_update(of=Attempt)
        ).all()
        for a in running:
            if attempt_alive(study, a.id):
                continue
            _mark_interrupted(a)
            recovered.append(a.id)
    for attempt_id in recovered:
        forget_attempt_lock(study, attempt_id)
    return recovered


def interrupt_attempt(study: StudyHandle, attempt_id: int, why: str, *, actor: str | None = None) -> None:
    """Mark one running attempt interrupted now (the worker running it was lost, or could not start it): it is
    kept, and its trial is pending again for a new attempt. ``why`` goes into the audit trail."""
    with study.session(actor=actor, reason=f"attempt interrupted: {why}") as s:
        a = attempt_row(s, study, attempt_id)
        if a.status != "running":
            raise StateError(f"attempt {attempt_id} is {a.status}, not running")
        _mark_interrupted(a)


def _mark_interrupted(a: Attempt) -> None:
    a.status = "interrupted"
    a.ended_at = datetime.now(UTC)
    a.termination_reason = "interrupted"
    if a.trial.status == "running":
        a.trial.status = "pending"
