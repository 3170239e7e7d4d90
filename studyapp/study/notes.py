"""Operator notes: free text on a participant, a trial or an attempt, audited like every change. A note written
with another change (an outcome, a stop's reason) goes into that change's transaction."""

from __future__ import annotations

from sqlalchemy.orm import Session

from studyapp.errors import UserError
from studyapp.store.models import Note
from studyapp.study.handle import StudyHandle
from studyapp.study.rows import participant_row


def write_note(
    s: Session,
    study: StudyHandle,
    text: str,
    *,
    participant: str | None = None,
    trial_id: int | None = None,
    attempt_id: int | None = None,
    author: str,
) -> Note:
    """Add a note inside the caller's session (so it commits, or not, with the caller's change)."""
    if not text.strip():
        raise UserError("a note must say something")
    pid = participant_row(s, study, participant).id if participant is not None else None
    note = Note(
        study_id=study.study_id,
        participant_id=pid,
        trial_id=trial_id,
        attempt_id=attempt_id,
        author=author,
        text=text.strip(),
    )
    s.add(note)
    s.flush()
    return note


def add_note(
    study: StudyHandle,
    text: str,
    *,
    participant: str | None = None,
    trial_id: int | None = None,
    attempt_id: int | None = None,
    actor: str,
) -> int:
    """Keep an operator's free-text note on a participant, trial or attempt (one transaction of its own)."""
    with study.session(actor=actor, reason="note added") as s:
        note = write_note(
            s, study, text, participant=participant, trial_id=trial_id, attempt_id=attempt_id, author=actor
        )
        return note.id
