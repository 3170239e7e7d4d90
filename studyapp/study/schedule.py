"""The frozen schedule, read as typed rows: one per trial, in slot, block and order order."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import selectinload

from studyapp.store.models import Condition, MethodCode, ParticipantSlot, Trial
from studyapp.study.handle import StudyHandle
from studyapp.study.rows import participant_row


@dataclass(frozen=True, kw_only=True)
class ScheduleRow:
    """One trial of the frozen schedule as it stands now. ``trial_id`` is the store's id (what commands take);
    ``number`` is the trial's place in its participant's schedule (1, 2, ...: what a person is shown)."""

    trial_id: int
    number: int
    participant_slot: int
    participant_id: str | None  # the pseudonym; None while nobody is enrolled in the slot
    block: int
    order: int  # the method's place in its block
    garment: str
    motion: str
    method: str
    method_code: str
    params: dict[str, Any]
    motion_seed: int
    status: str
    attempts: int
    withdrawn: bool


def schedule_rows(study: StudyHandle, participant: str | None = None) -> list[ScheduleRow]:
    """The frozen schedule as rows, one per trial, in slot, block and order order."""
    with study.read() as s:
        codes = dict(
            s.execute(
                select(MethodCode.method, MethodCode.code).where(MethodCode.study_id == study.study_id)
            ).all()
        )
        q = (
            select(Trial, Condition, ParticipantSlot)
            .join(Condition, Trial.condition_id == Condition.id)
            .join(ParticipantSlot, Condition.slot_id == ParticipantSlot.id)
            .where(ParticipantSlot.study_id == study.study_id)
            .options(selectinload(Trial.attempts), selectinload(ParticipantSlot.participant))
            .order_by(ParticipantSlot.slot, Condition.block, Trial.order)
        )
        if participant is not None:
            p = participant_row(s, study, participant)
            q = q.where(ParticipantSlot.id == p.slot_id)
        rows: list[ScheduleRow] = []
        numbers: dict[int, int] = {}  # slot -> trials seen so far
        for trial, cond, slot in s.execute(q).all():
            p = slot.participant
            numbers[slot.slot] = numbers.get(slot.slot, 0) + 1
            rows.append(
                ScheduleRow(
                    trial_id=trial.id,
                    number=numbers[slot.slot],
                    participant_slot=slot.slot,
                    participant_id=p.pseudonym if p else None,
                    block=cond.block,
                    order=trial.order,
                    garment=cond.garment,
                    motion=cond.motion,
                    method=trial.method,
                    method_code=codes[trial.method],
                    params=json.loads(cond.params_json),
                    motion_seed=cond.motion_seed,
                    status=trial.status,
                    attempts=len(trial.attempts),
                    withdrawn=bool(p and p.withdrawn_at is not None),
                )
            )
        return rows
