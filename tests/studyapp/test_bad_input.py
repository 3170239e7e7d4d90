"""Bad input through the CLI: each case exits 2 or 3 with one line naming what is wrong, prints no traceback,
and leaves every file of the study folder and the store's logical content exactly as they were."""

from __future__ import annotations

import hashlib
import math
import sqlite3
from pathlib import Path

import pytest
from cli_support import cli

from studyapp.export import COLUMNS, IDENTIFYING
from studyapp.study.attempts import finish_attempt, start_attempt
from studyapp.study.folders import open_study
from studyapp.study.schedule import schedule_rows


def snapshot(folder: Path) -> tuple[dict[str, str], list[str]]:
    """(sha256 of every file and folder name under `folder`, every row of the store as SQL): equal iff unchanged.

    Files are hashed first: the dump's own connection leaves nothing behind once closed.
    """
    files = {
        str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir")
        for p in sorted(folder.rglob("*"))
    }
    con = sqlite3.connect(folder / "study.db")
    try:
        dump = list(con.iterdump())
    finally:
        con.close()
    return files, dump


def assert_refused(capsys, folder: Path | None, argv: list, code: int, message: str) -> str:
    before = snapshot(folder) if folder is not None else None
    got, _out, err = cli(capsys, *argv)
    assert got == code, (argv, got, err)
    assert "Traceback" not in err and err.count("\n") == 1, err
    assert message in err, err
    if folder is not None:
        assert snapshot(folder) == before, f"{argv} changed the study folder"
    return err


@pytest.fixture
def study(tmp_path: Path, capsys) -> Path:
    """A study with P01 (real) enrolled, one attempt awaiting its outcome and one completed."""
    d = tmp_path / "s"
    assert cli(capsys, "init", "--study", d, "--protocol", "canonical_motion", "--seed", "3")[0] == 0
    add = ["participant", "add", "--study", d, "--sex", "f", "--height-cm", "165", "--arm-length-cm", "70"]
    assert cli(capsys, *add)[0] == 0
    with open_study(d) as s:
        t1, t2 = (r.trial_id for r in schedule_rows(s, "P01")[:2])
        for t in (t1, t2):
            a = start_attempt(s, t, backend="real", actor="op")
            finish_attempt(s, a, termination_reason="dressing_complete", actor="op")
    enter = [
        "outcome",
        "enter",
        "--study",
        d,
        "--attempt",
        "2",
        "--covered-arm-cm",
        "60",
        "--inserted",
        "yes",
    ]
    assert cli(capsys, *enter, "--freedom", "0", "--comfort", "1")[0] == 0
    return d


HEADER = (",".join(c for c in COLUMNS if c not in IDENTIFYING) + "\n").encode()  # what `export` writes
NON_FINITE = ["nan", "NaN", "inf", "-inf", "infinity", "1e999"]


@pytest.mark.parametrize("value", [*NON_FINITE, "-1", "-0.001", "70.5", "1e6"])
def test_outcome_enter_refuses_a_number_that_is_not_a_length(study: Path, capsys, value: str) -> None:
    argv = [
        "outcome",
        "enter",
        "--study",
        study,
        "--attempt",
        "1",
        f"--covered-arm-cm={value}",
        "--inserted",
        "yes",
    ]
    err = assert_refused(capsys, study, [*argv, "--freedom", "0", "--comfort", "0"], 2, "covered")
    if value.lower() in ("nan", "inf", "-inf", "infinity", "1e999"):
        assert "finite" in err


@pytest.mark.parametrize("value", [*NON_FINITE, "-2", "71", "abc", ""])
def test_outcome_edit_refuses_the_same_numbers_as_entry(study: Path, capsys, value: str) -> None:
    argv = ["outcome", "edit", "--study", study, "--attempt", "2", "--field", "covered_arm_length_cm"]
    assert_refused(capsys, study, [*argv, f"--value={value}", "--reason", "typo"], 2, "covered")


