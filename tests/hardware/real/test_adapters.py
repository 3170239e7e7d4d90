"""The real-device adapters run the same conformance checks as the simulator, over fake device libraries.

The fakes live here (never in production code); they mimic the few calls each adapter makes.
"""

from __future__ import annotations

import sys
import types
from collections import namedtuple

import numpy as np
import pytest
from conformance import check_depth_camera, check_robot_arm, check_teleop

from hardware.contracts import DeviceError
from hardware.real.realsense import RealSenseCamera, RealSenseConfig
from hardware.real.spacemouse import SpaceMouseTeleop
from hardware.real.ur_rtde_arm import URRtdeArm, URRtdeConfig, matrix_to_pose_vector, pose_vector_to_matrix
from hardware.sim.geometry import rotation_exp


class _FakeUR:
    """A robot that jumps to every servoL target (and refuses while protectively stopped)."""

    def __init__(self) -> None:
        self.pose = [0.4, -0.2, 0.3, 0.0, 3.14, 0.0]
        self.stopped = False
        self.calls: list = []


def _install_fake_rtde(monkeypatch) -> _FakeUR:
    ur = _FakeUR()

    class Control:
        def __init__(self, host):
            ur.calls.append(("connect", host))

        def servoL(self, pose, v, a, t, lookahead, gain):
            ur.calls.append(("servoL", t, lookahead, gain))
            if ur.stopped:
                return False
            ur.pose = list(pose)
            return True

        def servoStop(self):
            ur.calls.append(("servoStop",))

        def stopScript(self):
            pass

        def disconnect(self):
            pass

    class Receive:
        def __init__(self, host):
            pass

        def getActualTCPPose(self):
            return list(ur.pose)

        def getActualQ(self):
            return [0.0, -1.5, 1.5, -1.5, -1.5, 0.0]

        def getActualQd(self):
            return [0.0] * 6

        def getActualTCPForce(self):
            return [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]

        def getActualTCPSpeed(self):
            return [0.0] * 6

        def getActualMomentum(self):
            return 0.5

        def isProtectiveStopped(self):
            return ur.stopped

        def isEmergencyStopped(self):
            return False

        def disconnect(self):
            pass

    monkeypatch.setitem(sys.modules, "rtde_control", types.SimpleNamespace(RTDEControlInterface=Control))
    monkeypatch.setitem(sys.modules, "rtde_receive", types.SimpleNamespace(RTDEReceiveInterface=Receive))
    return ur


def test_pose_vector_round_trip() -> None:
    T = np.eye(4)
    T[:3, :3] = rotation_exp(np.array([0.3, -1.0, 2.0]))
    T[:3, 3] = [0.1, 0.2, 0.3]
    np.testing.assert_allclose(pose_vector_to_matrix(matrix_to_pose_vector(T)), T, atol=1e-12)


def test_ur_rtde_arm_conforms_and_checks_servo_results(monkeypatch) -> None:
    ur = _install_fake_rtde(monkeypatch)
    arm = URRtdeArm(URRtdeConfig(host="192.168.1.10"))
    check_robot_arm(arm)
    state = arm.get_state()
    np.testing.assert_allclose(state.tool_force_n, [1.0, 2.0, 3.0])
    assert state.joint_momentum_kgms == 0.5
    # a protective stop makes servoL return False: the adapter reports the held pose instead of dying
    ur.stopped = True
    held = arm.get_state().T_base_tcp
    far = held.copy()
    far[:3, 3] += 0.5
    np.testing.assert_allclose(arm.send_pose_target(far), held)
    assert arm.get_state().is_protective_stopped
    with pytest.raises(ValueError, match="host"):
        URRtdeConfig(host="")


def _install_fake_realsense(monkeypatch, w: int = 8, h: int = 6, depth_m: float = 1.0) -> None:
    vertex = np.dtype([("x", np.float32), ("y", np.float32), ("z", np.float32)])

    class Depth:
        def get_data(self):
            d = np.full((h, w), int(depth_m * 1000), dtype=np.uint16)
            d[0, 0] = 0  # a hole
            return d

        def get_units(self):
            return 0.001

    class Frames:
        def get_depth_frame(self):
            return Depth()

    class Points:
        def __init__(self, depth):
            d = depth.get_data().astype(np.float32) * 0.001
            v, u = np.mgrid[0:h, 0:w]
            arr = np.zeros(h * w, dtype=vertex)
            arr["x"] = ((u - w / 2) / 10.0 * d).ravel()
            arr["y"] = ((v - h / 2) / 10.0 * d).ravel()
            arr["z"] = d.ravel()
            self._arr = arr

        def get_vertices(self):
            return self._arr

    intr = namedtuple("Intr", "width height fx fy ppx ppy")(w, h, 10.0, 10.0, w / 2, h / 2)
    profile = types.SimpleNamespace(
        get_stream=lambda s: types.SimpleNamespace(
            as_video_stream_profile=lambda: types.SimpleNamespace(get_intrinsics=lambda: intr)
        )
    )

    class Pipeline:
        def start(self, cfg):
            return profile

        def wait_for_frames(self, timeout_ms):
            return Frames()

        def stop(self):
            pass

    class Config:
        def enable_stream(self, *a):
            pass

        def enable_device(self, s):
            pass

    rs = types.SimpleNamespace(
        config=Config, pipeline=Pipeline, pointcloud=lambda: types.SimpleNamespace(calculate=Points),
        stream=types.SimpleNamespace(depth="depth", color="color"),
        format=types.SimpleNamespace(z16="z16", rgb8="rgb8"),
    )  # fmt: skip
    monkeypatch.setitem(sys.modules, "pyrealsense2", rs)


def test_realsense_camera_conforms_and_moves_points_to_the_base(monkeypatch) -> None:
    _install_fake_realsense(monkeypatch)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 2.0]  # camera 2 m above the base origin, looking along +z (a test frame)
    cam = RealSenseCamera(RealSenseConfig(T_base_camera=tuple(map(tuple, T)), crop_min_base=(-5, -5, 0),
                                          crop_max_base=(5, 5, 10)))  # fmt: skip
    frame = check_depth_camera(cam)
    assert frame.labels is None
    assert frame.points_base.shape == (8 * 6 - 1, 3)  # the hole is dropped
    np.testing.assert_allclose(frame.points_base[:, 2], 3.0, atol=1e-6)
    with pytest.raises(ValueError, match="crop_min_base"):
        RealSenseConfig(T_base_camera=tuple(map(tuple, T)), crop_min_base=(1, 0, 0), crop_max_base=(0, 1, 1))


def test_spacemouse_conforms_with_deadband(monkeypatch) -> None:
    State = namedtuple("State", "x y z roll pitch yaw buttons")
    lib = types.SimpleNamespace(
        open=lambda: True, close=lambda: None, read=lambda: State(0.5, -2.0, 0.01, 0.0, 0.2, -0.3, [1, 0])
    )
    monkeypatch.setitem(sys.modules, "pyspacemouse", lib)
    state = check_teleop(SpaceMouseTeleop())
    np.testing.assert_allclose(state.twist, [0.5, -1.0, 0.0, 0.0, 0.2, -0.3])
    assert state.buttons == (True, False)
    monkeypatch.setitem(sys.modules, "pyspacemouse", types.SimpleNamespace(open=lambda: False))
    with pytest.raises(DeviceError, match="no SpaceMouse"):
        SpaceMouseTeleop().connect()
