"""Read-only views a face needs beyond `study_status`: progress per participant and per blinded method code, the
interrupted attempts, what to do next, a trial's attempts with their outcomes, the audit trail of an attempt; and
operator notes. Headless (the TUI renders these; `studyapp status`, `schedule`, `outcome history` print the same
facts). Method keys never leave this module except where a caller asks for them: the faces show codes.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime

from sqlalchemy import or_, select

from studyapp.errors import UserError
from studyapp.store.models import Attempt, AuditEntry, Condition, ParticipantSlot, Trial
from studyapp.study.handle import StudyHandle
from studyapp.study.participants import ParticipantInfo, list_participants, participant_info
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
    stop_reason: str | None = None
    stop_decision: str | None = None
    timing_degraded: bool | None = None
    recording_path: str | None = None


@dataclass(frozen=True, kw_only=True)
class AttemptRef:
    """An attempt as a face names it: the participant, the trial's number in their schedule, the attempt's number
    in its trial (the store's ids beside, for commands)."""

    attempt_id: int
    attempt_number: int
    trial_id: int
    trial_number: int
    participant: str | None
    method_code: str | None
    status: str
    trial_status: str
    started_at: datetime
    timing_degraded: bool | None = None  # real time: the loop missed the protocol's rates (None: not judged)

    @property
    def label(self) -> str:
        return f"{self.participant} trial {self.trial_number} attempt {self.attempt_number}"


@dataclass(frozen=True, kw_only=True)
class SafetyRef(AttemptRef):
    kind: str
    t_s: float
    value: float | None
    limit: float | None


@dataclass(frozen=True, kw_only=True)
class NextStep:
    """What to do next, and the one place it is decided (the dashboard's text and its key both follow it)."""

    kind: str  # decide_stop | enter_outcome | run | enrol | report
    text: str
    participant: str | None = None
    trial_id: int | None = None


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
    safety_events: list[SafetyRef]
    interrupted: list[AttemptRef]
    awaiting_outcome: list[AttemptRef]
    stopped: list[AttemptRef]  # operator stops waiting for the operator's word
    timing_degraded: list[AttemptRef]  # real-time attempts whose loop missed the protocol's rates
    next_step: NextStep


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
            awaiting_outcome=sum(
                r.status in ("awaiting_outcome", "stopped") for r in by_slot.get(p.slot, [])
            ),
            note="withdrawn"
            if p.withdrawn
            else ("rehearsal" if p.rehearsal else "virtual" if p.simulated else ""),
        )
        for p in people
    ]
    done_by_code: Counter[str] = Counter(r.method_code for r in rows if r.status in DONE)
    planned_by_code: Counter[str] = Counter(r.method_code for r in rows)
    methods = [
        Progress(label=code, done=done_by_code[code], planned=planned_by_code[code])
        for code in sorted(planned_by_code)
    ]
    refs, safety = _attempts(study, rows)
    awaiting = [a for a in refs if a.status == "awaiting_outcome"]
    stopped = [a for a in refs if a.status == "stopped"]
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
        interrupted=[a for a in refs if a.status == "interrupted"],
        awaiting_outcome=awaiting,
        stopped=stopped,
        timing_degraded=[a for a in refs if a.timing_degraded],
        next_step=next_step(rows, people, awaiting, stopped),
    )


def _attempts(study: StudyHandle, rows: list[ScheduleRow]) -> tuple[list[AttemptRef], list[SafetyRef]]:
    by_trial = {r.trial_id: r for r in rows}
    refs: list[AttemptRef] = []
    safety: list[SafetyRef] = []
    with study.read() as s:
        attempts = s.scalars(
            select(Attempt)
            .join(Trial, Attempt.trial_id == Trial.id)
            .join(Condition, Trial.condition_id == Condition.id)
            .join(ParticipantSlot, Condition.slot_id == ParticipantSlot.id)
            .where(ParticipantSlot.study_id == study.study_id)
            .order_by(Attempt.id)
        ).all()
        for a in attempts:
            r = by_trial[a.trial_id]
            base = {
                "attempt_id": a.id,
                "attempt_number": a.number,
                "trial_id": a.trial_id,
                "trial_number": r.number,
                "participant": r.participant_id,
                "method_code": r.method_code,
                "status": a.status,
                "trial_status": r.status,
                "started_at": a.started_at,
                "timing_degraded": a.timing_degraded,
            }
            refs.append(AttemptRef(**base))
            safety.extend(
                SafetyRef(**base, kind=e.kind, t_s=e.t_s, value=e.value, limit=e.limit_value)
                for e in a.safety_events
            )
    return refs, safety


def _seed(study: StudyHandle) -> int:
    from studyapp.store.models import Study

    with study.read() as s:
        return int(s.scalar(select(Study.seed).where(Study.id == study.study_id)))


