"""Lab settings and a stored calibration for the rig tests."""

from __future__ import annotations

import tomllib

import numpy as np
from synthetic_scene import T_BASE_CAMERA

from studyapp.lab_settings import TEMPLATE, parse_lab_settings
from studyapp.rig import calibration as cal


def _lab(tmp_path, **robot_safety):
    data = tomllib.loads(TEMPLATE)
    data["robot"]["safety"].update(robot_safety)
    data["camera"]["crop_min_m"], data["camera"]["crop_max_m"] = [-0.5, -1.0, -0.1], [1.5, 1.0, 0.5]
    return parse_lab_settings(data, source=tmp_path / "lab.toml")


def _calibrate(tmp_path, lab) -> None:
    base = np.random.default_rng(0).uniform(0, 1, (8, 3))
    camera = (base - T_BASE_CAMERA[:3, 3]) @ T_BASE_CAMERA[:3, :3]
    cal.save(cal.solve(base, camera, camera_serial=lab.camera.serial), lab.calibration_path())
