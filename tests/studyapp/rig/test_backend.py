"""The rig backend composes the devices behind the runner's interface: every trial's preflight checks the
calibration, the robot's safety configuration against the protocol's and a stopped arm; the experimenter's
confirmations drive insertion and the end; the camera side can be replayed from a recording."""

from __future__ import annotations

import json
import threading
from dataclasses import replace

import numpy as np
import pytest
from rig_fixtures import _calibrate, _lab
from synthetic_scene import STAMPS_MS, T_BASE_CAMERA, record_synthetic

from hardware.real.realsense import RealSenseCamera, RealSenseConfig
from hardware.scenario import Scenario
from studyapp.rig import calibration as cal
from studyapp.rig.backend import KinematicArm, ReplayBackend, RigBackend, RigNotReady, shoulder_from_cloud
from studyapp.rig.safety import ProtocolLimits

SCENARIO = Scenario(garment="shirt", motion="static", motion_seed=1, height_cm=175, arm_length_cm=60, sex="m")


class _Arm(KinematicArm):
    """The arm's double for composition tests (the adapter has its own tests): what the controller reports."""

    def __init__(self, **report) -> None:
        T = np.eye(4)
        T[:3, 3] = [0.5, 0.0, 0.35]
        super().__init__(T, max_tcp_speed_mps=0.25, max_tcp_angular_speed_rad_s=1.0)
        self.report = dict(model="UR10", safety_status="Safetystatus: NORMAL", safety_mode="normal",
                           remote_control=True, step_time_s=0.002) | report  # fmt: skip
        self.stopped = False

    def controller_report(self):
        return self.report

    def get_state(self):
        s = super().get_state()
        return replace(s, is_protective_stopped=self.stopped, safety_message="protective stop" * self.stopped)


def _rig(tmp_path, arm=None, lab=None, **kw):
    lab = lab or _lab(tmp_path)
    path = tmp_path / "scene.db3"
    if not path.exists():
        record_synthetic(path, with_color=False, stamps_ms=[STAMPS_MS[0] + k * 1000 / 30 for k in range(60)])
    camera = RealSenseCamera(RealSenseConfig(T_base_camera=tuple(map(tuple, T_BASE_CAMERA)),
                                             playback_file=str(path), playback_real_time=True))  # fmt: skip
    return RigBackend(lab, arm=arm or _Arm(), camera=camera, **kw)


def test_a_trial_on_the_rig_runs_on_the_experimenters_confirmations(tmp_path) -> None:
    rig = _rig(tmp_path)
    _calibrate(tmp_path, rig.lab)
    try:
        rig.connect()
        rig.prepare(SCENARIO)
        assert rig.name == "real" and not rig.simulated
        state, frame = rig.robot_state(), rig.camera_frame()
        assert state is not None and frame is not None and frame.points_base.dtype == np.float32
        assert np.all(frame.points_base >= np.array(rig.lab.camera.crop_min_m) - 1e-6)  # the lab's crop box
        assert np.isfinite(rig.shoulder_estimate_base()).all()
        far = state.T_base_tcp.copy()
        far[:3, 3] += 1.0
        sent = rig.send_target(far)
        assert np.linalg.norm(sent[:3, 3] - state.T_base_tcp[:3, 3]) < 0.1  # the arm's cap holds
        assert not rig.insertion_detected() and rig.ground_truth() is None
        threading.Thread(target=rig.confirm_insertion).start()  # a TUI key, from another thread
        threading.Event().wait(0.05)
        assert rig.insertion_detected()
        rig.confirm_dressed()
        gt = rig.ground_truth()
        assert gt.dressing_ratio == 1.0 and gt.inserted and not gt.invalid_contact
        rig.prepare(SCENARIO)  # the next trial starts with nothing confirmed
        assert not rig.insertion_detected() and rig.ground_truth() is None
    finally:
        rig.close()


def test_preflight_refusals_name_what_to_do(tmp_path) -> None:
    rig = _rig(tmp_path)
    with pytest.raises(cal.CalibrationError, match="calibrate capture"):
        rig.connect()
    _calibrate(tmp_path, rig.lab)
    strict = _rig(tmp_path, lab=_lab(tmp_path, force_limit_n=150.0), protocol_limits=ProtocolLimits())
    with pytest.raises(RigNotReady, match="force limit 150 N is above the protocol's 120 N"):
        strict.connect()
    lower = _rig(tmp_path, lab=_lab(tmp_path, momentum_limit_kgms=18.0),
                 protocol_limits=ProtocolLimits(max_tool_force_n=120, max_joint_momentum_kgms=15))  # fmt: skip
    with pytest.raises(RigNotReady, match="momentum limit 18 kg m/s is above the protocol's 15"):
        lower.connect()
    with pytest.raises(RigNotReady, match="Remote Control"):
        _rig(tmp_path, arm=_Arm(remote_control=False)).connect()
    arm = _Arm()
    arm.stopped = True
    with pytest.raises(RigNotReady, match="hardware unlock"):
        _rig(tmp_path, arm=arm).connect()


def test_shoulder_is_the_far_end_of_the_arm() -> None:
    hand = np.array([0.6, 0.0, 0.2])
    shoulder = np.array([0.6, 0.6, 0.35])
    t = np.random.default_rng(0).uniform(0, 1, 400)[:, None]
    arm = hand + t * (shoulder - hand) + np.random.default_rng(1).normal(scale=0.02, size=(400, 3))
    est = shoulder_from_cloud(arm, hand)
    assert np.linalg.norm(est - shoulder) < 0.05
    with pytest.raises(RigNotReady, match="only 0 points"):
        shoulder_from_cloud(np.zeros((0, 3)), hand)


def test_replay_backend_plays_the_camera_side_of_a_trial(tmp_path) -> None:
    path = tmp_path / "trial.db3"
    record_synthetic(path, with_color=False, stamps_ms=[STAMPS_MS[0] + k * 1000 / 30 for k in range(30)])
    with pytest.raises(RigNotReady, match="no sidecar"):
        ReplayBackend(path).prepare(SCENARIO)
    side = {"T_base_camera": T_BASE_CAMERA.tolist(), "crop_min_m": [-1, -1, 0.1], "crop_max_m": [2, 1, 0.5]}
    (tmp_path / "trial.db3.json").write_text(json.dumps(side))
    b = ReplayBackend(path, insert_after_s=0.0)
    try:
        b.prepare(SCENARIO)
        f = b.camera_frame()
        assert f is not None and f.points_base.shape == (200, 3)  # only the box is inside the sidecar's crop
        assert b.simulated and b.name == "replay" and b.insertion_detected()
        s0 = b.robot_state()
        target = s0.T_base_tcp.copy()
        target[:3, 3] += 1.0
        assert np.linalg.norm(b.send_target(target)[:3, 3] - s0.T_base_tcp[:3, 3]) < 0.1
    finally:
        b.close()
