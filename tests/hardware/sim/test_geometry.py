"""Geometry helpers: rotations, distances, ring crossings and meshes."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.sim.geometry import (
    box_sdf,
    capsule_mesh,
    capsule_sdf,
    circle_points,
    frame_from_z,
    mesh_edges,
    polyline_ring_crossings,
    quat_xyzw_from_matrix,
    rotation_about,
    rotation_angle,
    rotation_exp,
    rotation_log,
    segment_segment_closest,
    tube_mesh,
)


def test_rotation_log_exp_round_trip_including_near_pi() -> None:
    rng = np.random.default_rng(1)
    for angle in (1e-7, 0.3, 2.0, np.pi - 1e-7):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = rotation_exp(angle * axis)
        np.testing.assert_allclose(rotation_exp(rotation_log(R)), R, atol=1e-6)


# Angles from the identity to a half turn, the two ends where an arccos-based log loses its digits:
# arccos(1 - x) and arccos(-1 + x) are off by ~sqrt(machine eps) = 1.5e-8 rad there.
EDGE_ANGLES_RAD = (
    0.0,
    1e-12,
    1e-9,
    1e-7,
    1e-5,
    1e-3,
    0.5,
    2.0,
    np.pi - 1e-3,
    np.pi - 1e-6,
    np.pi - 1e-9,
    np.pi,
)


def _axes(n: int, seed: int) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("angle", EDGE_ANGLES_RAD)
def test_rotation_exp_log_invariants_near_zero_and_pi(angle: float) -> None:
    for axis in _axes(5, seed=int(angle * 1e6) % 1000):
        w = angle * axis
        R = rotation_exp(w)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(R @ axis, axis, atol=1e-14)  # the axis stays put
        u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)  # a perpendicular turns by the angle, in the right sense
        np.testing.assert_allclose(R @ u, np.cos(angle) * u + np.sin(angle) * np.cross(axis, u), atol=1e-14)
        assert rotation_angle(R) == pytest.approx(angle, rel=1e-9, abs=1e-15)
        back = rotation_log(R)
        if angle < np.pi - 1e-8:
            np.testing.assert_allclose(back, w, rtol=1e-9, atol=1e-15)
        else:  # at a half turn +w and -w are the same rotation: either is right
            assert min(np.linalg.norm(back - w), np.linalg.norm(back + w)) < 1e-8
        np.testing.assert_allclose(rotation_exp(back), R, atol=1e-14)
        np.testing.assert_allclose(rotation_about(axis, angle), R, atol=1e-14)


def test_quaternion_matches_pybullet() -> None:
    import pybullet as p

    rng = np.random.default_rng(2)
    for _ in range(10):
        R = rotation_exp(rng.normal(size=3))
        q = quat_xyzw_from_matrix(R)
        np.testing.assert_allclose(np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3), R, atol=1e-9)


def test_frame_from_z_is_a_rotation_with_that_z() -> None:
    R = frame_from_z(np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 1.0]))  # hint parallel to z
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [0, 0, 1])


def test_signed_distances() -> None:
    a, b = np.zeros(3), np.array([1.0, 0, 0])
    pts = np.array([[0.5, 0.0, 0.0], [0.5, 0.3, 0.0], [-0.5, 0.0, 0.0]])
    np.testing.assert_allclose(capsule_sdf(pts, a, b, 0.1), [-0.1, 0.2, 0.4])
    d = box_sdf(
        np.array([[0, 0, 0], [2.0, 0, 0], [1.0, 1.0, 0]]), np.zeros(3), np.eye(3), np.array([1.0, 1, 1])
    )
    np.testing.assert_allclose(d, [-1.0, 1.0, 0.0])
    p1, p2 = segment_segment_closest(
        np.zeros(3), np.array([1.0, 0, 0]), np.array([0.5, 1, -1]), np.array([0.5, 1, 1])
    )
    np.testing.assert_allclose(p1, [0.5, 0, 0])
    np.testing.assert_allclose(p2, [0.5, 1, 0])


def test_ring_crossing_inside_and_outside() -> None:
    ring = circle_points(np.zeros(3), np.array([0, 0, 1.0]), 0.1)
    through = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    beside = through + np.array([0.2, 0.0, 0.0])
    ((s, inside, p),) = polyline_ring_crossings(through, ring)
    assert inside and s == pytest.approx(1.0) and np.allclose(p, 0)
    assert [c[1] for c in polyline_ring_crossings(beside, ring)] == [False]
    assert polyline_ring_crossings(np.array([[0, 0, 0.5], [0, 0, 1.0]]), ring) == []


def test_tube_mesh_is_near_equilateral_and_closed_around() -> None:
    radius = 0.1
    n = 16
    spacing = 2 * np.pi * radius / n
    V, F = tube_mesh(np.full(6, radius), -spacing * np.arange(6), n)
    E = mesh_edges(F)
    lengths = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    assert lengths.max() / lengths.min() < 1.4
    # every interior vertex of a closed tube has six neighbours
    deg = np.bincount(E.ravel(), minlength=V.shape[0])
    assert np.all(deg[n:-n] == 6)
    Vc, Fc = capsule_mesh(0.05, 0.2)
    assert np.abs(np.linalg.norm(Vc[:, :2], axis=1).max() - 0.05) < 1e-9
    assert Fc.max() < Vc.shape[0]
