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

The world composes its parts, one module each: what it is built from (:mod:`hardware.sim.setup`), the robot's
motion model (:mod:`hardware.sim.robot`), the participant's arm (:mod:`hardware.sim.participant`), the tool and
its compliant opening (:mod:`hardware.sim.tool`) and the pybullet bodies (:mod:`hardware.sim.scene`); here are
the trial's reset, the stepping, the contacts and the ground truth. The device facades reach only those parts'
public methods.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from hardware.contracts import LABEL_GARMENT, GroundTruthState
from hardware.sim.anthropometry import body_model
from hardware.sim.arm_model import ELBOW_RANGE_RAD, SHOULDER_RANGE_RAD, ArmKinematics, ArmPose
from hardware.sim.camera import SimDepthCamera
from hardware.sim.garment_models import ClothGarment, FastGarment
from hardware.sim.garments import GarmentSpec, garment
from hardware.sim.geometry import frame_from_z, normalize, pose, rotation_exp, rotation_log
from hardware.sim.ground_truth import DressingState, DressingTracker, penalty_contact
from hardware.sim.motions import PREFERRED_PLANE_ROLL_RAD
from hardware.sim.participant import SimParticipant, SimParticipantArm
from hardware.sim.robot import SimRobotArm, SimUR10e, T_flange_tcp
from hardware.sim.scene import Scene
from hardware.sim.setup import TIERS, RobotConfig, WorldConfig, WorldSetup
from hardware.sim.tool import HeldOpening

START_DRAWS = 8  # postures drawn before a scenario counts as out of the robot's reach


class SimGroundTruth:
    """:class:`hardware.contracts.GroundTruth` of the simulated world (``read``: the world's own readout)."""

    def __init__(self, read: Callable[[], GroundTruthState]) -> None:
        self._read = read

    def get(self) -> GroundTruthState:
        return self._read()


