"""What a simulated world is built from: the robot's limits and tool (:class:`RobotConfig`), the world's tier, rates
and devices (:class:`WorldConfig`), and one trial's set-up (:class:`WorldSetup`: garment, body, the arm's motion
and posture, where the robot starts), made from a protocol's :class:`hardware.scenario.Scenario` by
:meth:`WorldSetup.from_scenario`. Configuration only: nothing here touches pybullet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from hardware import scenario as trial
from hardware.sim.anthropometry import BodyModel, body_model, body_model_for_participant
from hardware.sim.arm_model import ELBOW_RANGE_RAD, SHOULDER_RANGE_RAD, ArmMount
from hardware.sim.camera import CameraConfig
from hardware.sim.garment_models import ClothParams, GuardConfig
from hardware.sim.garments import GarmentSpec, garment
from hardware.sim.ground_truth import SHOULDER_LINE_M
from hardware.sim.motions import DEFAULT_RAMP_S, MotionSpec

TIERS = ("cloth", "fast")


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """The simulated UR10e's limits and tool. TCP speeds default to the arm's own (1 m/s, wrist 180 deg/s; the
    joint limits of :mod:`hardware.sim.ur10e` apply on top); the protective-stop limits are the protocol's UR
    safety settings."""

    max_tcp_speed_mps: float = 1.0
    max_tcp_angular_speed_rad_s: float = math.pi
    protective_stop_force_n: float = 120.0
    protective_stop_momentum_kgms: float = 20.0
    gripper_length_m: float = 0.10  # hoop top to flange
    gripper_radius_m: float = 0.03  # half the drawn jaw's width (its half-thickness is 0.8 of this)
    contact_stiffness_n_per_m: float = 2500.0  # penalty contact of hoop and gripper (uncalibrated)
    # The compliant opening (both tiers): the gripper holds the hem through loose fabric. Within the slack the
    # fabric's own weight and stiffness pull it back gently; past the slack the cloth stretches (a stiff spring).
    # Rest length zero at the TCP: with nothing touching it the opening is exactly where the rigid hoop was, so
    # still-arm observations are unchanged. 120 N (the protective stop) is reached 13.6 cm from the rest.
    compliant_opening: bool = True
    opening_slack_m: float = 0.06
    opening_slack_stiffness_n_per_m: float = 100.0
    opening_stiffness_n_per_m: float = 1500.0
    invalid_hoop_penetration_m: float = (
        0.02  # the held opening jammed into the body this deep = invalid contact
    )
    invalid_gripper_penetration_m: float = 0.002

    def __post_init__(self) -> None:
        for name in (
            "max_tcp_speed_mps",
            "max_tcp_angular_speed_rad_s",
            "protective_stop_force_n",
            "protective_stop_momentum_kgms",
            "gripper_length_m",
            "gripper_radius_m",
            "contact_stiffness_n_per_m",
            "opening_slack_m",
            "opening_slack_stiffness_n_per_m",
            "opening_stiffness_n_per_m",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        if self.max_tcp_speed_mps > 1.0:
            raise ValueError(
                f"max_tcp_speed_mps: the UR10e's TCP tops out at 1 m/s, got {self.max_tcp_speed_mps}"
            )


@dataclass(frozen=True, kw_only=True)
class WorldConfig:
    tier: str = "fast"
    control_rate_hz: float = 15.0
    fast_dt_s: float = 1.0 / 30.0  # the fast tier's internal step (kinematics and ground truth)
    cloth: ClothParams = field(default_factory=ClothParams)
    guard: GuardConfig = field(default_factory=GuardConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)

    def __post_init__(self) -> None:
        if self.tier not in TIERS:
            raise ValueError(f"tier: expected one of {TIERS}, got {self.tier!r}")
        if not (1.0 <= self.control_rate_hz <= 500.0):
            raise ValueError(f"control_rate_hz: expected 1..500, got {self.control_rate_hz}")
        if not (0 < self.fast_dt_s <= 0.1):
            raise ValueError(f"fast_dt_s: expected (0, 0.1], got {self.fast_dt_s}")

    @property
    def control_dt_s(self) -> float:
        return 1.0 / self.control_rate_hz


@dataclass(frozen=True, kw_only=True)
class WorldSetup:
    """How the world is built for one trial: the garment, the body, the arm's motion and posture, where the robot
    starts. ``None`` fields are drawn from the reset seed (posture within the 45 degree ranges, the motion's
    preferred plane with +/- 15 degrees of roll, the robot's start pose near the hand). A protocol's trial (a
    :class:`hardware.scenario.Scenario`) becomes one through :meth:`from_scenario`."""

    garment: str | GarmentSpec = "shirt"
    body_model: str | BodyModel = "male_slim"
    motion: MotionSpec = field(default_factory=MotionSpec)
    shoulder_rad: float | None = None
    elbow_rad: float | None = None
    plane_roll_rad: float | None = None
    mount: ArmMount = field(default_factory=ArmMount)
    mount_jitter_m: float = 0.03
    start_distance_m: float = 0.22  # the opening starts this far in front of the hand tip
    start_jitter_m: float = 0.04
    start_jitter_rad: float = 0.15
    start_motion_on_insertion: bool = False
    # start the motion at this simulated time whether or not the hand is in (None: only when started, or on
    # insertion): the paper's insertion success depends on speed, so insertion must be possible to fail
    motion_onset_s: float | None = None
    # the sleeve is fully on (dressing ratio 1) where the opening crosses the arm this far from the shoulder joint
    shoulder_line_m: float = SHOULDER_LINE_M

    def __post_init__(self) -> None:
        if self.motion_onset_s is not None and not (0.0 <= self.motion_onset_s <= 600.0):
            raise ValueError(f"motion_onset_s: expected 0 .. 600 s or None, got {self.motion_onset_s}")
        if not (0.0 <= self.shoulder_line_m <= 0.15):
            raise ValueError(f"shoulder_line_m: expected 0 .. 0.15 m, got {self.shoulder_line_m}")
        if isinstance(self.garment, str):
            garment(self.garment)  # validates the name
        if isinstance(self.body_model, str):
            body_model(self.body_model)
        if self.shoulder_rad is not None and not (
            SHOULDER_RANGE_RAD[0] - 1e-9 <= self.shoulder_rad <= SHOULDER_RANGE_RAD[1] + 1e-9
        ):
            raise ValueError(f"shoulder_rad: expected within {SHOULDER_RANGE_RAD}, got {self.shoulder_rad}")
        if self.elbow_rad is not None and not (
            ELBOW_RANGE_RAD[0] - 1e-9 <= self.elbow_rad <= ELBOW_RANGE_RAD[1] + 1e-9
        ):
            raise ValueError(f"elbow_rad: expected within {ELBOW_RANGE_RAD}, got {self.elbow_rad}")
        for name in ("mount_jitter_m", "start_jitter_m", "start_jitter_rad"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        if not (0.05 <= self.start_distance_m <= 0.6):
            raise ValueError(f"start_distance_m: expected 0.05..0.6, got {self.start_distance_m}")

    @classmethod
    def from_scenario(
        cls,
        scenario: trial.Scenario,
        *,
        motion_delay_s: float = 0.0,
        motion_ramp_s: float = DEFAULT_RAMP_S,
        motion_onset_s: float | None = None,
    ) -> WorldSetup:
        """The world for one trial of a protocol: the scenario's body model, or for a participant of the canonical
        protocol the slim model scaled to their sex and height; its posture offsets placed within the joints' 45
        degree ranges; its motion with its seed and parameters, and the count-down (``motion_delay_s``) and ramp
        (``motion_ramp_s``) it names, else these. The motion starts when the runner starts the motion phase, or
        (``motion_onset_s``) at that simulated time, inserted or not; never by itself on insertion."""
        if scenario.body_model is not None:
            body = scenario.body_model
        else:  # a canonical-protocol participant: the slim body model scaled to their sex and height
            body = body_model_for_participant("f" if scenario.sex == "f" else "m", scenario.height_cm)
        motion = MotionSpec(
            pattern=scenario.motion,
            speed_rad_s=scenario.speed_rad_s if scenario.speed_rad_s is not None else 1.0,
            amplitude_cm=scenario.amplitude_cm,
            frequency_hz=scenario.frequency_hz,
            seed=scenario.motion_seed,
            delay_s=motion_delay_s if scenario.motion_delay_s is None else scenario.motion_delay_s,
            ramp_s=motion_ramp_s if scenario.motion_ramp_s is None else scenario.motion_ramp_s,
        )
        return cls(
            garment=scenario.garment,
            body_model=body,
            motion=motion,
            shoulder_rad=None
            if scenario.shoulder_deg is None
            else _in_range(scenario.shoulder_deg, SHOULDER_RANGE_RAD),
            elbow_rad=None if scenario.elbow_deg is None else _in_range(scenario.elbow_deg, ELBOW_RANGE_RAD),
            start_motion_on_insertion=False,
            motion_onset_s=motion_onset_s,
            shoulder_line_m=SHOULDER_LINE_M if scenario.shoulder_line_m is None else scenario.shoulder_line_m,
        )


def _in_range(offset_deg: float, range_rad: tuple[float, float]) -> float:
    """A protocol's posture: ``offset_deg`` degrees into the joint's range from its low end, held inside it."""
    lo, hi = range_rad
    return min(max(lo + math.radians(offset_deg), lo), hi)
