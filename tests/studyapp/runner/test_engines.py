"""Sweeps on every engine: the same trial function in this process, on a local process pool and as Ray tasks
gives the same results for the same seeds; the driver alone writes the store; a worker killed mid-trial costs
that trial one interrupted attempt (kept) and it is run again."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from studyapp.recording import read_recording, verify_recording
from studyapp.runner.engines import RayEngine, run_sweep
from studyapp.runner.session import dry_run, enrol_virtual_participants, pending_trials
from studyapp.store.models import Attempt, AuditEntry
from studyapp.study.folders import create_study, open_study

SEED = 11
TRIALS = 2


def _study(path: Path):
    study = create_study(path, "canonical_motion", seed=SEED, actor="t")
    enrol_virtual_participants(study)
    return study


def _outcomes(study) -> dict[int, tuple]:
    """Per trial: how it ended, its ratio and ratings, and what the robot was commanded, tick by tick."""
    out = {}
    with study.read() as s:
        for a in s.scalars(select(Attempt).where(Attempt.status == "completed")):
            rec = read_recording(study.path / a.recording_path)
            assert verify_recording(study.path / a.recording_path) == a.recording_sha256
            targets = rec["streams"]["telemetry"]["T_base_target"]
            out[a.trial_id] = (
                a.termination_reason,
                a.dressing_ratio,
                tuple(sorted((r.scale, r.level) for r in a.ratings)),
                len(targets),
                np.nan_to_num(targets).round(9).tobytes(),
            )
    return out


@pytest.fixture(scope="module")
def ray_engine():
    engine = RayEngine(workers=2)
    yield engine
    engine.close()


def test_the_local_pool_and_ray_give_identical_results(tmp_path: Path, ray_engine) -> None:
    results = {}
    for name in ("in_process", "local_pool", "ray"):
        with _study(tmp_path / name) as study:
            if name == "ray":
                trials = pending_trials(study, virtual_only=True)[:TRIALS]
                sweep = run_sweep(study, trials, engine=ray_engine)
                assert not sweep.errors and not sweep.skipped and len(sweep.results) == TRIALS
            else:
                s = dry_run(study, workers=1 if name == "in_process" else 2, limit=TRIALS)
                assert not s.errors and len(s.completed) == TRIALS
            results[name] = _outcomes(study)
    assert len(results["ray"]) == TRIALS
    assert results["local_pool"] == results["in_process"]
    assert results["ray"] == results["in_process"]


def _ray_task_pids() -> list[int]:
    import psutil

    return [
        p.pid
        for p in psutil.process_iter(["cmdline"])
        if "ray::execute_job" in " ".join(p.info["cmdline"] or [])
    ]


def test_a_killed_ray_worker_costs_one_interrupted_attempt_and_the_trial_runs_again(
    tmp_path, ray_engine
) -> None:
    study = _study(tmp_path / "s")
    # an Ours trial: several seconds of static insertion before anything can end it, time to kill its worker
    trial = pending_trials(study, methods=["ours"], virtual_only=True)[0]
    out: dict = {}
    sweep = threading.Thread(target=lambda: out.update(r=run_sweep(study, [trial], engine=ray_engine)))
    sweep.start()
    deadline = time.monotonic() + 120
    while not (pids := _ray_task_pids()):
        assert time.monotonic() < deadline and sweep.is_alive(), "no Ray task ever ran"
        time.sleep(0.05)
    time.sleep(2.0)  # the trial is under way in that worker
    os.kill(pids[0], signal.SIGKILL)
    sweep.join(timeout=300)
    assert not sweep.is_alive()
    r = out["r"]
    assert len(r.interrupted) == 1 and len(r.results) == 1 and not r.errors
    with study.read() as s:
        attempts = s.scalars(select(Attempt).where(Attempt.trial_id == trial).order_by(Attempt.number)).all()
        assert [a.status for a in attempts] == ["interrupted", "completed"]  # both kept
        assert attempts[1].trial.status == "completed" and attempts[1].accepted
        reasons = [e.reason for e in s.scalars(select(AuditEntry)) if e.reason]
        path, sha = study.path / attempts[1].recording_path, attempts[1].recording_sha256
    assert any("worker lost" in why for why in reasons)
    assert verify_recording(path) == sha
    study.close()
    # a later run finds nothing left running and nothing to recover
    with open_study(study.path) as again:
        from studyapp.study.attempts import recover_interrupted

        assert recover_interrupted(again) == []


def test_a_trial_that_raises_in_a_pool_worker_comes_back_as_its_error_and_the_pool_goes_on(tmp_path) -> None:
    # A seed-101 canonical dry-run once died here: a world that could not place the robot raised in the worker,
    # the pool's results() let it out, and the whole sweep ended at trial 23 of 36 (the other engines already
    # handed a trial's own exception to the driver, which records it and goes on).
    from protocols.schema import ProtocolError
    from studyapp.runner.engines import LocalPool, WorkerLost
    from studyapp.runner.trial import plan_trial
    from studyapp.runner.worker import TrialJob

    with _study(tmp_path / "s") as study:
        plan = plan_trial(study, pending_trials(study, virtual_only=True)[0])
    pool = LocalPool(1)
    try:
        for attempt, text in ((1, "not = [a protocol"), (2, "schema_version = 1")):
            pool.submit(TrialJob(plan=plan, attempt_id=attempt, protocol_text=text, protocol_source="bad.toml",
                                 tier="fast", pacing="lockstep", checkpoints={}))  # fmt: skip
        back = dict(pool.results())
    finally:
        pool.close()
    assert sorted(back) == [1, 2]
    assert all(isinstance(v, ProtocolError) and not isinstance(v, WorkerLost) for v in back.values()), back
    assert "bad.toml" in str(back[1])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--configs", "pool9"], "--configs: unknown pool9"),
        (["--configs", ","], "--configs: unknown (none given)"),
        (["--trials", "0"], "--trials and --nodes must be at least 1"),
    ],
)
def test_bench_dryrun_refuses_bad_arguments(capsys, argv, message) -> None:
    from studyapp.cli import main

    assert main(["bench", "dryrun", *argv]) == 2
    assert message in capsys.readouterr().err
