"""Conformance checks every implementation of a device contract must pass (sim, real adapters over fakes).

Tests call these with a connected-capable device; nothing here is imported by production code.
"""

from __future__ import annotations

import numpy as np
import pytest

from hardware.contracts import (
    DepthCamera,
    DepthFrame,
    DeviceNotConnectedError,
    RobotArm,
    RobotState,
    Teleop,
    TeleopState,
)


def check_robot_arm(arm, *, settle=lambda: None) -> None:
    """``settle()`` lets time pass (the simulator's step; nothing on real hardware)."""
    assert isinstance(arm, RobotArm)
    arm.disconnect()
    arm.disconnect()  # idempotent
    assert not arm.is_connected
    with pytest.raises(DeviceNotConnectedError):
        arm.get_state()
    arm.connect()
    arm.connect()  # idempotent
    assert arm.is_connected
    s0 = arm.get_state()
    assert isinstance(s0, RobotState)
    # a target 1 m away is clamped to one control period's worth of motion, and the clamp is reported
    far = s0.T_base_tcp.copy()
    far[:3, 3] += np.array([0.0, 0.0, 1.0])
    sent = arm.send_pose_target(far)
    assert sent.shape == (4, 4)
    step = float(np.linalg.norm(sent[:3, 3] - s0.T_base_tcp[:3, 3]))
    assert 0.0 < step < 0.5
    settle()
    s1 = arm.get_state()
    assert s1.timestamp_s >= s0.timestamp_s
    arm.stop()
    settle()
    s2 = arm.get_state()
    settle()
    s3 = arm.get_state()
    np.testing.assert_allclose(s3.T_base_tcp, s2.T_base_tcp, atol=1e-9)  # stop holds
    with pytest.raises(ValueError):
        arm.send_pose_target(np.eye(3))


def check_depth_camera(cam) -> DepthFrame:
    assert isinstance(cam, DepthCamera)
    cam.disconnect()
    cam.disconnect()  # idempotent
    with pytest.raises(DeviceNotConnectedError):
        cam.get_frame()
    cam.connect()
    frame = cam.get_frame()
    assert isinstance(frame, DepthFrame)
    assert frame.points_base.dtype == np.float32 and frame.points_base.ndim == 2
    assert np.all(np.isfinite(frame.points_base))
    return frame


def check_teleop(dev) -> TeleopState:
    assert isinstance(dev, Teleop)
    with pytest.raises(DeviceNotConnectedError):
        dev.get_state()
    dev.connect()
    dev.connect()  # idempotent
    state = dev.get_state()
    assert isinstance(state, TeleopState)
    assert state.twist.shape == (6,) and np.all(np.abs(state.twist) <= 1.0 + 1e-9)
    dev.disconnect()
    dev.disconnect()  # idempotent
    assert not dev.is_connected
    with pytest.raises(DeviceNotConnectedError):
        dev.get_state()
    return state
