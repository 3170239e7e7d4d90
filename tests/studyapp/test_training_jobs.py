"""studyapp.training_jobs on its own: a child's lines become typed records in order, a failure says why from
the child's last words, cancel interrupts it; the CLI's --progress-json lines parse into the same records; and
the headless modules the app's screen wraps load no textual (nor torch, for the job runner)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from studyapp import training_jobs as tj
from studyapp.errors import UserError


def _child(code: str) -> list[str]:
    return [sys.executable, "-c", textwrap.dedent(code)]


def _run(argv, timeout_s: float = 20.0) -> tuple[list[tj.JobRecord], tj.Job]:
    records: list[tj.JobRecord] = []
    done = threading.Event()

    def on_record(r: tj.JobRecord) -> None:
        records.append(r)
        if isinstance(r, tj.JobExit):
            done.set()

    job = tj.Job(argv, on_record, grace_s=2.0)
    job.start()
    assert done.wait(timeout_s), records
    return records, job


FAKE_TRAIN = """
    import json, sys
    w = lambda **r: print(json.dumps(r), file=sys.stderr, flush=True)
    w(event="start", method="bc_lstm", out="x.pt", epochs=2)
    w(event="log", message="preparing")
    for step in range(1, 5):
        w(event="step", epoch=(step + 1) // 2, epochs=2, step=step, steps_total=4, loss=1.0 / step, elapsed_s=0.1 * step)
        if step % 2 == 0:
            w(event="epoch", epoch=step // 2, epochs=2, loss=0.5, elapsed_s=0.1 * step)
    print("a plain line on stdout")
    w(event="done", method="bc_lstm", out="x.pt", epochs_done=2, global_step=4, last_loss=0.5, data_hash="ab",
      wall_s=0.4, curve_png="x.pt.loss.png")
"""


def test_a_jobs_lines_arrive_as_typed_records_in_order() -> None:
    records, job = _run(_child(FAKE_TRAIN))
    kinds = [type(r).__name__ for r in records]
    assert kinds[:2] == ["TrainStarted", "JobLog"] and kinds[-2:] == ["TrainDone", "JobExit"]
    steps = [r for r in records if isinstance(r, tj.TrainStep)]
    assert [s.step for s in steps] == [1, 2, 3, 4] and steps[-1].steps_total == 4
    assert [r.epoch for r in records if isinstance(r, tj.TrainEpoch)] == [1, 2]
    assert tj.JobLog(text="a plain line on stdout") in records
    assert records[-1] == tj.JobExit(returncode=0, cancelled=False, error=None) and records[-1].ok
    assert not job.running


def test_a_failed_job_says_why_from_its_last_words() -> None:
    records, _ = _run(_child("""
        import sys
        print("some warning", file=sys.stderr)
        print("studyapp: error: --demos: nowhere is not a demonstration store", file=sys.stderr)
        sys.exit(2)
    """))  # fmt: skip
    end = records[-1]
    assert isinstance(end, tj.JobExit) and not end.ok and end.returncode == 2
    assert end.error == "--demos: nowhere is not a demonstration store"


def test_cancel_interrupts_the_child() -> None:
    records: list[tj.JobRecord] = []
    job = tj.Job(_child("""
        import sys, time
        print('{"event": "log", "message": "working"}', file=sys.stderr, flush=True)
        while True:
            time.sleep(0.05)
    """), records.append, grace_s=2.0)  # fmt: skip
    job.start()
    t0 = time.monotonic()
    while not records and time.monotonic() - t0 < 20:
        time.sleep(0.02)
    assert job.running
    job.cancel()
    assert job.wait(10.0) is not None and not job.running
    end = records[-1]
    assert isinstance(end, tj.JobExit) and end.cancelled and not end.ok and end.error is None


def test_a_job_that_ignores_the_interrupt_is_killed() -> None:
    records: list[tj.JobRecord] = []
    job = tj.Job(_child("""
        import signal, sys, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        print("ready", flush=True)
        while True:
            time.sleep(0.05)
    """), records.append, grace_s=0.5)  # fmt: skip
    job.start()
    t0 = time.monotonic()
    while not records and time.monotonic() - t0 < 20:
        time.sleep(0.02)
    job.cancel()
    assert job.wait(10.0) is not None and time.monotonic() - t0 < 15
    assert records[-1].cancelled


def test_parse_line_keeps_what_is_not_a_record() -> None:
    assert tj.parse_line("not json\n") == tj.JobLog(text="not json")
    assert tj.parse_line("{broken") == tj.JobLog(text="{broken")
    other = json.dumps({"event": "step", "epoch": 1})  # fields missing: shown, never lost or crashing
    assert tj.parse_line(other) == tj.JobLog(text=other)
    line = json.dumps(dict(event="step", epoch=1, epochs=3, step=7, steps_total=30, loss=0.25, elapsed_s=1.5))
    assert tj.parse_line(line) == tj.TrainStep(
        epoch=1, epochs=3, step=7, steps_total=30, loss=0.25, elapsed_s=1.5
    )


def test_the_train_request_refuses_what_the_cli_refuses(tmp_path) -> None:
    with pytest.raises(UserError, match="unknown method 'nope'"):
        tj.check_train_request("nope", tmp_path, None)
    with pytest.raises(UserError, match="not a demonstration store"):
        tj.check_train_request("bc_lstm", tmp_path, None)
    (tmp_path / "index.json").write_text("{}")
    with pytest.raises(UserError, match="expected >= 1, got 0"):
        tj.check_train_request("bc_lstm", tmp_path, 0)
    tj.check_train_request("bc_lstm", tmp_path, 2)
    req = tj.TrainRequest(method="bc_lstm", demos=tmp_path, out=tmp_path / "a.pt", epochs=2)
    assert req.argv()[1:4] == ["-m", "studyapp", "train"] and req.argv()[-1] == "--progress-json"
    assert req.command_line().startswith("studyapp train --method bc_lstm")
    (tmp_path / "bc_lstm.pt").write_bytes(b"")
    assert tj.free_checkpoint_path(tmp_path, "bc_lstm").name == "bc_lstm-2.pt"


HYGIENE = """
import sys
import studyapp.training_jobs, studyapp.demos, hardware.real.key_feed
bad = [m for m in ("textual", "torch", "pybullet") if m in sys.modules]
print(",".join(bad))
"""


def test_the_headless_modules_load_no_textual_torch_or_pybullet() -> None:
    out = subprocess.run([sys.executable, "-c", HYGIENE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


def test_the_key_feed_drives_the_keyboard_teleop_and_control_requests_are_taken_once() -> None:
    from hardware.real.key_feed import KeyFeed, key_fed_keyboard
    from studyapp.demos import TeleopControl

    feed = KeyFeed()
    teleop = key_fed_keyboard(feed, hold_s=0.5)
    teleop.connect()
    feed.press("w")
    feed.press("j")
    twist = teleop.get_state().twist
    assert twist[0] == pytest.approx(0.6) and twist[5] == pytest.approx(0.6) and not twist[1:5].any()
    control = TeleopControl()
    assert control.take() is None
    control.request("redo")
    assert control.take() == "redo" and control.take() is None
    control.request("stop")
    control.request("done")  # once asked to stop, the session stops whatever comes after
    assert control.stopped and control.take() == "stop" and control.take() == "stop"
    with pytest.raises(ValueError, match="expected one of"):
        control.request("pause")
