"""What the camera sees and the cloth collides with, in one pybullet client: the participant's arm (one kinematic
body per segment), torso and head, the robot's links and gripper (drawn only), their label lookup, and putting
them where the world's models say before each render. The garment's own bodies are the garment model's.
"""

from __future__ import annotations

import numpy as np

from hardware.contracts import LABEL_ARM, LABEL_BODY, LABEL_GARMENT, LABEL_NONE, LABEL_ROBOT
from hardware.sim import ur10e
from hardware.sim.anthropometry import BodyModel
from hardware.sim.arm_model import ArmKinematics, ArmPose
from hardware.sim.camera import SimDepthCamera
from hardware.sim.garments import GarmentSpec, mesh_file
from hardware.sim.geometry import box_mesh, capsule_mesh, frame_from_z, quat_xyzw_from_matrix, rotation_log
from hardware.sim.setup import RobotConfig

SKIN_RGBA = (0.87, 0.68, 0.56, 1.0)
BODY_RGBA = (0.55, 0.55, 0.58, 1.0)
ROBOT_RGBA = (0.70, 0.72, 0.75, 1.0)
GRIPPER_RGBA = (0.15, 0.15, 0.15, 1.0)
ARM_MESH_AROUND = 16  # tessellation: a surface error of r (1 - cos(pi / 16)) ~ 1 mm at r = 5 cm


