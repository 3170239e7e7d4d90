"""The rig refusing a command mid-trial: the UR10e's ``servoL`` returns False (the ur_rtde double's refusing
host), with the servo loop in its own process as on the rig. A safety event, not a crash: the trial ends as a
protective stop, nothing more is streamed, and the recording shows the arm held where the refusal left it."""

from __future__ import annotations

import threading
import time

import fake_ur_rtde as fake
import numpy as np
from rig_fixtures import _calibrate, _lab

from hardware.real.ur_rtde_arm import URRtdeArm
from studyapp.recording import read_recording, verify_recording
from studyapp.rig.backend import RigBackend
from studyapp.runner.executor import LoadedMethod, LoopSettings
from studyapp.runner.trial import TrialRunner
from studyapp.store.models import Attempt
from studyapp.study.folders import create_study, open_study
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows

REFUSING = next(iter(fake.REFUSES_SERVO_AFTER_S))
FAKE = ("fake_ur_rtde",) * 3


class _Frame:
    def __init__(self, t: float, points: np.ndarray) -> None:
        self.timestamp_s, self.points_base, self.rgb = t, points, None


class ArmCamera:
    """A depth camera double at 30 Hz: an arm-like line of points in the base frame, from near the TCP outward."""

    def __init__(self, tcp: np.ndarray) -> None:
        rng = np.random.default_rng(0)
        line = np.linspace(0.12, 0.7, 400)[:, None] * np.array([1.0, 0.0, 0.0])
        self.points = (tcp + line + rng.normal(0, 0.002, line.shape)).astype(np.float32)
        self._stop = threading.Event()

    def connect(self) -> None:
        self._stop.clear()

    def get_frame(self) -> _Frame:
        time.sleep(1 / 30)
        return _Frame(time.monotonic(), self.points)

    def disconnect(self) -> None:
        self._stop.set()


class Sideways:
    """A policy double: a chunk of targets 5 mm apart along +y from where the TCP is, its orientation kept."""

    def predict_poses(self, points_base: np.ndarray, T_base_tcp: np.ndarray) -> np.ndarray:
        out = np.stack([T_base_tcp.copy() for _ in range(8)])
        out[:, 1, 3] += 0.005 * np.arange(1, 9)
        return out


def _load(method: str) -> LoadedMethod:
    return LoadedMethod(policy=Sideways(), use_adaptation=False, checkpoint_sha256="f" * 64)


def test_a_refused_servo_command_is_a_safety_event_and_nothing_more_is_sent(tmp_path) -> None:
    fake.ROBOTS.pop(REFUSING, None)
    lab = _lab(tmp_path)
    _calibrate(tmp_path, lab)
    arm = URRtdeArm(lab.arm_config(host=REFUSING, modules=FAKE, isolation="process", state_timeout_s=2.0))
    tcp0 = np.array(fake.FakeRobot().pose[:3])
    rig = RigBackend(lab, arm=arm, camera=ArmCamera(tcp0))
    study = create_study(tmp_path / "s", "canonical_motion", seed=3, actor="t")
    try:
        enrol(study, sex="f", height_cm=165, arm_length_cm=70, actor="t")
        trial = schedule_rows(study, "P01")[0].trial_id
        runner = TrialRunner(study, rig, _load, None, settings=LoopSettings(pacing="realtime"), operator="t")
        res = runner.run_trial(trial)
        figures = arm.servo_figures()
        held = arm.get_state().T_base_tcp
        time.sleep(0.3)  # longer than the servo loop's command timeout: still nothing streamed, nothing moved
        assert arm.servo_figures()["servo_failures"] == figures["servo_failures"]
        np.testing.assert_allclose(arm.get_state().T_base_tcp, held)
    finally:
        rig.close()
        study.close()
    assert res.termination_reason == "protective_stop"
    # one refused servoL, then nothing more was sent to the controller
    assert figures["servo_failures"] == 1
    with open_study(tmp_path / "s") as again, again.read() as s:
        a = s.get(Attempt, res.attempt_id)
        (event,) = a.safety_events
        assert event.kind == "protective_stop" and "servoL returned False" in event.details_json
        rel, sha = a.recording_path, a.recording_sha256
    assert verify_recording(tmp_path / "s" / rel) == sha
    rec = read_recording(tmp_path / "s" / rel)
    tel = rec["streams"]["telemetry"]
    (safety,) = [e for e in rec["events"] if e["kind"] == "safety"]
    assert safety["safety_kind"] == "protective_stop"
    t, targets, tcp = tel["t_s"], tel["T_base_target"], tel["T_base_tcp"]
    assert np.ptp(tcp[:, 1, 3]) > 0.02  # the arm really moved before the refusal
    # No recorded tick after the one that saw the refusal; the last commands are the held pose (what the
    # adapter answers once the arm is stopped), never a target away from it.
    assert t.max() <= safety["t_s"] + 1e-9
    last = targets[-1]
    assert np.isfinite(last).all() and np.linalg.norm(last[:3, 3] - held[:3, 3]) < 0.01
    assert np.linalg.norm(tcp[-1][:3, 3] - held[:3, 3]) < 0.005
