"""Every motion pattern stays within its joint range and speed, starts at the posture, and actually moves."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest

from hardware.sim.motions import (
    ALL_PATTERNS,
    CANONICAL,
    SIM_PATTERNS,
    MotionSpec,
    MotionTrajectory,
)

ARM_LENGTH_M = 0.77
DT = 1e-3


def _sample(traj: MotionTrajectory, duration_s: float = 8.0) -> np.ndarray:
    return np.array([traj.q(t) for t in np.arange(0.0, duration_s, DT)])


def _check_range_and_speed(traj: MotionTrajectory, q: np.ndarray, speed_rad_s: float) -> None:
    assert np.all(q >= traj.lo - 1e-9) and np.all(q <= traj.hi + 1e-9)
    joint_speed = np.linalg.norm(np.diff(q, axis=0), axis=1) / DT
    assert joint_speed.max() <= speed_rad_s * 1.02 + 1e-6


@pytest.mark.parametrize("pattern", [*SIM_PATTERNS, *CANONICAL])
@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_pattern_within_range_and_speed_and_moves(pattern: str, speed: float) -> None:
    rng = np.random.default_rng(zlib.crc32(f"{pattern}-{speed}".encode()))
    # postures inside the ranges (a displacement toward a straight elbow has little room: tested apart)
    for q0 in [np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.2, 0.6)]) for _ in range(3)]:
        traj = MotionTrajectory(MotionSpec(pattern=pattern, speed_rad_s=speed), q0, ARM_LENGTH_M)
        q = _sample(traj)
        np.testing.assert_allclose(q[0], np.clip(q0, traj.lo, traj.hi), atol=1e-9)  # no jump at the start
        _check_range_and_speed(traj, q, speed)
        assert np.ptp(q, axis=0).max() > 0.1  # it really moves (> 5.7 degrees)
        joint_speed = np.linalg.norm(np.diff(q, axis=0), axis=1) / DT
        assert joint_speed.max() == pytest.approx(speed, rel=0.05)  # the paper's speed: the peak joint speed


@pytest.mark.parametrize("pattern", [*SIM_PATTERNS, "up_and_down", "waving"])
def test_motion_waits_ramps_in_and_turns_smoothly(pattern: str) -> None:
    v, delay, ramp = 2.0, 0.5, 0.4
    q0 = np.array([0.05, 0.4])
    traj = MotionTrajectory(
        MotionSpec(pattern=pattern, speed_rad_s=v, delay_s=delay, ramp_s=ramp), q0, ARM_LENGTH_M
    )
    q = _sample(traj, 6.0)
    assert np.ptp(q[: int(delay / DT)], axis=0).max() == 0.0  # still through the delay
    speed = np.linalg.norm(np.diff(q, axis=0), axis=1) / DT
    i0 = int(delay / DT)
    assert speed[i0 + int(0.05 / DT)] < 0.2 * v  # 50 ms into the ramp: still slow
    # bounded acceleration everywhere: no instant reversal (a bounce at the range edge reverses within 1 ms,
    # 2 v / 1 ms = 4000 rad/s^2); the displacement's turn is a cosine, 2 v^2 / A at most
    acc = np.linalg.norm(np.diff(np.diff(q, axis=0), axis=0), axis=1) / DT**2
    amp = traj.amplitude_rad or 0.25
    assert acc.max() < 1.2 * (2 * v * v / min(amp, 0.25) + math.pi * v / (2 * ramp)) + 1.0


def test_displacement_directions_are_eight_distinct_hand_directions() -> None:
    q0 = np.array([0.0, math.radians(22.5)])  # the middle of both ranges
    l1, l2 = 0.45 * ARM_LENGTH_M, 0.55 * ARM_LENGTH_M

    def hand(q: np.ndarray) -> np.ndarray:
        return np.array(
            [
                l1 * math.cos(q[0]) + l2 * math.cos(q[0] + q[1]),
                l1 * math.sin(q[0]) + l2 * math.sin(q[0] + q[1]),
            ]
        )

    h0 = hand(q0)
    out = h0 / np.linalg.norm(h0)
    lift = np.array([-out[1], out[0]])
    moves, paths = [], []
    for deg in range(0, 360, 45):
        traj = MotionTrajectory(
            MotionSpec(pattern=f"displace_{deg:03d}", speed_rad_s=1.0, ramp_s=0.0), q0, ARM_LENGTH_M
        )
        d = hand(traj.q(0.02)) - h0
        want = math.cos(math.radians(deg)) * lift + math.sin(math.radians(deg)) * out
        assert float(d @ want) / np.linalg.norm(d) > math.cos(math.radians(5.0)), (
            deg
        )  # the hand goes that way
        half = math.pi / traj._w  # the farthest point of the out-and-back
        moves.append(np.linalg.norm(hand(traj.q(half)) - h0))
        paths.append(hand(traj.q(half)) - h0)
    # every direction moves the hand (no cancelling direction: in joint space (-1, 1) left it almost still) and
    # D, D + 180 go opposite ways; moving the hand along the arm needs the elbow alone, so it travels less
    assert min(moves) > 0.01 and min(moves) > 0.04 * max(moves), moves
    for i in range(4):
        assert float(paths[i] @ paths[i + 4]) < 0.0


def test_displacement_reports_its_amplitude_near_a_range_edge() -> None:
    # a straight elbow cannot move the hand outward: the amplitude says how little room there is
    traj = MotionTrajectory(
        MotionSpec(pattern="displace_090", speed_rad_s=1.0), np.array([0.0, 0.0]), ARM_LENGTH_M
    )
    assert traj.amplitude_rad is not None and traj.amplitude_rad < 0.35


def test_peak_speeds_at_the_hand_scale_with_the_joint_speed() -> None:
    from hardware.sim.motions import peak_speeds

    q0 = np.array([0.0, 0.4])
    one = peak_speeds(MotionTrajectory(MotionSpec(pattern="displace_000", speed_rad_s=1.0), q0, ARM_LENGTH_M))
    two = peak_speeds(MotionTrajectory(MotionSpec(pattern="displace_000", speed_rad_s=2.0), q0, ARM_LENGTH_M))
    assert one["joint_rad_s"] == pytest.approx(1.0, rel=0.03)
    assert two["hand_mps"] == pytest.approx(2 * one["hand_mps"], rel=0.05)
    assert 0.2 < one["hand_mps"] <= ARM_LENGTH_M * 1.05  # about arm length x joint speed at most


@pytest.mark.parametrize("pattern", ALL_PATTERNS)
def test_zero_speed_or_static_holds_the_posture(pattern: str) -> None:
    q0 = np.array([0.1, 0.3])
    kw = {"amplitude_cm": 40.0, "frequency_hz": 0.4} if pattern.startswith("swing") else {}
    spec = MotionSpec(pattern=pattern, speed_rad_s=0.0, **kw)
    q = _sample(MotionTrajectory(spec, q0, ARM_LENGTH_M), 2.0)
    if pattern.startswith("swing"):  # a swing is set by amplitude and frequency, not by speed
        assert np.ptp(q[:, 0]) > 0.1
    else:
        assert np.ptp(q, axis=0).max() == 0.0


def test_rotations_turn_opposite_ways() -> None:
    q0 = np.array([0.1, 0.4])
    signs = []
    for pattern in ("rotate_cw", "rotate_ccw"):
        traj = MotionTrajectory(MotionSpec(pattern=pattern, speed_rad_s=1.0), q0, ARM_LENGTH_M)
        a, b = traj.q(0.1) - traj._c, traj.q(0.2) - traj._c
        signs.append(np.sign(a[0] * b[1] - a[1] * b[0]))  # z of the cross product: + anticlockwise
    assert signs == [-1.0, 1.0]


@pytest.mark.parametrize(
    ("motion", "amp", "freq"), [("swing_horizontal", 20.0, 1.0), ("swing_vertical", 100.0, 0.2)]
)
def test_capability_swing_amplitude_and_frequency(motion: str, amp: float, freq: float) -> None:
    q0 = np.array([0.0, 0.0])  # straight arm: the hand is arm_length from the shoulder
    spec = MotionSpec(pattern=motion, amplitude_cm=amp, frequency_hz=freq, ramp_s=0.0)  # exact periods
    traj = MotionTrajectory(spec, q0, ARM_LENGTH_M)
    q = _sample(traj, 2.0 / freq)
    # peak-to-peak arc of the hand tip, in cm
    assert np.ptp(q[:, 0]) * ARM_LENGTH_M * 100 == pytest.approx(amp, rel=0.02)
    assert traj.q(1.0 / freq)[0] == pytest.approx(q0[0], abs=1e-9)  # one full period later: back at the start
    _check_range_and_speed(traj, q, traj.peak_speed_rad_s)


def test_spec_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="pattern"):
        MotionSpec(pattern="moonwalk")
    with pytest.raises(ValueError, match="amplitude_cm"):
        MotionSpec(pattern="swing_vertical", frequency_hz=0.4)
    with pytest.raises(ValueError, match="speed_rad_s"):
        MotionSpec(pattern="rotate_cw", speed_rad_s=-1.0)


def test_patterns_body_models_and_garments_use_the_study_vocabulary() -> None:
    from hardware.sim.anthropometry import BODY_MODELS
    from hardware.sim.garments import GARMENTS
    from protocols import vocabulary

    assert set(ALL_PATTERNS) == {"static", *vocabulary.MOTIONS}
    assert set(BODY_MODELS) == set(vocabulary.BODY_MODELS)
    assert set(GARMENTS) == set(vocabulary.GARMENTS)
