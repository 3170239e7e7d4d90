"""The one SE(3) exp/log: round trips over the whole angle range, known values, powers and inverses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from policies import se3


def _random_T(rng: np.random.Generator, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(axis * angle).as_matrix()
    T[:3, 3] = rng.normal(scale=0.5, size=3)
    return T


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.3, 1.0, 2.5, np.pi - 1e-3, np.pi - 1e-7])
def test_exp_of_log_is_the_transform(angle):
    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    for _ in range(5):
        T = _random_T(rng, angle)
        np.testing.assert_allclose(se3.exp(se3.log(T)), T, atol=1e-9)


def test_exactly_pi_rotation_round_trips():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # pi about x
    T[:3, 3] = [0.1, -0.2, 0.3]
    xi = se3.log(T)
    assert np.linalg.norm(xi[3:]) == pytest.approx(np.pi)
    np.testing.assert_allclose(se3.exp(xi), T, atol=1e-9)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.7, 3.0])
def test_log_of_exp_is_the_twist(angle):
    rng = np.random.default_rng(7)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    xi = np.concatenate([rng.normal(size=3), axis * angle])
    np.testing.assert_allclose(se3.log(se3.exp(xi)), xi, atol=1e-9)


def test_known_values():
    # A pure translation's twist is the translation; a rotation about the origin has no translation part.
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, -0.3]
    np.testing.assert_allclose(se3.log(T), [0.1, 0.2, -0.3, 0, 0, 0], atol=1e-15)
    R = np.eye(4)
    R[:3, :3] = Rotation.from_rotvec([0, 0, 0.5]).as_matrix()
    np.testing.assert_allclose(se3.log(R), [0, 0, 0, 0, 0, 0.5], atol=1e-15)
    # A screw: rotation about z through the point (1, 0, 0): the twist's rho is -omega x q.
    q = np.array([1.0, 0.0, 0.0])
    S = np.eye(4)
    S[:3, :3] = R[:3, :3]
    S[:3, 3] = q - R[:3, :3] @ q
    np.testing.assert_allclose(
        se3.log(S), np.concatenate([-np.cross([0, 0, 0.5], q), [0, 0, 0.5]]), atol=1e-12
    )


def test_power_follows_the_geodesic():
    rng = np.random.default_rng(3)
    T = _random_T(rng, 1.2)
    np.testing.assert_allclose(se3.power(T, 0.0), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(se3.power(T, 1.0), T, atol=1e-12)
    half = se3.power(T, 0.5)
    np.testing.assert_allclose(half @ half, T, atol=1e-9)
    assert se3.norm(se3.power(T, 0.25)) == pytest.approx(0.25 * se3.norm(T))


def test_inverse_and_transform_points():
    rng = np.random.default_rng(4)
    T = _random_T(rng, 2.0)
    np.testing.assert_allclose(T @ se3.inverse(T), np.eye(4), atol=1e-12)
    pts = rng.normal(size=(10, 3))
    np.testing.assert_allclose(se3.transform_points(T, pts), pts @ T[:3, :3].T + T[:3, 3])
    assert se3.rotation_angle_rad(T) == pytest.approx(2.0)


def test_shapes_are_checked():
    with pytest.raises(ValueError, match=r"expected \(4, 4\)"):
        se3.log(np.eye(3))
    with pytest.raises(ValueError, match=r"expected \(6,\)"):
        se3.exp(np.zeros(5))
    with pytest.raises(ValueError, match=r"expected \(N, 3\)"):
        se3.transform_points(np.eye(4), np.zeros(3))
