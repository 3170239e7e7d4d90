"""A study's rows by their ids and names, each lookup refusing, with a message naming what exists, a row that
is not this study's (and an id no row could have: zero, negative, past a 64-bit integer)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from studyapp.errors import UserError
from studyapp.store.models import Attempt, Participant, Trial
from studyapp.study.folders import check_protocol_file
from studyapp.study.handle import StudyHandle

ID_MAX = 2**63 - 1  # a row id is a signed 64-bit integer in both stores (SQLite INTEGER, PostgreSQL BIGINT)


def _valid_id(row_id: object) -> bool:
    """Whether ``row_id`` could be a row's id at all: a whole number in [1, 2**63 - 1]. Anything else is looked
    up by no store (SQLite raises OverflowError past 2**63 - 1), and names no row of this study."""
    return isinstance(row_id, int) and not isinstance(row_id, bool) and 1 <= row_id <= ID_MAX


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
    t = s.get(Trial, trial_id, with_for_update=for_update) if _valid_id(trial_id) else None
    if t is None or t.condition.slot.study_id != study.study_id:
        raise UserError(f"no trial {trial_id} in this study (see `studyapp schedule` for trial ids)")
    return t


def attempt_row(s: Session, study: StudyHandle, attempt_id: int) -> Attempt:
    """An attempt of this study, for a change to it. A finished attempt (an outcome entered or edited, a stop
    explained) is only changed against the study's frozen protocol, as a trial only runs against it; a
    running attempt's end is always kept (its runner concludes or interrupts it, whatever the file says)."""
    a = s.get(Attempt, attempt_id) if _valid_id(attempt_id) else None
    if a is None or a.trial.condition.slot.study_id != study.study_id:
        raise UserError(f"no attempt {attempt_id} in this study")
    if a.status != "running":
        check_protocol_file(study, f"changing attempt {attempt_id}")
    return a
