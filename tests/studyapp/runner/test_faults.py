"""Faults inside a running real-time trial, with the processes as `studyapp run` has them (the simulator, the
network and the adaptation each in their own process): a child killed with SIGKILL, the camera going silent.
Each checks, from the attempt's recording, what the robot was commanded after the fault: it holds (nothing more
is sent, or the same target), it never jumps; the trial ends as a device fault naming what failed, the recording
is sealed, and the session runs its next trial with fresh processes."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from hardware.sim.setup import RobotConfig
from studyapp.recording import read_recording, verify_recording
from studyapp.runner.executor import LoopSettings, StopRequest
from studyapp.runner.session import TrialSession, pending_trials
from studyapp.store.models import Attempt, SafetyEvent
from studyapp.study.folders import create_study
from studyapp.study.participants import enrol

PERIOD_S = 1 / 60  # LoopSettings' control rate
FAULT_AT_S = 1.0  # into the static insertion phase, which takes several seconds


@pytest.fixture
def study(tmp_path: Path):
    # The canonical protocol with a long stall rule: on a loaded shared machine the network (nice +5) may be slow
    # enough to leave the robot still for 5 s before the fault is injected, which would end the trial first.
    from protocols.schema import load_protocol

    text = load_protocol("canonical_motion").text
    assert "stall_timeout_s = 5.0" in text
    protocol = tmp_path / "canonical_patient.toml"
    protocol.write_text(text.replace("stall_timeout_s = 5.0", "stall_timeout_s = 60.0"))
    s = create_study(tmp_path / "s", protocol, seed=5, actor="t")
    enrol(s, sex="m", height_cm=178, arm_length_cm=77, simulated=True, actor="t")
    yield s
    s.close()


@pytest.fixture
def session(study):
    with TrialSession(study, settings=LoopSettings(pacing="realtime"), operator="t") as sess:
        yield sess


def _kill_and_wait(pid: int, timeout_s: float = 10.0) -> None:
    """kill -9 a child of this process, then wait until it has wholly exited, every thread of it (waitid without
    reaping it: the leader of a process shows as a zombie while its other threads may still be exiting)."""
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
                return
        except ChildProcessError:  # already reaped
            return
        time.sleep(0.001)
    raise AssertionError(f"pid {pid} still running {timeout_s} s after SIGKILL")


COMMANDED_BEFORE = (
    30  # targets the trial has really sent before the fault (a loaded machine's first chunk is late)
)


class FaultAt:
    """An on_event hook: at the first telemetry at or after ``at_s`` of the trial, once the robot has been sent
    COMMANDED_BEFORE targets (still in the static insertion phase), it runs ``fault`` (on the loop's own thread,
    between two ticks, so the tick the fault happened after is known exactly)."""

    def __init__(self, fault, at_s: float = FAULT_AT_S, commanded: int = COMMANDED_BEFORE) -> None:
        self.fault, self.at_s, self.commanded = fault, at_s, commanded
        self.t_s: float | None = None

    def __call__(self, event) -> None:
        if event.kind != "telemetry" or self.t_s is not None or event.t_s < self.at_s:
            return
        # in the static phase: a participant moving against a held robot would end the trial on its own
        assert event.phase == "static_insertion", "the trial reached its motion phase before the fault"
        if event.rates.ticks - event.rates.stale_commands >= self.commanded:
            self.t_s = event.t_s
            self.fault()


def _attempt(study, attempt_id: int):
    with study.read() as s:
        a = s.get(Attempt, attempt_id)
        events = s.query(SafetyEvent).filter_by(attempt_id=attempt_id).all()
        return a.termination_reason, a.recording_path, a.recording_sha256, [(e.kind, e.t_s) for e in events]


def _telemetry(rec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tel = rec["streams"]["telemetry"]
    return tel["t_s"], tel["T_base_target"], tel["T_base_tcp"]


def _safety_event(rec) -> dict:
    (ev,) = [e for e in rec["events"] if e["kind"] == "safety"]
    return ev


def _assert_nothing_more_commanded(rec, fault_t_s: float) -> None:
    """The robot holds from the tick after the fault: no target sent after it (a hold sends none), and the cycle
    that saw the fault was the one right after it."""
    t, targets, _ = _telemetry(rec)
    assert len(t) > 30  # the trial really ran before the fault
    after = t > fault_t_s + 1e-9
    assert not np.isfinite(targets[after]).any(), "a target was commanded after the fault"
    ev = _safety_event(rec)
    assert ev["safety_kind"] == "device_fault"
    assert ev["t_s"] <= fault_t_s + PERIOD_S + 1e-6, "the fault was not seen in the next cycle"


def _child_pids(session, method: str) -> tuple[int, int | None]:
    policy = session.runner.load_method(method).policy
    adapter = session.adapters._adapter
    return policy._proc.pid, (adapter._proc.pid if adapter is not None else None)


def _trial_of(study, method: str, skip: int = 0) -> int:
    return pending_trials(study, "P01", methods=[method])[skip]


def _run_next_and_stop(session, study, method: str, killed: int) -> None:
    """The session's next trial runs, on a new process where one was killed; it is stopped a moment in."""
    stop = StopRequest()
    seen: dict = {}

    def look(event) -> None:
        if event.kind == "telemetry" and "pids" not in seen and event.t_s >= 0.3:
            seen["pids"] = _child_pids(session, method)
            stop.request()

    session.runner.executor.on_event = look
    res = session.run_trial(_trial_of(study, method), stop)
    assert res.termination_reason == "operator_stop"
    assert killed not in seen["pids"] and all(psutil.pid_exists(p) for p in seen["pids"])


