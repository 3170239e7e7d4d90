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
    for q0 in [np.array([rng.uniform(-0.38, 0.38), rng.uniform(0.0, 0.78)]) for _ in range(3)]:
        traj = MotionTrajectory(MotionSpec(pattern=pattern, speed_rad_s=speed), q0, ARM_LENGTH_M)
        q = _sample(traj)
        np.testing.assert_allclose(q[0], np.clip(q0, traj.lo, traj.hi), atol=1e-9)  # no jump at the start
        _check_range_and_speed(traj, q, speed)
        assert np.ptp(q, axis=0).max() > 0.1  # it really moves (> 5.7 degrees)
        # the benchmark's patterns run at the given joint speed most of the time (canonical ones peak at it)
        joint_speed = np.linalg.norm(np.diff(q, axis=0), axis=1) / DT
        if pattern in SIM_PATTERNS:
            assert np.median(joint_speed) == pytest.approx(speed, rel=0.05)
        else:
            assert joint_speed.max() == pytest.approx(speed, rel=0.05)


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


def test_displacement_directions_are_eight_distinct_joint_directions() -> None:
    q0 = np.array([0.0, math.radians(22.5)])  # the middle of both ranges
    dirs = []
    for deg in range(0, 360, 45):
        traj = MotionTrajectory(MotionSpec(pattern=f"displace_{deg:03d}", speed_rad_s=1.0), q0, ARM_LENGTH_M)
        d = traj.q(0.05) - q0
        dirs.append(d / np.linalg.norm(d))
        np.testing.assert_allclose(
            dirs[-1], [math.cos(math.radians(deg)), math.sin(math.radians(deg))], atol=1e-6
        )
    assert len({tuple(np.round(d, 3)) for d in dirs}) == 8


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
    traj = MotionTrajectory(MotionSpec(pattern=motion, amplitude_cm=amp, frequency_hz=freq), q0, ARM_LENGTH_M)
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
