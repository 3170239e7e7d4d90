"""`studyapp run` and `studyapp bench loop` from the command line: real time by default, Ctrl-C as the operator
stop, the refusals that come before anything is written, and wall-clock figures in `bench loop --json`."""

from __future__ import annotations

import json
import os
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


def test_run_is_real_time_and_ctrl_c_is_the_operator_stop(study_dir) -> None:
    """One trial of P01 through the CLI in a subprocess: real-time pacing with the network and the adaptation
    in their own processes; SIGINT (Ctrl-C) mid-trial stops the robot and records an operator stop."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [*STUDYAPP, "run", "--study", str(study_dir), "--participant", "P01", "--limit", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        start_new_session=True,  # its own process group, as a terminal's foreground job: SIGINT reaches all
    )
    lines = []
    try:
        deadline = time.monotonic() + 240
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.lstrip().startswith("trial ") and "method" in line:
                # the trial is under way: wait until its recording holds a whole chunk of telemetry (64 ticks
                # recorded), however slowly a loaded machine runs it, then Ctrl-C
                first_chunk = study_dir / "recordings" / "a000001" / "telemetry" / "000000.npz"
                while not first_chunk.exists():
                    assert time.monotonic() < deadline and proc.poll() is None, "".join(lines)
                    time.sleep(0.05)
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
    # no terminal to ask at: the stop waits for the operator's word, and the command says how to give it
    assert "waits for the operator's word: studyapp outcome stop" in text
    with open_study(study_dir) as study, study.read() as s:
        a = s.scalars(select(Attempt)).one()
        assert a.termination_reason == "operator_stop" and a.status == "stopped"
        rec = read_recording(study.path / a.recording_path)
    assert rec["sealed"] and rec["meta"]["pacing"] == "realtime"
    loop = rec["summary"]["loop"]
    assert loop["clock"].startswith("wall") and loop["ticks"] >= 64
    # stopped at the first tick after the signal (the robot halts in the cycle it arrives in)
    assert rec["summary"]["operator_stop"]["ticks_after_request"] in (0, 1)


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


def test_bench_loop_on_the_replay_backend_needs_its_recording(capsys) -> None:
    assert main(["bench", "loop", "--backend", "replay"]) == 2
    err = capsys.readouterr().err
    assert "--backend replay needs --recording FILE" in err and "Traceback" not in err