def test_a_killed_policy_process_holds_the_robot_and_ends_the_trial_as_a_device_fault(session, study) -> None:
    trial = _trial_of(study, "ours")
    session.preflight(trial)
    pids = _child_pids(session, "ours")
    hook = FaultAt(lambda: _kill_and_wait(pids[0]))
    session.runner.executor.on_event = hook
    res = session.run_trial(trial)  # no exception: a dead child is a fault of the trial, not of the runner
    assert hook.t_s is not None and res.termination_reason == "device_fault"
    reason, rel, sha, events = _attempt(study, res.attempt_id)
    assert reason == "device_fault" and [k for k, _ in events] == ["device_fault"]
    assert verify_recording(study.path / rel) == sha  # sealed
    rec = read_recording(study.path / rel)
    _assert_nothing_more_commanded(rec, hook.t_s)
    message = _safety_event(rec)["message"]
    assert f"inference process (policy-ours, pid {pids[0]})" in message and "SIGKILL" in message
    # the arm stayed where the last commanded tick left it: the last recorded row is the tick before the fault's
    # (that tick ends before it records), so the arm may have gone one more control step, at most the TCP speed
    # limit for 1/60 s (16.7 mm); under load it was measured 14 mm, a slow arm moves ~3 mm
    _, _, tcp = _telemetry(rec)
    now = session.backend.robot_state().T_base_tcp
    one_step_m = RobotConfig().max_tcp_speed_mps / LoopSettings().control_rate_hz
    assert np.linalg.norm(now[:3, 3] - tcp[-1][:3, 3]) <= one_step_m + 1e-3
    _run_next_and_stop(session, study, "ours", killed=pids[0])


def test_a_killed_adaptation_process_ends_the_trial_as_a_device_fault_by_default(session, study) -> None:
    trial = _trial_of(study, "ours")
    session.preflight(trial)
    pids: dict = {}

    def kill() -> None:
        pids["both"] = _child_pids(session, "ours")
        _kill_and_wait(pids["both"][1])

    hook = FaultAt(kill)
    session.runner.executor.on_event = hook
    res = session.run_trial(trial)
    assert res.termination_reason == "device_fault"
    reason, rel, sha, _ = _attempt(study, res.attempt_id)
    assert reason == "device_fault" and verify_recording(study.path / rel) == sha
    rec = read_recording(study.path / rel)
    _assert_nothing_more_commanded(rec, hook.t_s)
    message = _safety_event(rec)["message"]
    assert f"adaptation process (adaptation, pid {pids['both'][1]})" in message and "SIGKILL" in message
    assert "adaptation_lost" not in (rec["summary"]["loop"])
    _run_next_and_stop(session, study, "ours", killed=pids["both"][1])


