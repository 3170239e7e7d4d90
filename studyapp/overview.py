"""Read-only views a face needs beyond `study_status`: progress per participant and per blinded method code, the
interrupted attempts, what to do next, a trial's attempts with their outcomes, the audit trail of an attempt; and
operator notes. Headless (the TUI renders these; `studyapp status`, `schedule`, `outcome history` print the same
facts). Method keys never leave this module except where a caller asks for them: the faces show codes.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from sqlalchemy import or_, select

from studyapp.errors import UserError
from studyapp.store.models import Attempt, AuditEntry, Condition, Participant, ParticipantSlot, Trial
from studyapp.study.handle import StudyHandle
from studyapp.study.participants import list_participants
from studyapp.study.rows import participant_row
from studyapp.study.schedule import ScheduleRow, schedule_rows

DONE = ("completed", "skipped")


@dataclass(frozen=True, kw_only=True)
class Progress:
    label: str  # a pseudonym or a blinded method code
    done: int
    planned: int
    awaiting_outcome: int = 0
    note: str = ""  # "withdrawn", "simulated"


@dataclass(frozen=True, kw_only=True)
class AttemptView:
    attempt_id: int
    trial_id: int
    number: int
    status: str  # running | awaiting_outcome | completed | aborted | interrupted
    accepted: bool
    simulated: bool
    operator: str | None
    started_at: datetime
    termination_reason: str | None
    covered_arm_length_cm: float | None
    dressing_ratio: float | None
    insertion_success: bool | None
    ratings: dict[str, int] = field(default_factory=dict)  # scale -> level
    ratings_simulated: bool = False


@dataclass(frozen=True, kw_only=True)
class Overview:
    study: str
    protocol: str
    protocol_title: str
    protocol_sha256: str
    seed: int
    done: int
    planned: int
    participants: list[Progress]
    methods: list[Progress]  # by blinded code, in code order
    safety_events: list[dict[str, Any]]
    interrupted: list[dict[str, Any]]
    awaiting_outcome: list[dict[str, Any]]
    next_step: str


def overview(study: StudyHandle) -> Overview:
    rows = schedule_rows(study)
    people = list_participants(study)
    by_slot: dict[int, list[ScheduleRow]] = {}
    for r in rows:
        by_slot.setdefault(r.participant_slot, []).append(r)
    participants = [
        Progress(
            label=p.pseudonym,
            done=sum(r.status in DONE for r in by_slot.get(p.slot, [])),
            planned=len(by_slot.get(p.slot, [])),
            awaiting_outcome=sum(r.status == "awaiting_outcome" for r in by_slot.get(p.slot, [])),
            note="withdrawn" if p.withdrawn else ("simulated" if p.simulated else ""),
        )
        for p in people
    ]
    done_by_code: Counter[str] = Counter(r.method_code for r in rows if r.status in DONE)
    planned_by_code: Counter[str] = Counter(r.method_code for r in rows)
    methods = [
        Progress(label=code, done=done_by_code[code], planned=planned_by_code[code])
        for code in sorted(planned_by_code)
    ]
    with study.read() as s:
        attempts = s.execute(
            select(Attempt, Trial.id, ParticipantSlot.slot)
            .join(Trial, Attempt.trial_id == Trial.id)
            .join(Condition, Trial.condition_id == Condition.id)
            .join(ParticipantSlot, Condition.slot_id == ParticipantSlot.id)
            .where(ParticipantSlot.study_id == study.study_id)
            .order_by(Attempt.id)
        ).all()
        pseudonym = {p.slot: p.pseudonym for p in people}
        code_of = {r.trial_id: r.method_code for r in rows}
        interrupted = [
            {
                "attempt_id": a.id,
                "trial_id": trial_id,
                "participant": pseudonym.get(slot),
                "method_code": code_of.get(trial_id),
                "started_at": a.started_at,
            }
            for a, trial_id, slot in attempts
            if a.status == "interrupted"
        ]
        safety = [
            {
                "attempt_id": a.id,
                "trial_id": trial_id,
                "participant": pseudonym.get(slot),
                "kind": e.kind,
                "t_s": e.t_s,
                "value": e.value,
                "limit": e.limit_value,
            }
            for a, trial_id, slot in attempts
            for e in a.safety_events
        ]
        awaiting = [
            {"attempt_id": a.id, "trial_id": trial_id, "participant": pseudonym.get(slot)}
            for a, trial_id, slot in attempts
            if a.status == "awaiting_outcome"
        ]
    spec = study.protocol.spec
    return Overview(
        study=study.path.name,
        protocol=study.protocol.name,
        protocol_title=spec.title,
        protocol_sha256=study.protocol.sha256,
        seed=_seed(study),
        done=sum(p.done for p in methods),
        planned=len(rows),
        participants=participants,
        methods=methods,
        safety_events=safety,
        interrupted=interrupted,
        awaiting_outcome=awaiting,
        next_step=_next_step(rows, people, awaiting),
    )


def _seed(study: StudyHandle) -> int:
    from studyapp.store.models import Study

    with study.read() as s:
        return int(s.scalar(select(Study.seed).where(Study.id == study.study_id)))


def _next_step(rows: list[ScheduleRow], people: list, awaiting: list[dict[str, Any]]) -> str:
    if awaiting:
        a = awaiting[0]
        return f"enter the outcome of {a['participant']}'s trial {a['trial_id']} (attempt {a['attempt_id']})"
    active = [p for p in people if not p.withdrawn]
    for p in active:
        nxt = current_trial(rows, p.pseudonym)
        if nxt is not None:
            return (
                f"run {p.pseudonym}'s trial {nxt.trial_id} (block {nxt.block}, {nxt.garment} x "
                f"{nxt.motion}, method {nxt.method_code})"
            )
    free = {r.participant_slot for r in rows if r.participant_id is None}
    if free:
        return f"enrol the next participant ({len(free)} planned slot(s) free)"
    return "every planned trial is done: generate the report"


def current_trial(rows: list[ScheduleRow], participant: str) -> ScheduleRow | None:
    """A participant's trial that comes next: one waiting for its outcome first, else the first pending one."""
    mine = [r for r in rows if r.participant_id == participant]
    for status in ("awaiting_outcome", "running", "pending"):
        for r in mine:
            if r.status == status:
                return r
    return None