@pytest.mark.parametrize("value", ["banana", "", "interrupted", "DRESSING_COMPLETE", "dressing complete"])
def test_outcome_edit_accepts_only_known_termination_reasons(study: Path, capsys, value: str) -> None:
    argv = ["outcome", "edit", "--study", study, "--attempt", "2", "--field", "termination_reason"]
    err = assert_refused(
        capsys,
        study,
        [*argv, f"--value={value}", "--reason", "typo"],
        2,
        "--value: the termination reason must be one of",
    )
    assert "dressing_complete" in err and "step_cap" in err  # it lists what it would take


def test_outcome_edit_of_a_known_termination_reason_still_works(study: Path, capsys) -> None:
    argv = ["outcome", "edit", "--study", study, "--attempt", "2", "--field", "termination_reason"]
    code, out, err = cli(capsys, *argv, "--value", "stall", "--reason", "video review")
    assert code == 0, err
    assert "dressing_complete -> stall" in out


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("comfort", "6"),
        ("comfort", "-1"),
        ("comfort", "1.5"),
        ("freedom_of_movement", "nan"),
        ("comfort", ""),
    ],
)
def test_outcome_edit_refuses_rating_levels_out_of_range(study: Path, capsys, field: str, value: str) -> None:
    argv = ["outcome", "edit", "--study", study, "--attempt", "2", "--field", field, f"--value={value}"]
    label = {"comfort": "comfort", "freedom_of_movement": "freedom of movement"}[field]
    assert_refused(capsys, study, [*argv, "--reason", "typo"], 2, f"--value: {label} must be")


@pytest.mark.parametrize(
    ("flag", "value"),
    [("--height-cm", "nan"), ("--height-cm", "inf"), ("--arm-length-cm", "nan"), ("--arm-length-cm", "-inf")],
)
def test_enrolment_refuses_non_finite_body_measures(study: Path, capsys, flag: str, value: str) -> None:
    measures = {"--height-cm": "165", "--arm-length-cm": "70", flag: value}
    argv = ["participant", "add", "--study", study, "--sex", "f", *(f"{k}={v}" for k, v in measures.items())]
    assert_refused(capsys, study, argv, 2, flag)


@pytest.mark.parametrize("limit", ["0", "-1"])
def test_history_limit_must_be_positive(study: Path, capsys, limit: str) -> None:
    assert_refused(capsys, study, ["outcome", "history", "--study", study, f"--limit={limit}"], 2, "--limit")


@pytest.mark.parametrize("seed", [str(2**63), str(2**64 + 5), "-1", "-9223372036854775809"])
def test_a_seed_outside_the_schedules_range_is_refused(tmp_path: Path, capsys, seed: str) -> None:
    target = tmp_path / "new"
    assert_refused(
        capsys, None, ["init", "--study", target, "--protocol", "capability", f"--seed={seed}"], 2, "--seed"
    )
    assert not target.exists() and list(tmp_path.iterdir()) == []
    assert_refused(capsys, None, ["protocol", "check", "capability", f"--seed={seed}"], 2, "--seed")


def test_the_largest_seed_in_range_is_accepted(tmp_path: Path, capsys) -> None:
    code, _, err = cli(capsys, "protocol", "check", "capability", "--seed", str(2**63 - 1))
    assert code == 0, err


def test_init_into_a_path_under_a_file_is_refused(tmp_path: Path, capsys) -> None:
    f = tmp_path / "afile"
    f.write_text("x")
    assert_refused(
        capsys, None, ["init", "--study", f / "s", "--protocol", "capability", "--seed", "1"], 2, "afile"
    )
    assert f.read_text() == "x" and [p.name for p in tmp_path.iterdir()] == ["afile"]


# -- export ------------------------------------------------------------------------------------------------------


def test_export_into_proc_is_refused(study: Path, capsys) -> None:
    assert_refused(capsys, study, ["export", "--study", study, "--out", "/proc/trials.csv"], 2, "/proc")


