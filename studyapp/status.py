"""A study's progress at a glance: trials by status, attempts, termination reasons, safety events, and whether
the recordings still match their checksums. Reads only: on a read-only folder it works as anywhere else.

Several rigs may share one PostgreSQL study, each keeping the recordings of the attempts it ran in its own folder
(``attempts.recording_rig``). This rig checks the recordings it holds; another rig's are named with their rig,
never counted as failed (a recording of another rig that is in this folder too, copied, is checked as well).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select

from studyapp.store.models import Attempt, Condition, ParticipantSlot, SafetyEvent, Trial
from studyapp.study.folders import protocol_file_problem, rig_of
from studyapp.study.handle import StudyHandle
from studyapp.study.locks import attempt_alive
from studyapp.study.participants import list_participants


@dataclass(frozen=True, kw_only=True)
class RecordingCheck:
    """One attempt's recording against the store: ``ok`` True (sealed, matches), False (fails), None (unsealed)."""

    attempt_id: int
    trial_id: int
    attempt_status: str
    path: str | None
    ok: bool | None
    problem: str | None = None
    rig: str | None = None  # another rig that holds this recording (not checked here); None: this one


def check_recordings(study: StudyHandle, *, checksums: bool = True) -> list[RecordingCheck]:
    """Check every attempt's recording: a sealed one (the store holds its sha256) against its manifest and that
    sha256; an unsealed one (interrupted, running) is listed as such. ``checksums=False`` only checks that each
    sealed recording's manifest and files are there (no hashing: fast on a large study)."""
    with study.read() as s:
        attempts = s.execute(
            select(
                Attempt.id,
                Attempt.trial_id,
                Attempt.status,
                Attempt.recording_path,
                Attempt.recording_sha256,
                Attempt.recording_rig,
            )
            .join(Trial)
            .join(Condition)
            .join(ParticipantSlot)
            .where(ParticipantSlot.study_id == study.study_id)
            .order_by(Attempt.id)
        ).all()
    here = rig_of(study.path)
    out = []
    for a_id, trial_id, status, rel, sha, rig in attempts:
        if rig not in (None, here) and not (rel and (study.path / rel).is_dir()):
            what = "sealed" if sha is not None else "not sealed"
            out.append(
                RecordingCheck(
                    attempt_id=a_id,
                    trial_id=trial_id,
                    attempt_status=status,
                    path=rel,
                    ok=None,
                    problem=f"held by rig {rig} ({what})",
                    rig=rig,
                )
            )
            continue
        out.append(_check_one(study.path, a_id, trial_id, status, rel, sha, checksums))
    return out


def _check_one(
    root: Path, attempt_id: int, trial_id: int, status: str, rel: str | None, sha: str | None, checksums: bool
) -> RecordingCheck:
    import json

    from studyapp.recording import MANIFEST, verify_recording

    def result(ok: bool | None, problem: str | None = None) -> RecordingCheck:
        return RecordingCheck(
            attempt_id=attempt_id, trial_id=trial_id, attempt_status=status, path=rel, ok=ok, problem=problem
        )

    if sha is None:  # never sealed: interrupted, running, or a trial that ended before recording
        return result(None, "not sealed (the attempt did not finish)" if rel else "no recording")
    if rel is None:
        return result(False, "the store records a checksum but no recording path")
    path = root / rel
    if not path.is_dir():
        return result(False, f"{rel} is missing")
    try:
        if not checksums:
            manifest = json.loads((path / MANIFEST).read_text())
            missing = [name for name in manifest["files"] if not (path / name).is_file()]
            if missing:
                return result(False, f"{rel}: {missing[0]} is missing")
            return result(True)
        total = verify_recording(path)
    except FileNotFoundError:
        return result(False, f"{rel}: no {MANIFEST} (the sealed recording lost its manifest)")
    except json.JSONDecodeError as exc:
        return result(False, f"{rel}: its {MANIFEST} is not valid JSON ({exc})")
    except (
        ValueError,
        KeyError,
        TypeError,
        OSError,
    ) as exc:  # ValueError: a checksum or JSON that does not match
        return result(
            False, f"{exc}" if isinstance(exc, ValueError) else f"{rel}: unreadable manifest ({exc})"
        )
    if total != sha:
        return result(
            False, f"{rel}: its manifest is not the one sealed in the store (sha256 {total[:12]}...)"
        )
    return result(True)


