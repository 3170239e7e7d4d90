"""The UR10e model: published kinematics, IK round trips, Jacobian, momentum and speed limits."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.sim import ur10e


def test_zero_configuration_matches_the_dh_table() -> None:
    # with every joint at zero the UR's flange sits at (a2 + a3, -(d4 + d6), d1 - d5)
    T = ur10e.forward(np.zeros(6))
    np.testing.assert_allclose(
        T[:3, 3], [-0.6127 - 0.57155, -(0.17415 + 0.11655), 0.1807 - 0.11985], atol=1e-12
    )
    assert ur10e.LINK_MASS_KG.sum() == pytest.approx(29.104)


def test_ik_recovers_random_poses() -> None:
    rng = np.random.default_rng(3)
    for _ in range(15):
        q = rng.uniform(-2.5, 2.5, size=6)
        q[4] = np.sign(q[4]) * max(abs(q[4]), 0.4)  # stay off the wrist singularity
        T = ur10e.forward(q)
        q_found, ok = ur10e.inverse(T, q + rng.normal(scale=0.05, size=6), iterations=50)
        assert ok
        np.testing.assert_allclose(ur10e.forward(q_found), T, atol=1e-4)


def test_jacobian_matches_finite_differences() -> None:
    q = np.array([0.3, -1.2, 1.4, -1.5, -1.2, 0.4])
    J, T = ur10e.jacobian(q)
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        T2 = ur10e.forward(q + dq)
        np.testing.assert_allclose((T2[:3, 3] - T[:3, 3]) / h, J[:3, i], atol=1e-4)
        np.testing.assert_allclose(ur10e.pose_error(T2, T)[3:] / h, J[3:, i], atol=1e-4)


def test_momentum_of_a_base_rotation_is_sum_of_mass_times_radius_times_rate() -> None:
    q = np.array([0.0, -1.0, 1.2, -1.7, -1.57, 0.0])
    rate, dt = 0.5, 1e-4
    q2 = q.copy()
    q2[0] += rate * dt
    com = ur10e.com_positions(q)
    radii = np.linalg.norm(com[:, :2], axis=1)
    expected = float(ur10e.LINK_MASS_KG @ (radii * rate))
    assert ur10e.joint_momentum_kgms(q, q2, dt) == pytest.approx(expected, rel=1e-3)
    assert ur10e.joint_momentum_kgms(q, q, dt) == 0.0


def test_joint_step_limit() -> None:
    dt = 0.1
    dq = ur10e.JOINT_SPEED_LIMIT_RAD_S * dt * 0.5
    assert ur10e.limit_joint_step(dq, dt) == 1.0
    frac = ur10e.limit_joint_step(dq * 4, dt)
    assert np.all(np.abs(dq * 4 * frac) <= ur10e.JOINT_SPEED_LIMIT_RAD_S * dt + 1e-12)
    assert frac == pytest.approx(0.5)