def next_step(
    rows: list[ScheduleRow], people: list, awaiting: list[AttemptRef], stopped: list[AttemptRef]
) -> NextStep:
    """What the study needs next: a stop's explanation, an outcome to enter, a participant's next trial, the next
    participant to enrol, or the report."""
    if stopped:
        a = stopped[0]
        return NextStep(
            kind="decide_stop",
            participant=a.participant,
            trial_id=a.trial_id,
            text=f"say why {a.label} was stopped (and whether it counts)",
        )
    if awaiting:
        a = awaiting[0]
        return NextStep(
            kind="enter_outcome",
            participant=a.participant,
            trial_id=a.trial_id,
            text=f"enter the outcome of {a.label}",
        )
    for p in people:
        if p.withdrawn:
            continue
        nxt = current_trial(rows, p.pseudonym)
        if nxt is not None:
            return NextStep(
                kind="run",
                participant=p.pseudonym,
                trial_id=nxt.trial_id,
                text=f"run {p.pseudonym}'s trial {nxt.number} (block {nxt.block}, {nxt.garment} x "
                f"{nxt.motion.replace('_', ' ')}, method {nxt.method_code})",
            )
    free = {r.participant_slot for r in rows if r.participant_id is None}
    if free:
        return NextStep(kind="enrol", text=f"enrol the next participant ({len(free)} planned slot(s) free)")
    return NextStep(kind="report", text="every planned trial is done: generate the report")


def current_trial(rows: list[ScheduleRow], participant: str) -> ScheduleRow | None:
    """A participant's trial that comes next: one waiting for its outcome first, else the first pending one."""
    mine = [r for r in rows if r.participant_id == participant]
    for status in ("stopped", "awaiting_outcome", "running", "pending"):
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
                stop_reason=a.stop_reason,
                stop_decision=a.stop_decision,
                timing_degraded=a.timing_degraded,
                recording_path=a.recording_path,
            )
            for a in t.attempts
        ]


@dataclass(frozen=True, kw_only=True)
class AuditView:
    """One change of an attempt's recorded outcome, as a person reads it: the value by its name (a rating by its
    label), old and new in words (a rating's level with its label, yes/no)."""

    at: datetime
    actor: str
    action: str
    what: str
    old_value: str
    new_value: str
    reason: str | None


# the attempt's recorded values an audit view shows (the rest — paths, checksums, timing figures — are the
# recording's bookkeeping, and the timing figures would tell methods apart on a blinded screen)
AUDITED = {
    "covered_arm_length_cm": "covered arm length (cm)",
    "insertion_success": "hand through the opening",
    "termination_reason": "termination reason",
    "stop_reason": "why it was stopped",
    "stop_decision": "stop decision",
}


def attempt_audit(study: StudyHandle, attempt_id: int) -> list[AuditView]:
    """The changes of an attempt's outcome and ratings, oldest first."""
    import json

    from studyapp.store.models import Rating
    from studyapp.study.outcomes import level_text

    spec = study.protocol.spec

    def words(field: str, raw: str | None, scale: str | None) -> str:
        if raw is None:
            return ""
        value = json.loads(raw)
        if scale is not None:
            return level_text(spec, scale, value)
        if isinstance(value, bool):
            return "yes" if value else "no"
        return str(value).replace("_", " ")

    with study.read() as s:
        scales = dict(s.execute(select(Rating.id, Rating.scale).where(Rating.attempt_id == attempt_id)).all())
        q = (
            select(AuditEntry)
            .where(
                or_(
                    (AuditEntry.table_name == "attempts") & (AuditEntry.row_id == attempt_id),
                    (AuditEntry.table_name == "ratings") & AuditEntry.row_id.in_(list(scales)),
                )
            )
            .order_by(AuditEntry.id)
        )
        out = []
        for e in s.scalars(q).all():
            scale = scales.get(e.row_id) if e.table_name == "ratings" else None
            if (
                e.action != "update"
                or (scale is None and e.field not in AUDITED)
                or (scale and e.field != "level")
            ):
                continue
            what = spec.rating(scale).label if scale else AUDITED[e.field or ""]
            out.append(AuditView(at=e.at, actor=e.actor, action=e.action, what=what,
                                 old_value=words(e.field or "", e.old_value, scale),
                                 new_value=words(e.field or "", e.new_value, scale), reason=e.reason))  # fmt: skip
        return out


def participant_record(study: StudyHandle, pseudonym: str) -> ParticipantInfo:
    """A participant's registry entry as a face shows it (no identity is stored, only the pseudonym)."""
    with study.read() as s:
        return participant_info(s, participant_row(s, study, pseudonym))
