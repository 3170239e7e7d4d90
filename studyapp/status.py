"""A study's progress at a glance: trials by status, attempts, termination reasons and safety events."""

from __future__ import annotations

from collections import Counter
from typing import Any

from sqlalchemy import select

from studyapp.store.models import Attempt, Condition, ParticipantSlot, SafetyEvent, Trial
from studyapp.study import StudyHandle, list_participants


def study_status(study: StudyHandle) -> dict[str, Any]:
    with study.read() as s:
        base = (
            select(Trial, ParticipantSlot.slot)
            .join(Condition, Trial.condition_id == Condition.id)
            .join(ParticipantSlot, Condition.slot_id == ParticipantSlot.id)
            .where(ParticipantSlot.study_id == study.study_id)
        )
        trials = s.execute(base).all()
        attempts = s.scalars(
            select(Attempt)
            .join(Trial)
            .join(Condition)
            .join(ParticipantSlot)
            .where(ParticipantSlot.study_id == study.study_id)
        ).all()
        events = s.execute(
            select(SafetyEvent, Attempt.trial_id)
            .join(Attempt)
            .join(Trial)
            .join(Condition)
            .join(ParticipantSlot)
            .where(ParticipantSlot.study_id == study.study_id)
            .order_by(SafetyEvent.id)
        ).all()
        per_slot: dict[int, Counter[str]] = {}
        for t, slot in trials:
            per_slot.setdefault(slot, Counter())[t.status] += 1
        return {
            "study": study.path.name,
            "protocol": study.protocol.name,
            "protocol_sha256": study.protocol.sha256,
            "trials": len(trials),
            "trials_by_status": dict(Counter(t.status for t, _ in trials)),
            "attempts": len(attempts),
            "attempts_by_status": dict(Counter(a.status for a in attempts)),
            "termination_reasons": dict(
                Counter(a.termination_reason for a in attempts if a.termination_reason)
            ),
            "participants": [
                {
                    "id": p.pseudonym,
                    "slot": p.slot,
                    "simulated": p.simulated,
                    "withdrawn": p.withdrawn,
                    "trials": dict(per_slot.get(p.slot, {})),
                }
                for p in list_participants(study)
            ],
            "safety_events": [
                {
                    "attempt_id": e.attempt_id,
                    "trial_id": trial_id,
                    "kind": e.kind,
                    "t_s": e.t_s,
                    "value": e.value,
                    "limit": e.limit_value,
                    "at": e.at.isoformat(),
                }
                for e, trial_id in events
            ],
        }
