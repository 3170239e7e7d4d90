"""Headless study operations: enrolment, withdrawal, attempts, their locks and recovery, outcomes and the audit
trail of edits, on both store backends (SQLite and PostgreSQL)."""

from __future__ import annotations

import json

import pytest
from sqlalchemy import select

from studyapp.errors import StateError, UserError
from studyapp.store.models import AuditEntry, Participant
from studyapp.study.attempts import finish_attempt, open_attempt, recover_interrupted, start_attempt
from studyapp.study.folders import create_study
from studyapp.study.handle import StudyHandle
from studyapp.study.locks import attempt_alive, hold_attempt_lock
from studyapp.study.outcomes import edit_outcome, enter_outcome
from studyapp.study.participants import enrol, list_participants, withdraw
from studyapp.study.schedule import schedule_rows

pytestmark = pytest.mark.parametrize("store_backend", ["sqlite", "postgresql"], indirect=True)


def _first_trial(study: StudyHandle, participant: str) -> int:
    return schedule_rows(study, participant)[0].trial_id


def _completed_attempt(study: StudyHandle, covered: float = 35.0) -> int:
    a = start_attempt(study, _first_trial(study, "P01"), backend="real", actor="op")
    finish_attempt(study, a, termination_reason="dressing_complete", actor="op")
    enter_outcome(
        study,
        a,
        covered_arm_length_cm=covered,
        insertion_success=True,
        ratings={"freedom_of_movement": 1, "comfort": 0},
        actor="op",
    )
    return a


def test_create_study_freezes_protocol_and_schedule(canonical_study: StudyHandle) -> None:
    rows = schedule_rows(canonical_study)
    assert len(rows) == 252 and all(r.status == "pending" and r.participant_id is None for r in rows)
    assert (canonical_study.path / "protocol.toml").read_text() == canonical_study.protocol.text
    assert (canonical_study.path / "recordings").is_dir() and (canonical_study.path / "reports").is_dir()


def test_create_study_refuses_an_existing_folder_and_leaves_nothing(tmp_path, store_backend) -> None:
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("data")
    with pytest.raises(UserError, match="already exists"):
        create_study(tmp_path / "busy", "canonical_motion", seed=1, db=store_backend.url)
    with pytest.raises(UserError, match="no protocol named"):
        create_study(tmp_path / "new", "no_such_protocol", seed=1, db=store_backend.url)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy"]  # no half-made study, no temp folder
    if store_backend.url is not None:  # and the database is as it was: no study in it, a new one can be made
        create_study(tmp_path / "new", "canonical_motion", seed=1, db=store_backend.url).close()


def test_enrolment_fills_slots_in_order_with_slot_pseudonyms(
    canonical_study: StudyHandle, dump_store
) -> None:
    ids = [
        enrol(canonical_study, sex="x", height_cm=170, arm_length_cm=72, actor="op").pseudonym
        for _ in range(9)
    ]
    assert ids == [f"P0{i}" for i in range(1, 10)]
    before = dump_store(canonical_study.path)
    with pytest.raises(StateError, match="all 9 planned participant slots"):
        enrol(canonical_study, sex="f", height_cm=160, arm_length_cm=65, actor="op")
    assert dump_store(canonical_study.path) == before


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"sex": "q"}, "sex must be one of f, m, x"),
        ({"height_cm": 20}, "height must be between 50 and 250"),
        ({"arm_length_cm": 200}, "arm length must be between 20 and 120"),
        ({"height_cm": 60, "arm_length_cm": 70}, r"must be shorter than the height"),
        ({"handedness": "both"}, "handedness must be one of"),
        ({"consent_date": "12/12/2026"}, "consent date must be a date as YYYY-MM-DD"),
    ],
)
def test_bad_enrolment_is_refused_without_change(
    canonical_study: StudyHandle, kwargs, message, dump_store
) -> None:
    args = {"sex": "f", "height_cm": 165.0, "arm_length_cm": 70.0, **kwargs}
    before = dump_store(canonical_study.path)
    with pytest.raises(UserError, match=message):
        enrol(canonical_study, actor="op", **args)
    assert dump_store(canonical_study.path) == before


def test_enrolment_records_consent(canonical_study: StudyHandle) -> None:
    enrol(canonical_study, sex="f", height_cm=165, arm_length_cm=70, consent_obtained_by="Dr. A", actor="op")
    with canonical_study.session() as s:
        p = s.scalars(select(Participant)).one()
        assert p.consent_form_version == "1.0" and p.consent_obtained_by == "Dr. A" and p.consent_date


