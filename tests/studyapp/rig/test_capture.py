"""`studyapp calibrate capture`, headless: with the arm and the camera connected, each touch pairs the TCP's
position with the sphere's centre as the camera sees it; the pairs, kept and solved, recover the camera's pose
within 1 mm / 0.1 degree, and both devices are disconnected on leaving, an error included."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from rig_fixtures import _lab
from scipy.spatial.transform import Rotation

from studyapp.cli import main
from studyapp.rig import calibration as cal

RADIUS_M = 0.02


def _T_base_camera() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [170, 5, -90], degrees=True).as_matrix()
    T[:3, 3] = [0.9, 0.1, 0.7]
    return T


class _Arm:
    """The TCP (the sphere's centre) at the next of ``poses`` (base frame) each time it is read."""

    def __init__(self, poses: np.ndarray) -> None:
        self.poses, self.k, self.is_connected = poses, -1, False

    def connect(self) -> None:
        self.is_connected = True

    def disconnect(self) -> None:
        self.is_connected = False

    def get_state(self):
        self.k += 1
        T = np.eye(4)
        T[:3, 3] = self.poses[self.k]
        return SimpleNamespace(T_base_tcp=T)


class _Camera:
    """The sphere's visible cap around the arm's current TCP, in the camera's frame, behind a far wall."""

    def __init__(self, arm: _Arm, T_base_camera: np.ndarray) -> None:
        self.arm, self.T, self.is_connected = arm, T_base_camera, False
        self.rng = np.random.default_rng(4)

    def connect(self) -> None:
        self.is_connected = True

    def disconnect(self) -> None:
        self.is_connected = False

    def get_frame(self):
        centre_cam = (self.arm.poses[self.arm.k] - self.T[:3, 3]) @ self.T[:3, :3]
        d = self.rng.normal(size=(1500, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cap = centre_cam + RADIUS_M * d[d[:, 2] < -0.3]  # the side facing the camera (optical axis z)
        wall = np.column_stack([self.rng.uniform(-0.5, 0.5, (2000, 2)), np.full(2000, centre_cam[2] + 0.5)])
        pts = np.vstack([cap, wall])
        return SimpleNamespace(points_base=pts + self.rng.normal(scale=2e-4, size=pts.shape))


def test_captured_pairs_recover_the_camera_pose_and_the_devices_are_released(tmp_path) -> None:
    lab = _lab(tmp_path)
    T = _T_base_camera()
    poses = np.random.default_rng(5).uniform([0.3, -0.4, 0.1], [0.8, 0.4, 0.5], size=(8, 3))
    arm = _Arm(poses)
    camera = _Camera(arm, T)
    with cal.capture_rig(lab, radius_m=RADIUS_M, make_arm=lambda lab: arm,
                         make_camera=lambda lab: camera) as rig:  # fmt: skip
        assert arm.is_connected and camera.is_connected
        pairs = [rig.touch() for _ in poses]
    assert not arm.is_connected and not camera.is_connected
    base, cam = (np.asarray(x) for x in zip(*pairs, strict=True))
    np.testing.assert_allclose(base, poses)
    kept = cal.keep_pairs(lab, base, cam)
    assert kept == lab.calibration_path().with_suffix(".pairs.csv")
    c, path = cal.store(lab, *cal.read_pairs(kept))
    assert path == lab.calibration_path() and c.camera_serial == lab.camera.serial
    R_err = Rotation.from_matrix(c.T_base_camera[:3, :3] @ T[:3, :3].T).magnitude()
    assert np.linalg.norm(c.T_base_camera[:3, 3] - T[:3, 3]) < 1e-3 and np.degrees(R_err) < 0.1
    # the CLI solves the same kept pairs to the same calibration (with --out it needs no lab file)
    assert main(["calibrate", "solve", "--lab", str(tmp_path / "none.toml"), "--pairs", str(kept),
                 "--out", str(tmp_path / "again.json")]) == 0  # fmt: skip
    np.testing.assert_allclose(cal.load(tmp_path / "again.json").T_base_camera, c.T_base_camera, atol=1e-12)


def test_the_devices_are_released_when_a_touch_fails(tmp_path) -> None:
    lab = _lab(tmp_path)
    arm = _Arm(np.zeros((1, 3)))
    camera = _Camera(arm, _T_base_camera())
    with pytest.raises(IndexError), cal.capture_rig(lab, radius_m=RADIUS_M, make_arm=lambda lab: arm,
                                                    make_camera=lambda lab: camera) as rig:  # fmt: skip
        rig.touch()
        rig.touch()  # the arm has no second pose
    assert not arm.is_connected and not camera.is_connected
