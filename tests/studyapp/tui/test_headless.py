"""The headless modules under the app: the embedded default study, the one-writer lock, the live state folded from
runner events, the throttle, the motion cue, the overview; and that none of them loads textual."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest

from studyapp.app_lock import StudyLock
from studyapp.default_study import DATA_DIR_ENV, DEFAULT_SEED, open_default_study
from studyapp.errors import StateError
from studyapp.live import EventThrottle, LiveState, motion_cue
from studyapp.overview import overview
from studyapp.runner import events as ev
from studyapp.study.schedule import schedule_rows

LIMITS = ev.Limits(max_tool_force_n=120.0, max_joint_momentum_kgms=20.0, stall_timeout_s=5.0)
RATES = ev.LoopRates(
    tick_hz=60.0, fresh_correction_hz=51.0, chunk_hz=3.75, late_ticks=1, stale_commands=0, ticks=9
)


def telemetry(t: float, force: float = 10.0) -> ev.Telemetry:
    return ev.Telemetry(trial_id=1, t_s=t, phase="motion", dressing_ratio=0.4, tool_force_n=force,
                        joint_momentum_kgms=2.0, limits=LIMITS, stall_s=0.5, correction="held", correction_mm=4.0,
                        correction_deg=1.0, rates=RATES, tcp_m=(0.0, 0.0, 0.0))  # fmt: skip


def test_the_default_study_is_made_once_in_the_data_dir_with_a_virtual_participant(
    tmp_path, monkeypatch
) -> None:
    monkeypatch.setenv(DATA_DIR_ENV, str(tmp_path))
    first = open_default_study(actor="JS")
    assert first.created and first.enrolled == [("P01", "virtual"), ("P02", "rehearsal")]
    assert first.study.path == tmp_path / "default-study"
    rows = schedule_rows(first.study, "P01")
    assert len(rows) == 28 and first.study.protocol.name == "canonical_motion"
    assert overview(first.study).seed == DEFAULT_SEED
    first.study.close()
    again = open_default_study(actor="JS")
    assert not again.created and again.enrolled == []  # reopened as it stands, nobody enrolled twice
    again.study.close()


def test_a_second_writer_is_refused_with_who_holds_the_study(tmp_path) -> None:
    held = StudyLock(tmp_path, "JS").acquire()
    with pytest.raises(StateError, match=r"already open in another studyapp window.*operator JS"):
        StudyLock(tmp_path, "KL").acquire()
    held.release()
    with StudyLock(tmp_path, "KL") as again:  # released (or its holder died): the next one gets it
        assert again.held


def test_the_live_state_follows_the_typed_events() -> None:
    s = LiveState()
    s.apply(ev.TrialStarted(trial_id=1, attempt_id=7, method_code="C", pacing="realtime", control_rate_hz=60.0,
                            limits=LIMITS))  # fmt: skip
    s.apply(ev.PhaseChanged(trial_id=1, t_s=1.5, phase="motion"))
    for i in range(3):
        s.apply(telemetry(1.5 + i / 10, force=10.0 + i))
    assert (s.attempt_id, s.method_code, s.phase, s.t_motion_s) == (7, "C", "motion", 1.5)
    assert s.max_force_n == 120.0 and list(s.force_history) == [10.0, 11.0, 12.0]
    assert s.correction == "held" and s.fresh_correction_hz == 51.0 and s.late_ticks == 1
    s.apply(
        ev.SafetyStop(trial_id=1, t_s=2.0, reason="safety_force", value=130.0, limit=120.0, message="force")
    )
    s.apply(ev.TrialFinished(trial_id=1, attempt_id=7, t_s=2.0, reason="safety_force", inserted=True,
                             dressing_ratio=0.5))  # fmt: skip
    assert not s.running and s.end_reason == "safety_force" and s.dressing_ratio == 0.5
    assert any("SAFETY STOP safety force" in line for line in s.log)
    assert s.force_n == 130.0  # the panel shows the value that tripped the stop, not the sample before it


def test_the_throttle_batches_telemetry_keeps_every_sample_and_passes_other_events_at_once() -> None:
    batches: list[list] = []
    throttle = EventThrottle(batches.append, interval_s=10.0)
    throttle(telemetry(0.0))  # the first one goes at once
    for i in range(1, 50):
        throttle(telemetry(i / 60))
    assert len(batches) == 1
    throttle(ev.PhaseChanged(trial_id=1, t_s=1.0, phase="motion"))  # flushes what was held, in order
    assert len(batches) == 2 and len(batches[1]) == 50 and batches[1][-1].kind == "phase"


def test_the_throttle_never_waits_for_the_face() -> None:
    # the face's emit is slow: the runner thread pays only for the emits that go out (1 in 60 here)
    def slow_emit(batch) -> None:
        time.sleep(0.05)

    throttle = EventThrottle(slow_emit, interval_s=0.1)
    t0 = time.perf_counter()
    for i in range(600):
        throttle(telemetry(i / 600))
    assert time.perf_counter() - t0 < 0.05 * 10 + 0.5


def test_the_motion_cue_depends_on_the_condition_and_clock_only() -> None:
    import inspect

    # nothing of the method reaches the participant's cue: it is made from the condition's motion and the clock
    assert list(inspect.signature(motion_cue).parameters) == [
        "motion",
        "phase",
        "t_s",
        "t_motion_s",
        "delay_s",
    ]
    a = motion_cue("up_and_down", "motion", 3.2, 1.0)
    assert "raise and lower" in a.headline and a.beat.endswith(("up", "down"))
    assert motion_cue("waving", "motion", 3.2, 1.0).headline != a.headline  # the condition's motion shows
    assert (
        motion_cue("up_and_down", "motion", 1.2, 1.0).beat
        != motion_cue("up_and_down", "motion", 2.2, 1.0).beat
    )
    assert "still" in motion_cue("waving", "static_insertion", 0.5, None).headline.lower()


def test_the_motion_cue_counts_down_the_protocols_delay_before_the_beat() -> None:
    # the hand went through at t = 1.0 s; the protocol's participant starts moving 3 s later
    wait = [motion_cue("waving", "motion", t, 1.0, delay_s=3.0) for t in (1.0, 2.5, 3.9)]
    assert [c.beat for c in wait] == ["start in 3 s", "start in 2 s", "start in 1 s"]
    assert all(c.headline.startswith("Get ready") and "wave" in c.headline for c in wait)
    moving = motion_cue("waving", "motion", 4.2, 1.0, delay_s=3.0)
    assert moving.headline.startswith("Now") and moving.beat == motion_cue("waving", "motion", 1.2, 1.0).beat


def test_the_headless_modules_never_load_textual() -> None:
    mods = [
        "studyapp.default_study",
        "studyapp.app_lock",
        "studyapp.live",
        "studyapp.overview",
        "studyapp.reporting",
    ]
    code = "import sys\n" + "".join(f"import {m}\n" for m in mods) + "print('textual' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert out == "False"


def test_a_background_thread_can_post_while_the_lock_is_held() -> None:
    # the runner thread and the UI's flush timer call the throttle concurrently; no sample is lost or doubled
    got: list = []
    lock = threading.Lock()

    def emit(batch) -> None:
        with lock:
            got.extend(batch)

    throttle = EventThrottle(emit, interval_s=0.001)
    threads = [
        threading.Thread(target=lambda: [throttle(telemetry(i)) for i in range(200)]) for _ in range(2)
    ]
    flusher = threading.Thread(target=lambda: [throttle.flush() for _ in range(200)])
    for t in (*threads, flusher):
        t.start()
    for t in (*threads, flusher):
        t.join()
    throttle.flush()
    assert len(got) == 400


def test_batches_taken_by_two_threads_are_applied_in_the_order_they_were_taken() -> None:
    # The runner's thread and the UI's flush timer both take batches; Textual queues the runner thread's post
    # later than the UI's own, so a later batch can arrive first (a snapshot once showed a stale 18 % that way).
    from studyapp.live import EventThrottle, InOrder

    posted: list = []
    throttle = EventThrottle(posted.append, interval_s=10.0)

    class E:
        def __init__(self, kind: str, n: int) -> None:
            self.kind, self.n = kind, n

    throttle(E("phase", 0))  # taken at once: batch 0
    throttle(E("telemetry", 1))
    throttle.flush()  # batch 1
    throttle(E("telemetry", 2))
    throttle(E("trial_finished", 3))  # batch 2
    assert [b.seq for b in posted] == [0, 1, 2]
    order = InOrder()
    applied = [e.n for b in (posted[1], posted[2], posted[0]) for batch in order.accept(b) for e in batch]
    assert applied == [0, 1, 2, 3]  # batch 1 and 2 waited for batch 0
