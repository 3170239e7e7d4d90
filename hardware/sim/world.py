"""The pybullet dressing world: participant, UR10e, garment (cloth or fast tier) and camera behind the contracts.

One ``p.connect(p.DIRECT)`` client per world. ``reset(seed, scenario)`` rebuilds everything from scratch
(``saveState`` does not restore soft bodies), so a trial is reproducible from its seed. The robot, the
participant's arm and the hoop are kinematic: the robot's TCP follows targets within its speed limits, the arm
follows its motion pattern, and only the cloth is simulated. In both tiers the held opening is compliant: it
hangs from the gripper through fabric slack and a spring (:class:`RobotConfig`), sits exactly at the TCP while
nothing touches it, and is dragged by the participant's arm once the arm is through it; that spring's pull is
the tool force. The fast tier's opening is the hoop itself; the cloth tier's hem is anchored node by node to a
carrier that is that same displaced opening (a soft anchor, not one rigid to the gripper). Every advance checks
the cloth for explosion and deep penetration; a fault freezes the world and is reported as ``simulator_fault``
(not a method's failure).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from hardware import scenario as trial
from hardware.contracts import (
    LABEL_ARM,
    LABEL_BODY,
    LABEL_GARMENT,
    LABEL_NONE,
    LABEL_ROBOT,
    ArmLandmarks,
    Device,
    GroundTruthState,
    RobotState,
    check_pose,
)
from hardware.sim import ur10e
from hardware.sim.anthropometry import BodyModel, body_model, body_model_for_participant
from hardware.sim.arm_model import ELBOW_RANGE_RAD, SHOULDER_RANGE_RAD, ArmKinematics, ArmMount, ArmPose
from hardware.sim.camera import CameraConfig, SimDepthCamera
from hardware.sim.garment_models import ClothGarment, ClothParams, FastGarment, GuardConfig, hoop_points
from hardware.sim.garments import GarmentSpec, garment, mesh_file
from hardware.sim.geometry import (
    box_mesh,
    capsule_mesh,
    frame_from_z,
    normalize,
    point_at_arclength,
    polyline_ring_crossings,
    pose,
    quat_xyzw_from_matrix,
    rotation_exp,
    rotation_log,
)
from hardware.sim.ground_truth import SHOULDER_LINE_M, DressingTracker, penalty_contact
from hardware.sim.motions import DEFAULT_RAMP_S, PREFERRED_PLANE_ROLL_RAD, MotionSpec, MotionTrajectory

START_DRAWS = 8  # postures drawn before a scenario counts as out of the robot's reach
TIERS = ("cloth", "fast")
SKIN_RGBA = (0.87, 0.68, 0.56, 1.0)
BODY_RGBA = (0.55, 0.55, 0.58, 1.0)
ROBOT_RGBA = (0.70, 0.72, 0.75, 1.0)
GRIPPER_RGBA = (0.15, 0.15, 0.15, 1.0)
ARM_MESH_AROUND = 16  # tessellation: a surface error of r (1 - cos(pi / 16)) ~ 1 mm at r = 5 cm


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


# Until studyapp/cli/sim.py and studyapp/bench/sim.py import WorldSetup: the name the world's set-up had, which
# is not the trial's Scenario (hardware.scenario). Remove with those two imports.
Scenario = WorldSetup


def T_flange_tcp(spec: GarmentSpec, robot: RobotConfig) -> np.ndarray:
    """The tool: the gripper hangs the hoop below the flange; the TCP is the opening's centre, its z axis the
    dressing direction (flange x) and its x axis pointing from the opening up to the gripper (flange -z)."""
    R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    return pose(R, np.array([0.0, 0.0, robot.gripper_length_m + spec.opening_radius_m]))


# ----------------------------------------------------------------------------------- contract adapters


class SimRobotArm(Device):
    """:class:`hardware.contracts.RobotArm` of the simulated UR10e (see the world for the motion model)."""

    kind = "robot"

    def __init__(self, world: PyBulletWorld) -> None:
        self._w = world
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected

    def _open(self) -> None:
        self._connected = True

    def _close(self) -> None:
        self.stop()
        self._connected = False

    def send_pose_target(self, T_base_tcp: np.ndarray) -> np.ndarray:
        self._require_connected()
        return self._w._set_target(check_pose(T_base_tcp, "T_base_tcp"))

    def get_state(self) -> RobotState:
        self._require_connected()
        return self._w._robot_state()

    def stop(self) -> None:
        self._require_connected()
        self._w._target = self._w._T_tcp.copy()

    def clear_protective_stop(self) -> None:
        self._require_connected()
        self._w._protective_stop = ""
        self._w._target = self._w._T_tcp.copy()


class SimParticipantArm:
    """:class:`hardware.contracts.ParticipantArm` of the simulated participant."""

    def __init__(self, world: PyBulletWorld) -> None:
        self._w = world

    def set_motion(
        self,
        pattern: str,
        *,
        speed_rad_s: float = 1.0,
        amplitude_cm: float | None = None,
        frequency_hz: float | None = None,
        seed: int = 0,
    ) -> None:
        spec = MotionSpec(
            pattern=pattern,
            speed_rad_s=speed_rad_s,
            amplitude_cm=amplitude_cm,
            frequency_hz=frequency_hz,
            seed=seed,
        )
        w = self._w
        w._motion = w._trajectory(spec, w._q_arm)
        w._motion_start_s = None

    def start_motion(self) -> None:
        w = self._w
        if w._motion_start_s is None:
            w._motion_start_s = w._t
            w._q_motion_origin = w._q_arm.copy()

    def stop_motion(self) -> None:
        w = self._w
        w._motion = w._trajectory(MotionSpec(), w._q_arm)
        w._motion_start_s = None

    @property
    def is_moving(self) -> bool:
        w = self._w
        return w._motion_start_s is not None and w._motion.peak_speed_rad_s > 0

    @property
    def motion(self) -> MotionTrajectory:
        return self._w._motion

    def landmarks(self) -> ArmLandmarks:
        return self._w._landmarks()


class SimGroundTruth:
    def __init__(self, world: PyBulletWorld) -> None:
        self._w = world

    def get(self) -> GroundTruthState:
        return self._w._ground_truth()


# ------------------------------------------------------------------------------------------ the world


class PyBulletWorld:
    """:class:`hardware.contracts.SimWorld` on mainline pybullet. Use as a context manager or call close()."""

    def __init__(self, config: WorldConfig | None = None) -> None:
        import pybullet as p

        self.config = config or WorldConfig()
        self.tier = self.config.tier
        self._p = p
        self._cid = p.connect(p.DIRECT)
        self.robot = SimRobotArm(self)
        self.participant = SimParticipantArm(self)
        self.ground_truth = SimGroundTruth(self)
        self.camera = SimDepthCamera(self.config.camera, self._render, self.now_s, lambda: self._label_lut)
        self._built = False
        self.timings_s = {"physics": 0.0, "render": 0.0}
        self.seed: int | None = None
        self.scenario: WorldSetup | None = None

    # ---- lifecycle
    def __enter__(self) -> PyBulletWorld:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._cid is not None:
            try:
                self._p.disconnect(physicsClientId=self._cid)
            finally:
                self._cid = None

    def now_s(self) -> float:
        return self._t if self._built else 0.0

    def info(self) -> dict:
        """What a recording should store about the simulator."""
        sc = self.scenario
        return {
            "backend": "pybullet",
            "pybullet_api_version": int(self._p.getAPIVersion(physicsClientId=self._cid)),
            "tier": self.tier,
            "seed": self.seed,
            "garment": None if sc is None else self.spec.name,
            "body_model": None if sc is None else self.body.name,
            "motion": None if sc is None else sc.motion.pattern,
            "physics_dt_s": self.config.cloth.physics_dt_s if self.tier == "cloth" else self.config.fast_dt_s,
            "control_rate_hz": self.config.control_rate_hz,
            "cloth_vertices": self.spec.n_vertices if (sc is not None and self.tier == "cloth") else 0,
        }

    # ---- reset
    def reset(self, seed: int, scenario: WorldSetup | None = None) -> None:
        if self._cid is None:
            raise RuntimeError("world: closed")
        if self._built:
            # a fresh client per trial: resetSimulation does not free mesh visual shapes (~0.3 MB a trial), a
            # disconnect does; it costs ~15 ms
            self._p.disconnect(physicsClientId=self._cid)
            self._cid = self._p.connect(self._p.DIRECT)
        p, cid, cfg = self._p, self._cid, self.config
        sc = scenario or WorldSetup()
        rng = np.random.default_rng(seed)
        self.seed, self.scenario = int(seed), sc
        self.spec = garment(sc.garment) if isinstance(sc.garment, str) else sc.garment
        self.body = body_model(sc.body_model) if isinstance(sc.body_model, str) else sc.body_model
        if self.tier == "cloth":
            p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
            p.setPhysicsEngineParameter(sparseSdfVoxelSize=cfg.cloth.sparse_sdf_voxel_m, physicsClientId=cid)
            p.setTimeStep(cfg.cloth.physics_dt_s, physicsClientId=cid)
        else:
            # deformable world too: the fast sleeve is drawn as a (never simulated) soft body
            p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
            p.setTimeStep(1e-6, physicsClientId=cid)
        p.setGravity(0, 0, -9.81 if self.tier == "cloth" else 0.0, physicsClientId=cid)

        # participant posture and robot start (drawn in this fixed order so a seed means one trial); a posture
        # whose hand the robot cannot get in front of (a horizontal swing can bring the hand within ~20 cm of
        # the robot's base axis) is drawn again from the same generator, so the seed still means one trial
        self._T_flange_tcp = T_flange_tcp(self.spec, cfg.robot)
        for draw in range(START_DRAWS):
            T0 = self._draw_posture_and_start(sc, rng)
            try:
                self._q_robot = self._ik_start(T0)
                break
            except RuntimeError:
                if draw == START_DRAWS - 1:
                    raise RuntimeError(
                        f"robot: no IK solution for a start pose in front of the hand in {START_DRAWS} draws "
                        f"(last at {T0[:3, 3].round(3).tolist()}, the hand tip at "
                        f"{self._arm.hand_tip.round(3).tolist()}): this scenario's posture is out of the robot's "
                        "reach"
                    ) from None
        self._T_tcp = ur10e.forward(self._q_robot, self._T_flange_tcp)
        self._target = self._T_tcp.copy()
        self._qdot_robot = np.zeros(6)
        self._tcp_velocity = np.zeros(3)
        self._momentum = 0.0
        self._tool_force = np.zeros(3)
        self._protective_stop = ""
        self._robot_message = ""
        self._t = 0.0
        self._fault: str | None = None
        self._invalid: str | None = None
        self._tracker = DressingTracker(self._kin.arm_length_m, sc.shoulder_line_m)
        self._delta = np.zeros(3)  # the compliant opening's displacement from the TCP, base frame
        self._arm_holds_opening = False
        self._hold_force = np.zeros(3)  # the fabric's pull on the gripper
        self._dislodged_s: float | None = None
        self._off_arm = False  # the sleeve, once past the hand, is off the arm now (until it goes back on)
        self._deepest_s_m = 0.0  # the farthest the opening has been along the arm (from the hand tip)

        self._build_bodies()
        if self.tier == "cloth":
            self.garment_model = ClothGarment(p, cid, self.spec, self._T_tcp, cfg.cloth, cfg.guard)
        else:
            self.garment_model = FastGarment(p, cid, self.spec, self._T_tcp)
        self._make_label_lut()
        self.camera.reseed(seed)
        self.robot.connect()
        self.camera.connect()
        self._built = True
        self.timings_s = {"physics": 0.0, "render": 0.0}
        self._update_after_motion(0.0)

    def _draw_posture_and_start(self, sc: WorldSetup, rng: np.random.Generator) -> np.ndarray:
        """The participant's posture (where the scenario leaves it open) and the robot's start pose (returned),
        drawn from ``rng`` in a fixed order."""
        u = rng.uniform(size=8)
        pref = PREFERRED_PLANE_ROLL_RAD.get(sc.motion.pattern)
        roll = sc.plane_roll_rad
        if roll is None:
            roll = (0.0 if pref is None else pref) + math.radians(15.0) * (2 * u[0] - 1)
        q_s = (
            sc.shoulder_rad
            if sc.shoulder_rad is not None
            else SHOULDER_RANGE_RAD[0] + u[1] * (SHOULDER_RANGE_RAD[1] - SHOULDER_RANGE_RAD[0])
        )
        q_e = (
            sc.elbow_rad
            if sc.elbow_rad is not None
            else ELBOW_RANGE_RAD[0] + u[2] * (ELBOW_RANGE_RAD[1] - ELBOW_RANGE_RAD[0])
        )
        jitter = sc.mount_jitter_m * (2 * rng.uniform(size=3) - 1)
        mount = replace(sc.mount, shoulder_base=tuple(np.asarray(sc.mount.shoulder_base) + jitter))
        self._kin = ArmKinematics(self.body, mount, roll)
        self._q_arm = np.array([q_s, q_e], dtype=float)
        self._q_motion_origin = self._q_arm.copy()
        self._motion = self._trajectory(sc.motion, self._q_arm)
        self._motion_start_s = None
        self._arm = self._kin.pose(self._q_arm)

        # robot start: the opening in front of the hand, roughly facing along the forearm
        start_dir = rng.normal(size=3)
        start_rot = rng.normal(size=3)
        fore_in = -self._arm.fore_dir  # from the hand tip toward the elbow
        c0 = (
            self._arm.hand_tip
            - sc.start_distance_m * fore_in
            + sc.start_jitter_m * normalize(start_dir) * u[3]
        )
        R0 = frame_from_z(fore_in, np.array([0.0, 0.0, 1.0]))
        R0 = rotation_exp(sc.start_jitter_rad * u[4] * normalize(start_rot)) @ R0
        return pose(R0, c0)

    def _trajectory(self, spec: MotionSpec, q0: np.ndarray) -> MotionTrajectory:
        b = self.body
        return MotionTrajectory(
            spec, q0, self._kin.arm_length_m, (b.upper_arm_length_m, b.forearm_length_m + b.hand_length_m)
        )

    def _ik_start(self, T: np.ndarray) -> np.ndarray:
        base = math.atan2(T[1, 3], T[0, 3])
        best, best_score = None, -np.inf
        for b in (base, base + math.pi / 2, base - math.pi / 2):
            for sh, el in ((-1.2, 1.6), (-2.0, 1.8), (-1.6, 2.2), (-0.8, 1.2)):
                for w2 in (-math.pi / 2, math.pi / 2):
                    seed = np.array([b, sh, el, -math.pi / 2, w2, 0.0])
                    q, ok = ur10e.inverse(T, seed, self._T_flange_tcp, iterations=60)
                    if not ok:
                        continue
                    frames = ur10e.link_frames(q)
                    # prefer the elbow up and the wrist away from its singularity
                    score = frames[2][2, 3] + 0.2 * abs(math.sin(q[4]))  # frames[2]: the elbow joint
                    if score > best_score:
                        best, best_score = q, score
        if best is None:
            raise RuntimeError(f"robot: no IK solution for the start pose at {T[:3, 3].round(3).tolist()}")
        return (best + np.pi) % (2 * np.pi) - np.pi

    def _mesh_visual(self, V, F, rgba, smooth: bool = True) -> int:
        # through an .obj file, not vertex lists: pybullet's createVisualShape(vertices=...) never releases the
        # Python lists it is given (~0.3 MB leaked per trial); files are written once and reused
        path = mesh_file(np.asarray(V, dtype=float), np.asarray(F, dtype=np.int64), normals=smooth)
        return self._p.createVisualShape(
            self._p.GEOM_MESH, fileName=str(path), rgbaColor=list(rgba), physicsClientId=self._cid
        )

    def _build_bodies(self) -> None:
        p, cid, b = self._p, self._cid, self.body
        cloth = self.tier == "cloth"
        # arm: one kinematic body per segment (segment capsule + the joint sphere at its proximal end);
        # static bodies moved each substep are several times cheaper for the deformable solver than a multibody
        segs = [
            ("upper_arm", b.upper_arm_length_m, b.upper_arm_radius_m, b.shoulder_radius_m),
            ("forearm", b.forearm_length_m, b.forearm_radius_m, b.elbow_radius_m),
            ("hand", b.hand_length_m - b.hand_radius_m, b.hand_radius_m, b.wrist_radius_m),
        ]
        self._arm_bodies: list[int] = []
        for i, (_, length, radius, joint_r) in enumerate(segs):
            vis = self._mesh_visual(*self._arm_visual_mesh(i), SKIN_RGBA)
            col = -1
            if cloth:
                col = p.createCollisionShapeArray(
                    [p.GEOM_CAPSULE, p.GEOM_SPHERE],
                    radii=[radius, joint_r],
                    lengths=[length, 0.0],
                    collisionFramePositions=[[0, 0, 0], [0, 0, -length / 2]],
                    physicsClientId=cid,
                )
            self._arm_bodies.append(
                p.createMultiBody(0, col, vis, [0, 0, -3], [0, 0, 0, 1], physicsClientId=cid)
            )
        self._arm_seg_lengths = [s[1] for s in segs]
        # torso and head: static
        kin = self._kin
        Vb, Fb = box_mesh(kin.torso_half)
        col = (
            p.createCollisionShape(p.GEOM_BOX, halfExtents=kin.torso_half.tolist(), physicsClientId=cid)
            if cloth
            else -1
        )
        self._torso = p.createMultiBody(
            0, col, self._mesh_visual(Vb, Fb, BODY_RGBA, smooth=False), kin.torso_center.tolist(),
            quat_xyzw_from_matrix(kin.torso_R), physicsClientId=cid,
        )  # fmt: skip
        Vh, Fh = capsule_mesh(kin.head_radius, 0.0, n_around=12, n_cap=4)
        self._head = p.createMultiBody(
            0,
            -1,
            self._mesh_visual(Vh, Fh, SKIN_RGBA),
            kin.head_center.tolist(),
            [0, 0, 0, 1],
            physicsClientId=cid,
        )
        # robot links (drawn only) and the gripper
        self._robot_bodies: list[int] = []
        self._robot_seg_len: list[float] = []
        for a, c, r in ur10e.link_segments(self._q_robot):
            length = float(np.linalg.norm(c - a))
            V, F = capsule_mesh(r, length, n_around=12, n_cap=2)
            self._robot_bodies.append(
                p.createMultiBody(
                    0, -1, self._mesh_visual(V, F, ROBOT_RGBA), [0, 0, -3], [0, 0, 0, 1], physicsClientId=cid
                )
            )
            self._robot_seg_len.append(length)
        rc = self.config.robot
        Vg, Fg = box_mesh(np.array([rc.gripper_length_m / 2, rc.gripper_radius_m, 0.8 * rc.gripper_radius_m]))
        self._gripper = p.createMultiBody(
            0,
            -1,
            self._mesh_visual(Vg, Fg, GRIPPER_RGBA, smooth=False),
            [0, 0, -3],
            [0, 0, 0, 1],
            physicsClientId=cid,
        )
        self._arm_body_poses: list | None = None
        self._place_arm_bodies(self._arm)
        self._drawn_q_robot: np.ndarray | None = None

    def _arm_visual_mesh(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Segment i's drawn mesh in its body frame. Only the shoulder's sphere shows (the elbow and wrist
        spheres lie inside the neighbouring capsules), so only it is drawn; all three collide."""
        b = self.body
        length = (b.upper_arm_length_m, b.forearm_length_m, b.hand_length_m - b.hand_radius_m)[i]
        radius = (b.upper_arm_radius_m, b.forearm_radius_m, b.hand_radius_m)[i]
        V, F = capsule_mesh(radius, length, n_around=ARM_MESH_AROUND, n_cap=3)
        if i == 0:
            Vs, Fs = capsule_mesh(b.shoulder_radius_m, 0.0, n_around=ARM_MESH_AROUND, n_cap=4)
            V, F = (
                np.concatenate([V, Vs + np.array([0, 0, -length / 2])]),
                np.concatenate([F, Fs + V.shape[0]]),
            )
        return V, F

    def _make_label_lut(self) -> None:
        ids = {LABEL_ARM: self._arm_bodies, LABEL_BODY: [self._torso, self._head],
               LABEL_ROBOT: [*self._robot_bodies, self._gripper], LABEL_GARMENT: self.garment_model.body_ids}  # fmt: skip
        n = 1 + max(max(v) for v in ids.values() if v)
        lut = np.full(n, LABEL_NONE, dtype=np.uint8)
        for label, bodies in ids.items():
            lut[bodies] = label
        self._label_lut = lut

    # ---- placing kinematic bodies
    def _place_arm_bodies(self, arm: ArmPose, dt_s: float | None = None) -> None:
        """Move the arm's kinematic bodies; with ``dt_s`` also give them the velocity of that move, which the
        deformable solver uses in its contacts (without it a fast limb pushes cloth nodes inside itself)."""
        p, cid = self._p, self._cid
        ends = [
            (arm.shoulder, arm.elbow),
            (arm.elbow, arm.wrist),
            (arm.wrist, arm.hand_tip - self.body.hand_radius_m * arm.fore_dir),
        ]
        poses = []
        for bid, (a, c) in zip(self._arm_bodies, ends, strict=True):
            R = frame_from_z(c - a, self._kin.axis)
            centre = 0.5 * (a + c)
            p.resetBasePositionAndOrientation(
                bid, centre.tolist(), quat_xyzw_from_matrix(R), physicsClientId=cid
            )
            poses.append((centre, R))
        if dt_s is not None:
            prev = self._arm_body_poses or poses
            for bid, (c1, R1), (c0, R0) in zip(self._arm_bodies, poses, prev, strict=True):
                v = (c1 - c0) / dt_s
                w = rotation_log(R1 @ R0.T) / dt_s
                p.resetBaseVelocity(bid, v.tolist(), w.tolist(), physicsClientId=cid)
        self._arm_body_poses = poses

    def _sync_visuals(self) -> None:
        p, cid = self._p, self._cid
        if self.tier == "fast":
            self._place_arm_bodies(self._arm)
        if self._drawn_q_robot is None or not np.array_equal(self._drawn_q_robot, self._q_robot):
            for bid, (a, c, _r) in zip(self._robot_bodies, ur10e.link_segments(self._q_robot), strict=True):
                R = frame_from_z(c - a, np.array([0.0, 0.0, 1.0]))
                p.resetBasePositionAndOrientation(
                    bid, (0.5 * (a + c)).tolist(), quat_xyzw_from_matrix(R), physicsClientId=cid
                )
            self._drawn_q_robot = self._q_robot.copy()
        T, rc = self._T_tcp, self.config.robot
        centre = T[:3, 3] + T[:3, 0] * (self.spec.opening_radius_m + rc.gripper_length_m / 2)
        R = np.column_stack([T[:3, 0], T[:3, 1], T[:3, 2]])
        p.resetBasePositionAndOrientation(
            self._gripper, centre.tolist(), quat_xyzw_from_matrix(R), physicsClientId=cid
        )
        self.garment_model.sync_visuals()
        if getattr(self.garment_model, "needs_step", False):
            # a zero-length step makes the renderer pick up the fast sleeve's nodes; nothing else is dynamic
            p.stepSimulation(physicsClientId=cid)
            self.garment_model.needs_step = False

    def _render(self, camera: SimDepthCamera) -> tuple:
        import time

        t0 = time.perf_counter()
        self._sync_visuals()
        cam = camera.config
        view, proj = camera.gl_matrices()
        flags = 0 if cam.with_labels else self._p.ER_NO_SEGMENTATION_MASK
        img = self._p.getCameraImage(
            cam.width, cam.height, view, proj, renderer=self._p.ER_TINY_RENDERER, flags=flags, shadow=0,
            physicsClientId=self._cid,
        )  # fmt: skip
        self.timings_s["render"] += time.perf_counter() - t0
        return img

    def render_meshes(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(label, world vertices, triangles) of everything the camera can see (tests compare the cloud to it)."""
        self._sync_visuals()
        out = []
        for label, bodies in ((LABEL_ARM, self._arm_bodies), (LABEL_BODY, [self._torso, self._head]),
                              (LABEL_ROBOT, [*self._robot_bodies, self._gripper])):  # fmt: skip
            for bid in bodies:
                out.extend((label, V, F) for V, F in self._body_mesh(bid))
        out.extend((LABEL_GARMENT, V, F) for V, F in self.garment_model.render_meshes())
        return out

    def _body_mesh(self, bid: int) -> list[tuple[np.ndarray, np.ndarray]]:
        # meshes are regenerated from the same generators the bodies were built with
        rc = self.config.robot
        if bid in self._arm_bodies:
            V, F = self._arm_visual_mesh(self._arm_bodies.index(bid))
        elif bid == self._torso:
            V, F = box_mesh(self._kin.torso_half)
        elif bid == self._head:
            V, F = capsule_mesh(self._kin.head_radius, 0.0, n_around=12, n_cap=4)
        elif bid == self._gripper:
            V, F = box_mesh(
                np.array([rc.gripper_length_m / 2, rc.gripper_radius_m, 0.8 * rc.gripper_radius_m])
            )
        else:
            i = self._robot_bodies.index(bid)
            r = ur10e.link_segments(self._q_robot)[i][2]
            V, F = capsule_mesh(r, self._robot_seg_len[i], n_around=12, n_cap=2)
        pos, quat = self._p.getBasePositionAndOrientation(bid, physicsClientId=self._cid)
        R = np.array(self._p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        return [(V @ R.T + np.asarray(pos), F)]

    # ---- commands
    def _set_target(self, T: np.ndarray) -> np.ndarray:
        if self._protective_stop:
            return self._T_tcp.copy()
        rc = self.config.robot
        dt = self.config.control_dt_s
        cur = self._T_tcp
        d = T[:3, 3] - cur[:3, 3]
        step = rc.max_tcp_speed_mps * dt
        if np.linalg.norm(d) > step:
            d = d * (step / np.linalg.norm(d))
        w = rotation_log(T[:3, :3] @ cur[:3, :3].T)
        wmax = rc.max_tcp_angular_speed_rad_s * dt
        if np.linalg.norm(w) > wmax:
            w = w * (wmax / np.linalg.norm(w))
        sent = pose(rotation_exp(w) @ cur[:3, :3], cur[:3, 3] + d)
        # workspace: keep the target within the arm's reach from the shoulder joint
        shoulder = np.array([0.0, 0.0, ur10e.DH_D[0]])
        flange = sent @ np.linalg.inv(self._T_flange_tcp)
        r = np.linalg.norm(flange[:3, 3] - shoulder)
        if r > ur10e.REACH_M - 0.08:
            flange[:3, 3] = shoulder + (flange[:3, 3] - shoulder) * ((ur10e.REACH_M - 0.08) / r)
            sent = flange @ self._T_flange_tcp
        self._target = sent
        return sent.copy()

    # ---- stepping
    def step(self) -> str | None:
        return self.advance(self.config.control_dt_s)

    def advance(self, duration_s: float) -> str | None:
        """Let ``duration_s`` of simulated time pass; returns the simulator fault, if any (then the world is frozen)."""
        import time

        if not self._built:
            raise RuntimeError("world: reset() first")
        if not (duration_s > 0 and math.isfinite(duration_s)):
            raise ValueError(f"duration_s: expected > 0, got {duration_s}")
        if self._fault:
            return self._fault
        t_start = time.perf_counter()
        cfg = self.config
        dt = cfg.cloth.physics_dt_s if self.tier == "cloth" else cfg.fast_dt_s
        n = max(1, round(duration_s / dt))
        dt = duration_s / n if self.tier == "fast" else dt
        T0 = self._T_tcp.copy()
        q0 = self._q_robot.copy()
        T1, q1 = self._plan_robot(T0, q0, n * dt)
        if self.tier == "cloth":
            w01 = rotation_log(T1[:3, :3] @ T0[:3, :3].T)
            for i in range(1, n + 1):
                a = i / n
                Ti = pose(rotation_exp(a * w01) @ T0[:3, :3], T0[:3, 3] + a * (T1[:3, 3] - T0[:3, 3]))
                self._t += dt
                self._advance_arm()
                self._place_arm_bodies(self._arm, dt)
                # the hem's carrier is the held opening: the TCP displaced by the compliant opening's give, settled
                # against the arm at this substep (the soft anchor: the cloth's hem is anchored to it node by
                # node, and it hangs from the gripper through the same fabric slack and spring as the fast tier's
                # hoop; settled once per advance it lagged a moving arm, which then left the hem behind)
                self._settle_opening(Ti, True)
                self.garment_model.before_substep(self._shifted(Ti, self._delta))
                self._p.stepSimulation(physicsClientId=self._cid)
        else:  # nothing is integrated in the fast tier: only the end state of the period matters
            self._t += n * dt
            self._advance_arm()
        self._T_tcp = T1
        elapsed = n * dt
        self._qdot_robot = (q1 - q0) / elapsed
        self._momentum = ur10e.joint_momentum_kgms(q0, q1, elapsed)
        self._tcp_velocity = (T1[:3, 3] - T0[:3, 3]) / elapsed
        self._q_robot = q1
        self._update_after_motion(elapsed)
        self.timings_s["physics"] += time.perf_counter() - t_start
        return self._fault

    def _advance_arm(self) -> None:
        sc = self.scenario
        onset = None if sc is None else sc.motion_onset_s
        if onset is not None and self._motion_start_s is None and self._t >= onset - 1e-9:
            self.participant.start_motion()
        if self._motion_start_s is not None:
            self._q_arm = self._motion.q(self._t - self._motion_start_s)
            self._arm = self._kin.pose(self._q_arm)

    def _plan_robot(self, T0: np.ndarray, q0: np.ndarray, duration: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the TCP gets in ``duration``: toward the target at the TCP speed limits, then scaled down to the
        joint speed limits."""
        if self._protective_stop:
            return T0, q0
        rc = self.config.robot
        d = self._target[:3, 3] - T0[:3, 3]
        dist = float(np.linalg.norm(d))
        w = rotation_log(self._target[:3, :3] @ T0[:3, :3].T)
        ang = float(np.linalg.norm(w))
        frac = 1.0
        if dist > 1e-12:
            frac = min(frac, rc.max_tcp_speed_mps * duration / dist)
        if ang > 1e-12:
            frac = min(frac, rc.max_tcp_angular_speed_rad_s * duration / ang)
        if dist < 1e-9 and ang < 1e-9:
            return T0, q0
        T1 = pose(rotation_exp(frac * w) @ T0[:3, :3], T0[:3, 3] + frac * d)
        q1, ok = ur10e.inverse(T1, q0, self._T_flange_tcp, iterations=12)
        if not ok:
            self._robot_message = "target out of reach: holding"
            return T0, q0
        self._robot_message = ""
        scale = ur10e.limit_joint_step(q1 - q0, duration)
        if scale < 1.0:
            q1 = q0 + scale * (q1 - q0)
        # the reported pose is the joints' pose (IK converges to ~10 um; never report one and do the other)
        return ur10e.forward(q1, self._T_flange_tcp), q1

    def _update_after_motion(self, elapsed: float) -> None:
        """Ground truth, contact forces, protective stops and the fault guard after the world moved."""
        arm, kin, T, rc = self._arm, self._kin, self._T_tcp, self.config.robot
        gm = self.garment_model

        def sdf(pts: np.ndarray) -> np.ndarray:
            return kin.participant_sdf(pts, arm)

        # the tool (hoop + gripper) lies within this sphere; farther from the participant, there is no contact
        reach = self.spec.opening_radius_m + rc.gripper_length_m + rc.gripper_radius_m + 0.01
        near = float(sdf(T[:3, 3][None])[0]) <= reach + float(np.linalg.norm(self._delta))
        self._settle_opening(T, near)
        T_open = self.T_base_opening
        gm.after_advance(T_open, kin, arm, self._tracker.state.crossing_s_m)
        if elapsed > 0:
            fault = gm.check_fault(kin, arm, elapsed)
            if fault:
                self._fault = fault
                self._protective_stop = self._protective_stop or "simulator fault"
        ring = gm.hem_ring(T_open)
        before = self._tracker.state
        state = self._tracker.update(self._t, arm.centreline(), ring, T_open[:3, 2])
        # dislodged: the sleeve has been past the hand and is off the arm now (the hand came back out through it,
        # or it slid off); an opening that never got past the hand may come off and go back on as insertion goes on
        if state.crossing_s_m is not None:
            self._deepest_s_m = max(self._deepest_s_m, state.crossing_s_m)
        past_hand = self._deepest_s_m > self.body.hand_length_m
        if before.inserted and past_hand and not state.inserted:
            self._off_arm = True
            if self._dislodged_s is None:
                self._dislodged_s = self._t
        elif state.inserted:
            self._off_arm = False  # the hand went back in through the opening
        # the fast sleeve lies along the arm from the crossing just found
        gm.after_advance(T_open, kin, arm, state.crossing_s_m)

        force = gm.pull_force_n(self._tcp_velocity) + self._hold_force
        hoop_pen = grip_pen = 0.0
        if near:
            hoop_c = self._hoop_contact(sdf, T_open)
            if not self._arm_holds_opening:  # the rigid hoop pushes on the tool directly
                force = force + hoop_c.force_n
            gpts = self._gripper_points(T)  # 3 sample rows share what one row of 6 at weight 0.5 carried
            grip_c = penalty_contact(
                sdf, gpts, 0.8 * rc.gripper_radius_m, rc.contact_stiffness_n_per_m, 3.0 / gpts.shape[0]
            )
            force = force + grip_c.force_n
            hoop_pen, grip_pen = hoop_c.max_penetration_m, grip_c.max_penetration_m
        self._tool_force = force
        if self._invalid is None:
            if grip_pen > rc.invalid_gripper_penetration_m:
                self._invalid = "gripper_body"
            elif hoop_pen > rc.invalid_hoop_penetration_m:
                self._invalid = "garment_body"
        self._hoop_penetration_m = hoop_pen
        f = float(np.linalg.norm(self._tool_force))
        if not self._protective_stop:
            if f > rc.protective_stop_force_n:
                self._protective_stop = f"tool force {f:.0f} N over {rc.protective_stop_force_n:.0f} N"
            elif self._momentum > rc.protective_stop_momentum_kgms:
                self._protective_stop = (
                    f"joint momentum {self._momentum:.1f} kg m/s over {rc.protective_stop_momentum_kgms:.1f}"
                )
            if self._protective_stop:
                self._target = self._T_tcp.copy()
        sc = self.scenario
        if (
            sc is not None
            and sc.start_motion_on_insertion
            and state.inserted
            and self._motion_start_s is None
        ):
            self.participant.start_motion()

    # ---- the tool's contact geometry and the compliant opening
    @property
    def _compliant(self) -> bool:
        return self.config.robot.compliant_opening

    def _gripper_points(self, T: np.ndarray) -> np.ndarray:
        """(18, 3) centres of the spheres (radius: the jaw's half-thickness) that cover the drawn jaw, a box from
        the hoop's top (R) to R + gripper length along the TCP's x, 2 gripper radii wide: nothing reaches into the
        opening below R."""
        rc = self.config.robot
        r = 0.8 * rc.gripper_radius_m
        R = self.spec.opening_radius_m
        xs = np.linspace(R + r, R + rc.gripper_length_m - r, 6)
        ys = np.array([-(rc.gripper_radius_m - r), 0.0, rc.gripper_radius_m - r])
        local = (xs[:, None, None] * T[:3, 0] + ys[None, :, None] * T[:3, 1]).reshape(-1, 3)
        return T[:3, 3] + local

    def _hoop_contact(self, sdf, T_open: np.ndarray):
        rc = self.config.robot
        hoop = hoop_points(self.spec, T_open)
        weight = 2 * math.pi * self.spec.opening_radius_m / hoop.shape[0] / 0.04  # share of a 4 cm patch
        return penalty_contact(sdf, hoop, self.spec.hoop_tube_radius_m, rc.contact_stiffness_n_per_m, weight)

    def _hold_force_on_opening(self, delta: np.ndarray) -> tuple[np.ndarray, float]:
        """The fabric's pull on the opening at displacement ``delta`` (3,), and its stiffness there."""
        rc = self.config.robot
        x = float(np.linalg.norm(delta))
        if x < 1e-12:
            return np.zeros(3), rc.opening_slack_stiffness_n_per_m
        s, ks, k = rc.opening_slack_m, rc.opening_slack_stiffness_n_per_m, rc.opening_stiffness_n_per_m
        mag = ks * min(x, s) + k * max(0.0, x - s)
        return -mag * delta / x, (ks if x <= s else k)

    def _settle_opening(self, T: np.ndarray, near: bool) -> None:
        """Quasi-static, with the arm through the opening: the arm is rigid, so the opening moves just enough to
        keep the limb inside it (the least displacement, so the least pull). Before insertion the rim meets the
        hand as the rigid hoop did (the cloth tier's anchored hem does too, and a misaligned approach must snag
        there in both tiers). The cloth's own dynamics are not modelled."""
        delta = self._held_by_the_arm(T) if (self._compliant and near) else None
        self._arm_holds_opening = delta is not None
        self._delta = np.zeros(3) if delta is None else delta
        self._hold_force = -self._hold_force_on_opening(self._delta)[0]  # on the gripper: toward the opening

    def _held_by_the_arm(self, T: np.ndarray) -> np.ndarray | None:
        """The least displacement (3,) that keeps the limb inside the opening, the arm being through it; None
        when it is not (before insertion, or the centreline misses the opening's plane)."""
        st = self._tracker.state
        if not st.inserted or st.crossing_s_m is None:
            return None
        n = T[:3, 2]
        line = self._arm.centreline()
        crossings = polyline_ring_crossings(line, hoop_points(self.spec, T), n)
        if not crossings:
            return None
        s_m, _, p = min(crossings, key=lambda c: abs(c[0] - st.crossing_s_m))
        if abs(s_m - st.crossing_s_m) > 0.1:
            return None
        _, tangent = point_at_arclength(line, s_m)
        b = self.body
        if s_m < b.hand_length_m:
            r_limb = b.hand_radius_m
        elif s_m < b.hand_length_m + b.forearm_length_m:
            r_limb = b.forearm_radius_m
        else:
            r_limb = b.upper_arm_radius_m
        # the limb's section in the opening's plane is an ellipse: its half-width along the tilt grows
        cos_t = max(abs(float(tangent @ n)), 0.5)
        room = max(0.0, self.spec.opening_radius_m - self.spec.hoop_tube_radius_m - r_limb / cos_t)
        e = p - T[:3, 3]
        e = e - float(e @ n) * n
        dist = float(np.linalg.norm(e))
        if dist <= room:
            return np.zeros(3)
        return (dist - room) * e / dist

    @staticmethod
    def _shifted(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
        out = T.copy()
        out[:3, 3] = T[:3, 3] + delta
        return out

    @property
    def T_base_opening(self) -> np.ndarray:
        """The held opening's frame: the TCP's, displaced by the compliant opening's give (4, 4)."""
        return self._shifted(self._T_tcp, self._delta)

    @property
    def opening_displacement_m(self) -> np.ndarray:
        return self._delta.copy()

    @property
    def garment_dislodged_s(self) -> float | None:
        """When the garment first came off the arm after insertion (the hand back out, or the opening slid off)."""
        return self._dislodged_s

    @property
    def garment_off_arm(self) -> bool:
        """The garment, once past the hand, is off the arm now; False again once the hand is back in through the
        opening (a runner that ends on it may wait a moment: a pulled opening can come off for a few steps)."""
        return self._off_arm

    # ---- readouts
    def _robot_state(self) -> RobotState:
        return RobotState(
            timestamp_s=self._t,
            T_base_tcp=self._T_tcp.copy(),
            joint_positions_rad=self._q_robot.copy(),
            joint_speeds_rad_s=self._qdot_robot.copy(),
            tcp_speed_mps=float(np.linalg.norm(self._tcp_velocity)),
            joint_momentum_kgms=self._momentum,
            tool_force_n=self._tool_force.copy(),
            is_protective_stopped=bool(self._protective_stop),
            safety_message=self._protective_stop or self._robot_message,
        )

    def _landmarks(self) -> ArmLandmarks:
        a = self._arm
        return ArmLandmarks(
            timestamp_s=self._t,
            shoulder=a.shoulder.copy(),
            elbow=a.elbow.copy(),
            wrist=a.wrist.copy(),
            hand_tip=a.hand_tip.copy(),
            joint_positions_rad=self._q_arm.copy(),
            arm_length_m=self._kin.arm_length_m,
        )

    def _ground_truth(self) -> GroundTruthState:
        s = self._tracker.state
        return GroundTruthState(
            timestamp_s=self._t,
            tier=self.tier,
            dressing_ratio=s.dressing_ratio,
            inserted=s.inserted,
            insertion_time_s=s.insertion_time_s,
            invalid_contact=self._invalid is not None,
            invalid_contact_kind=self._invalid,
            landmarks=self._landmarks(),
            opening_center_base=self.garment_model.hem_ring(self.T_base_opening).mean(axis=0),
            simulator_fault=self._fault,
        )

    # ---- privileged accessors (tests, the scripted expert, the snapshot tool)
    @property
    def kinematics(self) -> ArmKinematics:
        return self._kin

    @property
    def arm_pose(self) -> ArmPose:
        return self._arm

    @property
    def garment_spec(self) -> GarmentSpec:
        return self.spec

    @property
    def T_flange_tcp(self) -> np.ndarray:
        return self._T_flange_tcp.copy()

    @property
    def hoop_penetration_m(self) -> float:
        return self._hoop_penetration_m

    @property
    def fault(self) -> str | None:
        return self._fault


__all__ = [
    "TIERS",
    "PyBulletWorld",
    "RobotConfig",
    "SimGroundTruth",
    "SimParticipantArm",
    "SimRobotArm",
    "WorldConfig",
    "WorldSetup",
]
