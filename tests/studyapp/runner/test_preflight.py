"""A trial that cannot start writes nothing: a study's own checkpoint that does not load (a damaged file in its
checkpoints/) leaves every trial of that method pending with one clear line naming the file, and no attempt and
no audit row, in `run`, in `dryrun` on each engine and in the app's session (the TrialSession it runs)."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_support import cli, sqlite_dump
from preflight_support import assert_one_clear_line, damage_checkpoints

from studyapp.runner.executor import PreflightError
from studyapp.runner.session import TrialSession, enrol_virtual_participants, pending_trials
from studyapp.study.folders import create_study
from studyapp.study.participants import enrol


@pytest.fixture
def virtual_study(tmp_path: Path) -> Path:
    with create_study(tmp_path / "s", "canonical_motion", seed=4, actor="t") as study:
        enrol(study, sex="m", height_cm=178, arm_length_cm=77, simulated=True, actor="t")
        enrol_virtual_participants(study)  # what a dry-run would enrol first, so that it writes nothing
    damage_checkpoints(tmp_path / "s")
    return tmp_path / "s"


def test_run_leaves_every_trial_of_a_damaged_checkpoint_pending_and_writes_nothing(
    virtual_study, capsys
) -> None:
    before = sqlite_dump(virtual_study)
    code, out, err = cli(capsys, "run", "--study", virtual_study, "--participant", "P01")
    assert code == 0, err
    assert "0 trials run" in out and "skipped at preflight and left pending" in out
    lines = [ln.strip() for ln in out.splitlines() if "does not load" in ln]
    assert lines, out
    for ln in lines:
        assert_one_clear_line(ln.split(" x ", 1)[1], virtual_study)
    assert sqlite_dump(virtual_study) == before  # no attempt, no audit row


@pytest.mark.parametrize("workers", [1, 2])
def test_dryrun_leaves_them_pending_on_every_local_engine_and_writes_nothing(
    virtual_study, capsys, workers
) -> None:
    before = sqlite_dump(virtual_study)
    code, out, err = cli(capsys, "dryrun", "--study", virtual_study, "--workers", workers, "--limit", 6)
    assert code == 0, err
    assert "0 trials run" in out and "FAILED" not in out and "interrupted" not in out
    lines = [ln.strip() for ln in out.splitlines() if "does not load" in ln]
    assert lines, out
    for ln in lines:
        assert_one_clear_line(ln.split(" x ", 1)[1], virtual_study)
    assert sqlite_dump(virtual_study) == before


def test_the_apps_session_refuses_at_preflight_and_writes_nothing(virtual_study) -> None:
    from studyapp.study.folders import open_study

    with open_study(virtual_study) as study:
        trial = pending_trials(study, "P01", methods=["ours"])[0]
        before = sqlite_dump(virtual_study)
        with TrialSession(study, operator="t") as session:
            with pytest.raises(PreflightError) as refused:
                session.preflight(trial)
            assert_one_clear_line(str(refused.value), virtual_study)
            with pytest.raises(PreflightError):
                session.run_trial(trial)
        assert sqlite_dump(virtual_study) == before