def test_outcome_gives_ratio_from_covered_length_and_scores_from_levels(enrolled_study: StudyHandle) -> None:
    a = _completed_attempt(enrolled_study, covered=52.5)
    rows = schedule_rows(enrolled_study, "P01")
    assert rows[0].status == "completed"
    from studyapp.export import trial_table

    df, _ = trial_table(enrolled_study)
    row = df[df["trial_id"] == rows[0].trial_id].iloc[0]
    assert row["dressing_ratio"] == pytest.approx(52.5 / 70)
    assert row["freedom_of_movement"] == pytest.approx(0.8) and row["comfort"] == pytest.approx(1.0)
    assert row["freedom_of_movement_level"] == 1 and row["attempt"] == 1
    assert a > 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"covered_arm_length_cm": 71}, "exceeds the participant's arm length 70"),
        ({"covered_arm_length_cm": -1}, "must be >= 0"),
        ({"ratings": {"freedom_of_movement": 6, "comfort": 0}}, "freedom of movement must be a level from 0"),
        ({"ratings": {"comfort": 0}}, "choose a level of freedom of movement"),
    ],
)
def test_bad_outcomes_are_refused_without_change(
    enrolled_study: StudyHandle, kwargs, message, dump_store
) -> None:
    a = start_attempt(enrolled_study, _first_trial(enrolled_study, "P01"), backend="real", actor="op")
    finish_attempt(enrolled_study, a, termination_reason="stall", actor="op")
    before = dump_store(enrolled_study.path)
    args = {
        "covered_arm_length_cm": 30.0,
        "insertion_success": True,
        "ratings": {"freedom_of_movement": 0, "comfort": 0},
        **kwargs,
    }
    with pytest.raises(UserError, match=message):
        enter_outcome(enrolled_study, a, actor="op", **args)
    assert dump_store(enrolled_study.path) == before


def test_editing_an_outcome_leaves_an_audit_row_with_old_and_new(enrolled_study: StudyHandle) -> None:
    a = _completed_attempt(enrolled_study, covered=35.0)
    old, new = edit_outcome(
        enrolled_study, a, "covered_arm_length_cm", "42", reason="re-measured", actor="Dr. B"
    )
    assert (old, new) == ("35", "42")
    edit_outcome(enrolled_study, a, "comfort", "3", reason="participant corrected", actor="Dr. B")
    with enrolled_study.session() as s:
        rows = s.scalars(
            select(AuditEntry).where(AuditEntry.action == "update", AuditEntry.actor == "Dr. B")
        ).all()
        changes = {(r.table_name, r.field): (r.old_value, r.new_value, r.reason) for r in rows}
    assert changes[("attempts", "covered_arm_length_cm")] == ("35.0", "42.0", "re-measured")
    assert changes[("attempts", "dressing_ratio")] == (json.dumps(0.5), json.dumps(0.6), "re-measured")
    assert changes[("ratings", "level")] == ("0", "3", "participant corrected")
    assert changes[("ratings", "score")] == ("1.0", "0.4", "participant corrected")


def test_edit_needs_a_reason_and_a_known_field(enrolled_study: StudyHandle) -> None:
    a = _completed_attempt(enrolled_study)
    with pytest.raises(UserError, match="say why the recorded value is being changed"):
        edit_outcome(enrolled_study, a, "comfort", "2", reason=" ", actor="op")
    with pytest.raises(UserError, match="the value to correct must be one of"):
        edit_outcome(enrolled_study, a, "dressing_ratio", "0.9", reason="x", actor="op")


def test_rerun_keeps_every_attempt_and_accepts_the_newest(enrolled_study: StudyHandle) -> None:
    trial = _first_trial(enrolled_study, "P01")
    first = start_attempt(enrolled_study, trial, backend="real", actor="op")
    finish_attempt(enrolled_study, first, termination_reason="stall", actor="op")
    with enrolled_study.session(actor="op") as s:  # the runner marks an abandoned attempt this way
        from studyapp.store.models import Attempt

        att = s.get(Attempt, first)
        att.status = "aborted"
        att.trial.status = "pending"
    second = start_attempt(enrolled_study, trial, backend="real", actor="op")
    finish_attempt(enrolled_study, second, termination_reason="dressing_complete", actor="op")
    enter_outcome(
        enrolled_study,
        second,
        covered_arm_length_cm=60,
        insertion_success=True,
        ratings={"freedom_of_movement": 0, "comfort": 0},
        actor="op",
    )
    row = next(r for r in schedule_rows(enrolled_study) if r.trial_id == trial)
    assert row.attempts == 2 and row.status == "completed"


