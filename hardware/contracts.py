"""The device contracts: what the simulation, the real rig and the test fakes all promise. Docstrings are the spec.

Every pose is a 4x4 homogeneous transform named ``T_<to>_<from>`` (``T_base_tcp`` maps TCP coordinates to
robot base coordinates); every position is in metres in the robot base frame unless its name says otherwise.
Every device connects and disconnects as :class:`Device` specifies; a device that is not connected raises
:class:`DeviceNotConnectedError` from every call except ``connect``, ``disconnect`` and ``is_connected``. Numpy
only: importing this module loads no device library and no physics engine.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

# Ground-truth point labels (simulation only; a real camera has none). Kept small and stable: recordings store them.
LABEL_NONE = 0
LABEL_ARM = 1  # the dressing-side arm (upper arm, forearm, hand)
LABEL_GARMENT = 2
LABEL_ROBOT = 3  # gripper, garment fixture and robot links
LABEL_BODY = 4  # torso and head
LABEL_NAMES: dict[int, str] = {
    LABEL_NONE: "none",
    LABEL_ARM: "arm",
    LABEL_GARMENT: "garment",
    LABEL_ROBOT: "robot",
    LABEL_BODY: "body",
}


class DeviceError(RuntimeError):
    """A device failed (lost connection, no frame in time, rejected command)."""


class DeviceNotConnectedError(DeviceError):
    """The device was used before ``connect()`` or after ``disconnect()``."""


class SimulatorFaultError(DeviceError):
    """The simulation became invalid (explosion, deep penetration, NaN). A trial that meets it ends as a
    *simulator fault*, never as the method's failure."""


class Device(ABC):
    """The connection every device has (the arm, the camera, the teleoperation device, real or simulated); this
    docstring is its specification.

    - ``connect()`` opens the device and leaves it ready (an arm holding its present pose). On a connected
      device it does nothing. When it fails it raises :class:`DeviceError` and leaves nothing open: the device
      is still disconnected, and ``connect()`` may be tried again.
    - ``disconnect()`` stops what the device is doing (an arm stops) and releases it. On a disconnected device
      it does nothing, so it belongs in every ``finally``. Afterwards the device is disconnected, even when
      releasing it raised.
    - ``is_connected`` never raises.
    - Every other call of a disconnected device raises :class:`DeviceNotConnectedError`
      (``"<kind>: not connected"``; ``_require_connected()`` does it).

    A device gives ``kind`` (``"robot"``, ``"camera"``, ``"teleop"``: the word its errors start with),
    ``is_connected``, and the two steps ``_open()`` and ``_close()``, which ``connect()`` and ``disconnect()``
    call only when there is something to do.
    """

    kind: ClassVar[str]

    @property
    @abstractmethod
    def is_connected(self) -> bool:
        """Whether ``connect()`` succeeded and nothing has disconnected the device since."""

    @abstractmethod
    def _open(self) -> None:
        """Open the disconnected device; on failure raise :class:`DeviceError` with nothing left open."""

    @abstractmethod
    def _close(self) -> None:
        """Stop and release the connected device; ``is_connected`` is False afterwards, even if this raised."""

    def connect(self) -> None:
        if not self.is_connected:
            self._open()

    def disconnect(self) -> None:
        if self.is_connected:
            self._close()

    def _require_connected(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self.kind}: not connected")


