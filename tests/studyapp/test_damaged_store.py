"""A study folder whose store is not what it should be: not a study, damaged, newer than this app, read-only,
locked, or with an edited protocol. Every command says which, exits 2 or 3 without a traceback, and leaves
every file of the folder byte for byte as it was (an empty or foreign file is never migrated into)."""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from cli_support import cli, file_hashes, sqlite_dump

from studyapp.cli import main
from studyapp.study.attempts import finish_attempt, start_attempt
from studyapp.study.folders import open_study
from studyapp.study.schedule import schedule_rows


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A study with P01 enrolled and one attempt awaiting its outcome (copied for each test)."""
    d = tmp_path_factory.mktemp("template") / "s"
    assert main(["init", "--study", str(d), "--protocol", "canonical_motion", "--seed", "5"]) == 0
    add = [
        "participant",
        "add",
        "--study",
        str(d),
        "--sex",
        "m",
        "--height-cm",
        "180",
        "--arm-length-cm",
        "76",
    ]
    assert main(add) == 0
    with open_study(d) as s:
        a = start_attempt(s, schedule_rows(s, "P01")[0].trial_id, backend="real", actor="op")
        finish_attempt(s, a, termination_reason="stall", actor="op")
    return d


@pytest.fixture
def study(template: Path, tmp_path: Path) -> Path:
    d = tmp_path / "s"
    shutil.copytree(template, d)
    return d


# Every command that opens a study, reading and writing ones alike.
COMMANDS = {
    "status": ["status"],
    "schedule": ["schedule"],
    "participant list": ["participant", "list"],
    "participant add": ["participant", "add", "--sex", "f", "--height-cm", "160", "--arm-length-cm", "66"],
    "withdraw": ["participant", "withdraw", "P01", "--reason", "asked to stop"],
    "outcome enter": [
        "outcome",
        "enter",
        "--attempt",
        "1",
        "--covered-arm-cm",
        "40",
        "--inserted",
        "yes",
        "--freedom",
        "0",
        "--comfort",
        "1",
    ],
    "history": ["outcome", "history"],
    "export": ["export", "--out", "{tmp}/t.csv"],
    "verify": ["verify"],
    "dryrun": ["dryrun", "--limit", "1"],
    "protocol restore": ["protocol", "restore"],
}


def command(name: str, study: Path, tmp: Path) -> list[str]:
    argv = [a.replace("{tmp}", str(tmp)) for a in COMMANDS[name]]
    at = 2 if argv[0] in ("participant", "outcome", "protocol") else 1
    return [*argv[:at], "--study", str(study), *argv[at:]]


def _foreign(db: Path) -> None:
    db.unlink()
    con = sqlite3.connect(db)
    con.executescript(
        "CREATE TABLE notes (id INTEGER PRIMARY KEY, body TEXT); INSERT INTO notes VALUES (1, 'x');"
    )
    con.close()


def _empty_sqlite(db: Path) -> None:
    db.unlink()
    con = sqlite3.connect(db)
    con.execute("PRAGMA user_version = 3")  # a valid database file with no tables at all
    con.close()


def _alembic_of_another_app(db: Path) -> None:
    db.unlink()
    con = sqlite3.connect(db)
    con.executescript(
        "CREATE TABLE alembic_version (version_num VARCHAR(32)); INSERT INTO alembic_version VALUES ('abc');"
    )
    con.close()


def _corrupt_page(db: Path) -> None:
    data = bytearray(db.read_bytes())
    data[4096 * 5 : 4096 * 5 + 3000] = b"\xff" * 3000
    db.write_bytes(bytes(data))


def _newer(db: Path) -> None:
    con = sqlite3.connect(db)
    con.execute("UPDATE alembic_version SET version_num = '0042_from_the_future'")
    con.commit()
    con.close()


def _no_study_row(db: Path) -> None:
    from studyapp.store.db import open_store

    fresh = db.with_name("fresh.db")
    open_store(fresh, create=True).close()  # this app's schema at head, but no study in it
    os.replace(fresh, db)


# name -> (how to damage study.db, exit code, what the message must say)
DAMAGE = {
    "zero bytes": (lambda db: db.write_bytes(b""), 2, "empty file (0 bytes)"),
    "foreign sqlite": (_foreign, 2, "another application's tables: notes"),
    "sqlite without tables": (_empty_sqlite, 2, "empty SQLite database"),
    "another app's alembic": (_alembic_of_another_app, 2, "another application"),
    "no study row": (_no_study_row, 2, "holds no study"),
    "random bytes": (lambda db: db.write_bytes(os.urandom(len(db.read_bytes()))), 3, "is damaged"),
    "text file": (lambda db: db.write_text("id,name\n1,x\n"), 3, "is damaged"),
    "header only": (lambda db: db.write_bytes(db.read_bytes()[:100]), 3, "is damaged (truncated"),
    "first page only": (lambda db: db.write_bytes(db.read_bytes()[:4096]), 3, "is damaged (truncated"),
    "truncated half": (
        lambda db: db.write_bytes(db.read_bytes()[: len(db.read_bytes()) // 2]),
        3,
        "truncated",
    ),
    "corrupt page": (_corrupt_page, 3, "is damaged"),
    "newer revision": (_newer, 3, "newer studyapp"),
}


@pytest.mark.parametrize("kind", list(DAMAGE))
@pytest.mark.parametrize("name", list(COMMANDS))
def test_a_store_that_is_not_a_readable_study_is_refused_untouched(
    study: Path, tmp_path: Path, capsys, kind: str, name: str
) -> None:
    damage, code, message = DAMAGE[kind]
    damage(study / "study.db")
    before = file_hashes(study)
    got, _out, err = cli(capsys, *command(name, study, tmp_path))
    assert got == code, (kind, name, err)
    assert "Traceback" not in err and err.count("\n") == 1, err
    assert message in err, err
    if code == 3 and "damaged" in message:
        assert "backup" in err and "recordings" in err and "intact" in err
    assert file_hashes(study) == before, f"{name} changed a {kind} study folder"
    assert not (tmp_path / "t.csv").exists()


def test_a_zero_byte_store_is_never_migrated_into(study: Path, capsys) -> None:
    db = study / "study.db"
    db.write_bytes(b"")
    for name in COMMANDS:
        cli(capsys, *command(name, study, study.parent))
        assert db.stat().st_size == 0, name
    assert sorted(p.name for p in study.iterdir()) == ["protocol.toml", "recordings", "reports", "study.db"]


def test_a_good_store_opens_and_reading_leaves_it_byte_for_byte(study: Path, tmp_path: Path, capsys) -> None:
    before, rows = file_hashes(study), sqlite_dump(study)
    for name in ("status", "schedule", "participant list", "history", "verify", "export"):
        got, _out, err = cli(capsys, *command(name, study, tmp_path))
        assert got == 0, (name, err)
    assert file_hashes(study) == before and sqlite_dump(study) == rows
    assert (tmp_path / "t.csv").is_file()


# -- locked ------------------------------------------------------------------------------------------------------


@pytest.fixture
def short_busy_timeout(monkeypatch):
    import studyapp.store.db as db

    monkeypatch.setattr(db, "BUSY_TIMEOUT_MS", 300)


@pytest.mark.parametrize("name", ["participant add", "withdraw", "outcome enter"])
def test_a_store_locked_by_another_writer_is_reported_as_locked(
    study: Path, tmp_path: Path, capsys, short_busy_timeout, name: str
) -> None:
    other = sqlite3.connect(study / "study.db", isolation_level=None)
    other.execute("BEGIN IMMEDIATE")  # another process's write transaction, held
    try:
        before, rows = file_hashes(study), sqlite_dump(study)
        got, _out, err = cli(capsys, *command(name, study, tmp_path))
        assert got == 3 and "Traceback" not in err and err.count("\n") == 1, err
        assert "locked by another process" in err and "Try again" in err
        assert file_hashes(study) == before and sqlite_dump(study) == rows
        # reading goes on beside the writer (WAL): status still works
        got, out, err = cli(capsys, *command("status", study, tmp_path))
        assert got == 0 and "trials 252" in out, err
    finally:
        other.execute("ROLLBACK")
        other.close()
    got, _out, err = cli(capsys, *command(name, study, tmp_path))
    assert got == 0, err  # once the other writer is gone the same command works


def test_a_store_held_exclusively_is_reported_as_locked_even_for_reading(
    study: Path, tmp_path: Path, capsys, short_busy_timeout
) -> None:
    other = sqlite3.connect(study / "study.db", isolation_level=None)
    other.execute("PRAGMA locking_mode = EXCLUSIVE")
    other.execute("BEGIN EXCLUSIVE")
    other.execute("UPDATE participants SET handedness = 'left' WHERE pseudonym = 'P01'")  # takes the lock
    try:
        for name in ("status", "schedule", "participant add"):
            got, _out, err = cli(capsys, *command(name, study, tmp_path))
            assert got == 3 and "Traceback" not in err and "locked" in err, (name, err)
    finally:
        other.execute("ROLLBACK")
        other.close()


# -- read-only ---------------------------------------------------------------------------------------------------

_RUN_IN_NS = r"""
import contextlib, io, json, sys, traceback
from studyapp.cli import main
results = []
for argv in json.loads(sys.argv[1]):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code
        except BaseException:
            traceback.print_exc(file=err)
            code = 1
    results.append([code, out.getvalue(), err.getvalue()])
