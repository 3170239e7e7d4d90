"""A study's rows by their ids and names, each lookup refusing, with a message naming what exists, a row that
is not this study's."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from studyapp.errors import UserError
from studyapp.store.models import Attempt, Participant, Trial
from studyapp.study.handle import StudyHandle


def participant_row(s: Session, study: StudyHandle, pseudonym: str) -> Participant:
    p = s.scalars(
        select(Participant).where(Participant.study_id == study.study_id, Participant.pseudonym == pseudonym)
    ).one_or_none()
    if p is None:
        known = s.scalars(select(Participant.pseudonym).where(Participant.study_id == study.study_id)).all()
        raise UserError(
            f"no participant {pseudonym!r} in this study (enrolled: {', '.join(known) or 'none'})"
        )
    return p


def trial_row(s: Session, study: StudyHandle, trial_id: int, *, for_update: bool = False) -> Trial:
    # for_update: the trial's row stays locked to the end of the transaction (SELECT ... FOR UPDATE on
    # PostgreSQL; SQLite's writers are serialised by BEGIN IMMEDIATE already, and it has no FOR UPDATE).
    t = s.get(Trial, trial_id, with_for_update=for_update)
    if t is None or t.condition.slot.study_id != study.study_id:
        raise UserError(f"no trial {trial_id} in this study (see `studyapp schedule` for trial ids)")
    return t


def attempt_row(s: Session, study: StudyHandle, attempt_id: int) -> Attempt:
    a = s.get(Attempt, attempt_id)
    if a is None or a.trial.condition.slot.study_id != study.study_id:
        raise UserError(f"no attempt {attempt_id} in this study")
    return a
