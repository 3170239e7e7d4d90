"""Sweeps on every engine: the same trial function in this process, on a local process pool and as Ray tasks
gives the same results for the same seeds; the driver alone writes the store; a worker killed mid-trial costs
that trial one interrupted attempt (kept) and it is run again."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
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


def _first_chunk_written(folder: Path, sweep: threading.Thread, timeout_s: float = 180.0) -> Path:
    """Wait until a recording under ``folder`` holds a whole telemetry chunk (the trial is under way, past its
    start), the sweep still running; the recording's folder."""
    deadline = time.monotonic() + timeout_s
    while True:
        chunks = sorted(folder.glob("**/recordings/a*/telemetry/*.npz"))
        if chunks:
            return chunks[0].parents[1]
        assert time.monotonic() < deadline and sweep.is_alive(), "no trial got under way"
        time.sleep(0.05)


def _no_scratch_left(study, root: Path) -> None:
    from studyapp.runner.engines import scratch_tag

    assert not list(root.glob(f"studyapp-trial-{scratch_tag(study)}-*")), list(root.iterdir())


def _kill_mid_trial(study, engine, kill, scratch_root: Path | None = None) -> tuple:
    """Run one Ours trial (several seconds of static insertion before anything can end it) on ``engine``, kill
    its worker once its recording holds a first chunk; the sweep's outcome and the trial's attempts."""
    trial = pending_trials(study, methods=["ours"], virtual_only=True)[0]
    out: dict = {}
    sweep = threading.Thread(target=lambda: out.update(r=run_sweep(study, [trial], engine=engine)))
    sweep.start()
    written = _first_chunk_written(scratch_root or study.path, sweep)
    kill()
    sweep.join(timeout=600)
    assert not sweep.is_alive()
    with study.read() as s:
        attempts = s.scalars(select(Attempt).where(Attempt.trial_id == trial).order_by(Attempt.number)).all()
        reasons = [e.reason for e in s.scalars(select(AuditEntry)) if e.reason]
        rows = [(a.status, a.recording_path, a.recording_sha256, a.trial.status) for a in attempts]
    return out["r"], rows, reasons, written


def _check_interrupted_and_rerun(study, r, rows, reasons) -> None:
    assert len(r.interrupted) == 1 and len(r.results) == 1 and not r.errors
    (lost_status, lost_path, lost_sha, _), (status, path, sha, trial_status) = rows
    assert (lost_status, status, trial_status) == ("interrupted", "completed", "completed")  # both kept
    assert any("worker lost" in why for why in reasons)
    assert verify_recording(study.path / path) == sha
    # the interrupted attempt's partial recording is in the study folder, readable to its last whole chunk
    partial = read_recording(study.path / lost_path)
    assert not partial["sealed"] and lost_sha is None
    assert (
        partial["meta"]["attempt_id"] == r.interrupted[0]
        and len(partial["streams"]["telemetry"]["t_s"]) >= 64
    )
    study.close()
    with open_study(study.path) as again:  # a later run finds nothing left running and nothing to recover
        from studyapp.study.attempts import recover_interrupted

        assert recover_interrupted(again) == []


def test_a_killed_ray_worker_costs_one_interrupted_attempt_and_the_trial_runs_again(
    tmp_path, ray_engine
) -> None:
    # a local Ray instance writes in place: the killed worker's partial recording is already in the study
    study = _study(tmp_path / "s")
    pids: list[int] = []
    r, rows, reasons, written = _kill_mid_trial(
        study, ray_engine, lambda: (pids.extend(_ray_task_pids()), os.kill(pids[0], signal.SIGKILL))
    )
    assert written.parent == study.path / "recordings"
    _check_interrupted_and_rerun(study, r, rows, reasons)
    _no_scratch_left(study, Path(tempfile.gettempdir()))


def test_a_killed_ray_cluster_worker_leaves_its_partial_recording_for_the_driver_to_collect(
    tmp_path, ray_engine
) -> None:
    # a cluster's worker writes a scratch folder on its node; killed, it leaves it there, and a driver that
    # reaches that folder brings the partial recording home and removes the rest
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    study = _study(tmp_path / "s")
    ray_engine.in_place, ray_engine.scratch_root = False, str(scratch)
    try:
        r, rows, reasons, written = _kill_mid_trial(
            study, ray_engine, lambda: os.kill(_ray_task_pids()[0], signal.SIGKILL), scratch_root=scratch
        )
    finally:
        ray_engine.in_place, ray_engine.scratch_root = True, None
    assert written.is_relative_to(scratch)
    _check_interrupted_and_rerun(study, r, rows, reasons)
    _no_scratch_left(study, scratch)


def test_a_killed_pool_worker_keeps_its_partial_recording_in_the_study(tmp_path) -> None:
    from studyapp.runner.engines import LocalPool

    study = _study(tmp_path / "s")
    pool = LocalPool(1)
    try:
        r, rows, reasons, written = _kill_mid_trial(
            study, pool, lambda: [os.kill(pid, signal.SIGKILL) for pid in list(pool._pool._processes)]
        )
    finally:
        pool.close()
    assert written.parent == study.path / "recordings"
    _check_interrupted_and_rerun(study, r, rows, reasons)
    _no_scratch_left(study, Path(tempfile.gettempdir()))


