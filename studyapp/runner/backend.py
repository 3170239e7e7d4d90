"""What the trial runner needs from a backend (the pybullet world, the real rig, a test fake). Backends adapt the
device contracts of ``hardware/`` to this one object; the scenario it hands over is :class:`hardware.scenario.Scenario`
and the robot's state the arm contract's own :class:`hardware.contracts.RobotState`, as the arm reports it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hardware.contracts import RobotState
from hardware.scenario import Scenario

__all__ = [
    "CameraSample",
    "GroundTruth",
    "Scenario",
    "TrialBackend",
]  # Scenario: the one in hardware.scenario


@dataclass(frozen=True, kw_only=True)
class CameraSample:
    t_s: float
    points_base: np.ndarray  # (N, 3) float32, cropped, robot base frame
    image: np.ndarray | None = None  # (H, W, 3) uint8, for image-conditioned methods


@dataclass(frozen=True, kw_only=True)
class GroundTruth:
    """Simulation only: what really happened (never shown to a policy)."""

    dressing_ratio: float
    inserted: bool
    invalid_contact: bool
    invalid_contact_kind: str | None = None  # "garment_body" | "gripper_body" where the simulator knows
    fault: str | None = None  # simulator fault (explosion, deep penetration): not the method's failure
    dislodged: bool = False  # the garment, once past the hand, is off the arm now (hand back out, slid off)


class TrialBackend(Protocol):
    name: str  # "sim" | "real"
    tier: str | None
    simulated: bool

    def connect(self) -> None: ...

    def prepare(self, scenario: Scenario) -> None:
        """Reset to the start of a trial: participant posture, garment in the gripper, robot at its start pose."""
        ...

    def now_s(self) -> float:
        """The backend's clock: simulated time in simulation, monotonic time on the rig."""
        ...

    def advance(self, dt_s: float) -> None:
        """Let `dt_s` of the world pass (simulation: step the physics; rig: nothing, time passes by itself)."""
        ...

    def robot_state(self) -> RobotState | None:
        """The arm's latest state; None when the arm gave none (the runner ends the trial as a device fault)."""
        ...

    def camera_frame(self) -> CameraSample | None: ...

    def send_target(self, T_base_tcp: np.ndarray) -> np.ndarray:
        """Command a TCP target; returns what was really sent after the arm's own limits."""
        ...

    def stop_robot(self) -> None: ...

    def insertion_detected(self) -> bool: ...

    def start_motion(self) -> None:
        """The participant may move from now on (simulation: the motion pattern starts)."""
        ...

    def shoulder_estimate_base(self) -> np.ndarray:
        """(3,) where the participant's shoulder is believed to be (sim: landmark; rig: calibration)."""
        ...

    def ground_truth(self) -> GroundTruth | None: ...

    def close(self) -> None: ...