def test_export_onto_a_folder_is_refused_and_writes_nothing(study: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    (out / "t.csv").mkdir(parents=True)
    assert_refused(capsys, study, ["export", "--study", study, "--out", out / "t.csv"], 2, "is a folder")
    (out / "t.csv").rmdir()
    (out / "u.meta.json").mkdir()  # the dictionary's path in the way: not even the CSV is written
    assert_refused(capsys, study, ["export", "--study", study, "--out", out / "u.csv"], 2, "u.meta.json")
    assert sorted(p.name for p in out.iterdir()) == ["u.meta.json"]


def test_export_under_a_file_is_refused(study: Path, tmp_path: Path, capsys) -> None:
    f = tmp_path / "plain"
    f.write_text("")
    assert_refused(capsys, study, ["export", "--study", study, "--out", f / "t.csv"], 2, "is a file")


# -- report ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "is empty"),
        (b"\n\n", "is empty"),
        (HEADER, "no trial rows"),
        (HEADER.replace(b"\n", b"\r\n"), "no trial rows"),
        (bytes(range(256)) * 8, "not a text CSV"),
        (b"\x89PNG\r\n\x1a\n" + b"\x00\xff" * 300, "not a text CSV"),
        (b'a,b\n"unterminated\n', "cannot be read"),
    ],
    ids=["empty", "blank lines", "header only", "header only CRLF", "bytes", "png", "unterminated quote"],
)
def test_report_refuses_an_unreadable_trial_table(
    tmp_path: Path, capsys, content: bytes, message: str
) -> None:
    table = tmp_path / "t.csv"
    table.write_bytes(content)
    out = tmp_path / "rep"
    got, _o, err = cli(capsys, "report", "--trials", table, "--out", out)
    assert got == 2 and "Traceback" not in err and err.count("\n") == 1, err
    assert message in err and "t.csv" in err, err
    assert not out.exists() and table.read_bytes() == content


def test_report_refuses_a_folder_as_the_trial_table(tmp_path: Path, capsys) -> None:
    (tmp_path / "t.csv").mkdir()
    assert_refused(
        capsys, None, ["report", "--trials", tmp_path / "t.csv", "--out", tmp_path / "r"], 2, "folder"
    )


# -- demonstrations ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--max-steps", "0", "--max-steps"),
        ("--max-steps", "-3", "--max-steps"),
        ("--max-steps", "501", "--max-steps"),
        ("--episodes", "0", "--episodes"),
        ("--num-points", "0", "--num-points"),
        ("--seed", "-1", "--seed"),
    ],
)
def test_demos_record_refuses_bad_numbers_before_recording(
    tmp_path: Path, capsys, flag: str, value: str, message: str
) -> None:
    args = {"--episodes": "1", "--out": str(tmp_path / "demos"), flag: value}
    argv = ["demos", "record", *(f"{k}={v}" for k, v in args.items())]
    assert_refused(capsys, None, argv, 2, message)
    assert not (tmp_path / "demos").exists()


def test_demos_max_steps_zero_is_not_read_as_the_default(tmp_path: Path) -> None:
    from studyapp.demos import record_sim_demos
    from studyapp.errors import UserError

    with pytest.raises(UserError, match="--max-steps"):
        record_sim_demos(tmp_path / "d", 1, max_steps=0)


def test_a_demonstration_store_path_that_is_a_file_is_refused(tmp_path: Path, capsys) -> None:
    f = tmp_path / "demos.zarr"
    f.write_bytes(b"not a store")
    assert_refused(capsys, None, ["demos", "record", "--episodes", "1", "--out", f], 2, "is a file")
    assert_refused(capsys, None, ["demos", "record", "--episodes", "1", "--out", f / "x"], 2, "is a file")
    assert_refused(capsys, None, ["demos", "info", f], 2, "is a file")
    assert f.read_bytes() == b"not a store"


