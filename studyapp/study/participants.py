"""Participants: enrolled into the next planned slot under a pseudonym made from the slot (never from identity),
listed, and withdrawn (their finished trials kept)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, date, datetime

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from studyapp import validation
from studyapp.errors import FieldError, StateError
from studyapp.store.models import Condition, Participant, ParticipantSlot, Study, Trial
from studyapp.study.folders import check_protocol_file
from studyapp.study.handle import StudyHandle, default_actor
from studyapp.study.rows import participant_row

SEXES = ("f", "m", "x")
HANDEDNESS = ("left", "right", "ambidextrous")


@dataclass(frozen=True, kw_only=True)
class ParticipantInfo:
    pseudonym: str
    slot: int
    sex: str
    height_cm: float
    arm_length_cm: float
    handedness: str | None
    simulated: bool  # a virtual participant (simulated trials, no consent)
    rehearsal: bool  # virtual, its outcomes entered by hand
    enrolled_at: datetime
    withdrawn: bool
    withdrawal_reason: str | None
    trials_done: int
    trials_total: int
    consent_form_version: str | None = None
    consent_date: str | None = None
    consent_obtained_by: str | None = None

    @property
    def kind(self) -> str:
        """real, virtual (simulated trials, the simulator's outcomes) or rehearsal (virtual, outcomes by hand)."""
        return "rehearsal" if self.rehearsal else ("virtual" if self.simulated else "real")


def pseudonym_for(slot: int) -> str:
    # From the slot number, never from identity; wide enough for any planned study size.
    return f"P{slot:02d}"


def enrol(
    study: StudyHandle,
    *,
    sex: str,
    height_cm: float,
    arm_length_cm: float,
    handedness: str | None = None,
    consent_form_version: str | None = None,
    consent_date: str | None = None,
    consent_obtained_by: str | None = None,
    simulated: bool = False,
    rehearsal: bool = False,
    actor: str | None = None,
) -> ParticipantInfo:
    """Enrol the next planned slot and return the new participant (pseudonym P01, P02, ...). A ``rehearsal``
    participant is virtual (no consent, simulated trials) but its outcomes are entered by hand, as a real one's:
    a new experimenter rehearses outcome entry on it, the simulator's figures shown beside for comparison.

    A bad value raises a :class:`~studyapp.errors.FieldError` naming its field, in a person's words."""
    simulated = simulated or rehearsal
    if sex not in SEXES:
        raise FieldError("sex", f"sex must be one of {', '.join(SEXES)}, got {sex!r}")
    height_cm = validation.number("height", height_cm, lo=50, hi=250, unit="cm", field="height_cm")
    arm_length_cm = validation.number(
        "arm length", arm_length_cm, lo=20, hi=120, unit="cm", field="arm_length_cm"
    )
    if arm_length_cm >= height_cm:
        raise FieldError(
            "arm_length_cm",
            f"arm length ({arm_length_cm:g} cm) must be shorter than the height ({height_cm:g} cm)",
        )
    if handedness is not None and handedness not in HANDEDNESS:
        raise FieldError(
            "handedness", f"handedness must be one of {', '.join(HANDEDNESS)}, got {handedness!r}"
        )
    if not simulated:
        consent_form_version = consent_form_version or (
            study.protocol.spec.consent.form_version if study.protocol.spec.consent else None
        )
        if not consent_form_version:
            raise FieldError(
                "consent_form_version", "the consent form version is required (the protocol names none)"
            )
        consent_date = _consent_date(consent_date or date.today().isoformat())
        consent_obtained_by = consent_obtained_by or actor or default_actor()
    check_protocol_file(study, "enrolling a participant")  # the schedule they join is the frozen protocol's
    with study.session(actor=actor, reason="participant enrolled") as s:
        # Two rigs enrolling at once on one PostgreSQL study take turns here, so they never pick the same slot
        # (SQLite serialises its writers anyway; FOR UPDATE is a no-op there).
        s.execute(select(Study.id).where(Study.id == study.study_id).with_for_update())
        slot = s.scalars(
            select(ParticipantSlot)
            .where(ParticipantSlot.study_id == study.study_id, ~ParticipantSlot.participant.has())
            .order_by(ParticipantSlot.slot)
            .limit(1)
        ).first()
        if slot is None:
            n = s.scalar(
                select(func.count())
                .select_from(ParticipantSlot)
                .where(ParticipantSlot.study_id == study.study_id)
            )
            raise StateError(f"all {n} planned participant slots of this study are enrolled; no slot left")
        p = Participant(
            study_id=study.study_id,
            slot_id=slot.id,
            pseudonym=pseudonym_for(slot.slot),
            sex=sex,
            height_cm=float(height_cm),
            arm_length_cm=float(arm_length_cm),
            handedness=handedness,
            simulated=simulated,
            rehearsal=rehearsal,
            consent_form_version=consent_form_version,
            consent_date=consent_date,
            consent_obtained_by=consent_obtained_by,
        )
        s.add(p)
        s.flush()
        return participant_info(s, p)


def _consent_date(text: str) -> str:
    """An ISO date that is not in the future (consent is recorded when it was given)."""
    try:
        given = date.fromisoformat(text)
    except ValueError:
        raise FieldError("consent_date", f"consent date must be a date as YYYY-MM-DD, got {text!r}") from None
    if given > date.today():
        raise FieldError("consent_date", f"consent date {given.isoformat()} is in the future")
    return given.isoformat()


def participant_info(s: Session, p: Participant) -> ParticipantInfo:
    trials = s.scalars(select(Trial.status).join(Condition).where(Condition.slot_id == p.slot_id)).all()
    return ParticipantInfo(
        pseudonym=p.pseudonym,
        slot=p.slot.slot,
        sex=p.sex,
        height_cm=p.height_cm,
        arm_length_cm=p.arm_length_cm,
        handedness=p.handedness,
        simulated=p.simulated,
        rehearsal=p.rehearsal,
        enrolled_at=p.enrolled_at,
        withdrawn=p.withdrawn_at is not None,
        withdrawal_reason=p.withdrawal_reason,
        trials_done=sum(t in ("completed", "skipped") for t in trials),
        trials_total=len(trials),
        consent_form_version=p.consent_form_version,
        consent_date=p.consent_date,
        consent_obtained_by=p.consent_obtained_by,
    )


def list_participants(study: StudyHandle) -> list[ParticipantInfo]:
    with study.read() as s:
        ps = s.scalars(
            select(Participant).where(Participant.study_id == study.study_id).order_by(Participant.pseudonym)
        ).all()
        return [participant_info(s, p) for p in ps]


def withdraw(study: StudyHandle, pseudonym: str, reason: str, *, actor: str | None = None) -> ParticipantInfo:
    """Withdraw a participant: their finished trials are kept, no further attempt can be started."""
    if not reason.strip():
        raise FieldError("reason", "say why the participant is withdrawn")
    check_protocol_file(study, f"withdrawing {pseudonym}")  # the withdrawal rule is the frozen protocol's
    with study.session(actor=actor, reason=reason) as s:
        p = participant_row(s, study, pseudonym)
        if p.withdrawn_at is not None:
            raise StateError(f"{pseudonym} was already withdrawn on {p.withdrawn_at:%Y-%m-%d}")
        p.withdrawn_at = datetime.now(UTC)
        p.withdrawal_reason = reason
        s.flush()
        return participant_info(s, p)