class Scene:
    """One trial's bodies in client ``cid`` of pybullet ``p``: built at the participant's pose ``arm`` and the
    robot's joints ``q_robot``; in the cloth tier the arm, torso and gripper collide, in the fast tier they are
    only drawn."""

    def __init__(
        self,
        p,
        cid: int,
        *,
        tier: str,
        body: BodyModel,
        kin: ArmKinematics,
        spec: GarmentSpec,
        robot: RobotConfig,
        q_robot: np.ndarray,
        arm: ArmPose,
    ) -> None:
        self._p, self._cid, self.tier = p, cid, tier
        self.body, self.kin, self.spec, self.robot = body, kin, spec, robot
        self._build_arm()
        self._build_torso_and_head()
        self._build_robot(q_robot)
        self._arm_body_poses: list | None = None
        self.place_arm_bodies(arm)
        self._drawn_q_robot: np.ndarray | None = None
        self.label_lut = np.zeros(0, dtype=np.uint8)  # set by label() once the garment's bodies exist

    # ---- building
    def _mesh_visual(self, V, F, rgba, smooth: bool = True) -> int:
        # through an .obj file, not vertex lists: pybullet's createVisualShape(vertices=...) never releases the
        # Python lists it is given (~0.3 MB leaked per trial); files are written once and reused
        path = mesh_file(np.asarray(V, dtype=float), np.asarray(F, dtype=np.int64), normals=smooth)
        return self._p.createVisualShape(
            self._p.GEOM_MESH, fileName=str(path), rgbaColor=list(rgba), physicsClientId=self._cid
        )

    def _build_arm(self) -> None:
        """One kinematic body per segment (segment capsule + the joint sphere at its proximal end); static bodies
        moved each substep are several times cheaper for the deformable solver than a multibody."""
        p, cid, b = self._p, self._cid, self.body
        segs = [
            ("upper_arm", b.upper_arm_length_m, b.upper_arm_radius_m, b.shoulder_radius_m),
            ("forearm", b.forearm_length_m, b.forearm_radius_m, b.elbow_radius_m),
            ("hand", b.hand_length_m - b.hand_radius_m, b.hand_radius_m, b.wrist_radius_m),
        ]
        self._arm_bodies: list[int] = []
        for i, (_, length, radius, joint_r) in enumerate(segs):
            vis = self._mesh_visual(*self._arm_visual_mesh(i), SKIN_RGBA)
            col = -1
            if self.tier == "cloth":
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

    def _build_torso_and_head(self) -> None:
        """Static; the torso collides in the cloth tier, the head never."""
        p, cid, kin = self._p, self._cid, self.kin
        Vb, Fb = box_mesh(kin.torso_half)
        col = (
            p.createCollisionShape(p.GEOM_BOX, halfExtents=kin.torso_half.tolist(), physicsClientId=cid)
            if self.tier == "cloth"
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

    def _build_robot(self, q_robot: np.ndarray) -> None:
        """The robot's links (drawn only) and the gripper."""
        p, cid = self._p, self._cid
        self._robot_bodies: list[int] = []
        self._robot_seg_len: list[float] = []
        for a, c, r in ur10e.link_segments(q_robot):
            length = float(np.linalg.norm(c - a))
            V, F = capsule_mesh(r, length, n_around=12, n_cap=2)
            self._robot_bodies.append(
                p.createMultiBody(
                    0, -1, self._mesh_visual(V, F, ROBOT_RGBA), [0, 0, -3], [0, 0, 0, 1], physicsClientId=cid
                )
            )
            self._robot_seg_len.append(length)
        rc = self.robot
        Vg, Fg = box_mesh(np.array([rc.gripper_length_m / 2, rc.gripper_radius_m, 0.8 * rc.gripper_radius_m]))
        self._gripper = p.createMultiBody(
            0,
            -1,
            self._mesh_visual(Vg, Fg, GRIPPER_RGBA, smooth=False),
            [0, 0, -3],
            [0, 0, 0, 1],
            physicsClientId=cid,
        )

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

    def label(self, garment_ids: list[int]) -> None:
        """The body id -> ``LABEL_*`` lookup the camera's segmentation is read with (the garment's bodies too)."""
        ids = {LABEL_ARM: self._arm_bodies, LABEL_BODY: [self._torso, self._head],
               LABEL_ROBOT: [*self._robot_bodies, self._gripper], LABEL_GARMENT: garment_ids}  # fmt: skip
        n = 1 + max(max(v) for v in ids.values() if v)
        lut = np.full(n, LABEL_NONE, dtype=np.uint8)
        for label, bodies in ids.items():
            lut[bodies] = label
        self.label_lut = lut

    # ---- placing kinematic bodies
    def place_arm_bodies(self, arm: ArmPose, dt_s: float | None = None) -> None:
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
            R = frame_from_z(c - a, self.kin.axis)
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

    def sync(self, arm: ArmPose, q_robot: np.ndarray, T_tcp: np.ndarray, garment_model) -> None:
        """Everything drawn where the models have it now: the arm (moved each substep in the cloth tier
        already), the robot's links (when its joints moved), the gripper at the TCP, the garment."""
        p, cid = self._p, self._cid
        if self.tier == "fast":
            self.place_arm_bodies(arm)
        if self._drawn_q_robot is None or not np.array_equal(self._drawn_q_robot, q_robot):
            for bid, (a, c, _r) in zip(self._robot_bodies, ur10e.link_segments(q_robot), strict=True):
                R = frame_from_z(c - a, np.array([0.0, 0.0, 1.0]))
                p.resetBasePositionAndOrientation(
                    bid, (0.5 * (a + c)).tolist(), quat_xyzw_from_matrix(R), physicsClientId=cid
                )
            self._drawn_q_robot = q_robot.copy()
        T, rc = T_tcp, self.robot
        centre = T[:3, 3] + T[:3, 0] * (self.spec.opening_radius_m + rc.gripper_length_m / 2)
        R = np.column_stack([T[:3, 0], T[:3, 1], T[:3, 2]])
        p.resetBasePositionAndOrientation(
            self._gripper, centre.tolist(), quat_xyzw_from_matrix(R), physicsClientId=cid
        )
        garment_model.sync_visuals()
        if getattr(garment_model, "needs_step", False):
            # a zero-length step makes the renderer pick up the fast sleeve's nodes; nothing else is dynamic
            p.stepSimulation(physicsClientId=cid)
            garment_model.needs_step = False

    # ---- images and meshes
    def camera_image(self, camera: SimDepthCamera) -> tuple:
        """pybullet's ``getCameraImage`` tuple for ``camera`` (the scene synced first)."""
        cam = camera.config
        view, proj = camera.gl_matrices()
        flags = 0 if cam.with_labels else self._p.ER_NO_SEGMENTATION_MASK
        return self._p.getCameraImage(
            cam.width, cam.height, view, proj, renderer=self._p.ER_TINY_RENDERER, flags=flags, shadow=0,
            physicsClientId=self._cid,
        )  # fmt: skip

    def meshes(self, q_robot: np.ndarray) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(label, world vertices, triangles) of the scene's own bodies (the scene synced first)."""
        out = []
        for label, bodies in ((LABEL_ARM, self._arm_bodies), (LABEL_BODY, [self._torso, self._head]),
                              (LABEL_ROBOT, [*self._robot_bodies, self._gripper])):  # fmt: skip
            for bid in bodies:
                out.extend((label, V, F) for V, F in self._body_mesh(bid, q_robot))
        return out

    def _body_mesh(self, bid: int, q_robot: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        # meshes are regenerated from the same generators the bodies were built with
        rc = self.robot
        if bid in self._arm_bodies:
            V, F = self._arm_visual_mesh(self._arm_bodies.index(bid))
        elif bid == self._torso:
            V, F = box_mesh(self.kin.torso_half)
        elif bid == self._head:
            V, F = capsule_mesh(self.kin.head_radius, 0.0, n_around=12, n_cap=4)
        elif bid == self._gripper:
            V, F = box_mesh(
                np.array([rc.gripper_length_m / 2, rc.gripper_radius_m, 0.8 * rc.gripper_radius_m])
            )
        else:
            i = self._robot_bodies.index(bid)
            r = ur10e.link_segments(q_robot)[i][2]
            V, F = capsule_mesh(r, self._robot_seg_len[i], n_around=12, n_cap=2)
        pos, quat = self._p.getBasePositionAndOrientation(bid, physicsClientId=self._cid)
        R = np.array(self._p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        return [(V @ R.T + np.asarray(pos), F)]
