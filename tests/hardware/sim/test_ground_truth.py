"""Dressing progress counts only a real insertion through the opening; the penalty contact pushes back."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.sim.geometry import capsule_sdf, circle_points
from hardware.sim.ground_truth import SHOULDER_LINE_M, DressingTracker, penalty_contact

# a straight arm along +y: hand tip at y = 0, shoulder at y = 0.75
LINE = np.array([[0.0, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.45, 0.0], [0.0, 0.75, 0.0]])
AXIS = np.array([0.0, 1.0, 0.0])


def _ring(y: float, x: float = 0.0, radius: float = 0.1) -> np.ndarray:
    return circle_points(np.array([x, y, 0.0]), AXIS, radius)


def test_ring_slid_from_the_hand_to_the_shoulder_dresses_in_proportion_up_to_the_shoulder_line() -> None:
    tr = DressingTracker(0.75)  # the shoulder line 5 cm short of the joint: 0.70 m of arm to dress
    line = 0.75 - SHOULDER_LINE_M
    ratios = []
    for k, y in enumerate(np.linspace(-0.2, 0.73, 60)):
        s = tr.update(k * 0.1, LINE, _ring(y), AXIS)
        ratios.append(s.dressing_ratio)
        if y > 0.01:
            assert s.inserted
            assert s.dressing_ratio == pytest.approx(min(1.0, y / line), abs=1e-9)
        elif y < 0:
            assert not s.inserted and s.dressing_ratio == 0.0
    assert np.all(np.diff(ratios) >= -1e-12)
    assert ratios[-1] == 1.0  # past the line: fully on, and no further
    assert tr.insertion_time_s is not None and tr.insertion_time_s > 0


@pytest.mark.parametrize("shoulder_line_m", [0.0, 0.1])
def test_the_ratio_is_the_covered_length_over_hand_tip_to_the_shoulder_line(shoulder_line_m: float) -> None:
    tr = DressingTracker(0.75, shoulder_line_m)
    tr.update(0.0, LINE, _ring(-0.1), AXIS)
    s = tr.update(0.1, LINE, _ring(0.5), AXIS)
    assert s.dressing_ratio == pytest.approx(0.5 / (0.75 - shoulder_line_m), abs=1e-9)


@pytest.mark.parametrize("bad", [-0.01, 0.375, float("nan")])
def test_a_shoulder_line_off_the_arm_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="shoulder_line_m"):
        DressingTracker(0.75, bad)


def test_ring_missing_the_hand_never_counts() -> None:
    tr = DressingTracker(0.75)
    for k, y in enumerate(np.linspace(-0.2, 0.7, 40)):
        s = tr.update(k * 0.1, LINE, _ring(y, x=0.25), AXIS)  # passes beside the arm
        assert not s.inserted and s.dressing_ratio == 0.0
    assert tr.insertion_time_s is None


def test_ring_pushed_sideways_through_the_forearm_does_not_count() -> None:
    tr = DressingTracker(0.75)
    # the ring is already past the hand (behind its plane) and comes in from the side onto the forearm
    for k, x in enumerate(np.linspace(0.4, 0.0, 20)):
        s = tr.update(k * 0.1, LINE, _ring(0.3, x=x), AXIS)
    assert s.dressing_ratio == 0.0 and not s.inserted and tr.insertion_time_s is None


def test_pulling_the_garment_back_off_the_hand_ends_insertion() -> None:
    tr = DressingTracker(0.75)
    for k, y in enumerate([-0.1, 0.1, 0.3, 0.1, -0.05]):
        s = tr.update(k * 0.1, LINE, _ring(y), AXIS)
    assert not s.inserted and s.dressing_ratio == 0.0
    assert tr.insertion_time_s == pytest.approx(0.1)  # insertion success is kept


def test_penalty_contact_grows_with_depth_and_pushes_out() -> None:
    a, b, r = np.zeros(3), np.array([0.0, 1.0, 0.0]), 0.05

    def sdf(p):
        return capsule_sdf(p, a, b, r)

    clear = penalty_contact(sdf, np.array([[0.2, 0.5, 0.0]]), 0.01, 1000.0, 1.0)
    assert clear.max_penetration_m == 0.0 and not clear.force_n.any()
    shallow = penalty_contact(sdf, np.array([[0.055, 0.5, 0.0]]), 0.01, 1000.0, 1.0)
    deep = penalty_contact(sdf, np.array([[0.045, 0.5, 0.0]]), 0.01, 1000.0, 1.0)
    assert deep.max_penetration_m == pytest.approx(0.015)
    assert np.linalg.norm(deep.force_n) > np.linalg.norm(shallow.force_n) > 0
    assert deep.force_n[0] > 0 and abs(deep.force_n[1]) < 1e-6  # out of the limb, along its normal
