"""Extrinsic calibration: the rigid fit recovers a known transform within 1 mm / 0.1 degree from noisy touched
points, the sphere fit finds a sphere's centre from its visible cap, and a trial is refused with a missing, old
or foreign calibration."""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hardware.calibration import fit_rigid, fit_sphere, nearest_blob
from studyapp.errors import UserError
from studyapp.rig import calibration as cal


def _truth(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def test_rigid_fit_recovers_the_camera_pose() -> None:
    rng = np.random.default_rng(1)
    T = _truth()
    base = rng.uniform([0.3, -0.4, 0.0], [0.9, 0.4, 0.6], size=(12, 3))  # TCP positions
    camera = (base - T[:3, 3]) @ T[:3, :3]  # the same points in the camera frame (T maps camera -> base)
    camera += rng.normal(scale=0.0005, size=camera.shape)  # 0.5 mm of detection noise
    c = cal.solve(base, camera, camera_serial="123456789012")
    R_err = Rotation.from_matrix(c.T_base_camera[:3, :3] @ T[:3, :3].T).magnitude()
    assert np.linalg.norm(c.T_base_camera[:3, 3] - T[:3, 3]) < 1e-3 and np.degrees(R_err) < 0.1
    assert 0 < c.rms_residual_m < 1e-3
    np.testing.assert_allclose(c.T_base_camera @ np.linalg.inv(c.T_base_camera), np.eye(4), atol=1e-12)
    # a bad pair (the sphere was mis-detected) is refused unless forced
    camera[3] += 0.05
    with pytest.raises(UserError, match="worst pair #4"):
        cal.solve(base, camera)
    assert cal.solve(base, camera, force=True).max_residual_m > 0.01
    with pytest.raises(UserError, match="collinear"):
        line = np.outer(np.linspace(0, 1, 8), [1.0, 0.0, 0.0])
        cal.solve(line, line)
    with pytest.raises(ValueError, match=r"expected \(N, 3\)"):
        fit_rigid(np.zeros((5, 2)), np.zeros((5, 2)))


def test_sphere_fit_on_the_visible_cap() -> None:
    rng = np.random.default_rng(2)
    centre, r = np.array([0.05, -0.02, 0.8]), 0.03
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cap = centre + r * d[d[:, 2] < -0.3]  # the side facing the camera
    table = np.column_stack([rng.uniform(-0.5, 0.5, (3000, 2)), np.full(3000, 1.2)])
    blob = nearest_blob(np.vstack([cap, table]))
    c, radius, rms = fit_sphere(blob + rng.normal(scale=2e-4, size=blob.shape))
    assert np.linalg.norm(c - centre) < 2e-3 and abs(radius - r) < 2e-3 and rms < 1e-3


def test_a_trial_is_refused_without_a_current_calibration(tmp_path) -> None:
    path = tmp_path / "calibration.json"
    with pytest.raises(cal.CalibrationError, match="no camera calibration"):
        cal.load_current(path, timedelta(days=30))
    rng = np.random.default_rng(3)
    base = rng.uniform(0, 1, (8, 3))
    c = cal.solve(base, base, camera_serial="111111111111")
    cal.save(c, path)
    assert cal.load_current(path, timedelta(days=30)).n_pairs == 8
    old = replace(c, created_utc=datetime.now(UTC) - timedelta(days=31))
    cal.save(old, path)
    with pytest.raises(cal.CalibrationError, match="31 days old"):
        cal.load_current(path, timedelta(days=30))
    cal.save(c, path)
    with pytest.raises(cal.CalibrationError, match="is of camera 111111111111"):
        cal.load_current(path, timedelta(days=30), camera_serial="222222222222")
    path.write_text("{not json")
    with pytest.raises(cal.CalibrationError, match="not a readable calibration"):
        cal.load_current(path, timedelta(days=30))