def study_status(study: StudyHandle, *, verify: bool = True, checksums: bool = True) -> dict[str, Any]:
    """Everything `studyapp status` shows. A running attempt whose runner is gone (its lock is free) is shown as
    interrupted, as the next run will record it; nothing is written here."""
    with study.read() as s:
        trials, attempts, events = _study_rows(s, study.study_id)
        dead = {
            a.id: a.trial_id for a in attempts if a.status == "running" and not attempt_alive(study, a.id)
        }
        dead_trials = set(dead.values())

        def trial_status(t: Trial) -> str:
            return "pending" if t.id in dead_trials and t.status == "running" else t.status

        per_slot: dict[int, Counter[str]] = {}
        for t, slot in trials:
            per_slot.setdefault(slot, Counter())[trial_status(t)] += 1
        out: dict[str, Any] = {
            "study": study.path.name,
            "protocol": study.protocol.name,
            "protocol_sha256": study.protocol.sha256,
            "protocol_file": protocol_file_problem(study),  # None: protocol.toml is the frozen text
            "read_only": study.store.readonly,
            "trials": len(trials),
            "trials_by_status": dict(Counter(trial_status(t) for t, _ in trials)),
            **_attempt_summary(attempts, dead),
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
    if verify:
        out["recordings"] = _recordings_summary(study, checksums=checksums)
    return out


def _study_rows(s: Any, study_id: int) -> tuple[list[Any], list[Attempt], list[Any]]:
    """The study's (trial, slot) rows, its attempts and its (safety event, trial id) rows in order."""
    trials = s.execute(
        select(Trial, ParticipantSlot.slot)
        .join(Condition, Trial.condition_id == Condition.id)
        .join(ParticipantSlot, Condition.slot_id == ParticipantSlot.id)
        .where(ParticipantSlot.study_id == study_id)
    ).all()
    attempts = s.scalars(
        select(Attempt)
        .join(Trial)
        .join(Condition)
        .join(ParticipantSlot)
        .where(ParticipantSlot.study_id == study_id)
    ).all()
    events = s.execute(
        select(SafetyEvent, Attempt.trial_id)
        .join(Attempt)
        .join(Trial)
        .join(Condition)
        .join(ParticipantSlot)
        .where(ParticipantSlot.study_id == study_id)
        .order_by(SafetyEvent.id)
    ).all()
    return list(trials), list(attempts), list(events)


def _attempt_summary(attempts: list[Attempt], dead: dict[int, int]) -> dict[str, Any]:
    """The attempts by status and end, the interrupted ones not yet recorded (``dead``: attempt -> trial), the
    timing-degraded ones and the operator stops."""
    return {
        "attempts": len(attempts),
        "attempts_by_status": dict(Counter("interrupted" if a.id in dead else a.status for a in attempts)),
        "interrupted_unrecorded": sorted(dead),  # runner gone; the next run records them as interrupted
        "termination_reasons": dict(
            Counter(
                "interrupted" if a.id in dead else a.termination_reason
                for a in attempts
                if a.termination_reason or a.id in dead
            )
        ),
        # real-time attempts whose loop missed the protocol's rates: not valid trials of their method
        "timing_degraded": [
            {"attempt_id": a.id, "trial_id": a.trial_id, "accepted": bool(a.accepted)}
            for a in attempts
            if a.timing_degraded
        ],
        # operator stops by their reason and the operator's word (None: not given yet; the trial waits)
        "operator_stops": [
            {"attempt_id": a.id, "trial_id": a.trial_id, "reason": a.stop_reason, "decision": a.stop_decision}
            for a in attempts
            if a.termination_reason == "operator_stop"
        ],
    }


def _recordings_summary(study: StudyHandle, *, checksums: bool) -> dict[str, Any]:
    """The sealed recordings checked on this rig; those of other rigs counted by rig (checked there)."""
    checks = check_recordings(study, checksums=checksums)
    elsewhere: dict[str, int] = {}
    for c in checks:
        if c.rig is not None:
            elsewhere[c.rig] = elsewhere.get(c.rig, 0) + 1
    return {
        "rig": rig_of(study.path),
        "sealed": sum(c.ok is not None for c in checks),
        "verified": sum(c.ok is True for c in checks),
        "checksums": checksums,
        "failed": [asdict(c) for c in checks if c.ok is False],
        "other_rigs": elsewhere,  # rig -> how many of its recordings (checked there, not here)
    }
