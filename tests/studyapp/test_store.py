"""The store: migrations, durability settings and the constraints that reject impossible values, on SQLite and
on PostgreSQL (a throwaway server the session's fixture starts; see tests/conftest.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, text
from sqlalchemy.exc import IntegrityError

from studyapp.store.db import (
    alembic_config,
    current_revision,
    head_revision,
    make_engine,
    migrate,
    open_store,
)
from studyapp.store.models import Base
from studyapp.study.attempts import finish_attempt, start_attempt
from studyapp.study.handle import StudyHandle
from studyapp.study.outcomes import enter_outcome
from studyapp.study.participants import withdraw

both_backends = pytest.mark.parametrize("store_backend", ["sqlite", "postgresql"], indirect=True)


@both_backends
def test_empty_database_upgrades_to_head_with_every_table(tmp_path: Path, store_backend) -> None:
    engine = make_engine(store_backend.empty_url(tmp_path))
    assert current_revision(engine) is None
    migrate(engine)
    assert current_revision(engine) == head_revision(engine)
    tables = set(inspect(engine).get_table_names())
    assert set(Base.metadata.tables) <= tables
    engine.dispose()


def test_revision_chain_is_linear(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'x.db'}")
    script = ScriptDirectory.from_config(alembic_config(engine))
    revisions = list(script.walk_revisions())
    assert len(script.get_heads()) == 1 and len(script.get_bases()) == 1
    for rev in revisions:
        down = rev.down_revision
        assert down is None or isinstance(down, str), f"{rev.revision} merges {down}"
    downs = [r.down_revision for r in revisions if r.down_revision]
    assert len(downs) == len(set(downs)), "two revisions share a parent (a branch)"
    engine.dispose()


@both_backends
def test_migrated_schema_matches_the_models(tmp_path: Path, store_backend) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    engine = make_engine(store_backend.empty_url(tmp_path))
    migrate(engine)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diff == [], f"models and migrations disagree: {diff}"
    engine.dispose()


@both_backends
def test_a_study_of_the_first_schema_upgrades_with_its_rows_and_rules(tmp_path: Path, store_backend) -> None:
    # a study made before revision 0002: its rows survive the upgrade, the new statuses are accepted, the old
    # rules still hold (SQLite rebuilds tables for that, and the trigger on attempts must come back)
    engine = make_engine(store_backend.empty_url(tmp_path))
    migrate(engine, "0001")
    with engine.begin() as c:
        c.execute(text("INSERT INTO studies (id, name, protocol_name, protocol_kind, protocol_text, protocol_sha256, "
                       "seed, software_version, created_at, balance_json) VALUES (1, 's', 'p', 'human', 't', "
                       ":sha, 1, '0', CURRENT_TIMESTAMP, '{}')"), {"sha": "a" * 64})  # fmt: skip
        c.execute(text("INSERT INTO participant_slots (id, study_id, slot) VALUES (1, 1, 1), (2, 1, 2)"))
        c.execute(text("INSERT INTO participants (id, study_id, slot_id, pseudonym, sex, height_cm, arm_length_cm, "
                       "simulated, enrolled_at) VALUES (1, 1, 1, 'P01', 'f', 160, 70, true, CURRENT_TIMESTAMP)"))  # fmt: skip
        c.execute(text("INSERT INTO conditions (id, slot_id, block, garment, motion, params_json, motion_seed) "
                       "VALUES (1, 1, 1, 'vest', 'waving', '{}', 1), (2, 2, 1, 'vest', 'waving', '{}', 2)"))  # fmt: skip
        c.execute(text("INSERT INTO trials (id, condition_id, \"order\", method, status) VALUES "
                       "(1, 1, 1, 'ours', 'completed'), (2, 2, 1, 'ours', 'pending')"))  # fmt: skip
    migrate(engine)
    assert current_revision(engine) == head_revision(engine)
    with engine.begin() as c:
        assert c.execute(text("SELECT pseudonym, rehearsal FROM participants")).one() == ("P01", False)
        c.execute(text("UPDATE trials SET status = 'stopped' WHERE id = 1"))
        c.execute(text("INSERT INTO attempts (trial_id, number, status, accepted, backend, simulated, started_at) "
                       "VALUES (1, 1, 'stopped', false, 'sim', true, CURRENT_TIMESTAMP)"))  # fmt: skip
    for bad in [
        "UPDATE trials SET status = 'done' WHERE id = 1",
        "UPDATE attempts SET stop_decision = 'maybe'",
        "UPDATE participants SET rehearsal = true, simulated = false",
        # trial 2's slot has nobody enrolled: the trigger on attempts still refuses it
        "INSERT INTO attempts (trial_id, number, status, accepted, backend, simulated, started_at) "
        "VALUES (2, 1, 'running', false, 'sim', true, CURRENT_TIMESTAMP)",
    ]:
        with pytest.raises(IntegrityError), engine.begin() as c:
            c.execute(text(bad))
    engine.dispose()


def test_sqlite_is_durable_and_enforces_foreign_keys(tmp_path: Path) -> None:
    store = open_store(tmp_path / "s.db", create=True)
    with store.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
    store.close()


def _raw(study: StudyHandle, sql: str, **params: object) -> None:
    with study.store.engine.begin() as conn:
        conn.execute(text(sql), params)


def _trial_of(study: StudyHandle, slot: int) -> int:
    with study.store.engine.connect() as conn:
        return conn.execute(
            text(
                "SELECT t.id FROM trials t JOIN conditions c ON c.id = t.condition_id "
                "JOIN participant_slots s ON s.id = c.slot_id WHERE s.slot = :slot ORDER BY t.id LIMIT 1"
            ),
            {"slot": slot},
        ).scalar_one()


@both_backends
@pytest.mark.parametrize(
    "sql",
    [
        "UPDATE attempts SET dressing_ratio = 1.2",
        "UPDATE attempts SET dressing_ratio = -0.1",
        "UPDATE ratings SET level = 6",
        "UPDATE ratings SET score = 1.5",
        "UPDATE participants SET sex = 'q'",
        "UPDATE participants SET height_cm = 400",
        "UPDATE trials SET status = 'done'",
        "UPDATE participants SET withdrawn_at = '2026-01-01'",  # a withdrawal without a reason
    ],
)
def test_schema_rejects_impossible_values(enrolled_study: StudyHandle, sql: str) -> None:
    attempt = start_attempt(enrolled_study, _trial_of(enrolled_study, 1), backend="real", actor="t")
    finish_attempt(enrolled_study, attempt, termination_reason="dressing_complete", actor="t")
    enter_outcome(
        enrolled_study,
        attempt,
        covered_arm_length_cm=35,
        insertion_success=True,
        ratings={"freedom_of_movement": 1, "comfort": 2},
        actor="t",
    )
    with pytest.raises(IntegrityError):
        _raw(enrolled_study, sql)


@both_backends
def test_schema_refuses_an_attempt_for_a_withdrawn_participant(enrolled_study: StudyHandle) -> None:
    trial = _trial_of(enrolled_study, 2)
    withdraw(enrolled_study, "P02", "felt unwell", actor="t")
    with pytest.raises(IntegrityError, match="withdrawn or unenrolled"):
        _raw(
            enrolled_study,
            "INSERT INTO attempts (trial_id, number, status, accepted, backend, simulated, started_at) "
            "VALUES (:t, 1, 'running', false, 'real', false, '2026-01-01')",
            t=trial,
        )


@both_backends
def test_schema_refuses_an_attempt_for_an_unenrolled_slot(enrolled_study: StudyHandle) -> None:
    with pytest.raises(IntegrityError, match="withdrawn or unenrolled"):
        _raw(
            enrolled_study,
            "INSERT INTO attempts (trial_id, number, status, accepted, backend, simulated, started_at) "
            "VALUES (:t, 1, 'running', false, 'real', false, '2026-01-01')",
            t=_trial_of(enrolled_study, 5),
        )


@both_backends
def test_audit_log_is_append_only(enrolled_study: StudyHandle) -> None:
    with pytest.raises(IntegrityError, match="append-only"):
        _raw(enrolled_study, "UPDATE audit_log SET actor = 'someone else'")
    with pytest.raises(IntegrityError, match="append-only"):
        _raw(enrolled_study, "DELETE FROM audit_log")
    if enrolled_study.store.dialect == "postgresql":  # SQLite has no TRUNCATE
        with pytest.raises(IntegrityError, match="append-only"):
            _raw(enrolled_study, "TRUNCATE audit_log")
    with enrolled_study.store.engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM audit_log")).scalar() > 0


@both_backends
def test_a_change_without_an_actor_is_refused(enrolled_study: StudyHandle) -> None:
    from studyapp.store.models import Participant

    with pytest.raises(PermissionError, match="actor"), enrolled_study.store.session(actor=None) as s:
        p = s.query(Participant).first()
        p.height_cm = 170.0


def test_postgres_connections_read_timestamps_in_utc(postgres_server) -> None:
    """Whatever the server's time zone, the app's PostgreSQL connections read and write timestamps in UTC."""
    engine = make_engine(postgres_server.url(postgres_server.template))
    with engine.connect() as conn:
        assert conn.exec_driver_sql("SHOW timezone").scalar() == "UTC"
    engine.dispose()


@both_backends
def test_a_big_seed_round_trips(tmp_path: Path, store_backend) -> None:
    """The schedule seed's whole range (up to 2**63 - 1) is stored: BIGINT on PostgreSQL, whose INTEGER is 32-bit."""
    from studyapp.study.folders import SEED_LIMIT, create_study, open_study

    create_study(
        tmp_path / "s", "canonical_motion", seed=SEED_LIMIT - 1, actor="t", db=store_backend.url
    ).close()
    from studyapp.store.models import Study

    with open_study(tmp_path / "s") as study, study.read() as s:
        assert s.query(Study).one().seed == SEED_LIMIT - 1
