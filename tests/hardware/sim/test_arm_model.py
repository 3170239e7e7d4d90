"""The participant's arm kinematics: rigid segments, a planar two-joint arm, signed distances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hardware.sim.anthropometry import body_model
from hardware.sim.arm_model import ArmKinematics


@pytest.fixture
def kin() -> ArmKinematics:
    return ArmKinematics(body_model("male_slim"))


def test_segments_keep_their_lengths_and_stay_in_one_plane(kin: ArmKinematics) -> None:
    rng = np.random.default_rng(0)
    b = kin.body
    for _ in range(20):
        a = kin.pose(rng.uniform(-0.4, 0.8, size=2))
        assert np.linalg.norm(a.elbow - a.shoulder) == pytest.approx(b.upper_arm_length_m)
        assert np.linalg.norm(a.wrist - a.elbow) == pytest.approx(b.forearm_length_m)
        assert np.linalg.norm(a.hand_tip - a.wrist) == pytest.approx(b.hand_length_m)
        # both joints share one axis: every landmark lies in the plane through the shoulder normal to it
        for p in (a.elbow, a.wrist, a.hand_tip):
            assert abs((p - a.shoulder) @ kin.axis) < 1e-9


def test_positive_angles_lift_the_arm_in_the_vertical_plane(kin: ArmKinematics) -> None:
    rest = kin.pose(np.zeros(2))
    raised = kin.pose(np.array([0.3, 0.0]))
    flexed = kin.pose(np.array([0.0, 0.5]))
    assert raised.elbow[2] > rest.elbow[2]
    assert flexed.hand_tip[2] > rest.hand_tip[2]
    np.testing.assert_allclose(flexed.elbow, rest.elbow)  # the elbow joint does not move the elbow


def test_horizontal_plane_moves_the_hand_sideways_not_up() -> None:
    kin = ArmKinematics(body_model("female_slim"), plane_roll_rad=math.pi / 2)
    rest, moved = kin.pose(np.zeros(2)), kin.pose(np.array([0.3, 0.2]))
    d = moved.hand_tip - rest.hand_tip
    # the plane contains the rest direction, which points 8 degrees down: nearly, not exactly, horizontal
    assert abs(d[2]) < 0.15 * np.linalg.norm(d[:2])
    assert np.linalg.norm(d) > 0.1


def test_sdf_is_zero_on_the_surface_negative_inside(kin: ArmKinematics) -> None:
    a = kin.pose(np.array([0.1, 0.3]))
    mid_fore = 0.5 * (a.elbow + a.wrist)
    normal = np.cross(a.fore_dir, kin.axis)
    normal /= np.linalg.norm(normal)
    on = mid_fore + kin.body.forearm_radius_m * normal
    pts = np.stack([mid_fore, on, mid_fore + 0.2 * normal])
    d = kin.arm_sdf(pts, a)
    assert d[0] == pytest.approx(-kin.body.forearm_radius_m)
    assert d[1] == pytest.approx(0.0, abs=1e-9)
    assert d[2] == pytest.approx(0.2 - kin.body.forearm_radius_m)
    # the torso is next to the shoulder, on the body's side
    assert kin.body_sdf(kin.torso_center[None])[0] < 0
    assert kin.arm_sdf(a.hand_tip[None], a)[0] == pytest.approx(0.0, abs=1e-9)