class PyBulletWorld:
    """:class:`hardware.contracts.SimWorld` on mainline pybullet. Use as a context manager or call close().

    ``robot_model`` (the UR10e's motion model) and ``participant_model`` (the arm's kinematics and motion) are
    what the ``robot`` and ``participant`` contracts drive; they last across resets."""

    def __init__(self, config: WorldConfig | None = None) -> None:
        import pybullet as p

        self.config = config or WorldConfig()
        self.tier = self.config.tier
        self._p = p
        self._cid = p.connect(p.DIRECT)
        self.robot_model = SimUR10e(self.config.robot, self.config.control_dt_s)
        self.participant_model = SimParticipant()
        self.robot = SimRobotArm(self.robot_model, self.now_s)
        self.participant = SimParticipantArm(self.participant_model, self.now_s)
        self.ground_truth = SimGroundTruth(self.ground_truth_state)
        self.camera = SimDepthCamera(
            self.config.camera, self._render, self.now_s, lambda: self._scene.label_lut
        )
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
        cfg = self.config
        sc = scenario or WorldSetup()
        rng = np.random.default_rng(seed)
        self.seed, self.scenario = int(seed), sc
        self.spec = garment(sc.garment) if isinstance(sc.garment, str) else sc.garment
        self.body = body_model(sc.body_model) if isinstance(sc.body_model, str) else sc.body_model
        self._reset_physics()
        self.robot_model.T_flange_tcp = T_flange_tcp(self.spec, cfg.robot)
        self.robot_model.start(self._draw_start(sc, rng))
        self._t = 0.0
        self._fault: str | None = None
        self._invalid: str | None = None
        self._tracker = DressingTracker(self.participant_model.kin.arm_length_m, sc.shoulder_line_m)
        self._tool = HeldOpening(self.spec, cfg.robot, self.body)
        self._dislodged_s: float | None = None
        self._off_arm = False  # the sleeve, once past the hand, is off the arm now (until it goes back on)
        self._deepest_s_m = 0.0  # the farthest the opening has been along the arm (from the hand tip)
        self._build(seed)
        self._update_after_motion(0.0)

    def _reset_physics(self) -> None:
        p, cid, cfg = self._p, self._cid, self.config
        if self.tier == "cloth":
            p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
            p.setPhysicsEngineParameter(sparseSdfVoxelSize=cfg.cloth.sparse_sdf_voxel_m, physicsClientId=cid)
            p.setTimeStep(cfg.cloth.physics_dt_s, physicsClientId=cid)
        else:
            # deformable world too: the fast sleeve is drawn as a (never simulated) soft body
            p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=cid)
            p.setTimeStep(1e-6, physicsClientId=cid)
        p.setGravity(0, 0, -9.81 if self.tier == "cloth" else 0.0, physicsClientId=cid)

    def _draw_start(self, sc: WorldSetup, rng: np.random.Generator) -> np.ndarray:
        """The participant's posture and the robot's start joints (drawn in this fixed order so a seed means one
        trial); a posture whose hand the robot cannot get in front of (a horizontal swing can bring the hand
        within ~20 cm of the robot's base axis) is drawn again from the same generator, so the seed still means
        one trial."""
        for draw in range(START_DRAWS):
            T0 = self._draw_posture_and_start(sc, rng)
            try:
                return self.robot_model.ik_start(T0)
            except RuntimeError:
                if draw == START_DRAWS - 1:
                    raise RuntimeError(
                        f"robot: no IK solution for a start pose in front of the hand in {START_DRAWS} draws "
                        f"(last at {T0[:3, 3].round(3).tolist()}, the hand tip at "
                        f"{self.participant_model.arm.hand_tip.round(3).tolist()}): this scenario's posture is "
                        "out of the robot's reach"
                    ) from None
        raise AssertionError("unreachable")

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
        kin = ArmKinematics(self.body, mount, roll)
        self.participant_model.place(self.body, kin, np.array([q_s, q_e], dtype=float), sc.motion)
        arm = self.participant_model.arm

        # robot start: the opening in front of the hand, roughly facing along the forearm
        start_dir = rng.normal(size=3)
        start_rot = rng.normal(size=3)
        fore_in = -arm.fore_dir  # from the hand tip toward the elbow
        c0 = arm.hand_tip - sc.start_distance_m * fore_in + sc.start_jitter_m * normalize(start_dir) * u[3]
        R0 = frame_from_z(fore_in, np.array([0.0, 0.0, 1.0]))
        R0 = rotation_exp(sc.start_jitter_rad * u[4] * normalize(start_rot)) @ R0
        return pose(R0, c0)

    def _build(self, seed: int) -> None:
        """The trial's bodies and garment in the fresh client, the devices connected and the clock at 0."""
        p, cid, cfg = self._p, self._cid, self.config
        pm, rm = self.participant_model, self.robot_model
        self._scene = Scene(p, cid, tier=self.tier, body=self.body, kin=pm.kin, spec=self.spec, robot=cfg.robot,
                            q_robot=rm.q, arm=pm.arm)  # fmt: skip
        if self.tier == "cloth":
            self.garment_model = ClothGarment(p, cid, self.spec, rm.T_tcp, cfg.cloth, cfg.guard)
        else:
            self.garment_model = FastGarment(p, cid, self.spec, rm.T_tcp)
        self._scene.label(self.garment_model.body_ids)
        self.camera.reseed(seed)
        self.robot.connect()
        self.camera.connect()
        self._built = True
        self.timings_s = {"physics": 0.0, "render": 0.0}

    # ---- images
    def _render(self, camera: SimDepthCamera) -> tuple:
        t0 = time.perf_counter()
        self._sync_visuals()
        img = self._scene.camera_image(camera)
        self.timings_s["render"] += time.perf_counter() - t0
        return img

    def _sync_visuals(self) -> None:
        rm = self.robot_model
        self._scene.sync(self.participant_model.arm, rm.q, rm.T_tcp, self.garment_model)

    def render_meshes(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(label, world vertices, triangles) of everything the camera can see (tests compare the cloud to it)."""
        self._sync_visuals()
        out = self._scene.meshes(self.robot_model.q)
        out.extend((LABEL_GARMENT, V, F) for V, F in self.garment_model.render_meshes())
        return out

    # ---- stepping
    def step(self) -> str | None:
        return self.advance(self.config.control_dt_s)

    def advance(self, duration_s: float) -> str | None:
        """Let ``duration_s`` of simulated time pass; returns the simulator fault, if any (then the world is frozen)."""
        if not self._built:
            raise RuntimeError("world: reset() first")
        if not (duration_s > 0 and math.isfinite(duration_s)):
            raise ValueError(f"duration_s: expected > 0, got {duration_s}")
        if self._fault:
            return self._fault
        t_start = time.perf_counter()
        cfg, rm = self.config, self.robot_model
        dt = cfg.cloth.physics_dt_s if self.tier == "cloth" else cfg.fast_dt_s
        n = max(1, round(duration_s / dt))
        dt = duration_s / n if self.tier == "fast" else dt
        T0 = rm.T_tcp.copy()
        q0 = rm.q.copy()
        T1, q1 = rm.plan(T0, q0, n * dt)
        if self.tier == "cloth":
            self._cloth_substeps(T0, T1, n, dt)
        else:  # nothing is integrated in the fast tier: only the end state of the period matters
            self._t += n * dt
            self._advance_arm()
        rm.move(T0, q0, T1, q1, n * dt)
        self._update_after_motion(n * dt)
        self.timings_s["physics"] += time.perf_counter() - t_start
        return self._fault

    def _cloth_substeps(self, T0: np.ndarray, T1: np.ndarray, n: int, dt: float) -> None:
        """The cloth tier's ``n`` physics steps, the TCP interpolated from T0 to T1 and the arm moved at each."""
        w01 = rotation_log(T1[:3, :3] @ T0[:3, :3].T)
        for i in range(1, n + 1):
            a = i / n
            Ti = pose(rotation_exp(a * w01) @ T0[:3, :3], T0[:3, 3] + a * (T1[:3, 3] - T0[:3, 3]))
            self._t += dt
            self._advance_arm()
            self._scene.place_arm_bodies(self.participant_model.arm, dt)
            # the hem's carrier is the held opening: the TCP displaced by the compliant opening's give, settled
            # against the arm at this substep (the soft anchor: the cloth's hem is anchored to it node by node,
            # and it hangs from the gripper through the same fabric slack and spring as the fast tier's hoop;
            # settled once per advance it lagged a moving arm, which then left the hem behind)
            self._tool.settle(Ti, True, self._tracker.state, self.participant_model.arm)
            self.garment_model.before_substep(self._tool.frame(Ti))
            self._p.stepSimulation(physicsClientId=self._cid)

    def _advance_arm(self) -> None:
        sc = self.scenario
        onset = None if sc is None else sc.motion_onset_s
        pm = self.participant_model
        if onset is not None and pm.motion_start_s is None and self._t >= onset - 1e-9:
            self.participant.start_motion()
        pm.advance(self._t)

    # ---- after the world moved
    def _update_after_motion(self, elapsed: float) -> None:
        """Ground truth, contact forces, protective stops and the fault guard after the world moved."""
        pm, rm, rc = self.participant_model, self.robot_model, self.config.robot
        arm, kin, T = pm.arm, pm.kin, rm.T_tcp
        gm = self.garment_model

        def sdf(pts: np.ndarray) -> np.ndarray:
            return kin.participant_sdf(pts, arm)

        # the tool (hoop + gripper) lies within this sphere; farther from the participant, there is no contact
        reach = self.spec.opening_radius_m + rc.gripper_length_m + rc.gripper_radius_m + 0.01
        near = float(sdf(T[:3, 3][None])[0]) <= reach + float(np.linalg.norm(self._tool.delta))
        self._tool.settle(T, near, self._tracker.state, arm)
        T_open = self.T_base_opening
        gm.after_advance(T_open, kin, arm, self._tracker.state.crossing_s_m)
        if elapsed > 0:
            fault = gm.check_fault(kin, arm, elapsed)
            if fault:
                self._fault = fault
                rm.stop_for("simulator fault")
        state = self._track_dressing(gm.hem_ring(T_open), T_open, arm)
        # the fast sleeve lies along the arm from the crossing just found
        gm.after_advance(T_open, kin, arm, state.crossing_s_m)
        force, hoop_pen, grip_pen = self._tool_contact(sdf, T, T_open, near)
        rm.feel(force)
        if self._invalid is None:
            if grip_pen > rc.invalid_gripper_penetration_m:
                self._invalid = "gripper_body"
            elif hoop_pen > rc.invalid_hoop_penetration_m:
                self._invalid = "garment_body"
        self._hoop_penetration_m = hoop_pen
        sc = self.scenario
        if sc is not None and sc.start_motion_on_insertion and state.inserted and pm.motion_start_s is None:
            self.participant.start_motion()

    def _track_dressing(self, ring: np.ndarray, T_open: np.ndarray, arm: ArmPose) -> DressingState:
        """The dressing tracker's update, and whether the sleeve is off the arm: it has been past the hand and is
        off now (the hand came back out through it, or it slid off); an opening that never got past the hand may
        come off and go back on as insertion goes on."""
        before = self._tracker.state
        state = self._tracker.update(self._t, arm.centreline(), ring, T_open[:3, 2])
        if state.crossing_s_m is not None:
            self._deepest_s_m = max(self._deepest_s_m, state.crossing_s_m)
        past_hand = self._deepest_s_m > self.body.hand_length_m
        if before.inserted and past_hand and not state.inserted:
            self._off_arm = True
            if self._dislodged_s is None:
                self._dislodged_s = self._t
        elif state.inserted:
            self._off_arm = False  # the hand went back in through the opening
        return state

    def _tool_contact(
        self, sdf, T: np.ndarray, T_open: np.ndarray, near: bool
    ) -> tuple[np.ndarray, float, float]:
        """The force on the tool (the garment's pull, the fabric's hold, and the hoop's and the gripper's contact
        with the participant when near), and how deep the hoop and the gripper are in the participant."""
        rc, tool = self.config.robot, self._tool
        force = self.garment_model.pull_force_n(self.robot_model.tcp_velocity) + tool.hold_force
        hoop_pen = grip_pen = 0.0
        if near:
            hoop_c = tool.hoop_contact(sdf, T_open)
            if not tool.arm_holds_opening:  # the rigid hoop pushes on the tool directly
                force = force + hoop_c.force_n
            gpts = tool.gripper_points(T)  # 3 sample rows share what one row of 6 at weight 0.5 carried
            grip_c = penalty_contact(
                sdf, gpts, 0.8 * rc.gripper_radius_m, rc.contact_stiffness_n_per_m, 3.0 / gpts.shape[0]
            )
            force = force + grip_c.force_n
            hoop_pen, grip_pen = hoop_c.max_penetration_m, grip_c.max_penetration_m
        return force, hoop_pen, grip_pen

    # ---- the held opening
    @property
    def T_base_opening(self) -> np.ndarray:
        """The held opening's frame: the TCP's, displaced by the compliant opening's give (4, 4)."""
        return self._tool.frame(self.robot_model.T_tcp)

    @property
    def opening_displacement_m(self) -> np.ndarray:
        return self._tool.delta.copy()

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
    def ground_truth_state(self) -> GroundTruthState:
        """What really happened so far (:class:`hardware.contracts.GroundTruthState`; ``ground_truth.get()``)."""
        s = self._tracker.state
        return GroundTruthState(
            timestamp_s=self._t,
            tier=self.tier,
            dressing_ratio=s.dressing_ratio,
            inserted=s.inserted,
            insertion_time_s=s.insertion_time_s,
            invalid_contact=self._invalid is not None,
            invalid_contact_kind=self._invalid,
            landmarks=self.participant_model.landmarks(self._t),
            opening_center_base=self.garment_model.hem_ring(self.T_base_opening).mean(axis=0),
            simulator_fault=self._fault,
        )

    # ---- privileged accessors (tests, the scripted expert, the snapshot tool)
    @property
    def kinematics(self) -> ArmKinematics:
        return self.participant_model.kin

    @property
    def arm_pose(self) -> ArmPose:
        return self.participant_model.arm

    @property
    def garment_spec(self) -> GarmentSpec:
        return self.spec

    @property
    def T_flange_tcp(self) -> np.ndarray:
        return self.robot_model.T_flange_tcp.copy()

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
