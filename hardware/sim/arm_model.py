"""The participant's kinematics: a planar two-joint capsule arm (shoulder, elbow) on a box torso. Numpy only.

The two revolute joints share one axis ``k``; at ``plane_roll_rad = 0`` the arm moves in the vertical plane
through its rest direction (positive shoulder angle raises it, positive elbow flexion lifts the forearm), at
``pi/2`` in the horizontal plane. The participant sits to the robot's left (+y), facing +x, the dressing (right)
arm held out toward the robot (-y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hardware.sim.anthropometry import BodyModel
from hardware.sim.geometry import box_sdf, normalize, rotation_about

# The protocol's joint ranges: 45 degrees each.
SHOULDER_RANGE_RAD = (math.radians(-22.5), math.radians(22.5))
ELBOW_RANGE_RAD = (0.0, math.radians(45.0))


@dataclass(frozen=True, kw_only=True)
class ArmMount:
    """Where the participant sits, base frame."""

    shoulder_base: tuple[float, float, float] = (0.50, 0.72, 0.15)
    rest_direction_base: tuple[float, float, float] = (0.24, -0.96, -0.144)  # shoulder -> hand at q = 0
    up_base: tuple[float, float, float] = (0.0, 0.0, 1.0)
    midline_base: tuple[float, float, float] = (0.0, 1.0, 0.0)  # from the dressing shoulder toward the body
    forward_base: tuple[float, float, float] = (1.0, 0.0, 0.0)  # where the participant faces

    def __post_init__(self) -> None:
        for name in ("shoulder_base", "rest_direction_base", "up_base", "midline_base", "forward_base"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
        if np.linalg.norm(np.cross(self.rest_direction_base, self.up_base)) < 1e-3:
            raise ValueError("rest_direction_base: must not be vertical")


@dataclass(frozen=True, kw_only=True)
class ArmPose:
    """The arm at one joint configuration: landmarks (base frame) and collision primitives."""

    q_rad: np.ndarray  # (2,) shoulder, elbow
    shoulder: np.ndarray
    elbow: np.ndarray
    wrist: np.ndarray
    hand_tip: np.ndarray
    upper_dir: np.ndarray  # unit, shoulder -> elbow
    fore_dir: np.ndarray  # unit, elbow -> wrist -> hand tip
    capsules: tuple[tuple[np.ndarray, np.ndarray, float, str], ...] = field(repr=False)

    def centreline(self) -> np.ndarray:
        """(4, 3) hand tip, wrist, elbow, shoulder (the dressing direction)."""
        return np.stack([self.hand_tip, self.wrist, self.elbow, self.shoulder])


class ArmKinematics:
    """Forward kinematics of one participant (body model + mount + posture plane). Cheap: called per substep."""

    def __init__(self, body: BodyModel, mount: ArmMount | None = None, plane_roll_rad: float = 0.0) -> None:
        self.body = body
        self.mount = mount or ArmMount()
        self.plane_roll_rad = float(plane_roll_rad)
        self.shoulder = np.asarray(self.mount.shoulder_base, dtype=float)
        self.u0 = normalize(np.asarray(self.mount.rest_direction_base, dtype=float))
        up = normalize(np.asarray(self.mount.up_base, dtype=float))
        k0 = normalize(np.cross(self.u0, up))  # positive rotation about k0 lifts the arm
        self.axis = rotation_about(self.u0, self.plane_roll_rad) @ k0
        midline = normalize(np.asarray(self.mount.midline_base, dtype=float))
        forward = normalize(np.asarray(self.mount.forward_base, dtype=float))
        b = body
        self.torso_R = np.column_stack([forward, midline, np.cross(forward, midline)])
        self.torso_half = np.array([b.torso_half_depth_m, b.torso_half_width_m, 0.5 * b.torso_height_m])
        self.torso_center = (
            self.shoulder
            + midline * (0.8 * b.shoulder_radius_m + b.torso_half_width_m)
            + up * (0.03 - 0.5 * b.torso_height_m)
        )
        self.head_center = (
            self.shoulder + midline * (0.8 * b.shoulder_radius_m + b.torso_half_width_m) + up * 0.22
        )
        self.head_radius = 0.095 * b.height_m / 1.75
        self.arm_length_m = b.arm_length_m

    def pose(self, q_rad: np.ndarray) -> ArmPose:
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (2,):
            raise ValueError(f"q_rad: expected (2,), got {q.shape}")
        b = self.body
        d1 = rotation_about(self.axis, q[0]) @ self.u0
        d2 = rotation_about(self.axis, q[0] + q[1]) @ self.u0
        s = self.shoulder
        e = s + b.upper_arm_length_m * d1
        w = e + b.forearm_length_m * d2
        h = w + b.hand_length_m * d2
        hand_end = h - b.hand_radius_m * d2  # the hand capsule's surface ends at the tip
        capsules = (
            (s, e, b.upper_arm_radius_m, "upper_arm"),
            (e, w, b.forearm_radius_m, "forearm"),
            (w, hand_end, b.hand_radius_m, "hand"),
            (s, s, b.shoulder_radius_m, "shoulder"),
            (e, e, b.elbow_radius_m, "elbow"),
            (w, w, b.wrist_radius_m, "wrist"),
        )
        return ArmPose(
            q_rad=q.copy(), shoulder=s.copy(), elbow=e, wrist=w, hand_tip=h, upper_dir=d1, fore_dir=d2,
            capsules=capsules,
        )  # fmt: skip

    def arm_sdf(self, points: np.ndarray, arm: ArmPose) -> np.ndarray:
        """Signed distance (N,) from points to the arm's surface (capsules and joint spheres), all at once."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        A = np.array([c[0] for c in arm.capsules])  # (C, 3)
        AB = np.array([c[1] for c in arm.capsules]) - A
        r = np.array([c[2] for c in arm.capsules])
        denom = np.maximum((AB * AB).sum(axis=1), 1e-18)  # spheres: a == b, t is then 0
        rel = pts[:, None, :] - A[None]  # (N, C, 3)
        t = np.clip((rel * AB[None]).sum(axis=2) / denom, 0.0, 1.0)
        d = np.linalg.norm(rel - t[..., None] * AB[None], axis=2) - r
        return d.min(axis=1)

    def body_sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (N,) to the torso box and the head sphere."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        d = box_sdf(pts, self.torso_center, self.torso_R, self.torso_half)
        return np.minimum(d, np.linalg.norm(pts - self.head_center, axis=1) - self.head_radius)

    def participant_sdf(self, points: np.ndarray, arm: ArmPose) -> np.ndarray:
        return np.minimum(self.arm_sdf(points, arm), self.body_sdf(points))