def test_withdrawal_keeps_trials_and_blocks_new_attempts(enrolled_study: StudyHandle) -> None:
    _completed_attempt(enrolled_study)
    info = withdraw(enrolled_study, "P01", "no longer wishes to continue", actor="op")
    assert info.withdrawn and info.trials_done == 1
    with pytest.raises(StateError, match="withdrawn"):
        start_attempt(
            enrolled_study, schedule_rows(enrolled_study, "P01")[1].trial_id, backend="real", actor="op"
        )
    with pytest.raises(StateError, match="already withdrawn"):
        withdraw(enrolled_study, "P01", "again", actor="op")
    with pytest.raises(UserError, match="no participant 'P07'"):
        withdraw(enrolled_study, "P07", "x", actor="op")
    assert [p.withdrawn for p in list_participants(enrolled_study)] == [True, False]


def test_start_attempt_refuses_a_trial_that_is_running(enrolled_study: StudyHandle) -> None:
    trial = _first_trial(enrolled_study, "P01")
    a = start_attempt(enrolled_study, trial, backend="sim", actor="op")
    with pytest.raises(StateError, match="running right now"):
        start_attempt(enrolled_study, trial, backend="sim", actor="other")
    with pytest.raises(StateError, match="running right now"):
        open_attempt(enrolled_study, trial, backend="sim", actor="other")
    rows = [r for r in schedule_rows(enrolled_study) if r.trial_id == trial]
    assert rows[0].attempts == 1 and a > 0


def test_open_attempt_holds_the_lock_before_the_attempt_commits(enrolled_study: StudyHandle) -> None:
    """No moment where a recovery or `status` sees the new attempt running with nobody holding its lock: at the
    commit that makes it visible, open_attempt's lock is held already (start_attempt's caller locks later)."""
    from sqlalchemy import event, text

    seen: list[tuple[int, bool]] = []

    def look(_session) -> None:  # after each commit, from another connection: what a recovery would see
        with enrolled_study.store.engine.connect() as conn:
            running = conn.execute(text("SELECT id FROM attempts WHERE status = 'running'")).scalars().all()
        seen.extend((a, attempt_alive(enrolled_study, a)) for a in running)

    event.listen(enrolled_study.store.sessions, "after_commit", look)
    trials = [r.trial_id for r in schedule_rows(enrolled_study, "P01")]
    attempt, lock = open_attempt(enrolled_study, trials[0], backend="sim", actor="op")
    try:
        assert seen == [(attempt, True)]
        assert recover_interrupted(enrolled_study, actor="t") == []
    finally:
        lock.close()
    assert lock.closed and not attempt_alive(enrolled_study, attempt)
    seen.clear()
    bare = start_attempt(enrolled_study, trials[1], backend="sim", actor="op")  # the gap open_attempt closes
    event.remove(enrolled_study.store.sessions, "after_commit", look)
    assert (bare, False) in seen


def test_recovery_spares_a_live_runner_and_marks_a_dead_ones_attempt(enrolled_study: StudyHandle) -> None:
    from studyapp.store.models import Attempt

    trials = [r.trial_id for r in schedule_rows(enrolled_study, "P01")]
    live, lock = open_attempt(enrolled_study, trials[0], backend="sim", actor="op")
    dead = start_attempt(enrolled_study, trials[1], backend="sim", actor="op")  # nobody ever locked it
    with pytest.raises(BlockingIOError):
        hold_attempt_lock(enrolled_study, live)  # a second runner cannot take a held attempt
    assert recover_interrupted(enrolled_study, actor="t") == [dead]
    lock.close()  # the runner goes without concluding: now it is dead too
    assert recover_interrupted(enrolled_study, actor="t") == [live]
    assert recover_interrupted(enrolled_study, actor="t") == []
    with enrolled_study.read() as s:
        assert {s.get(Attempt, a).status for a in (live, dead)} == {"interrupted"}
        assert {s.get(Attempt, a).trial.status for a in (live, dead)} == {"pending"}
    again, lock = open_attempt(enrolled_study, trials[0], backend="sim", actor="op")  # its trial runs again
    lock.close()
    rows = {r.trial_id: r for r in schedule_rows(enrolled_study, "P01")}
    assert rows[trials[0]].attempts == 2 and again > live