def test_the_trial_goes_on_without_the_adaptation_only_where_the_protocol_says_so(session, study) -> None:
    # The protocol's [control] on_adaptation_fault = "continue" (read by the executor; set here on it directly)
    session.runner.executor.on_adaptation_fault = "continue"
    trial = _trial_of(study, "ours")
    session.preflight(trial)
    stop = StopRequest()
    pids: dict = {}

    def kill() -> None:
        pids["both"] = _child_pids(session, "ours")
        _kill_and_wait(pids["both"][1])

    hook = FaultAt(kill)

    def on_event(event) -> None:
        hook(event)
        if event.kind == "telemetry" and hook.t_s is not None and event.t_s >= hook.t_s + 1.0:
            stop.request()  # a second of the trial without TA is enough to see

    session.runner.executor.on_event = on_event
    res = session.run_trial(trial, stop)
    assert res.termination_reason == "operator_stop"  # it went on past the loss
    _, rel, sha, events = _attempt(study, res.attempt_id)
    assert events == [] and verify_recording(study.path / rel) == sha
    rec = read_recording(study.path / rel)
    (lost,) = [e for e in rec["events"] if e["kind"] == "adaptation_lost"]
    assert "adaptation process" in lost["message"] and lost["t_s"] <= hook.t_s + PERIOD_S + 1e-6
    assert "adaptation process" in rec["summary"]["loop"]["adaptation_lost"]  # the attempt says so
    t, targets, _ = _telemetry(rec)
    codes = rec["streams"]["telemetry"]["correction_state"]
    from studyapp.runner.events import CORRECTION_CODES

    later = t > lost["t_s"] + 1e-9
    assert later.sum() > 30 and set(codes[later]) <= {CORRECTION_CODES.index("off")}
    # never a jump: the held correction stays until the chunk's own end, then chunks run uncorrected; the
    # target across the loss moves no more than it did from one command to the next before it
    sent = np.isfinite(targets[:, 0, 3])
    p_before, p_after = targets[sent & ~later][:, :3, 3], targets[sent & later][:, :3, 3]
    normal = np.linalg.norm(np.diff(p_before, axis=0), axis=1).max()
    across = np.linalg.norm(p_after[0] - p_before[-1])
    assert across <= normal + 0.005, (across, normal)


def test_a_silent_camera_holds_the_robot_and_ends_the_trial_after_the_timeout(session, study) -> None:
    trial = _trial_of(study, "ours")
    session.preflight(trial)
    backend = session.backend
    real_frame = backend.camera_frame
    silent = threading.Event()
    backend.camera_frame = lambda: None if silent.is_set() else real_frame()
    hook = FaultAt(silent.set, at_s=0.5, commanded=6)  # early: a held robot must meet a still participant
    session.runner.executor.on_event = hook
    try:
        res = session.run_trial(trial)
    finally:
        del backend.camera_frame
    assert res.termination_reason == "device_fault"
    _, rel, sha, _ = _attempt(study, res.attempt_id)
    assert verify_recording(study.path / rel) == sha
    rec = read_recording(study.path / rel)
    t, targets, tcp = _telemetry(rec)
    timeout_s = session.runner.executor.limits.device_timeout_s  # the protocol's (0.5 s where it is silent)
    (stale,) = [e for e in rec["events"] if e["kind"] == "observation_stale"]
    assert stale["t_s"] <= hook.t_s + PERIOD_S + 1e-6  # held from the first cycle without a frame
    held = t > hook.t_s + PERIOD_S + 1e-9
    assert held.sum() >= int(timeout_s / PERIOD_S) - 2  # the loop kept ticking (and watching) meanwhile
    assert not np.isfinite(targets[held]).any()  # nothing commanded from the stale observation
    moved = np.linalg.norm(tcp[held][:, :3, 3] - tcp[held][0, :3, 3], axis=1)
    assert moved.max() < 0.005  # the arm holds where it was stopped
    ev = _safety_event(rec)
    assert ev["safety_kind"] == "device_fault" and "no camera frame" in ev["message"]
    assert hook.t_s + timeout_s <= ev["t_s"] <= hook.t_s + timeout_s + 3 * PERIOD_S


