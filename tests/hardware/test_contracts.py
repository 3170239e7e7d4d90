"""The contracts' own checks, and that every simulated device satisfies its contract."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.contracts import (
    LABEL_ARM,
    CameraIntrinsics,
    DepthFrame,
    Device,
    DeviceError,
    DeviceNotConnectedError,
    RobotState,
    TeleopState,
    check_pose,
)


def _state(**kw) -> RobotState:
    base = dict(
        timestamp_s=0.0,
        T_base_tcp=np.eye(4),
        joint_positions_rad=np.zeros(6),
        joint_speeds_rad_s=np.zeros(6),
        tcp_speed_mps=0.0,
        joint_momentum_kgms=0.0,
        tool_force_n=np.array([3.0, 4.0, 0.0]),
    )
    base.update(kw)
    return RobotState(**base)


def test_robot_state_checks_shapes_and_reports_force_magnitude() -> None:
    assert _state().tool_force_magnitude_n == pytest.approx(5.0)
    with pytest.raises(ValueError, match=r"joint_positions_rad: expected \(6,\)"):
        _state(joint_positions_rad=np.zeros(5))
    with pytest.raises(ValueError, match="tool_force_n"):
        _state(tool_force_n=np.zeros((3, 1)))
    with pytest.raises(ValueError, match="joint_momentum_kgms"):
        _state(joint_momentum_kgms=-1.0)
    assert _state(is_protective_stopped=True).is_stopped


def test_check_pose_rejects_non_rigid_transforms() -> None:
    T = np.eye(4)
    T[:3, :3] *= 2.0
    with pytest.raises(ValueError, match="orthonormal"):
        check_pose(T, "T_x")
    with pytest.raises(ValueError, match=r"expected \(4, 4\)"):
        check_pose(np.eye(3))
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="det"):
        check_pose(mirror)


def test_depth_frame_checks_and_drops_ground_truth() -> None:
    K = CameraIntrinsics(width=4, height=3, fx=2.0, fy=2.0, cx=2.0, cy=1.5)
    pts = np.zeros((5, 3), dtype=np.float32)
    frame = DepthFrame(timestamp_s=1.0, points_base=pts, T_base_camera=np.eye(4), intrinsics=K,
                       labels=np.full(5, LABEL_ARM, dtype=np.uint8))  # fmt: skip
    assert frame.without_ground_truth().labels is None
    with pytest.raises(ValueError, match="float32"):
        DepthFrame(timestamp_s=0, points_base=pts.astype(np.float64), T_base_camera=np.eye(4), intrinsics=K)
    with pytest.raises(ValueError, match=r"expected \(N, 3\)"):
        DepthFrame(
            timestamp_s=0, points_base=np.zeros((5, 2), np.float32), T_base_camera=np.eye(4), intrinsics=K
        )
    with pytest.raises(ValueError, match="labels"):
        DepthFrame(timestamp_s=0, points_base=pts, T_base_camera=np.eye(4), intrinsics=K, labels=np.zeros(4))
    with pytest.raises(ValueError, match="rgb"):
        DepthFrame(timestamp_s=0, points_base=pts, T_base_camera=np.eye(4), intrinsics=K,
                   rgb=np.zeros((4, 3, 3), np.uint8))  # fmt: skip


def test_teleop_state_checks_twist() -> None:
    assert TeleopState(timestamp_s=0.0, twist=np.zeros(6), buttons=(True,)).buttons == (True,)
    with pytest.raises(ValueError, match="twist"):
        TeleopState(timestamp_s=0.0, twist=np.zeros(3))


class _Lamp(Device):
    """The smallest device: it counts what the base asks of it, and its first ``_open`` fails when told to."""

    kind = "lamp"

    def __init__(self, fail_first: bool = False) -> None:
        self.on, self.opened, self.closed, self.fail_first = False, 0, 0, fail_first

    @property
    def is_connected(self) -> bool:
        return self.on

    def _open(self) -> None:
        self.opened += 1
        if self.fail_first and self.opened == 1:
            raise DeviceError("lamp: no bulb")
        self.on = True

    def _close(self) -> None:
        self.closed += 1
        self.on = False

    def shine(self) -> str:
        self._require_connected()
        return "light"


def test_the_device_base_opens_once_closes_once_and_refuses_use_while_disconnected() -> None:
    lamp = _Lamp(fail_first=True)
    lamp.disconnect()  # nothing to release: _close is not called
    assert lamp.closed == 0
    with pytest.raises(DeviceNotConnectedError, match=r"^lamp: not connected$"):
        lamp.shine()
    with pytest.raises(DeviceError, match="no bulb"):
        lamp.connect()
    assert not lamp.is_connected  # a failed connect leaves it disconnected, and it may be tried again
    lamp.connect()
    lamp.connect()
    assert lamp.opened == 2 and lamp.shine() == "light"
    lamp.disconnect()
    lamp.disconnect()
    assert lamp.closed == 1 and not lamp.is_connected
    with pytest.raises(TypeError):  # a device must say how it opens and closes
        type("Half", (Device,), {"kind": "half", "is_connected": property(lambda self: False)})()


def test_every_device_class_is_a_device() -> None:
    from hardware.real.keyboard import KeyboardTeleop
    from hardware.real.realsense import RealSenseCamera
    from hardware.real.spacemouse import SpaceMouseTeleop
    from hardware.real.ur_rtde_arm import URRtdeArm
    from hardware.sim.camera import SimDepthCamera
    from hardware.sim.teleop import ScriptedTeleop
    from hardware.sim.world import SimRobotArm

    devices = (
        URRtdeArm,
        RealSenseCamera,
        SimDepthCamera,
        SpaceMouseTeleop,
        KeyboardTeleop,
        SimRobotArm,
        ScriptedTeleop,
    )
    for cls in devices:
        assert issubclass(cls, Device) and cls.kind in ("robot", "camera", "teleop"), cls
