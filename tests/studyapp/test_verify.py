"""`studyapp verify` and what `status` tells about attempts and recordings; and the dry-run that must never touch
a real participant's trials."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_support import cli, file_hashes, sqlite_dump

from studyapp.recording import MANIFEST, Recorder
from studyapp.study.attempts import finish_attempt, recover_interrupted, start_attempt
from studyapp.study.folders import open_study
from studyapp.study.locks import attempt_lock_path, hold_attempt_lock
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows


def _record(study, attempt_id: int, *, seal: bool = True) -> str | None:
    rel = f"recordings/a{attempt_id:06d}"
    rec = Recorder(study.path / rel, {"attempt_id": attempt_id}, chunk_rows=4)
    rng = np.random.default_rng(attempt_id)
    for i in range(10):
        rec.record("telemetry", t_s=i / 50, force_n=rng.normal(size=3))
    rec.event("phase", 0.1, phase="motion")
    if not seal:
        rec.flush()
        return None
    return rec.close({"ticks": 10})


@pytest.fixture
def study(tmp_path: Path, capsys) -> Path:
    """Two sealed recordings (attempts 1, 2) and one interrupted, unsealed one (attempt 3)."""
    d = tmp_path / "s"
    assert cli(capsys, "init", "--study", d, "--protocol", "canonical_motion", "--seed", "11")[0] == 0
    add = ["participant", "add", "--study", d, "--sex", "x", "--height-cm", "170", "--arm-length-cm", "72"]
    assert cli(capsys, *add)[0] == 0
    with open_study(d) as s:
        trials = [r.trial_id for r in schedule_rows(s, "P01")[:3]]
        for t in trials[:2]:
            a = start_attempt(s, t, backend="real", actor="op")
            sha = _record(s, a)
            finish_attempt(
                s, a, termination_reason="stall", recording_path=f"recordings/a{a:06d}", recording_sha256=sha
            )
        a = start_attempt(s, trials[2], backend="real", actor="op")
        _record(s, a, seal=False)
        assert recover_interrupted(s, actor="t") == [a]
    return d


def test_verify_passes_on_intact_recordings_and_reads_only(study: Path, capsys) -> None:
    before, rows = file_hashes(study), sqlite_dump(study)
    code, out, err = cli(capsys, "verify", "--study", study)
    assert code == 0, err
    assert "2/2 sealed recordings match" in out and "1 unsealed" in out
    code, out, err = cli(capsys, "status", "--study", study)
    assert code == 0 and "recordings: 2/2 sealed ones match their checksums" in out and "FAILS" not in out
    assert file_hashes(study) == before and sqlite_dump(study) == rows


def _flip_byte(study: Path) -> None:
    chunk = study / "recordings/a000002/telemetry/000000.npz"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x01
    chunk.write_bytes(bytes(data))


def _rewrite_manifest_consistently(study: Path) -> None:
    # someone "fixes" the manifest after editing a file: the manifest agrees with itself, not with the store
    rec = study / "recordings/a000002"
    (rec / "summary.json").write_text('{"ticks": 11}')
    files = {
        str(p.relative_to(rec)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(rec.rglob("*"))
        if p.is_file() and p.name != MANIFEST
    }
    total = hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()
    (rec / MANIFEST).write_text(json.dumps({"files": files, "sha256": total}))


TAMPERING = {
    "a flipped byte in a chunk": (_flip_byte, "telemetry/000000.npz does not match its checksum", True),
    "a file deleted": (
        lambda d: (d / "recordings/a000002/events.jsonl").unlink(),
        "events.jsonl is missing",
        False,
    ),
    "the manifest deleted": (
        lambda d: (d / "recordings/a000002" / MANIFEST).unlink(),
        "MANIFEST.json",
        False,
    ),
    "the manifest garbled": (
        lambda d: (d / "recordings/a000002" / MANIFEST).write_text("{"),
        "a000002",
        False,
    ),
    "the folder deleted": (
        lambda d: __import__("shutil").rmtree(d / "recordings/a000002"),
        "is missing",
        False,
    ),
    "a consistent new manifest": (_rewrite_manifest_consistently, "not the one sealed in the store", True),
}


@pytest.mark.parametrize("how", list(TAMPERING))
def test_verify_and_status_name_a_recording_that_fails(study: Path, capsys, how: str) -> None:
    tamper, message, only_with_checksums = TAMPERING[how]
    tamper(study)
    before, rows = file_hashes(study), sqlite_dump(study)
    code, out, err = cli(capsys, "verify", "--study", study)
    assert code == 3 and "Traceback" not in err and err.count("\n") == 1, err
    assert "1 of 2 sealed recordings fail" in err and "attempt 2" in err
    assert "FAIL attempt 2" in out and message in out, out
    code, out, err = cli(capsys, "status", "--study", study)
    assert code == 0 and "RECORDING FAILS VERIFICATION: attempt 2" in out and message in out, out + err
    code, out, _ = cli(capsys, "status", "--study", study, "--quick")
    assert ("RECORDING FAILS" in out) != only_with_checksums  # --quick only sees what is missing
    code, out, _ = cli(capsys, "status", "--study", study, "--json")
    failed = json.loads(out)["recordings"]["failed"]
    assert [f["attempt_id"] for f in failed] == [2]
    assert file_hashes(study) == before and sqlite_dump(study) == rows


# -- attempts whose runner is gone -------------------------------------------------------------------------------


def _status(capsys, study: Path) -> dict:
    code, out, err = cli(capsys, "status", "--study", study, "--json")
    assert code == 0, err
    return json.loads(out)


def test_status_shows_an_attempt_whose_runner_died_as_interrupted_without_writing(
    study: Path, capsys
) -> None:
    with open_study(study) as s:
        trial = schedule_rows(s, "P01")[3].trial_id
        attempt = start_attempt(s, trial, backend="real", actor="op")  # its runner never took the lock: dead
    before, rows = file_hashes(study), sqlite_dump(study)
    st = _status(capsys, study)
    assert st["interrupted_unrecorded"] == [attempt]
    assert st["attempts_by_status"].get("running", 0) == 0 and st["attempts_by_status"]["interrupted"] == 2
    assert st["trials_by_status"].get("running", 0) == 0
    _code, out, _ = cli(capsys, "status", "--study", study)
    assert f"interrupted (runner gone, recorded at the next run): attempt {attempt}" in out
    assert file_hashes(study) == before and sqlite_dump(study) == rows  # shown, not written
    assert not attempt_lock_path(open_study(study), attempt).exists()


def test_status_tells_a_live_runner_from_a_killed_one(study: Path, capsys, tmp_path: Path) -> None:
    with open_study(study) as s:
        trial = schedule_rows(s, "P01")[3].trial_id
        attempt = start_attempt(s, trial, backend="real", actor="op")
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from studyapp.study.folders import open_study\nfrom studyapp.study.locks import hold_attempt_lock\n"
            "lock = hold_attempt_lock(open_study(sys.argv[1]), int(sys.argv[2]))\n"
            "print('held', flush=True)\n"
            "time.sleep(120)\n",
            str(study),
            str(attempt),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "held"
        st = _status(capsys, study)
        assert st["interrupted_unrecorded"] == [] and st["attempts_by_status"]["running"] == 1
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    st = _status(capsys, study)
    assert st["interrupted_unrecorded"] == [attempt] and "running" not in st["attempts_by_status"]
    with open_study(study) as s:
        lock = attempt_lock_path(s, attempt)
        assert lock.exists()  # a killed runner leaves its lock file ...
        assert recover_interrupted(s, actor="t") == [attempt]
        assert not lock.exists()  # ... and recovery removes it


def test_a_finished_attempt_leaves_no_lock_file(study: Path) -> None:
    with open_study(study) as s:
        trial = schedule_rows(s, "P01")[3].trial_id
        attempt = start_attempt(s, trial, backend="real", actor="op")
        lock = hold_attempt_lock(s, attempt)
        path = attempt_lock_path(s, attempt)
        assert path.exists()
        with pytest.raises(BlockingIOError):
            hold_attempt_lock(s, attempt)  # a second runner cannot take it
        finish_attempt(s, attempt, termination_reason="stall", actor="op")
        lock.close()
        lock.close()  # idempotent
        assert not path.exists()
        assert not list((study / "recordings").glob(".a*.lock"))


# -- the dry-run never touches a real participant -----------------------------------------------------------------


def _p01_view(study_dir: Path) -> tuple[list, list]:
    with open_study(study_dir) as s:
        rows = schedule_rows(s, "P01")
    con = sqlite3.connect(study_dir / "study.db")
    try:
        attempts = con.execute(
            "SELECT a.* FROM attempts a JOIN trials t ON a.trial_id = t.id JOIN conditions c ON t.condition_id = c.id "
            "JOIN participants p ON p.slot_id = c.slot_id WHERE p.pseudonym = 'P01'"
        ).fetchall()
    finally:
        con.close()
    return rows, attempts


def test_a_dry_run_beside_a_real_participant_runs_only_virtual_trials(tmp_path: Path, capsys) -> None:
    from studyapp.runner.methods import BUNDLED_DIR

    if not (BUNDLED_DIR / "dp3.pt").is_file():
        pytest.skip("no bundled checkpoints")
    d = tmp_path / "s"
    assert cli(capsys, "init", "--study", d, "--protocol", "canonical_motion", "--seed", "3")[0] == 0
    add = ["participant", "add", "--study", d, "--sex", "f", "--height-cm", "165", "--arm-length-cm", "70"]
    assert cli(capsys, *add)[0] == 0
    with open_study(d) as s:  # the state an earlier version's dry-run left: virtual participants beside P01
        for _ in range(8):
            enrol(s, sex="m", height_cm=180, arm_length_cm=76, simulated=True, actor="dry-run")
    p01_before = _p01_view(d)
    code, out, err = cli(capsys, "dryrun", "--study", d, "--limit", "2", "--tier", "fast")
    assert code == 0, err
    assert "2 trials run" in out
    rows, attempts = _p01_view(d)
    assert (rows, attempts) == p01_before and attempts == []  # P01 untouched: no attempt, all pending
    assert {r.status for r in rows} == {"pending"}
    with open_study(d) as s:
        ran = [r for r in schedule_rows(s) if r.status != "pending"]
    assert len(ran) == 2 and all(r.participant_id != "P01" for r in ran)
    assert not list((d / "recordings").glob(".a*.lock"))  # finished attempts leave no lock behind
    code, out, err = cli(capsys, "verify", "--study", d)
    assert code == 0 and "2/2 sealed recordings match" in out, out + err


def test_a_dry_run_refuses_to_take_the_slots_of_participants_still_to_come(tmp_path: Path, capsys) -> None:
    d = tmp_path / "s"
    assert cli(capsys, "init", "--study", d, "--protocol", "canonical_motion", "--seed", "3")[0] == 0
    add = ["participant", "add", "--study", d, "--sex", "f", "--height-cm", "165", "--arm-length-cm", "70"]
    assert cli(capsys, *add)[0] == 0
    before, rows = file_hashes(d), sqlite_dump(d)
    code, _out, err = cli(capsys, "dryrun", "--study", d, "--limit", "2")
    assert code == 3 and "Traceback" not in err and err.count("\n") == 1, err
    assert "real participants (P01)" in err and "8 free slot(s) are kept" in err and "dry-run copy" in err
    assert file_hashes(d) == before and sqlite_dump(d) == rows


def test_a_dry_run_refuses_where_every_slot_is_a_real_participant(tmp_path: Path, capsys) -> None:
    d = tmp_path / "cap"
    assert cli(capsys, "init", "--study", d, "--protocol", "capability", "--seed", "1")[0] == 0
    for _ in range(3):
        add = [
            "participant",
            "add",
            "--study",
            d,
            "--sex",
            "x",
            "--height-cm",
            "170",
            "--arm-length-cm",
            "72",
        ]
        assert cli(capsys, *add)[0] == 0
    before, rows = file_hashes(d), sqlite_dump(d)
    code, _out, err = cli(capsys, "dryrun", "--study", d)
    assert code == 3 and "all 3 slots are held by real participants" in err and "Traceback" not in err, err
    assert file_hashes(d) == before and sqlite_dump(d) == rows
    # the copy the message offers has the same schedule
    copy = tmp_path / "copy"
    assert cli(capsys, "init", "--study", copy, "--protocol", d / "protocol.toml", "--seed", "1")[0] == 0
    strip = ("participant_id", "status", "attempts", "withdrawn")
    with open_study(d) as a, open_study(copy) as b:
        ra = [{k: v for k, v in dataclasses.asdict(r).items() if k not in strip} for r in schedule_rows(a)]
        rb = [{k: v for k, v in dataclasses.asdict(r).items() if k not in strip} for r in schedule_rows(b)]
    assert ra == rb


def test_pending_trials_for_a_dry_run_are_virtual_participants_only(tmp_path: Path) -> None:
    from studyapp.runner.session import pending_trials
    from studyapp.study.folders import create_study

    with create_study(tmp_path / "s", "capability", seed=4, actor="t") as s:
        enrol(s, sex="f", height_cm=160, arm_length_cm=66, actor="t")  # P01, real
        enrol(s, sex="m", height_cm=180, arm_length_cm=76, simulated=True, actor="t")  # P02, virtual
        rows = {r.trial_id: r.participant_id for r in schedule_rows(s)}
        virtual = pending_trials(s, virtual_only=True)
        everyone = pending_trials(s)
    assert virtual and {rows[t] for t in virtual} == {"P02"}
    assert {rows[t] for t in everyone} == {"P01", "P02"}
