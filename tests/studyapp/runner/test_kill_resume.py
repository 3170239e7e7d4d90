"""Never lose a trial: a runner killed with SIGKILL mid-attempt leaves every finished attempt intact, the store
consistent, and the interrupted attempt kept, marked interrupted, with its trial pending again."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from studyapp.recording import read_recording, verify_recording
from studyapp.runner.executor import LoopSettings
from studyapp.runner.trial import TrialRunner
from studyapp.store.models import Attempt
from studyapp.study.attempts import recover_interrupted
from studyapp.study.folders import open_study
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows

MID_ATTEMPT_S = 2.0  # of a trial that needs > 10 s: a chunk of each stream is on disk by then
DEADLINE_S = 120.0  # for the child to get there, however loaded the machine

CHILD = r"""
import sys
MID_ATTEMPT_S = float(sys.argv[4])
sys.path.insert(0, sys.argv[2])
from conftest import FakeWorld, MeanShiftAdapter, TowardShoulder, loader_for
from studyapp.runner.executor import LoopSettings
from studyapp.runner.trial import TrialRunner
from studyapp.study.folders import open_study

study = open_study(sys.argv[1])
trial = int(sys.argv[3])
said = set()


def events(e):
    # the attempt is under way once its telemetry (recorded as it runs) reaches MID_ATTEMPT_S of the trial's time
    kind = "mid_attempt" if e.kind == "telemetry" and e.t_s >= MID_ATTEMPT_S else e.kind
    if kind in ("trial_started", "mid_attempt") and kind not in said:
        said.add(kind)
        print(kind, flush=True)


# realtime pacing and a slow arm: the attempt takes many seconds, long enough to be killed in the middle
runner = TrialRunner(study, FakeWorld(speed_mps=0.02), loader_for(TowardShoulder()), lambda s, b, **kw: MeanShiftAdapter(**kw),
                     settings=LoopSettings(pacing="realtime"), on_event=events, operator="child")
runner.run_trial(trial)
print("finished", flush=True)
"""


def test_kill_mid_trial_then_resume(canonical_study, fakes, tmp_path: Path) -> None:
    study = canonical_study
    enrol(study, sex="x", height_cm=170, arm_length_cm=70, simulated=True, actor="t")
    rows = schedule_rows(study, "P01")
    done_trial, killed_trial = rows[0].trial_id, rows[1].trial_id

    finished = TrialRunner(
        study,
        fakes["FakeWorld"](),
        fakes["loader_for"](fakes["TowardShoulder"]()),
        lambda s, b, **kw: fakes["MeanShiftAdapter"](**kw),
        operator="t",
    ).run_trial(done_trial)
    assert finished.committed

    here = str(Path(__file__).parent)
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(study.path), here, str(killed_trial), str(MID_ATTEMPT_S)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        said = _lines_until(proc, "mid_attempt", DEADLINE_S)
    finally:
        os.kill(proc.pid, signal.SIGKILL)  # well inside the attempt, by its own telemetry
        proc.wait(timeout=10)
    assert said == ["trial_started", "mid_attempt"], proc.stderr.read() if proc.stderr else ""

    # A fresh process (here: a fresh handle) finds the store consistent and the finished attempt untouched.
    study2 = open_study(study.path)
    with study2.session() as s:
        running = s.scalars(select(Attempt).where(Attempt.status == "running")).all()
        assert [a.trial_id for a in running] == [killed_trial]
        done = s.scalars(select(Attempt).where(Attempt.trial_id == done_trial)).one()
        assert done.status == "completed" and done.accepted
        done_path, done_sha = study2.path / done.recording_path, done.recording_sha256
    assert verify_recording(done_path) == done_sha

    recovered = recover_interrupted(study2, actor="t")
    assert len(recovered) == 1
    assert recover_interrupted(study2, actor="t") == []  # idempotent
    by_id = {r.trial_id: r for r in schedule_rows(study2, "P01")}
    assert by_id[killed_trial].status == "pending" and by_id[done_trial].status == "completed"
    with study2.session() as s:
        a = s.get(Attempt, recovered[0])
        assert a.status == "interrupted" and a.termination_reason == "interrupted"
        partial = read_recording(study2.path / a.recording_path)
    assert not partial["sealed"] and partial["meta"]["trial_id"] == killed_trial
    # what it recorded before the kill is there, whole: the telemetry's chunks written as the trial ran
    t_s = partial["streams"]["telemetry"]["t_s"]
    assert len(t_s) >= 64 and all(np.diff(t_s) > 0)

    # The rerun adds an attempt and keeps the interrupted one.
    res = TrialRunner(
        study2,
        fakes["FakeWorld"](),
        fakes["loader_for"](fakes["TowardShoulder"]()),
        lambda s, b, **kw: fakes["MeanShiftAdapter"](**kw),
        operator="t",
    ).run_trial(killed_trial)
    assert res.committed
    with study2.session() as s:
        attempts = s.scalars(
            select(Attempt).where(Attempt.trial_id == killed_trial).order_by(Attempt.number)
        ).all()
        assert [(a.number, a.status, a.accepted) for a in attempts] == [
            (1, "interrupted", False),
            (2, "completed", True),
        ]
    study2.close()


def _lines_until(proc: subprocess.Popen, last: str, deadline_s: float) -> list[str]:
    """The child's stdout lines up to ``last`` (or its end), read on a thread so the wait has a deadline."""
    lines: queue.Queue[str | None] = queue.Queue()

    def read() -> None:
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)  # the child's end

    threading.Thread(target=read, daemon=True).start()
    said: list[str] = []
    end = time.monotonic() + deadline_s
    while not said or said[-1] != last:
        try:
            line = lines.get(timeout=max(end - time.monotonic(), 0.0))
        except queue.Empty:
            pytest.fail(f"the child did not say {last!r} within {deadline_s:g} s; it said {said}")
        if line is None:
            break
        said.append(line.strip())
    return said


def test_recovery_leaves_a_live_runner_alone(canonical_study, fakes) -> None:
    study = canonical_study
    enrol(study, sex="x", height_cm=170, arm_length_cm=70, simulated=True, actor="t")
    trial = schedule_rows(study, "P01")[0].trial_id
    seen = []

    def on_event(e):
        if e.kind == "telemetry" and not seen:
            seen.append(recover_interrupted(study, actor="t"))

    TrialRunner(
        study,
        fakes["FakeWorld"](),
        fakes["loader_for"](fakes["TowardShoulder"]()),
        lambda s, b, **kw: fakes["MeanShiftAdapter"](**kw),
        on_event=on_event,
        operator="t",
        settings=LoopSettings(),
    ).run_trial(trial)
    assert seen == [[]]