# ---------------------------------------------------------------------------------------------------------------


def trial_attempts(study: StudyHandle, trial_id: int) -> list[AttemptView]:
    with study.read() as s:
        t = s.get(Trial, trial_id)
        if t is None or t.condition.slot.study_id != study.study_id:
            raise UserError(f"no trial {trial_id} in this study")
        return [
            AttemptView(
                attempt_id=a.id,
                trial_id=t.id,
                number=a.number,
                status=a.status,
                accepted=a.accepted,
                simulated=a.simulated,
                operator=a.operator,
                started_at=a.started_at,
                termination_reason=a.termination_reason,
                covered_arm_length_cm=a.covered_arm_length_cm,
                dressing_ratio=a.dressing_ratio,
                insertion_success=a.insertion_success,
                ratings={r.scale: r.level for r in a.ratings},
                ratings_simulated=any(r.simulated for r in a.ratings),
            )
            for a in t.attempts
        ]


@dataclass(frozen=True, kw_only=True)
class AuditView:
    at: datetime
    actor: str
    action: str
    table_name: str
    row_id: int | None
    field: str | None
    old_value: str | None
    new_value: str | None
    reason: str | None


def attempt_audit(study: StudyHandle, attempt_id: int) -> list[AuditView]:
    """Every audit row of an attempt and of its ratings, oldest first."""
    from studyapp.store.models import Rating

    with study.read() as s:
        rating_ids = s.scalars(select(Rating.id).where(Rating.attempt_id == attempt_id)).all()
        q = (
            select(AuditEntry)
            .where(
                or_(
                    (AuditEntry.table_name == "attempts") & (AuditEntry.row_id == attempt_id),
                    (AuditEntry.table_name == "ratings") & AuditEntry.row_id.in_(rating_ids),
                )
            )
            .order_by(AuditEntry.id)
        )
        return [
            AuditView(at=e.at, actor=e.actor, action=e.action, table_name=e.table_name, row_id=e.row_id,
                      field=e.field, old_value=e.old_value, new_value=e.new_value, reason=e.reason)
            for e in s.scalars(q).all()
        ]  # fmt: skip


def participant_record(study: StudyHandle, pseudonym: str) -> dict[str, Any]:
    """A participant's registry entry as a face shows it (no identity is stored, only the pseudonym)."""
    with study.read() as s:
        p: Participant = participant_row(s, study, pseudonym)
        return {
            "pseudonym": p.pseudonym,
            "sex": p.sex,
            "height_cm": p.height_cm,
            "arm_length_cm": p.arm_length_cm,
            "handedness": p.handedness,
            "simulated": p.simulated,
            "consent_form_version": p.consent_form_version,
            "consent_date": p.consent_date,
            "consent_obtained_by": p.consent_obtained_by,
            "withdrawn": p.withdrawn_at is not None,
            "withdrawal_reason": p.withdrawal_reason,
        }
