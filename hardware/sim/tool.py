"""The robot's tool as the world's contacts see it: the gripper's jaw and the garment opening it holds. The
opening is compliant (both tiers): it hangs from the gripper through fabric slack and a spring
(:class:`hardware.sim.setup.RobotConfig`), sits exactly at the TCP while nothing touches it, and is held by the
participant's arm once the arm is through it; the spring's pull is the tool force. Geometry only: nothing here
touches pybullet.
"""

from __future__ import annotations

import math

import numpy as np

from hardware.sim.anthropometry import BodyModel
from hardware.sim.arm_model import ArmPose
from hardware.sim.garment_models import hoop_points
from hardware.sim.garments import GarmentSpec
from hardware.sim.geometry import point_at_arclength, polyline_ring_crossings
from hardware.sim.ground_truth import DressingState, penalty_contact
from hardware.sim.setup import RobotConfig


class HeldOpening:
    """The gripper and the opening it holds for one trial: where the opening is (``delta``, its displacement
    from the TCP), whether the arm holds it, the fabric's pull on the gripper, and the contact geometry."""

    def __init__(self, spec: GarmentSpec, robot: RobotConfig, body: BodyModel) -> None:
        self.spec, self.robot, self.body = spec, robot, body
        self.delta = np.zeros(3)  # the compliant opening's displacement from the TCP, base frame
        self.arm_holds_opening = False
        self.hold_force = np.zeros(3)  # the fabric's pull on the gripper

    def frame(self, T: np.ndarray) -> np.ndarray:
        """The held opening's frame for TCP pose ``T``: the TCP's, displaced by the opening's give (4, 4)."""
        out = T.copy()
        out[:3, 3] = T[:3, 3] + self.delta
        return out

    def gripper_points(self, T: np.ndarray) -> np.ndarray:
        """(18, 3) centres of the spheres (radius: the jaw's half-thickness) that cover the drawn jaw, a box from
        the hoop's top (R) to R + gripper length along the TCP's x, 2 gripper radii wide: nothing reaches into the
        opening below R."""
        rc = self.robot
        r = 0.8 * rc.gripper_radius_m
        R = self.spec.opening_radius_m
        xs = np.linspace(R + r, R + rc.gripper_length_m - r, 6)
        ys = np.array([-(rc.gripper_radius_m - r), 0.0, rc.gripper_radius_m - r])
        local = (xs[:, None, None] * T[:3, 0] + ys[None, :, None] * T[:3, 1]).reshape(-1, 3)
        return T[:3, 3] + local

    def hoop_contact(self, sdf, T_open: np.ndarray):
        rc = self.robot
        hoop = hoop_points(self.spec, T_open)
        weight = 2 * math.pi * self.spec.opening_radius_m / hoop.shape[0] / 0.04  # share of a 4 cm patch
        return penalty_contact(sdf, hoop, self.spec.hoop_tube_radius_m, rc.contact_stiffness_n_per_m, weight)

    def hold_force_on_opening(self, delta: np.ndarray) -> tuple[np.ndarray, float]:
        """The fabric's pull on the opening at displacement ``delta`` (3,), and its stiffness there."""
        rc = self.robot
        x = float(np.linalg.norm(delta))
        if x < 1e-12:
            return np.zeros(3), rc.opening_slack_stiffness_n_per_m
        s, ks, k = rc.opening_slack_m, rc.opening_slack_stiffness_n_per_m, rc.opening_stiffness_n_per_m
        mag = ks * min(x, s) + k * max(0.0, x - s)
        return -mag * delta / x, (ks if x <= s else k)

    def settle(self, T: np.ndarray, near: bool, dressing: DressingState, arm: ArmPose) -> None:
        """Quasi-static, with the arm through the opening: the arm is rigid, so the opening moves just enough to
        keep the limb inside it (the least displacement, so the least pull). Before insertion the rim meets the
        hand as the rigid hoop did (the cloth tier's anchored hem does too, and a misaligned approach must snag
        there in both tiers). The cloth's own dynamics are not modelled."""
        delta = self._held_by_the_arm(T, dressing, arm) if (self.robot.compliant_opening and near) else None
        self.arm_holds_opening = delta is not None
        self.delta = np.zeros(3) if delta is None else delta
        self.hold_force = -self.hold_force_on_opening(self.delta)[0]  # on the gripper: toward the opening

    def _held_by_the_arm(self, T: np.ndarray, st: DressingState, arm: ArmPose) -> np.ndarray | None:
        """The least displacement (3,) that keeps the limb inside the opening, the arm being through it; None
        when it is not (before insertion, or the centreline misses the opening's plane)."""
        if not st.inserted or st.crossing_s_m is None:
            return None
        n = T[:3, 2]
        line = arm.centreline()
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