class DyingAdapter:
    """An asynchronous adapter's stand-in that behaves as ProcessAdapter does when its child dies: a constant
    3 cm correction while alive; once dead, ``fault()`` says so and the last correction is held until the next
    chunk's reference (identity then: a chunk's own observation needs none)."""

    asynchronous = False

    def __init__(self, config=None) -> None:
        self.config = config
        self.dead = False
        self._T = self._offset()

    @staticmethod
    def _offset() -> np.ndarray:
        T = np.eye(4)
        T[1, 3] = 0.03
        return T

    def fault(self) -> str | None:
        return "the adaptation process (adaptation, pid 0) died: killed by SIGKILL" if self.dead else None

    def set_reference(self, points_base, t_s=None) -> None:
        self._T = np.eye(4) if self.dead else self._offset()

    def correction(self, points_base, t_s=None):
        return self._T, {"trusted": not self.dead, "held": self.dead}


def test_going_on_without_the_adaptation_holds_its_last_correction_to_the_chunks_end(canonical_study, fakes):
    """The loop's half of an adaptation loss where the protocol lets the trial go on: the adapter stays in place
    (holding its last correction), so the target does not jump by the correction at the loss; lockstep on the
    fake world, so the loss falls between two ticks of one action of one chunk."""
    from studyapp.runner.events import CORRECTION_CODES
    from studyapp.runner.trial import TrialRunner
    from studyapp.study.schedule import schedule_rows

    study = canonical_study
    enrol(study, sex="x", height_cm=170, arm_length_cm=70, simulated=True, actor="t")
    trial = next(r.trial_id for r in schedule_rows(study, "P01") if r.method in ("ours", "dp3_ta"))
    adapters: list[DyingAdapter] = []

    def factory(scenario, backend, **kw) -> DyingAdapter:
        adapters.append(DyingAdapter(**kw))
        return adapters[-1]

    stop = StopRequest()
    hook = FaultAt(lambda: setattr(adapters[-1], "dead", True), commanded=0)

    def on_event(event) -> None:
        hook(event)
        if event.kind == "telemetry" and hook.t_s is not None and event.t_s >= hook.t_s + 0.5:
            stop.request()

    runner = TrialRunner(
        study,
        fakes["FakeWorld"](speed_mps=0.02),  # slow: still in the static phase at the loss
        fakes["loader_for"](fakes["TowardShoulder"]()),
        factory,
        on_event=on_event,
        operator="t",
    )
    runner.executor.on_adaptation_fault = "continue"
    res = runner.run_trial(trial, stop)
    assert res.termination_reason == "operator_stop"
    with study.read() as s:
        rel = s.get(Attempt, res.attempt_id).recording_path
    rec = read_recording(study.path / rel)
    (lost,) = [e for e in rec["events"] if e["kind"] == "adaptation_lost"]
    t, targets, _ = _telemetry(rec)
    corr = rec["streams"]["telemetry"]["correction"]
    kill = int(np.flatnonzero(np.isclose(t, hook.t_s))[0])
    assert np.isclose(lost["t_s"], t[kill + 1])  # seen in the next cycle
    # the loss falls inside one action of one chunk (lockstep: a chunk every 16 ticks, an action every 4)
    assert kill % 16 not in (15,) and kill % 4 != 3
    np.testing.assert_allclose(corr[kill + 1], corr[kill])  # held, not dropped
    assert corr[kill][1, 3] == pytest.approx(0.03)
    np.testing.assert_allclose(targets[kill + 1], targets[kill], atol=1e-12)  # no jump
    codes = rec["streams"]["telemetry"]["correction_state"]
    assert set(codes[kill + 1 :]) == {CORRECTION_CODES.index("off")}
    assert np.allclose(corr[-1], np.eye(4))  # later chunks run uncorrected