def test_a_scratch_folder_never_outlives_its_attempt(tmp_path) -> None:
    """A worker's scratch: gone when the attempt comes back (whole, or failed with its partial recording);
    one a dead worker left is collected by the driver, or removed by a later job once the grace has passed."""
    from studyapp.runner.worker import (
        SCRATCH_GRACE_S,
        collect_leftover,
        scratch_name,
        sweep_stale_scratch,
    )

    root = tmp_path / "scratch"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    left = root / f"{scratch_name('tag', 7)}{dead.pid}-x1y2"
    (left / "recordings/a000007/telemetry").mkdir(parents=True)
    (left / "recordings/a000007/meta.json").write_text("{}")
    live = root / f"{scratch_name('tag', 8)}{os.getpid()}-x3y4"
    live.mkdir()
    assert sweep_stale_scratch(root) == []  # within the grace: the driver's to collect
    study = tmp_path / "study" / "recordings"
    study.mkdir(parents=True)
    assert collect_leftover(root, "tag", 7, study / "a000007")
    assert (study / "a000007/meta.json").is_file() and not left.exists()
    old = time.time() - SCRATCH_GRACE_S - 1
    stale = root / f"{scratch_name('tag', 9)}{dead.pid}-x5y6"
    stale.mkdir()
    for p in (stale, live):
        os.utime(p, (old, old))
    assert sweep_stale_scratch(root) == [stale]  # a dead worker's, long past: removed; a live one's stays
    assert live.exists()


def test_a_damaged_checkpoint_costs_no_attempt_on_ray_either(tmp_path, ray_engine, dump_store) -> None:
    from preflight_support import assert_one_clear_line, damage_checkpoints

    with _study(tmp_path / "s") as study:
        damage_checkpoints(study.path)
        trials = pending_trials(study, virtual_only=True)[:4]
        before = dump_store(study.path)
        sweep = run_sweep(study, trials, engine=ray_engine)
        assert not sweep.results and not sweep.errors and not sweep.interrupted
        assert sorted(sweep.skipped) == sorted(trials)
        for why in sweep.skipped.values():
            if "does not load" in why:
                assert_one_clear_line(why, study.path)
        assert dump_store(study.path) == before  # no attempt, no audit row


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


RAY_LISTENERS = r"""
import json, sys, time
import ray  # imported before the app: Ray reads its switch at this import
import psutil
from studyapp.runner.engines import RayEngine

engine = RayEngine(workers=1)
ray.get(ray.remote(lambda: 1).remote())  # a worker process started too
me = psutil.Process()
found = []
for p in [me, *me.children(recursive=True)]:
    try:
        name = p.name() + " " + " ".join(p.cmdline())[:60]
        for c in p.net_connections(kind="inet"):
            if c.status == psutil.CONN_LISTEN:
                found.append([p.pid, name, c.laddr.ip, c.laddr.port])
    except psutil.Error:
        pass
engine.close()
print(json.dumps(found))
"""


def test_a_local_ray_instance_listens_on_loopback_only_whatever_was_imported_first(tmp_path) -> None:
    # Ray imported first, and its own switch set the other way in the environment: still loopback only.
    import json

    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "1"}
    done = subprocess.run(
        [sys.executable, "-c", RAY_LISTENERS], capture_output=True, text=True, timeout=300, env=env
    )
    assert done.returncode == 0, done.stderr[-3000:]
    listening = json.loads(done.stdout.strip().splitlines()[-1])
    names = " ".join(n for _, n, _, _ in listening)
    assert "gcs_server" in names and "raylet" in names, listening  # Ray's own servers were looked at
    exposed = [x for x in listening if x[2] not in ("127.0.0.1", "::1", "::ffff:127.0.0.1")]
    assert not exposed, f"listening beyond the loopback interface: {exposed}"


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


def test_bench_dryrun_projection_pays_the_one_drivers_time_per_trial_and_counts_the_protocols_trials() -> (
    None
):
    from studyapp.bench.dryrun import _projection

    row = {"config": "ray2", "workers": 2, "task_wall_s_mean": 20.0, "driver_s_per_task": 0.5,
           "protocol": "sim_benchmark", "overhead_per_task_s": 3.0}  # fmt: skip
    p = _projection(row, nodes=8, trials=1470)
    # 16 workers: each trial's cycle is its task and the driver's turn on it; the driver is not the bound
    assert p["workers"] == 16 and not p["driver_bound"]
    assert p["trials_per_hour"] == pytest.approx(3600 * 16 / 20.5)
    assert p["start_s"] == 0.0 and p["trials"] == 1470  # no wall time measured beyond the trials'
    assert p["hours"] == pytest.approx(1470 * 20.5 / 16 / 3600)
    assert p["trials_from"] == "sim_benchmark's schedule"
    # so many workers that the one driver, serving them in turn, is the limit: its time is not divided by them
    big = _projection(row, nodes=1000, trials=84)
    assert big["driver_bound"] and big["trials_per_hour"] == pytest.approx(3600 / 0.5)
    assert big["hours"] == pytest.approx(84 * 0.5 / 3600)
    # the measured run's start and tail (its wall beyond its trials at its own pace) is paid once, not per trial
    timed = _projection({**row, "wall_s": 30.0, "trials": 2}, nodes=8, trials=1470)
    assert timed["start_s"] == pytest.approx(30.0 - 2 * 20.5 / 2)
    assert timed["hours"] == pytest.approx((1470 * 20.5 / 16 + 9.5) / 3600)
    assert timed["trials_per_hour"] == p["trials_per_hour"]


def test_bench_dryrun_refuses_a_protocol_file_that_is_not_there(capsys, tmp_path) -> None:
    from studyapp.cli import main

    assert main(["bench", "dryrun", "--protocol", str(tmp_path / "none.toml")]) == 2
    assert "--protocol: no protocol file" in capsys.readouterr().err