print(json.dumps(results))
"""


def _read_only(folder: Path, argvs: list[list[str]]) -> list[tuple[int, str, str]]:
    """Run CLI commands in a mount namespace where `folder` is a read-only bind mount (EROFS for every write)."""
    script = 'mount --bind "$1" "$1" && mount -o remount,bind,ro "$1" && exec "$2" -c "$3" "$4"'
    done = subprocess.run(
        [
            "unshare",
            "-rm",
            "sh",
            "-c",
            script,
            "sh",
            str(folder),
            sys.executable,
            _RUN_IN_NS,
            json.dumps(argvs),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return [tuple(r) for r in json.loads(done.stdout.strip().splitlines()[-1])]


@pytest.fixture(scope="module")
def read_only_mounts(tmp_path_factory) -> None:
    probe = tmp_path_factory.mktemp("ro_probe")
    try:
        ok = subprocess.run(
            [
                "unshare",
                "-rm",
                "sh",
                "-c",
                f"mount --bind {probe} {probe} && mount -o remount,bind,ro {probe}",
            ],
            capture_output=True,
            timeout=30,
        )
    except (FileNotFoundError, subprocess.TimeoutExpired):
        pytest.skip("no unshare here")
    if ok.returncode != 0:
        pytest.skip(f"cannot make a read-only mount here: {ok.stderr.decode().strip()}")


def test_a_read_only_study_folder_reads_and_refuses_writes_by_name(
    study: Path, tmp_path: Path, read_only_mounts
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    before, rows = file_hashes(study), sqlite_dump(study)
    reading = ["status", "schedule", "participant list", "history", "verify", "export"]
    writing = ["participant add", "withdraw", "outcome enter", "protocol restore"]
    (study / "protocol.toml").write_text("edited")  # so that restore has something to write
    before, rows = file_hashes(study), sqlite_dump(study)
    results = _read_only(study, [command(n, study, out) for n in reading + writing])
    for name, (code, _stdout, err) in zip(reading + writing, results, strict=True):
        assert "Traceback" not in err, (name, err)
        if name in reading:
            assert code == 0, (name, err)
        else:
            assert code == 3 and err.count("\n") == 1 and "read-only" in err, (name, err)
    assert "[read-only folder]" in results[0][1]
    assert (out / "t.csv").is_file()  # an export from a read-only study to a writable place works
    assert file_hashes(study) == before and sqlite_dump(study) == rows


def test_a_dry_run_of_a_read_only_study_is_refused_by_name(tmp_path: Path, capsys, read_only_mounts) -> None:
    d = tmp_path / "fresh"  # nobody enrolled: the dry-run would enrol virtual participants, which is a write
    assert cli(capsys, "init", "--study", d, "--protocol", "capability", "--seed", "2")[0] == 0
    before, rows = file_hashes(d), sqlite_dump(d)
    [(code, _out, err)] = _read_only(d, [["dryrun", "--study", str(d), "--limit", "1"]])
    assert code == 3 and "Traceback" not in err and "read-only" in err, err
    assert file_hashes(d) == before and sqlite_dump(d) == rows


def test_export_to_a_read_only_file_system_is_refused(study: Path, tmp_path: Path, read_only_mounts) -> None:
    target = tmp_path / "ro_out"
    target.mkdir()
    before = file_hashes(study)
    [(code, _out, err)] = _read_only(
        target, [["export", "--study", str(study), "--out", str(target / "t.csv")]]
    )
    assert code == 2 and "Traceback" not in err and "cannot be written" in err, err
    assert list(target.iterdir()) == [] and file_hashes(study) == before


def test_a_read_only_store_with_unfolded_wal_is_refused_rather_than_read_stale(
    study: Path, tmp_path: Path, read_only_mounts
) -> None:
    # a writer killed before its WAL was folded into the store: reading the store alone would miss its changes
    con = sqlite3.connect(study / "study.db", isolation_level=None)
    con.execute("PRAGMA wal_autocheckpoint = 0")
    con.execute("UPDATE participants SET handedness = 'right'")
    db_then, wal_then = (study / "study.db").read_bytes(), (study / "study.db-wal").read_bytes()
    con.close()  # folds the WAL in and removes it; put the killed writer's state back
    (study / "study.db").write_bytes(db_then)
    (study / "study.db-wal").write_bytes(wal_then)
    before = file_hashes(study)
    [(code, _out, err)] = _read_only(study, [command("status", study, tmp_path)])
    assert code == 3 and "Traceback" not in err and "study.db-wal" in err, err
    assert file_hashes(study) == before


# -- protocol.toml against the frozen sha256 -------------------------------------------------------------------


def _edit_participants(p: Path) -> None:
    text = p.read_text()
    assert "participants = 9" in text
    p.write_text(text.replace("participants = 9", "participants = 8"))


PROTOCOL_EDITS = {
    "participants 9 -> 8": (_edit_participants, "was changed"),
    "a comment added": (lambda p: p.write_text(p.read_text() + "\n# tweaked\n"), "was changed"),
    "line endings": (lambda p: p.write_bytes(p.read_bytes().replace(b"\n", b"\r\n")), "was changed"),
    "emptied": (lambda p: p.write_bytes(b""), "was changed"),
    "deleted": (lambda p: p.unlink(), "is missing"),
    "a folder instead": (lambda p: (p.unlink(), p.mkdir()), "is a folder"),
}


@pytest.mark.parametrize("edit", list(PROTOCOL_EDITS))
def test_an_edited_or_missing_protocol_stops_trials_and_says_how_to_get_it_back(
    study: Path, tmp_path: Path, capsys, edit: str
) -> None:
    change, message = PROTOCOL_EDITS[edit]
    change(study / "protocol.toml")
    before, rows = file_hashes(study), sqlite_dump(study)
    got, _out, err = cli(capsys, *command("dryrun", study, tmp_path))
    assert got == 3 and "Traceback" not in err and err.count("\n") == 1, err
    assert "protocol.toml" in err and message in err and "studyapp protocol restore" in err
    assert file_hashes(study) == before and sqlite_dump(study) == rows
    # the one gate every trial passes (what `run` meets as well): no attempt is opened
    from studyapp.errors import ProtocolChangedError

    with open_study(study) as s:
        trial = schedule_rows(s, "P01")[1].trial_id
        with pytest.raises(ProtocolChangedError, match=r"protocol\.toml"):
            start_attempt(s, trial, backend="sim", actor="t")
    assert sqlite_dump(study) == rows
    got, out, _ = cli(capsys, *command("status", study, tmp_path))
    assert got == 0 and "PROTOCOL CHANGED" in out
    if edit == "a folder instead":
        return  # restore refuses to remove a folder it did not write; the user moves it
    got, out, err = cli(capsys, *command("protocol restore", study, tmp_path))
    assert got == 0, err
    with open_study(study) as s:
        frozen = s.protocol.text
    assert (study / "protocol.toml").read_bytes() == frozen.encode()
    kept = sorted(study.glob("protocol.toml.edited-*"))
    assert len(kept) == (0 if edit == "deleted" else 1)
    got, out, _ = cli(capsys, *command("status", study, tmp_path))
    assert got == 0 and "PROTOCOL CHANGED" not in out
    with open_study(study) as s:
        from studyapp.study.folders import check_protocol_file

        check_protocol_file(s)  # passes again


def test_protocol_diff_shows_the_edit(study: Path, capsys) -> None:
    _edit_participants(study / "protocol.toml")
    got, out, _ = cli(capsys, "protocol", "diff", "--study", study)
    assert got == 1 and "-participants = 9" in out and "+participants = 8" in out
    cli(capsys, "protocol", "restore", "--study", study)
    got, out, _ = cli(capsys, "protocol", "diff", "--study", study)
    assert got == 0 and "is the frozen protocol" in out


@pytest.mark.parametrize(
    "path_kind", ["missing folder", "a file", "folder without store", "store is a folder"], ids=str
)
def test_a_path_that_is_not_a_study_folder_is_refused(tmp_path: Path, capsys, path_kind: str) -> None:
    p = tmp_path / "x"
    if path_kind == "a file":
        p.write_text("hello")
    elif path_kind == "folder without store":
        p.mkdir()
    elif path_kind == "store is a folder":
        (p / "study.db").mkdir(parents=True)
    before = file_hashes(tmp_path)
    got, _out, err = cli(capsys, "status", "--study", p)
    assert got == 2 and "Traceback" not in err and err.count("\n") == 1 and str(p) in err, err
    assert file_hashes(tmp_path) == before