@pytest.mark.parametrize("index", ["{", "", "[]", '{"format": 1}'])
def test_demos_info_on_a_damaged_index_is_refused(tmp_path: Path, capsys, index: str) -> None:
    d = tmp_path / "store"
    d.mkdir()
    (d / "index.json").write_text(index)
    assert_refused(capsys, None, ["demos", "info", d], 2, "not a readable demonstration store")


# -- checkpoints -------------------------------------------------------------------------------------------------


def _checkpoint_cases(tmp_path: Path) -> dict[str, bytes]:
    import torch

    from policies.checkpoint import save_checkpoint

    good = tmp_path / "good.pt"
    save_checkpoint(good, {"method": "dp3", "method_config": {}, "weights": torch.zeros(64)})
    data = good.read_bytes()
    torch.save([1, 2, 3], tmp_path / "list.pt")
    return {
        "empty": b"",
        "garbage": bytes(range(256)) * 16,
        "text": b"this is not a checkpoint\n",
        "truncated": data[: len(data) // 2],
        "header only": data[:64],
        "a list, not a checkpoint": (tmp_path / "list.pt").read_bytes(),
    }


@pytest.mark.parametrize(
    "case", ["empty", "garbage", "text", "truncated", "header only", "a list, not a checkpoint"]
)
@pytest.mark.parametrize("action", ["info", "bundle"])
def test_a_damaged_checkpoint_is_refused(tmp_path: Path, capsys, case: str, action: str) -> None:
    content = _checkpoint_cases(tmp_path)[case]
    bad = tmp_path / "bad.pt"
    bad.write_bytes(content)
    to = tmp_path / "bundle"
    argv = ["checkpoint", action, bad, *(["--to", to] if action == "bundle" else [])]
    assert_refused(capsys, None, argv, 2, "bad.pt")
    assert bad.read_bytes() == content and not to.exists()


def test_load_checkpoint_raises_one_error_for_any_damaged_file(tmp_path: Path) -> None:
    from policies.checkpoint import load_checkpoint

    for name, content in _checkpoint_cases(tmp_path).items():
        p = tmp_path / f"{name}.bin"
        p.write_bytes(content)
        with pytest.raises(ValueError, match="checkpoint"):
            load_checkpoint(p)
    assert load_checkpoint(tmp_path / "good.pt")["method"] == "dp3"  # the real one still loads
    assert math.isfinite(float(load_checkpoint(tmp_path / "good.pt")["weights"].sum()))


def test_a_checkpoint_path_that_is_a_folder_is_refused(tmp_path: Path, capsys) -> None:
    assert_refused(capsys, None, ["checkpoint", "info", tmp_path], 2, "is a folder")


# -- the CLI's one translation point -----------------------------------------------------------------------------


def test_a_command_module_that_does_not_import_fails_loudly(monkeypatch, tmp_path: Path) -> None:
    import studyapp.cli as cli_module

    monkeypatch.setattr(
        cli_module, "COMMAND_MODULES", [*cli_module.COMMAND_MODULES, "studyapp.cli.no_such_face"]
    )
    with pytest.raises(ModuleNotFoundError, match="no_such_face"):
        cli_module.build_parser()
    broken = tmp_path / "broken_face.py"
    broken.write_text("import a_library_that_is_not_installed\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cli_module, "COMMAND_MODULES", ["broken_face"])
    with pytest.raises(ModuleNotFoundError, match="a_library_that_is_not_installed"):
        cli_module.build_parser()


@pytest.mark.parametrize(
    ("exc", "kind", "fragment"),
    [
        (sqlite3.OperationalError("database is locked"), "StoreLockedError", "locked by another process"),
        (sqlite3.DatabaseError("file is not a database"), "DamagedStoreError", "backup"),
        (sqlite3.DatabaseError("database disk image is malformed"), "DamagedStoreError", "intact"),
        (sqlite3.OperationalError("attempt to write a readonly database"), "ReadOnlyStudyError", "read-only"),
        (sqlite3.IntegrityError("CHECK constraint failed: ratio_range"), "StateError", "nothing was written"),
        (OSError(28, "No space left on device", "/x/t.csv"), "StateError", "/x/t.csv"),
        (PermissionError(13, "Permission denied", "/x/t.csv"), "UserError", "/x/t.csv"),
        (OSError(30, "Read-only file system", "/x/t.csv"), "UserError", "Read-only file system"),
        (IsADirectoryError(21, "Is a directory", "/x/t.csv"), "UserError", "Is a directory"),
    ],
)
def test_expected_failures_become_the_apps_errors(exc: Exception, kind: str, fragment: str) -> None:
    from studyapp.cli import translate_error

    err = translate_error(exc)
    assert type(err).__name__ == kind and fragment in str(err)


@pytest.mark.parametrize("exc", [RuntimeError("a bug"), KeyError("x"), ValueError("y"), OSError("no errno")])
def test_a_bug_is_not_dressed_up_as_an_error_message(exc: Exception) -> None:
    from studyapp.cli import translate_error

    assert translate_error(exc) is None  # main() re-raises it: a traceback to report


# ---------------------------------------------------------------------------------------------------------------
# The last bad inputs (issue 29): ids no row could have, a full disk under an export, a consent date in the
# future, and writes on a study whose protocol file was changed.

IMPOSSIBLE_IDS = ["99999999999999999999", str(2**63), "-1", "0"]  # past SQLite's INTEGER, negative, zero
OUTCOME_ARGS = {
    "enter": ["--covered-arm-cm", "60", "--inserted", "yes", "--freedom", "0", "--comfort", "1"],
    "edit": ["--field", "comfort", "--value", "2", "--reason", "typo"],
    "stop": ["--why", "mistake"],
}


@pytest.mark.parametrize("attempt", IMPOSSIBLE_IDS)
@pytest.mark.parametrize("command", sorted(OUTCOME_ARGS))
def test_an_attempt_id_no_row_could_have_is_refused(study: Path, capsys, command: str, attempt: str) -> None:
    argv = ["outcome", command, "--study", study, f"--attempt={attempt}", *OUTCOME_ARGS[command]]
    assert_refused(capsys, study, argv, 2, f"no attempt {attempt} in this study")


def test_export_onto_a_full_disk_writes_none_of_its_files_and_names_the_path(
    study: Path, tmp_path: Path, capsys, monkeypatch
) -> None:
    import errno
    import os

    import studyapp.export as export

    out = tmp_path / "out"
    out.mkdir()
    assert cli(capsys, "export", "--study", study, "--out", out / "t.csv")[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real_fsync, synced = os.fsync, []

    def fsync(fd: int) -> None:  # the disk is full from the second file on
        synced.append(fd)
        if len(synced) >= 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(export.os, "fsync", fsync)
    argv = ["export", "--study", study, "--out", out / "t.csv"]
    err = assert_refused(capsys, study, argv, 3, f"{out / 't.dictionary.md'}: No space left on device")
    assert "nothing was exported" in err
    assert {
        p.name: p.read_bytes() for p in out.iterdir()
    } == before  # the earlier export, whole; no temp file
    other = out / "new.csv"
    assert_refused(
        capsys, study, ["export", "--study", study, "--out", other], 3, "new.meta.json"
    )  # the first
    assert sorted(p.name for p in out.iterdir()) == sorted(before)  # none of new.* was left


def test_a_consent_date_in_the_future_is_refused(study: Path, capsys) -> None:
    argv = [
        "participant",
        "add",
        "--study",
        study,
        "--sex",
        "f",
        "--height-cm",
        "165",
        "--arm-length-cm",
        "70",
    ]
    message = "--consent-date: consent date 2999-01-01 is in the future"
    assert_refused(capsys, study, [*argv, "--consent-date", "2999-01-01"], 2, message)


@pytest.fixture
def edited_protocol(study: Path) -> Path:
    """The study with a third attempt stopped by the operator (waiting for why), then its protocol.toml edited."""
    with open_study(study) as s:
        t3 = schedule_rows(s, "P01")[2].trial_id
        a = start_attempt(s, t3, backend="real", actor="op")
        finish_attempt(s, a, termination_reason="operator_stop", actor="op")
    f = study / "protocol.toml"
    f.write_text(f.read_text().replace("stall_timeout_s = 5.0", "stall_timeout_s = 9.0") + "\n# edited\n")
    return study


@pytest.mark.parametrize(
    "argv",
    [
        ["participant", "add", "--sex", "m", "--height-cm", "180", "--arm-length-cm", "75"],
        ["participant", "withdraw", "P01", "--reason", "felt unwell"],
        ["outcome", "enter", "--attempt", "1", *OUTCOME_ARGS["enter"]],
        ["outcome", "edit", "--attempt", "2", *OUTCOME_ARGS["edit"]],
        ["outcome", "stop", "--attempt", "3", "--why", "mistake", "--decision", "counts"],
    ],
    ids=["participant add", "withdraw", "outcome enter", "outcome edit", "outcome stop"],
)
def test_writes_on_a_study_whose_protocol_file_was_changed_are_refused(
    edited_protocol: Path, capsys, argv: list[str]
) -> None:
    study = edited_protocol
    err = assert_refused(
        capsys, study, [*argv[:2], "--study", study, *argv[2:]], 3, "protocol.toml was changed"
    )
    assert (
        f"studyapp protocol diff --study {study}" in err
        and f"studyapp protocol restore --study {study}" in err
    )
    assert cli(capsys, "protocol", "restore", "--study", study)[0] == 0
    code, _, err = cli(capsys, *argv[:2], "--study", study, *argv[2:])
    assert code == 0, err  # with the frozen text back, the same change goes through


def _exported(study: Path, tmp_path: Path, capsys) -> tuple[list[str], list[list[str]]]:
    import csv

    out = tmp_path / "export" / "t.csv"
    out.parent.mkdir()
    assert cli(capsys, "export", "--study", study, "--out", out)[0] == 0
    with out.open(newline="") as f:
        header, *rows = list(csv.reader(f))
    return header, rows


def _write(path: Path, header: list[str], rows: list[list[str]]) -> bytes:
    import csv

    with path.open("w", newline="") as f:
        csv.writer(f).writerows([header, *rows])
    return path.read_bytes()


def test_report_refuses_a_trial_table_with_a_trial_twice_naming_it(
    study: Path, tmp_path: Path, capsys
) -> None:
    header, rows = _exported(study, tmp_path, capsys)
    col = header.index("dressing_ratio")
    done = next(i for i, r in enumerate(rows) if r[col])
    twice = [*rows, [*rows[done][:col], "0.1", *rows[done][col + 1 :]]]  # the same trial, another ratio
    table, out = tmp_path / "t.csv", tmp_path / "rep"
    content = _write(table, header, twice)
    tid = rows[done][header.index("trial_id")]
    message = f"trial id(s) {tid} appear in more than one row (lines {done + 2}, {len(twice) + 1})"
    assert_refused(capsys, None, ["report", "--trials", table, "--out", out], 2, message)
    assert not out.exists() and table.read_bytes() == content


def test_report_refuses_a_trial_table_with_an_unknown_column_naming_it(
    study: Path, tmp_path: Path, capsys
) -> None:
    header, rows = _exported(study, tmp_path, capsys)
    table, out = tmp_path / "t.csv", tmp_path / "rep"
    content = _write(table, [*header, "dressing_ration"], [[*r, "0.9"] for r in rows])
    assert_refused(
        capsys, None, ["report", "--trials", table, "--out", out], 2, "unknown column(s) 'dressing_ration'"
    )
    assert not out.exists() and table.read_bytes() == content
