"""`studyapp run` and `studyapp bench loop` from the command line: real time by default, Ctrl-C as the operator
stop, the refusals that come before anything is written, and wall-clock figures in `bench loop --json`."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import select

from studyapp.cli import main
from studyapp.recording import read_recording
from studyapp.store.models import Attempt
from studyapp.study.folders import create_study, open_study
from studyapp.study.participants import enrol, withdraw

STUDYAPP = [str(Path(sys.executable).parent / "studyapp")]  # the installed command, as a person runs it


@pytest.fixture
def study_dir(tmp_path: Path) -> Path:
    study = create_study(tmp_path / "s", "canonical_motion", seed=5, actor="t")
    with study:
        enrol(study, sex="x", height_cm=172, arm_length_cm=74, simulated=True, actor="t")  # P01, virtual
        enrol(study, sex="f", height_cm=165, arm_length_cm=69, actor="t")  # P02, a real person
        enrol(study, sex="m", height_cm=180, arm_length_cm=78, simulated=True, actor="t")  # P03
        withdraw(study, "P03", "felt unwell", actor="t")
    return tmp_path / "s"


def _files(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize(
    ("participant", "code", "message"),
    [
        ("P03", 3, "P03 is withdrawn (felt unwell)"),
        ("P02", 3, "P02 is a real participant: a simulated backend would commit"),
        ("P09", 2, "no participant 'P09'"),
    ],
)
def test_run_refuses_before_writing(study_dir, capsys, participant, code, message) -> None:
    before = _files(study_dir)
    assert main(["run", "--study", str(study_dir), "--participant", participant]) == code
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert _files(study_dir) == before


def _under_way(study_dir: Path, line: str, timeout_s: float = 120.0) -> int:
    """The attempt a `trial N: method X (attempt id K) ...` line announced, once its recording holds a first
    whole chunk of telemetry (the trial is running, not starting); its attempt id."""
    attempt = int(re.search(r"attempt id (\d+)", line).group(1))
    telemetry = study_dir / f"recordings/a{attempt:06d}/telemetry"
    deadline = time.monotonic() + timeout_s
    while not (telemetry.is_dir() and any(telemetry.glob("*.npz"))):
        assert time.monotonic() < deadline, f"attempt {attempt} recorded no telemetry in {timeout_s:g} s"
        time.sleep(0.05)
    return attempt


def _start_run(study_dir: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [*STUDYAPP, "run", "--study", str(study_dir), "--participant", "P01", "--limit", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        start_new_session=True,  # its own process group, as a terminal's foreground job: SIGINT reaches all
    )


def test_run_is_real_time_and_ctrl_c_is_the_operator_stop(study_dir) -> None:
    """One trial of P01 through the CLI in a subprocess: real-time pacing with the network and the adaptation
    in their own processes; SIGINT (Ctrl-C) mid-trial stops the robot and records an operator stop."""
    proc = _start_run(study_dir)
    lines = []
    try:
        deadline = time.monotonic() + 240
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.lstrip().startswith("trial ") and "method" in line:
                _under_way(study_dir, line)
                os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole foreground group
                break
            assert time.monotonic() < deadline, "".join(lines)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    text = "".join(lines) + out
    assert proc.returncode == 0, text
    assert "ended: operator_stop" in text and "Traceback" not in text
    assert "waits for the operator's word: studyapp outcome stop" in text
    with open_study(study_dir) as study, study.read() as s:
        a = s.scalars(select(Attempt)).one()
        # the canonical protocol asks the operator why (operator_stop = "ask"); without a terminal it waits
        assert a.termination_reason == "operator_stop" and a.status == "stopped"
        rec = read_recording(study.path / a.recording_path)
    assert rec["sealed"] and rec["meta"]["pacing"] == "realtime"
    loop = rec["summary"]["loop"]
    assert loop["clock"].startswith("wall") and loop["ticks"] >= 64
    # stopped at the first tick after the signal (the robot halts in the cycle it arrives in)
    assert rec["summary"]["operator_stop"]["ticks_after_request"] in (0, 1)


def test_a_kill_9_of_the_runs_child_processes_ends_the_trial_as_a_device_fault(study_dir) -> None:
    """kill -9 of the network's and the adaptation's processes mid-trial: the command goes on (no traceback),
    the robot is stopped, the attempt ends as a device fault naming the process, its recording sealed."""
    import psutil

    proc = _start_run(study_dir)
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.lstrip().startswith("trial ") and "method" in line:
                _under_way(study_dir, line)
                children = [
                    c
                    for c in psutil.Process(proc.pid).children()
                    if "spawn_main" in " ".join(c.cmdline())
                    and "resource_tracker" not in " ".join(c.cmdline())
                ]
                assert children, "the run has no child processes"
                for c in children:  # the network's (and, for a TA method, the adaptation's)
                    os.kill(c.pid, signal.SIGKILL)
                break
        out, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    text = "".join(lines) + out
    assert proc.returncode == 0, text
    assert "ended: device_fault" in text and "Traceback" not in text and "EOFError" not in text
    with open_study(study_dir) as study, study.read() as s:
        a = s.scalars(select(Attempt)).one()
        assert a.termination_reason == "device_fault" and a.recording_sha256 is not None
        (details,) = [e.details_json for e in a.safety_events]
        rec = read_recording(study.path / a.recording_path)
    assert "process" in details and "SIGKILL" in details
    assert rec["sealed"] and rec["summary"]["termination_reason"] == "device_fault"


def test_bench_loop_json_reports_wall_clock_figures(capsys) -> None:
    assert main(["bench", "loop", "--json", "--inference", "thread", "--method", "ours_no_ta"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["pacing"] == "realtime" and r["clock"].startswith("wall")
    assert r["machine"]["reference_laplacian_1024_ms"] > 0
    # the rates are counts over the wall-clock span, not the simulator's period by construction
    assert r["control_rate_hz"] == pytest.approx(r["ticks"] / r["wall_s"], rel=1e-6)
    assert r["sim"]["control_rate_hz"] == pytest.approx(60.0, rel=0.02)
    assert r["tick_period_ms_p50"] > 0 and r["tick_period_ms_max"] >= r["tick_period_ms_p50"]
    assert r["adaptation_rate_hz"] is None  # no adaptation in this method
    assert 0 <= r["late_tick_fraction"] <= 1 and r["stale_commands"] >= 0


def test_bench_loop_says_where_the_cpu_goes_process_by_process(capsys) -> None:
    from studyapp.bench.loop import format_text

    assert main(["bench", "loop", "--json", "--inference", "process", "--method", "ours"]) == 0
    r = json.loads(capsys.readouterr().out)
    cores = r["cpu"]["cores"]
    # the network and the adaptation each ran in a process of its own and did work there during the trial
    assert cores["network process"] > 0.01 and cores["adaptation process"] > 0.01, cores
    # the control thread is one thread of the control process: never more than it
    assert 0 < cores["control thread"] <= cores["control process"] + 0.02, cores
    assert r["cpu"]["total_cores"] == pytest.approx(sum(v for k, v in cores.items() if k != "control thread"))
    parts = r["tick_parts_ms_per_s"]
    assert {"sense", "safety", "control", "record"} <= set(parts) and all(v >= 0 for v in parts.values()), (
        parts
    )
    # the parts are wall time of the control thread: together never more than the trial's second
    assert sum(parts.values()) <= 1000.0 * 1.05, parts
    text = format_text(r)
    assert "CPU, cores per second of the trial: " in text and "network process" in text


def test_bench_loop_on_the_replay_backend_needs_its_recording(capsys) -> None:
    assert main(["bench", "loop", "--backend", "replay"]) == 2
    err = capsys.readouterr().err
    assert "--backend replay needs --recording FILE" in err and "Traceback" not in err
