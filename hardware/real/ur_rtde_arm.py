"""The UR10e over RTDE (the ``ur_rtde`` package) behind :class:`hardware.contracts.RobotArm`.

Frames: ``T_base_tcp`` is in the UR controller's base frame with the controller's configured TCP (set the TCP
on the teach pendant to the garment opening's centre, as the simulator's tool is). Commands are streamed with
``servoL``; its boolean result is checked, never asserted (it returns False on a protective stop). Targets are
clamped to one control period of motion at ``max_tcp_speed_mps`` / ``max_tcp_angular_speed_rad_s`` before they
are sent; the controller's own safety limits (the protocol's 120 N and 20 kg m/s) apply on top.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass

import numpy as np

from hardware.contracts import DeviceError, DeviceNotConnectedError, RobotState, check_pose
from hardware.sim.geometry import pose, rotation_exp, rotation_log


@dataclass(frozen=True, kw_only=True)
class URRtdeConfig:
    host: str
    control_rate_hz: float = 15.0
    max_tcp_speed_mps: float = 0.25
    max_tcp_angular_speed_rad_s: float = 1.0
    servo_lookahead_s: float = 0.1
    servo_gain: float = 300.0

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("host: expected the robot's address, got an empty string")
        if not (1.0 <= self.control_rate_hz <= 500.0):
            raise ValueError(f"control_rate_hz: expected 1..500, got {self.control_rate_hz}")
        if not (0 < self.max_tcp_speed_mps <= 1.0):
            raise ValueError(f"max_tcp_speed_mps: expected (0, 1], got {self.max_tcp_speed_mps}")
        if not (0.03 <= self.servo_lookahead_s <= 0.2):
            raise ValueError(f"servo_lookahead_s: ur_rtde accepts 0.03..0.2, got {self.servo_lookahead_s}")
        if not (100 <= self.servo_gain <= 2000):
            raise ValueError(f"servo_gain: ur_rtde accepts 100..2000, got {self.servo_gain}")


def pose_vector_to_matrix(v) -> np.ndarray:
    """UR pose [x, y, z, rx, ry, rz] (rotation vector) -> 4x4."""
    v = np.asarray(v, dtype=float)
    if v.shape != (6,):
        raise ValueError(f"pose vector: expected (6,), got {v.shape}")
    return pose(rotation_exp(v[3:]), v[:3])


def matrix_to_pose_vector(T: np.ndarray) -> list[float]:
    return [*map(float, T[:3, 3]), *map(float, rotation_log(T[:3, :3]))]


class URRtdeArm:
    def __init__(self, config: URRtdeConfig) -> None:
        self.config = config
        self._ctrl = None
        self._recv = None

    @property
    def is_connected(self) -> bool:
        return self._ctrl is not None

    def connect(self) -> None:
        if self._ctrl is not None:
            return
        try:
            rtde_control = importlib.import_module("rtde_control")
            rtde_receive = importlib.import_module("rtde_receive")
        except ImportError as exc:  # pragma: no cover - depends on the rig
            raise DeviceError("robot: the ur_rtde package is not installed (pip install ur-rtde)") from exc
        self._recv = rtde_receive.RTDEReceiveInterface(self.config.host)
        self._ctrl = rtde_control.RTDEControlInterface(self.config.host)

    def disconnect(self) -> None:
        if self._ctrl is None:
            return
        try:
            self._ctrl.servoStop()
            self._ctrl.stopScript()
        finally:
            self._ctrl.disconnect()
            self._recv.disconnect()
            self._ctrl = self._recv = None

    def _check(self) -> None:
        if self._ctrl is None:
            raise DeviceNotConnectedError("robot: not connected")

    def send_pose_target(self, T_base_tcp: np.ndarray) -> np.ndarray:
        self._check()
        T = check_pose(T_base_tcp, "T_base_tcp")
        cur = pose_vector_to_matrix(self._recv.getActualTCPPose())
        if self._recv.isProtectiveStopped() or self._recv.isEmergencyStopped():
            return cur
        dt = 1.0 / self.config.control_rate_hz
        d = T[:3, 3] - cur[:3, 3]
        step = self.config.max_tcp_speed_mps * dt
        if np.linalg.norm(d) > step:
            d *= step / np.linalg.norm(d)
        w = rotation_log(T[:3, :3] @ cur[:3, :3].T)
        wmax = self.config.max_tcp_angular_speed_rad_s * dt
        if np.linalg.norm(w) > wmax:
            w *= wmax / np.linalg.norm(w)
        sent = pose(rotation_exp(w) @ cur[:3, :3], cur[:3, 3] + d)
        ok = self._ctrl.servoL(
            matrix_to_pose_vector(sent), 0.0, 0.0, dt, self.config.servo_lookahead_s, self.config.servo_gain
        )
        if not ok:  # a protective stop or a dropped script: report the pose the arm holds
            return cur
        return sent

    def get_state(self) -> RobotState:
        self._check()
        r = self._recv
        q = np.asarray(r.getActualQ(), dtype=float)
        qd = np.asarray(r.getActualQd(), dtype=float)
        wrench = np.asarray(r.getActualTCPForce(), dtype=float)
        speed = np.asarray(r.getActualTCPSpeed(), dtype=float)
        momentum = float(r.getActualMomentum()) if hasattr(r, "getActualMomentum") else _model_momentum(q, qd)
        stopped = bool(r.isProtectiveStopped())
        return RobotState(
            timestamp_s=time.monotonic(),
            T_base_tcp=pose_vector_to_matrix(r.getActualTCPPose()),
            joint_positions_rad=q,
            joint_speeds_rad_s=qd,
            tcp_speed_mps=float(np.linalg.norm(speed[:3])),
            joint_momentum_kgms=abs(momentum),
            tool_force_n=wrench[:3],
            is_protective_stopped=stopped,
            is_emergency_stopped=bool(r.isEmergencyStopped()),
            safety_message="protective stop" if stopped else "",
        )

    def stop(self) -> None:
        self._check()
        self._ctrl.servoStop()

    def clear_protective_stop(self) -> None:
        self._check()
        dashboard = importlib.import_module("dashboard_client")
        client = dashboard.DashboardClient(self.config.host)
        client.connect()
        try:
            client.unlockProtectiveStop()
        finally:
            client.disconnect()


def _model_momentum(q: np.ndarray, qd: np.ndarray) -> float:
    """Fallback when the controller does not report momentum: the simulator's definition on the UR10e model."""
    from hardware.sim import ur10e

    dt = 1e-3
    return ur10e.joint_momentum_kgms(q, q + qd * dt, dt)
