"""A study whose store is a PostgreSQL database: the folder names it (store.url, never a password), opening tells
an unreachable server, a missing database, a database that is not a study and a newer revision apart, a user who
may only read gets a read-only study, attempt locks are advisory locks a runner elsewhere holds, and two writers
at once on one study lose nothing and never run a trial twice.

The server is the throwaway one of tests/conftest.py (a unix socket in a temp folder, no TCP)."""

from __future__ import annotations

import multiprocessing
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_support import cli
from sqlalchemy import create_engine, make_url

from studyapp.errors import NewerStoreError, NotAStudyError, ReadOnlyStudyError, StateError, UserError
from studyapp.store.db import redacted
from studyapp.store.models import Attempt, AuditEntry, Trial
from studyapp.study.attempts import recover_interrupted, start_attempt
from studyapp.study.folders import create_study, open_study
from studyapp.study.handle import StudyHandle
from studyapp.study.location import STORE_URL_FILE
from studyapp.study.locks import attempt_alive
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows

pytestmark = pytest.mark.parametrize("store_backend", ["postgresql"], indirect=True)


def _sql(url: str, *statements: str) -> None:
    engine = create_engine(url, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as conn:
            for sql in statements:
                conn.exec_driver_sql(sql)
    finally:
        engine.dispose()


def _folder_naming(tmp_path: Path, url: str) -> Path:
    """A study folder as `init --db` leaves it, naming `url` (the store under test)."""
    folder = tmp_path / "study"
    (folder / "recordings").mkdir(parents=True)
    (folder / STORE_URL_FILE).write_text(f"# test\n{url}\n")
    return folder


# ---------------------------------------------------------------------------------------------------------------
# The folder and its URL


def test_init_with_db_keeps_the_store_on_the_server_and_no_password_in_the_folder(
    tmp_path: Path, store_backend, capsys, monkeypatch
) -> None:
    url = store_backend.empty_url(tmp_path)
    with_password = url.replace("studyapp@", "studyapp:s3cret-pw@")  # the test server trusts its socket
    folder = tmp_path / "site-a"
    code, out, err = cli(
        capsys,
        "init",
        "--study",
        folder,
        "--protocol",
        "canonical_motion",
        "--seed",
        3,
        "--db",
        with_password,
    )
    assert code == 0, err
    assert "password given in the URL was not kept" in out and "s3cret" not in out
    assert sorted(p.name for p in folder.iterdir()) == [
        "protocol.toml",
        "recordings",
        "reports",
        STORE_URL_FILE,
    ]
    assert not any("s3cret" in p.read_text() for p in folder.rglob("*") if p.is_file())
    recorded = [ln for ln in (folder / STORE_URL_FILE).read_text().splitlines() if not ln.startswith("#")]
    assert recorded == [redacted(url)] and make_url(recorded[0]).password is None
    add = ["participant", "add", "--study", folder, "--sex", "f", "--height-cm", 165, "--arm-length-cm", 70]
    assert cli(capsys, *add, "--virtual")[0] == 0
    with open_study(folder) as study:
        assert study.store.dialect == "postgresql" and len(schedule_rows(study, "P01")) == 28
    code, out, err = cli(capsys, "status", "--study", folder)
    assert code == 0 and "P01" in out, err


def test_init_defaults_to_studyapp_db_and_a_second_site_joins_the_same_study(
    tmp_path: Path, store_backend, capsys, monkeypatch
) -> None:
    monkeypatch.setenv("STUDYAPP_DB", store_backend.url)
    a, b = tmp_path / "site-a", tmp_path / "site-b"
    assert cli(capsys, "init", "--study", a, "--protocol", "canonical_motion", "--seed", 4)[0] == 0
    assert not (a / "study.db").exists() and (a / STORE_URL_FILE).is_file()
    code, _, err = cli(capsys, "init", "--study", b, "--protocol", "canonical_motion", "--seed", 4)
    assert code == 3 and "already holds a study" in err and "--join" in err and not b.exists()
    code, out, err = cli(capsys, "init", "--study", b, "--join")
    assert code == 0 and "joined study" in out, err
    assert (b / "protocol.toml").read_bytes() == (a / "protocol.toml").read_bytes()
    with open_study(a) as sa, open_study(b) as sb:
        enrol(sa, sex="m", height_cm=180, arm_length_cm=75, simulated=True, actor="site-a")
        assert sa.study_id == sb.study_id and schedule_rows(sb, "P01") == schedule_rows(sa, "P01")


def test_studyapp_db_must_name_the_folders_own_database(tmp_path: Path, store_backend, monkeypatch) -> None:
    create_study(tmp_path / "s", "canonical_motion", seed=1, actor="t", db=store_backend.url).close()
    other = store_backend.empty_url(tmp_path)
    monkeypatch.setenv("STUDYAPP_DB", other)
    with pytest.raises(UserError, match="belongs to"):
        open_study(tmp_path / "s")
    monkeypatch.setenv("STUDYAPP_DB", store_backend.url.replace("studyapp@", "studyapp:pw@"))
    open_study(tmp_path / "s").close()  # the same database, with a password: taken


def test_a_folder_with_both_stores_is_refused(tmp_path: Path, store_backend) -> None:
    create_study(tmp_path / "s", "canonical_motion", seed=1, actor="t", db=store_backend.url).close()
    (tmp_path / "s" / "study.db").write_bytes(b"")
    with pytest.raises(StateError, match=r"both study\.db and store\.url"):
        open_study(tmp_path / "s")


# ---------------------------------------------------------------------------------------------------------------
# Opening: what the server or the database is, told apart, nothing written


def _unreachable(tmp_path: Path, backend) -> str:
    return f"postgresql+psycopg://studyapp@/x?host={tmp_path / 'no-server-here'}"


def _no_database(tmp_path: Path, backend) -> str:
    return backend.server.url("no_such_database")


def _empty(tmp_path: Path, backend) -> str:
    return backend.empty_url(tmp_path)


def _foreign(tmp_path: Path, backend) -> str:
    url = backend.empty_url(tmp_path)
    _sql(url, "CREATE TABLE invoices (id integer primary key, total numeric)")
    return url


def _newer(tmp_path: Path, backend) -> str:
    create_study(tmp_path / "made", "canonical_motion", seed=1, actor="t", db=backend.url).close()
    _sql(backend.url, "UPDATE alembic_version SET version_num = '9999_from_the_future'")
    return backend.url


def _no_study_row(tmp_path: Path, backend) -> str:
    return backend.url  # this app's schema at head, no study in it


OPENING = {
    "unreachable server": (_unreachable, StateError, 3, "cannot reach the PostgreSQL server"),
    "no such database": (_no_database, NotAStudyError, 2, "no such database"),
    "empty database": (_empty, NotAStudyError, 2, "empty PostgreSQL database"),
    "another application's tables": (_foreign, NotAStudyError, 2, "another application's tables: invoices"),
    "newer revision": (_newer, NewerStoreError, 3, "newer studyapp"),
    "no study in it": (_no_study_row, NotAStudyError, 2, "holds no study"),
}


@pytest.mark.parametrize("case", list(OPENING))
def test_opening_says_what_the_database_is_and_changes_nothing(
    tmp_path: Path, store_backend, case: str, capsys, dump_store
) -> None:
    make, error, code, message = OPENING[case]
    url = make(tmp_path, store_backend)
    folder = _folder_naming(tmp_path, url)
    reachable = case not in ("unreachable server", "no such database")
    before = dump_store(folder) if reachable else None
    with pytest.raises(error, match=message):
        open_study(folder)
    got, _, err = cli(capsys, "status", "--study", folder)
    assert got == code and message in err and "Traceback" not in err and len(err.splitlines()) == 1, err
    if reachable:
        assert dump_store(folder) == before  # never migrated into, never written


def test_a_user_who_may_only_read_gets_a_read_only_study(
    tmp_path: Path, store_backend, capsys, dump_store, monkeypatch
) -> None:
    create_study(tmp_path / "s", "canonical_motion", seed=2, actor="t", db=store_backend.url).close()
    db = make_url(store_backend.url).database
    _sql(
        store_backend.url,
        "DO $$ BEGIN CREATE ROLE reader LOGIN; EXCEPTION WHEN duplicate_object THEN NULL; END $$",
        "GRANT SELECT ON ALL TABLES IN SCHEMA public TO reader",
    )
    folder = tmp_path / "s"
    before = dump_store(folder)
    monkeypatch.setenv("STUDYAPP_DB", store_backend.server.url(db, user="reader"))
    with open_study(folder) as study:
        assert study.store.readonly and "may only read" in study.store.readonly_why
        assert len(schedule_rows(study)) == 252  # reading works
        with pytest.raises(ReadOnlyStudyError, match="as a user that may write there"):
            enrol(study, sex="f", height_cm=160, arm_length_cm=66, simulated=True, actor="t")
    add = ["participant", "add", "--study", folder, "--sex", "f", "--height-cm", 160, "--arm-length-cm", 66]
    code, _, err = cli(capsys, *add, "--virtual")
    assert code == 3 and "read-only" in err, err
    assert dump_store(folder) == before


# ---------------------------------------------------------------------------------------------------------------
# Attempt locks across processes: advisory locks on the server


@pytest.fixture
def pg_study(tmp_path: Path, store_backend) -> StudyHandle:
    study = create_study(tmp_path / "study", "canonical_motion", seed=11, actor="t", db=store_backend.url)
    for _ in range(2):
        enrol(study, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="t")
    yield study
    study.close()


def test_a_runner_in_another_process_is_seen_alive_until_it_is_killed(pg_study: StudyHandle) -> None:
    trial = schedule_rows(pg_study, "P01")[0].trial_id
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from studyapp.study.attempts import open_attempt\nfrom studyapp.study.folders import open_study\n"
            "attempt, lock = open_attempt(open_study(sys.argv[1]), int(sys.argv[2]), backend='sim', actor='rig')\n"
            "print(attempt, flush=True)\n"
            "time.sleep(120)\n",
            str(pg_study.path),
            str(trial),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None
        attempt = int(child.stdout.readline())
        assert attempt_alive(pg_study, attempt)
        assert recover_interrupted(pg_study, actor="t") == []  # left alone: its runner is at work
        assert not list((pg_study.path / "recordings").glob(".a*.lock"))  # no lock files on PostgreSQL
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    deadline = time.monotonic() + 10  # the server ends the dead client's session as its socket closes
    while attempt_alive(pg_study, attempt) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not attempt_alive(pg_study, attempt)
    assert recover_interrupted(pg_study, actor="t") == [attempt]
    with pg_study.read() as s:
        a = s.get(Attempt, attempt)
        assert a.status == "interrupted" and a.trial.status == "pending"


# ---------------------------------------------------------------------------------------------------------------
# Two writers at once on one study


def _run_all(procs: list, results, timeout_s: float = 240) -> list:
    """Start the processes and return what each put on `results`; fail at once when one dies without a result."""
    import queue

    for p in procs:
        p.start()
    got: list = []
    deadline = time.monotonic() + timeout_s
    try:
        while len(got) < len(procs):
            try:
                got.append(results.get(timeout=0.5))
                continue
            except queue.Empty:
                pass
            dead = [p for p in procs if p.exitcode not in (None, 0)]
            assert not dead, (
                f"a writer process failed (exit codes {[p.exitcode for p in procs]}); see its stderr"
            )
            assert time.monotonic() < deadline, f"the writers did not finish in {timeout_s:g} s"
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    assert [p.exitcode for p in procs] == [0] * len(procs)
    return got


def _driver(folder: str, name: str, start, results) -> None:
    """A dry-run driver's store traffic, in its own process: every pending trial in schedule order, each opened
    with its lock, held a moment (the trial 'runs'), then concluded with a simulated outcome; a trial another
    driver has (running, or done already) is skipped."""
    from studyapp.attempt import AttemptEnd, SimulatedOutcome
    from studyapp.study.attempts import conclude_attempt, open_attempt
    from studyapp.study.folders import open_study
    from studyapp.study.schedule import schedule_rows

    ran, skipped = [], 0
    with open_study(Path(folder)) as study:
        trials = [r.trial_id for r in schedule_rows(study) if r.participant_id and r.status == "pending"]
        start.wait(timeout=60)  # a barrier: all have read the schedule, and go together
        for trial in trials:
            try:
                attempt, lock = open_attempt(study, trial, backend="sim", simulated=True, actor=name)
            except StateError:
                skipped += 1
                continue
            try:
                time.sleep(0.01)
                end = AttemptEnd(
                    termination_reason="dressing_complete",
                    outcome=SimulatedOutcome(
                        covered_arm_length_cm=35.0,
                        insertion_success=True,
                        ratings={"freedom_of_movement": 1, "comfort": 1},
                    ),
                )
                conclude_attempt(study, attempt, end, actor=name)
            finally:
                lock.close()
            ran.append((trial, attempt))
    results.put((name, ran, skipped))


def test_two_drivers_on_one_study_lose_nothing_and_never_run_a_trial_twice(pg_study: StudyHandle) -> None:
    pending = sorted(r.trial_id for r in schedule_rows(pg_study) if r.participant_id)
    assert len(pending) == 56  # two participants' trials
    ctx = multiprocessing.get_context("spawn")
    start, results = ctx.Barrier(2), ctx.Queue()
    drivers = [ctx.Process(target=_driver, args=(str(pg_study.path), n, start, results)) for n in ("A", "B")]
    reports = {name: (ran, skipped) for name, ran, skipped in _run_all(drivers, results)}
    ran = {name: dict(r) for name, (r, _) in reports.items()}
    assert ran["A"] and ran["B"], f"both drivers should have run trials: {reports}"
    # Never the same trial twice, and every trial run by exactly one of them.
    assert not set(ran["A"]) & set(ran["B"])
    assert sorted([*ran["A"], *ran["B"]]) == pending
    assert all(len(r) + s == len(pending) for r, s in reports.values())
    with pg_study.read() as s:
        attempts = s.query(Attempt).all()
        assert len(attempts) == len(pending)  # one attempt per trial: no second opened, none lost
        assert all(a.status == "completed" and a.accepted and a.number == 1 for a in attempts)
        assert {t.status for t in s.query(Trial).filter(Trial.id.in_(pending))} == {"completed"}
        by_attempt = {a.id: a for a in attempts}
        for name, trials in ran.items():
            assert all(
                by_attempt[a].trial_id == t and by_attempt[a].operator == name for t, a in trials.items()
            )
        # The audit trail has each driver's every change: the attempt's creation and its trial's
        # pending -> running -> completed, by the driver that made them.
        created = {
            e.row_id: e.actor
            for e in s.query(AuditEntry).filter_by(table_name="attempts", action="create").all()
        }
        assert created == {a: name for name, trials in ran.items() for a in trials.values()}
        steps: dict[int, list[tuple[str, str]]] = {}
        for e in (
            s.query(AuditEntry)
            .filter_by(table_name="trials", action="update", field="status")
            .order_by(AuditEntry.id)
        ):
            steps.setdefault(e.row_id, []).append((e.actor, e.new_value))
        for name, trials in ran.items():
            for t in trials:
                assert steps[t] == [(name, '"running"'), (name, '"completed"')], (t, steps[t])
    assert recover_interrupted(pg_study, actor="t") == []  # nothing left running


def test_two_writers_starting_one_trial_at_once_open_one_attempt(pg_study: StudyHandle) -> None:
    """The trial's row is locked before its status is read: of writers racing for one trial, one gets it and
    the others are told it is running (never an IntegrityError, never two attempts)."""
    trial = schedule_rows(pg_study, "P02")[0].trial_id
    ctx = multiprocessing.get_context("spawn")
    start, results = ctx.Barrier(3), ctx.Queue()
    racers = [
        ctx.Process(target=_racer, args=(str(pg_study.path), trial, f"r{i}", start, results))
        for i in range(3)
    ]
    outcomes = sorted(_run_all(racers, results))
    assert [o for o in outcomes if o.startswith("opened")] and len(outcomes) == 3
    assert sum(o.startswith("opened") for o in outcomes) == 1, outcomes
    assert all(o.startswith("opened") or "running right now" in o for o in outcomes), outcomes
    with pg_study.read() as s:
        assert s.query(Attempt).filter_by(trial_id=trial).count() == 1


def _racer(folder: str, trial: int, name: str, start, results) -> None:
    from studyapp.study.attempts import start_attempt
    from studyapp.study.folders import open_study

    with open_study(Path(folder)) as study:
        start.wait(timeout=60)  # a barrier: all have read the schedule, and go together
        try:
            results.put(f"opened {start_attempt(study, trial, backend='sim', simulated=True, actor=name)}")
        except Exception as exc:  # reported to the test, which says what was expected
            results.put(f"{type(exc).__name__}: {exc}")


def test_a_second_attempt_of_a_trial_waits_for_the_first_to_end(pg_study: StudyHandle) -> None:
    trial = schedule_rows(pg_study, "P01")[1].trial_id
    first = start_attempt(pg_study, trial, backend="sim", actor="a")
    with pytest.raises(StateError, match="running right now"):
        start_attempt(pg_study, trial, backend="sim", actor="b")
    assert recover_interrupted(pg_study, actor="t") == [first]  # nobody locked it: its runner is gone
    second = start_attempt(pg_study, trial, backend="sim", actor="b")
    with pg_study.read() as s:
        assert [a.number for a in s.get(Trial, trial).attempts] == [1, 2] and second > first


def test_a_writer_stuck_behind_another_gives_up_as_locked(pg_study: StudyHandle, monkeypatch) -> None:
    """As SQLite's busy timeout: a writer waiting on a row another transaction holds gives up after the lock
    timeout, and the error is the app's StoreLockedError (what the CLI prints), with nothing written."""
    from sqlalchemy.exc import OperationalError

    import studyapp.store.db as db
    from studyapp.errors import StoreLockedError

    monkeypatch.setattr(db, "PG_LOCK_TIMEOUT_MS", 300)
    trial = schedule_rows(pg_study, "P01")[2].trial_id
    holder = create_engine(pg_study.store.engine.url)
    try:
        with holder.connect() as conn, conn.begin():
            conn.exec_driver_sql(f"SELECT id FROM trials WHERE id = {trial} FOR UPDATE")
            with open_study(pg_study.path) as other:
                t0 = time.monotonic()
                with pytest.raises(OperationalError) as caught:
                    start_attempt(other, trial, backend="sim", actor="b")
                assert time.monotonic() - t0 < 5
        assert isinstance(db.classify_db_error(caught.value, pg_study.store.location), StoreLockedError)
    finally:
        holder.dispose()
    with pg_study.read() as s:
        assert s.query(Attempt).filter_by(trial_id=trial).count() == 0


def test_init_refuses_a_db_that_studyapp_db_contradicts(tmp_path: Path, store_backend, monkeypatch) -> None:
    monkeypatch.setenv("STUDYAPP_DB", store_backend.empty_url(tmp_path))
    with pytest.raises(UserError, match="every later command would take"):
        create_study(tmp_path / "s", "canonical_motion", seed=1, actor="t", db=store_backend.url)
    assert not (tmp_path / "s").exists()
