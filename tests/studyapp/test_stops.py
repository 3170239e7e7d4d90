"""What an operator stop means for its trial: the protocol's ``[trials] operator_stop`` rule and the operator's word
(why, and counts or runs again), kept in the store with the stopped attempt and in the audit trail."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import select

from protocols.schema import load_protocol
from studyapp.attempt import AttemptEnd, SimulatedOutcome
from studyapp.errors import FieldError, StateError
from studyapp.store.models import Attempt, AuditEntry, Note
from studyapp.study.attempts import conclude_attempt, record_stop, start_attempt
from studyapp.study.folders import create_study
from studyapp.study.handle import StudyHandle
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows

SIMULATED = SimulatedOutcome(
    covered_arm_length_cm=35.0, insertion_success=True, ratings={"freedom_of_movement": 1, "comfort": 2}
)


def _study(tmp_path: Path, rule: str | None, *, virtual: bool = True, rehearsal: bool = False) -> StudyHandle:
    text = load_protocol("canonical_motion").text
    if rule is not None:
        assert 'operator_stop = "ask"' in text
        text = text.replace('operator_stop = "ask"', f'operator_stop = "{rule}"')
    f = tmp_path / "protocol.toml"
    f.write_text(text, encoding="utf-8")
    study = create_study(tmp_path / "s", f, 7, actor="t")
    enrol(study, sex="f", height_cm=165, arm_length_cm=70, simulated=virtual, rehearsal=rehearsal, actor="t")
    return study


def _stopped(study: StudyHandle, *, outcome: SimulatedOutcome | None = SIMULATED):
    trial = schedule_rows(study, "P01")[0].trial_id
    a = start_attempt(study, trial, backend="sim", simulated=outcome is not None, actor="op")
    done = conclude_attempt(
        study, a, AttemptEnd(termination_reason="operator_stop", outcome=outcome), actor="op"
    )
    return trial, a, done


def _state(study: StudyHandle, attempt: int) -> tuple[str, str, bool, str | None, str | None]:
    with study.read() as s:
        a = s.get(Attempt, attempt)
        return a.status, a.trial.status, a.accepted, a.stop_reason, a.stop_decision


def test_the_canonical_protocol_asks_and_the_stop_waits_for_the_operators_word(tmp_path: Path) -> None:
    with _study(tmp_path, None) as study:
        assert study.protocol.spec.trials.operator_stop == "ask"
        _, a, done = _stopped(study)
        assert done.status == "stopped" and done.dressing_ratio is None  # nothing counts yet
        assert _state(study, a) == ("stopped", "stopped", False, None, None)
        with pytest.raises(FieldError, match="say whether the attempt counts"):
            record_stop(study, a, why="participant_asked", actor="JS")
        assert _state(study, a) == ("stopped", "stopped", False, None, None)  # nothing half-written
        assert record_stop(
            study, a, why="participant_asked", decision="counts", note="felt a pull", actor="JS"
        ) == ("completed")
        assert _state(study, a) == ("completed", "completed", True, "participant_asked", "counts")
        with study.read() as s:
            assert s.get(Attempt, a).dressing_ratio == pytest.approx(0.5)  # the simulator's 35 of 70 cm
            audit = s.scalars(select(AuditEntry).where(AuditEntry.field == "stop_decision")).one()
            assert audit.actor == "JS" and audit.new_value == '"counts"'
            assert "the participant asked to stop" in audit.reason and "counts" in audit.reason
            note = s.scalars(select(Note)).one()
            assert note.attempt_id == a and note.text == "felt a pull" and note.author == "JS"


def test_run_again_keeps_the_stopped_attempt_and_the_trial_gets_a_new_one(tmp_path: Path) -> None:
    with _study(tmp_path, None) as study:
        trial, a, _ = _stopped(study)
        assert record_stop(study, a, why="technical_problem", decision="rerun", actor="JS") == "pending"
        assert _state(study, a) == ("aborted", "pending", False, "technical_problem", "rerun")
        again = start_attempt(study, trial, backend="sim", simulated=True, actor="JS")
        with study.read() as s:
            attempts = s.scalars(
                select(Attempt).where(Attempt.trial_id == trial).order_by(Attempt.number)
            ).all()
            assert [(x.id, x.number, x.status) for x in attempts] == [
                (a, 1, "aborted"),
                (again, 2, "running"),
            ]


def test_on_the_rig_a_stop_that_counts_waits_for_the_measured_outcome(tmp_path: Path) -> None:
    with _study(tmp_path, None, virtual=False) as study:
        _, a, _ = _stopped(study, outcome=None)
        assert (
            record_stop(study, a, why="safety_concern", decision="counts", actor="JS") == "awaiting_outcome"
        )
        assert _state(study, a)[:2] == ("awaiting_outcome", "awaiting_outcome")


@pytest.mark.parametrize(
    ("rule", "status", "trial_status"),
    [("counts", "completed", "completed"), ("rerun", "aborted", "pending")],
)
def test_a_protocol_that_decides_leaves_only_the_why(tmp_path: Path, rule, status, trial_status) -> None:
    with _study(tmp_path, rule) as study:
        _, a, done = _stopped(study)
        assert done.status == status and _state(study, a) == (
            status,
            trial_status,
            rule == "counts",
            None,
            rule,
        )
        other = "rerun" if rule == "counts" else "counts"
        with pytest.raises(StateError, match="the protocol decided already"):
            record_stop(study, a, why="mistake", decision=other, actor="JS")
        record_stop(study, a, why="mistake", actor="JS")
        assert _state(study, a) == (status, trial_status, rule == "counts", "mistake", rule)
        with pytest.raises(StateError, match="already explained"):
            record_stop(study, a, why="mistake", actor="JS")


def test_a_rehearsal_participant_enters_the_outcome_by_hand(tmp_path: Path) -> None:
    with _study(tmp_path, "counts", rehearsal=True) as study:
        _, a, done = _stopped(study)
        # the simulator measured it, but a rehearsal's outcome is the experimenter's to enter
        assert done.status == "awaiting_outcome"
        with study.read() as s:
            assert s.get(Attempt, a).covered_arm_length_cm is None


def test_only_an_operator_stop_is_explained_and_only_with_known_words(tmp_path: Path) -> None:
    with _study(tmp_path, None) as study:
        trial = schedule_rows(study, "P01")[0].trial_id
        a = start_attempt(study, trial, backend="sim", simulated=True, actor="op")
        conclude_attempt(study, a, AttemptEnd(termination_reason="stall", outcome=SIMULATED), actor="op")
        with pytest.raises(StateError, match="not an operator stop"):
            record_stop(study, a, why="mistake", decision="counts", actor="JS")
        with pytest.raises(FieldError, match="why the robot was stopped must be one of"):
            record_stop(study, a, why="bored", actor="JS")
        with pytest.raises(FieldError, match="the decision must be one of"):
            record_stop(study, a, why="mistake", decision="maybe", actor="JS")
