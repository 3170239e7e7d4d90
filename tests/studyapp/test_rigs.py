"""Several rigs on one PostgreSQL study: each attempt records which rig (host and study folder) holds its
recording; `status` and `verify` on a rig check the recordings it holds and name the rig of the others, never
calling them failed; a dry-run's summary says a trial another rig took meanwhile was taken there, not that it was
"skipped at preflight"."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
from cli_support import cli
from sqlalchemy import select

from studyapp.runner.trial import TrialRunner
from studyapp.store.models import Attempt
from studyapp.study.folders import create_study, join_study, rig_of
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows

pytestmark = pytest.mark.parametrize("store_backend", ["postgresql"], indirect=True)


def _fakes():
    """The runner tests' kinematic fake world (tests/studyapp/runner/conftest.py)."""
    if "runner_fakes" not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            "runner_fakes", Path(__file__).parent / "runner" / "conftest.py"
        )
        module = importlib.util.module_from_spec(spec)
        sys.modules["runner_fakes"] = module  # dataclasses look their module up
        spec.loader.exec_module(module)  # type: ignore[union-attr]
    return sys.modules["runner_fakes"]


def _run(study, trial: int):
    f = _fakes()
    runner = TrialRunner(
        study, f.FakeWorld(), f.loader_for(f.TowardShoulder()), lambda s, b, **kw: f.MeanShiftAdapter(**kw)
    )
    return runner.run_trial(trial)


@pytest.fixture
def two_rigs(tmp_path: Path, store_backend):
    a = create_study(tmp_path / "rig-a", "canonical_motion", seed=2, actor="t", db=store_backend.url)
    enrol(a, sex="m", height_cm=178, arm_length_cm=77, simulated=True, actor="t")
    b = join_study(tmp_path / "rig-b", store_backend.url)
    yield a, b
    a.close()
    b.close()


def test_each_rig_checks_its_own_recordings_and_names_the_others(two_rigs, capsys) -> None:
    a, b = two_rigs
    t1, t2 = (r.trial_id for r in schedule_rows(a, "P01")[:2])
    on_b, on_a = _run(b, t1), _run(a, t2)
    assert on_b.committed and on_a.committed
    with a.read() as s:
        rigs = dict(s.execute(select(Attempt.id, Attempt.recording_rig)).all())
    assert rigs == {on_b.attempt_id: rig_of(b.path), on_a.attempt_id: rig_of(a.path)}
    assert rig_of(a.path) != rig_of(b.path) and str(b.path.resolve()) in rigs[on_b.attempt_id]

    for here, other in ((a, b), (b, a)):
        code, out, err = cli(capsys, "status", "--study", here.path)
        assert code == 0, err
        assert f"1 recording(s) held by rig {rig_of(other.path)}" in out
        assert "1/1 sealed ones match" in out and "FAILS" not in out and "missing" not in out
        code, out, err = cli(capsys, "verify", "--study", here.path)
        assert code == 0, err
        assert "1/1 sealed recordings this rig holds match" in out
        assert f"1 recording(s) held by rig {rig_of(other.path)}: verify them there" in out
        assert "FAIL" not in out

    # this rig's own recordings are still checked: one damaged here fails here (and only here)
    with a.read() as s:
        rel = s.get(Attempt, on_a.attempt_id).recording_path
    (a.path / rel / "events.jsonl").write_text("tampered\n")
    code, out, err = cli(capsys, "verify", "--study", a.path)
    assert code == 3 and f"FAIL attempt {on_a.attempt_id}" in out
    assert cli(capsys, "verify", "--study", b.path)[0] == 0


def test_a_dry_run_names_the_trial_another_rig_took_meanwhile(two_rigs, capsys, monkeypatch) -> None:
    from studyapp.runner import session as session_module
    from studyapp.runner.engines import InProcess, run_sweep

    a, b = two_rigs
    t1 = schedule_rows(a, "P01")[0].trial_id
    done = _run(b, t1)  # rig B ran it after rig A's sweep had listed it as pending
    sweep = run_sweep(a, [t1], engine=InProcess())
    assert not sweep.skipped and not sweep.results and not sweep.errors
    assert sweep.elsewhere == {t1: f"completed on rig {rig_of(b.path)} (attempt {done.attempt_id})"}
    # and through the command: the summary says where it went, never "skipped at preflight"
    monkeypatch.setattr(session_module, "pending_trials", lambda *args, **kw: [t1])  # listed before B took it
    code, out, err = cli(capsys, "dryrun", "--study", a.path, "--limit", 1)
    assert code == 0, err
    assert "skipped at preflight" not in out
    assert "1 trial(s) were taken by another runner meanwhile (not run here):" in out
    assert f"trial {t1}: completed on rig {rig_of(b.path)}" in out
