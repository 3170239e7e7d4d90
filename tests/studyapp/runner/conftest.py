"""A kinematic fake backend for runner tests: an arm along x, a TCP that carries the opening, injectable faults.

It satisfies studyapp.runner.backend.TrialBackend exactly as the simulator and the rig do; only tests use it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from hardware.contracts import RobotState
from studyapp.runner.backend import CameraSample, GroundTruth, Scenario
from studyapp.runner.executor import LoadedMethod

HAND_X, SHOULDER_X = 0.6, 0.0


def pose(x: float, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


@dataclass
class Faults:
    force_spike_at_s: float | None = None
    momentum_spike_at_s: float | None = None
    camera_freeze_at_s: float | None = None
    robot_disconnect_at_s: float | None = None
    invalid_contact_at_s: float | None = None
    sim_fault_at_s: float | None = None
    dislodged_at_s: float | None = None  # the garment comes off the arm then ...
    dislodged_for_s: float | None = None  # ... and goes back on this much later (None: stays off)
    connect_fails: bool = False


@dataclass
class FakeWorld:
    faults: Faults = field(default_factory=Faults)
    speed_mps: float = 0.3  # the arm's TCP speed limit
    arm_motion_amplitude_m: float = 0.0
    name: str = "sim"
    tier: str | None = "fake"
    simulated: bool = True
    t: float = 0.0
    tcp: np.ndarray = field(default_factory=lambda: pose(0.8))
    target: np.ndarray | None = None
    moving: bool = False
    inserted: bool = False
    stopped_at: list[float] = field(default_factory=list)
    connected: bool = False
    prepared: int = 0

    def connect(self) -> None:
        if self.faults.connect_fails:
            raise ConnectionError("no route to robot")
        self.connected = True

    def prepare(self, scenario: Scenario) -> None:
        self.t, self.tcp, self.target, self.moving, self.inserted = 0.0, pose(0.8), None, False, False
        self.prepared += 1

    def now_s(self) -> float:
        return self.t

    def arm_offset_y(self) -> float:
        return self.arm_motion_amplitude_m * np.sin(2.0 * self.t) if self.moving else 0.0

    def advance(self, dt_s: float) -> None:
        if self.target is not None:
            d = self.target[:3, 3] - self.tcp[:3, 3]
            step = min(np.linalg.norm(d), self.speed_mps * dt_s)
            if step > 0:
                self.tcp[:3, 3] += d / np.linalg.norm(d) * step
        self.t += dt_s
        x, y = self.tcp[0, 3], self.tcp[1, 3]
        if not self.inserted and x < HAND_X and abs(y - self.arm_offset_y()) < 0.05:
            self.inserted = True

    def _due(self, at: float | None) -> bool:
        return at is not None and self.t >= at

    def robot_state(self) -> RobotState | None:
        if self._due(self.faults.robot_disconnect_at_s):
            return None
        force = np.array([0.0, 0.0, 5.0])
        if self._due(self.faults.force_spike_at_s):
            force = np.array([0.0, 0.0, 150.0])
        momentum = 25.0 if self._due(self.faults.momentum_spike_at_s) else 1.0
        return RobotState(
            timestamp_s=self.t, T_base_tcp=self.tcp.copy(), joint_positions_rad=np.zeros(6),
            joint_speeds_rad_s=np.zeros(6), tcp_speed_mps=0.0, joint_momentum_kgms=momentum, tool_force_n=force,
        )  # fmt: skip

    def camera_frame(self) -> CameraSample | None:
        if self._due(self.faults.camera_freeze_at_s):
            return None
        xs = np.linspace(SHOULDER_X, HAND_X, 64)
        pts = np.stack([xs, np.full_like(xs, self.arm_offset_y()), np.zeros_like(xs)], axis=1).astype(
            np.float32
        )
        return CameraSample(t_s=self.t, points_base=pts)

    def send_target(self, T_base_tcp: np.ndarray) -> np.ndarray:
        self.target = T_base_tcp.copy()
        return self.target

    def stop_robot(self) -> None:
        self.target = None
        self.stopped_at.append(self.t)

    def insertion_detected(self) -> bool:
        return self.inserted

    def start_motion(self) -> None:
        self.moving = True

    def shoulder_estimate_base(self) -> np.ndarray:
        return np.array([SHOULDER_X, self.arm_offset_y(), 0.0])

    def ground_truth(self) -> GroundTruth:
        ratio = (
            float(np.clip((HAND_X - self.tcp[0, 3]) / (HAND_X - SHOULDER_X), 0, 1)) if self.inserted else 0.0
        )
        return GroundTruth(
            dressing_ratio=ratio,
            inserted=self.inserted,
            invalid_contact=self._due(self.faults.invalid_contact_at_s),
            invalid_contact_kind="gripper_body" if self._due(self.faults.invalid_contact_at_s) else None,
            fault="explosion" if self._due(self.faults.sim_fault_at_s) else None,
            dislodged=self._off_arm(),
        )

    def _off_arm(self) -> bool:
        f = self.faults
        if not self._due(f.dislodged_at_s):
            return False
        return f.dislodged_for_s is None or self.t < f.dislodged_at_s + f.dislodged_for_s

    def close(self) -> None:
        self.connected = False


class TowardShoulder:
    """A policy that aims at the arm seen in the cloud and advances along it."""

    def __init__(self, step_m: float = 0.02, stuck: bool = False) -> None:
        self.step_m, self.stuck = step_m, stuck
        self.calls = 0

    def predict_poses(self, points_base: np.ndarray, T_base_tcp: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.stuck:
            return np.stack([T_base_tcp.copy() for _ in range(8)])
        y = float(np.mean(points_base[:, 1]))
        x0 = T_base_tcp[0, 3]
        return np.stack([pose(max(x0 - self.step_m * (i + 1), SHOULDER_X - 0.05), y) for i in range(8)])


class MeanShiftAdapter:
    """Estimates the arm's motion as the shift of the cloud's mean (a stand-in for GICP on the ROI)."""

    def __init__(self, config=None) -> None:
        # the protocol's AdapterConfig, kept as the runner checks it is run (a stand-in: it bounds nothing)
        self.config = config
        self.ref: np.ndarray | None = None

    def set_reference(self, points_base: np.ndarray, t_s: float | None = None) -> None:
        self.ref = points_base.mean(axis=0)

    def correction(self, points_base: np.ndarray, t_s: float | None = None):
        T = np.eye(4)
        if self.ref is not None:
            T[:3, 3] = points_base.mean(axis=0) - self.ref
        return T, {"lambda": 1.0, "roi_size": len(points_base)}


@pytest.fixture
def world() -> FakeWorld:
    return FakeWorld()


class WithHistory(TowardShoulder):
    """TowardShoulder with T_o = 2: remembers the current and earlier poses it was handed at each request."""

    observation_steps = 2

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.requests: list[tuple[np.ndarray, list[np.ndarray]]] = []

    def predict_poses(self, points_base, T_base_tcp, image=None, history=None) -> np.ndarray:
        self.requests.append((T_base_tcp.copy(), [T.copy() for _, T, _ in history]))
        return super().predict_poses(points_base, T_base_tcp)


def loader_for(policy, use_ta: bool = True):
    def load(method: str) -> LoadedMethod:
        return LoadedMethod(
            policy=policy,
            use_adaptation=use_ta and method in ("ours", "dp3_ta"),
            checkpoint_sha256="f" * 64,
            observation_steps=getattr(policy, "observation_steps", 1),
        )

    return load


@pytest.fixture
def fakes():
    return {
        "FakeWorld": FakeWorld,
        "Faults": Faults,
        "TowardShoulder": TowardShoulder,
        "WithHistory": WithHistory,
        "MeanShiftAdapter": MeanShiftAdapter,
        "loader_for": loader_for,
    }