def check_pose(T: np.ndarray, name: str = "T") -> np.ndarray:
    """Return ``T`` as a float64 (4, 4) rigid transform or raise ValueError naming ``name``."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains non-finite values")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or abs(np.linalg.det(R) - 1.0) > 1e-4:
        raise ValueError(f"{name}: rotation part is not orthonormal with det +1")
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 1e-9:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1]")
    return T


def _check_vector(name: str, value: np.ndarray, n: int) -> np.ndarray:
    value = np.asarray(value, dtype=np.float64)
    if value.shape != (n,):
        raise ValueError(f"{name}: expected ({n},), got {value.shape}")
    return value


# --------------------------------------------------------------------------------------------- robot arm


@dataclass(frozen=True, kw_only=True)
class RobotState:
    """One sample of the arm's state.

    ``tool_force_n`` is the force the environment exerts on the tool (garment pull and contact), in the base
    frame, newtons. ``joint_momentum_kgms`` is the arm's momentum as its safety system sees it (the simulator
    uses the sum over links of link mass times link centre-of-mass speed). Both are uncalibrated in simulation.
    """

    timestamp_s: float
    T_base_tcp: np.ndarray  # (4, 4)
    joint_positions_rad: np.ndarray  # (6,)
    joint_speeds_rad_s: np.ndarray  # (6,)
    tcp_speed_mps: float
    joint_momentum_kgms: float
    tool_force_n: np.ndarray  # (3,) base frame
    is_protective_stopped: bool = False
    is_emergency_stopped: bool = False
    # The controller refused a command (a real UR's servoL returned False, its control script stopped, the
    # connection dropped): the arm holds and nothing more is sent until it is recovered. Never set in simulation.
    control_fault: bool = False
    safety_message: str = ""  # why the arm stopped itself ("" while running)

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_base_tcp", check_pose(self.T_base_tcp, "T_base_tcp"))
        object.__setattr__(
            self, "joint_positions_rad", _check_vector("joint_positions_rad", self.joint_positions_rad, 6)
        )
        object.__setattr__(
            self, "joint_speeds_rad_s", _check_vector("joint_speeds_rad_s", self.joint_speeds_rad_s, 6)
        )
        object.__setattr__(self, "tool_force_n", _check_vector("tool_force_n", self.tool_force_n, 3))
        if not np.isfinite(self.joint_momentum_kgms) or self.joint_momentum_kgms < 0:
            raise ValueError(
                f"joint_momentum_kgms: expected a finite value >= 0, got {self.joint_momentum_kgms}"
            )

    @property
    def tool_force_magnitude_n(self) -> float:
        return float(np.linalg.norm(self.tool_force_n))

    @property
    def is_stopped(self) -> bool:
        return self.is_protective_stopped or self.is_emergency_stopped or self.control_fault


@runtime_checkable
class RobotArm(Protocol):
    """A position-controlled 6-DoF arm commanded by TCP pose targets (the UR10e on the rig); it connects as
    :class:`Device` specifies (``connect()`` leaves it holding its present pose, ``disconnect()`` stops it).

    - ``send_pose_target(T_base_tcp)`` asks the TCP to move toward ``T_base_tcp`` (4x4, base frame). The arm
      clamps the target to its workspace and to what its speed limits allow within one control period
      (``max_tcp_speed_mps``, ``max_tcp_angular_speed_rad_s``, joint speed limits) and **returns the target it
      really sent** after clamping. While protectively stopped it sends nothing and returns the present pose.
    - ``get_state()`` returns the latest :class:`RobotState`; it never blocks for longer than one period.
    - ``stop()`` decelerates to rest and holds; the next ``send_pose_target`` moves again.
    - ``clear_protective_stop()`` unlocks a protective stop once its cause is gone.
    """

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def send_pose_target(self, T_base_tcp: np.ndarray) -> np.ndarray: ...

    def get_state(self) -> RobotState: ...

    def stop(self) -> None: ...

    def clear_protective_stop(self) -> None: ...


# ------------------------------------------------------------------------------------------ depth camera


@dataclass(frozen=True, kw_only=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the depth image in pixels (OpenCV convention: +x right, +y down, +z forward)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"width/height: expected positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"fx/fy: expected positive, got {self.fx}, {self.fy}")


@dataclass(frozen=True, kw_only=True)
class DepthFrame:
    """One observation: a point cloud in the robot base frame, timestamped at exposure.

    ``points_base`` (N, 3) float32, metres, already cropped to the camera's crop box (N may be 0).
    ``labels`` (N,) uint8 with the ``LABEL_*`` codes: ground truth, **simulation only, never passed to a
    policy** (tests and the adaptation study use it). ``rgb`` (H, W, 3) uint8 and ``depth_m`` (H, W) float32
    (0 where there is no return) are the full images, for image-conditioned methods and for people to look at.
    """

    timestamp_s: float
    points_base: np.ndarray  # (N, 3) float32
    T_base_camera: np.ndarray  # (4, 4), camera optical frame (OpenCV convention)
    intrinsics: CameraIntrinsics
    labels: np.ndarray | None = None  # (N,) uint8
    rgb: np.ndarray | None = None  # (H, W, 3) uint8
    depth_m: np.ndarray | None = None  # (H, W) float32
    timings_ms: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_base)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points_base: expected (N, 3), got {pts.shape}")
        if pts.dtype != np.float32:
            raise ValueError(f"points_base: expected float32, got {pts.dtype}")
        check_pose(self.T_base_camera, "T_base_camera")
        if self.labels is not None and np.asarray(self.labels).shape != (pts.shape[0],):
            raise ValueError(f"labels: expected ({pts.shape[0]},), got {np.asarray(self.labels).shape}")
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.rgb is not None and np.asarray(self.rgb).shape != (h, w, 3):
            raise ValueError(f"rgb: expected ({h}, {w}, 3), got {np.asarray(self.rgb).shape}")
        if self.depth_m is not None and np.asarray(self.depth_m).shape != (h, w):
            raise ValueError(f"depth_m: expected ({h}, {w}), got {np.asarray(self.depth_m).shape}")

    def without_ground_truth(self) -> DepthFrame:
        """The same frame with the labels removed: what a policy may see."""
        return DepthFrame(
            timestamp_s=self.timestamp_s,
            points_base=self.points_base,
            T_base_camera=self.T_base_camera,
            intrinsics=self.intrinsics,
            labels=None,
            rgb=self.rgb,
            depth_m=self.depth_m,
            timings_ms=dict(self.timings_ms),
        )


@runtime_checkable
class DepthCamera(Protocol):
    """A depth camera calibrated to the robot base (the D435i above and in front of the participant); it
    connects as :class:`Device` specifies.

    ``get_frame()`` returns the newest :class:`DepthFrame` (in simulation: renders the world as it is now).
    A real camera raises :class:`DeviceError` when no frame arrived within its timeout.
    """

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def get_frame(self) -> DepthFrame: ...


# ---------------------------------------------------------------------------------------------- teleop


@dataclass(frozen=True, kw_only=True)
class TeleopState:
    """A 6-DoF teleoperation sample: ``twist`` (6,) = (vx, vy, vz, wx, wy, wz), unitless in [-1, 1] (the
    recorder scales it to speeds), in the device frame; ``buttons`` pressed state, device order."""

    timestamp_s: float
    twist: np.ndarray  # (6,)
    buttons: tuple[bool, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "twist", _check_vector("twist", self.twist, 6))


@runtime_checkable
class Teleop(Protocol):
    """A teleoperation device (3Dconnexion SpaceMouse on the rig), connected as :class:`Device` specifies.
    ``get_state()`` never blocks."""

    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def get_state(self) -> TeleopState: ...


# ------------------------------------------------------------------------------- participant (simulated)


@dataclass(frozen=True, kw_only=True)
class ArmLandmarks:
    """The dressing-side arm's skeleton, base frame, metres. The centreline runs hand tip -> wrist -> elbow ->
    shoulder; ``arm_length_m`` is its length (the dressing ratio's denominator runs from the hand tip to the
    shoulder line, :data:`hardware.sim.ground_truth.SHOULDER_LINE_M` short of the shoulder)."""

    timestamp_s: float
    shoulder: np.ndarray  # (3,)
    elbow: np.ndarray  # (3,)
    wrist: np.ndarray  # (3,)
    hand_tip: np.ndarray  # (3,)
    joint_positions_rad: np.ndarray  # (2,) shoulder, elbow
    arm_length_m: float

    def __post_init__(self) -> None:
        for name in ("shoulder", "elbow", "wrist", "hand_tip"):
            object.__setattr__(self, name, _check_vector(name, getattr(self, name), 3))
        object.__setattr__(
            self, "joint_positions_rad", _check_vector("joint_positions_rad", self.joint_positions_rad, 2)
        )

    def centreline(self) -> np.ndarray:
        """(4, 3): hand tip, wrist, elbow, shoulder."""
        return np.stack([self.hand_tip, self.wrist, self.elbow, self.shoulder])


@runtime_checkable
class ParticipantArm(Protocol):
    """The simulated participant's dressing-side arm: two revolute joints driven by a motion pattern.

    - ``set_motion(pattern, *, speed_rad_s, amplitude_cm, frequency_hz, seed)`` chooses the pattern (the
      vocabulary's canonical motions, simulation patterns or capability swings; ``"static"`` for none).
    - ``start_motion()`` lets the arm move from now on (the protocol keeps it static until insertion);
      idempotent. ``stop_motion()`` freezes it where it is.
    - ``landmarks()`` gives the present skeleton.
    """

    def set_motion(
        self,
        pattern: str,
        *,
        speed_rad_s: float = 1.0,
        amplitude_cm: float | None = None,
        frequency_hz: float | None = None,
        seed: int = 0,
    ) -> None: ...

    def start_motion(self) -> None: ...

    def stop_motion(self) -> None: ...

    @property
    def is_moving(self) -> bool: ...

    def landmarks(self) -> ArmLandmarks: ...


# ------------------------------------------------------------------------------ ground truth (simulated)


@dataclass(frozen=True, kw_only=True)
class GroundTruthState:
    """What really happened, per step (simulation only; never shown to a policy).

    ``dressing_ratio`` in [0, 1]: progress of the garment opening along the arm centreline from the hand tip
    to the shoulder, counted only while the centreline passes through the opening *and* the hand went in
    through it. ``inserted``: the hand is now inside the opening; ``insertion_time_s``: when it first went in
    (None: never; insertion success is ``insertion_time_s is not None``). ``invalid_contact``: the gripper
    touched the body, or the garment's held opening was jammed into it. ``simulator_fault`` names an explosion
    or deep penetration; such a trial is not the method's failure.
    """

    timestamp_s: float
    tier: str
    dressing_ratio: float
    inserted: bool
    insertion_time_s: float | None
    invalid_contact: bool
    invalid_contact_kind: str | None
    landmarks: ArmLandmarks
    opening_center_base: np.ndarray  # (3,)
    simulator_fault: str | None = None

    @property
    def insertion_success(self) -> bool:
        return self.insertion_time_s is not None


@runtime_checkable
class GroundTruth(Protocol):
    def get(self) -> GroundTruthState: ...


# ------------------------------------------------------------------------------------ simulated world


@runtime_checkable
class SimWorld(Protocol):
    """A whole simulated rig: the devices above plus the participant and the ground truth, on one clock.

    ``reset(seed, scenario)`` rebuilds the world from scratch (a trial is reproducible from its seed);
    ``advance(duration_s)`` lets simulated time pass (the real rig's time passes by itself); ``step()`` is
    one control period. ``tier`` is ``"cloth"`` or ``"fast"`` and is recorded with every trial.
    """

    tier: str
    robot: RobotArm
    camera: DepthCamera
    participant: ParticipantArm
    ground_truth: GroundTruth

    def reset(self, seed: int, scenario: object) -> None: ...

    def step(self) -> str | None: ...

    def advance(self, duration_s: float) -> str | None: ...

    def now_s(self) -> float: ...

    def close(self) -> None: ...
