"""The one preprocessing path: crop, FPS, normalisation, kNN, pose vectors, images."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from policies.preprocess import (
    PreprocessConfig,
    crop_points,
    denormalise_points,
    farthest_point_sample,
    knn_indices,
    matrix_to_rot6d,
    normalise_points,
    pose_to_vec9,
    preprocess_image,
    preprocess_points,
    rot6d_to_matrix,
    sample_points_base,
    vec9_to_pose,
)

CFG = PreprocessConfig(crop_min_m=(-0.2, -0.4, 0.0), crop_max_m=(0.2, 0.4, 0.3), num_points=256)


def _cloud(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    return rng.uniform(-0.6, 0.6, (n, 3))


def test_config_validates_and_names_the_field() -> None:
    with pytest.raises(ValueError, match="crop_min_m must be < crop_max_m"):
        PreprocessConfig(crop_min_m=(0, 0, 0), crop_max_m=(1, -1, 1))
    with pytest.raises(ValueError, match="num_points"):
        PreprocessConfig(crop_min_m=(0, 0, 0), crop_max_m=(1, 1, 1), num_points=0)
    assert PreprocessConfig.from_dict(CFG.to_dict()) == CFG


def test_crop_keeps_exactly_the_points_inside_the_box() -> None:
    pts = _cloud(np.random.default_rng(0))
    kept = crop_points(pts, CFG.crop_min_m, CFG.crop_max_m)
    lo, hi = np.array(CFG.crop_min_m), np.array(CFG.crop_max_m)
    assert np.all((kept >= lo) & (kept <= hi))
    inside = np.all((pts >= lo) & (pts <= hi), axis=1)
    assert kept.shape[0] == inside.sum() > 0
    with pytest.raises(ValueError, match=r"expected \(N, 3\)"):
        crop_points(pts[:, :2], lo, hi)


def test_fps_returns_a_spread_subset_deterministically() -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 1, (4000, 3))
    a = farthest_point_sample(pts, 200)
    b = farthest_point_sample(pts, 200)
    assert a.shape == (200, 3)
    np.testing.assert_array_equal(a, b)
    # every sampled point is an input point, no duplicates
    d, _ = cKDTree(pts).query(a)
    assert np.max(d) == 0.0
    assert np.unique(a, axis=0).shape[0] == 200
    # FPS covers the set: its covering radius beats a random subset of the same size
    cover_fps = cKDTree(a).query(pts)[0].max()
    cover_rand = cKDTree(pts[rng.choice(4000, 200, replace=False)]).query(pts)[0].max()
    assert cover_fps < cover_rand


def _open3d_fps(points: np.ndarray, n: int) -> np.ndarray:
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    return np.asarray(cloud.farthest_point_down_sample(n).points)


@pytest.mark.parametrize("kind", ["uniform", "float32", "surface", "grid_ties", "duplicates"])
def test_fps_is_open3ds_sample_point_for_point(kind: str) -> None:
    # The pruned sampler must pick exactly the greedy sampler's points (training data was sampled by
    # open3d): ties between equal distances (a grid) and duplicated points included.
    rng = np.random.default_rng(7)
    if kind == "uniform":
        pts = rng.uniform(-0.5, 0.5, (5000, 3))
    elif kind == "float32":  # what the cameras hand over
        pts = rng.uniform(-0.5, 0.5, (3000, 3)).astype(np.float32).astype(np.float64)
    elif kind == "surface":  # a limb-like tube seen from one side, as the depth camera sees it
        s, a = rng.uniform(0, 0.6, 2500), rng.uniform(0, np.pi, 2500)
        pts = np.stack([s, 0.04 * np.cos(a), 0.04 * np.sin(a)], axis=1)
    elif kind == "grid_ties":
        g = np.stack(np.meshgrid(*[np.arange(14) * 0.01] * 3), axis=-1).reshape(-1, 3)
        pts = g[rng.permutation(len(g))]
    else:
        base = rng.uniform(0, 1, (1500, 3))
        pts = np.concatenate([base, base[:900], base[:600]])[rng.permutation(3000)]
    for n in (64, 1024):
        np.testing.assert_array_equal(farthest_point_sample(pts, n), _open3d_fps(pts, n))


def test_fps_pads_small_clouds_and_rejects_empty_ones() -> None:
    pts = np.random.default_rng(2).uniform(0, 1, (10, 3))
    out = farthest_point_sample(pts, 25)
    assert out.shape == (25, 3)
    assert {tuple(p) for p in out} == {tuple(p) for p in pts}
    with pytest.raises(ValueError, match="empty"):
        farthest_point_sample(np.zeros((0, 3)), 4)


def test_fps_of_a_padded_cloud_with_fewer_distinct_points_than_asked() -> None:
    # a stored cloud padded by cycling (60 distinct points in 100), re-sampled to 80: open3d stops at the
    # 60 distinct ones; the result is padded the same way instead of failing the trial
    distinct = np.random.default_rng(4).uniform(0, 1, (60, 3))
    out = farthest_point_sample(np.resize(distinct, (100, 3)), 80)
    assert out.shape == (80, 3)
    assert {tuple(p) for p in out} == {tuple(p) for p in distinct}


def test_normalisation_is_isotropic_and_invertible() -> None:
    rng = np.random.default_rng(3)
    pts = crop_points(_cloud(rng), CFG.crop_min_m, CFG.crop_max_m)
    norm = normalise_points(pts, CFG)
    assert np.all(np.abs(norm) <= 1.0 + 1e-6)
    # one scale for all axes: distance ratios survive
    i, j, k = 0, 1, 2
    r_before = np.linalg.norm(pts[i] - pts[j]) / np.linalg.norm(pts[i] - pts[k])
    r_after = np.linalg.norm(norm[i] - norm[j]) / np.linalg.norm(norm[i] - norm[k])
    assert r_before == pytest.approx(r_after, rel=1e-5)
    np.testing.assert_allclose(denormalise_points(norm, CFG), pts, atol=1e-6)


def test_preprocess_is_idempotent_on_what_a_store_keeps() -> None:
    raw = _cloud(np.random.default_rng(4))
    stored = sample_points_base(raw, CFG)  # what recording keeps
    assert stored.shape == (CFG.num_points, 3)
    # the same function on the stored cloud keeps the same set: training sees what run time sees
    np.testing.assert_array_equal(sample_points_base(stored, CFG), stored)
    np.testing.assert_allclose(preprocess_points(raw, CFG), normalise_points(stored, CFG), atol=1e-6)


def test_knn_matches_brute_force() -> None:
    pts = np.random.default_rng(5).normal(size=(300, 3))
    idx = knn_indices(pts, 7)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    brute = np.argsort(d, axis=1)[:, :7]
    assert idx.shape == (300, 7)
    assert all(set(a) == set(b) for a, b in zip(idx, brute, strict=True))
    assert np.all(idx[:, 0] == np.arange(300))  # the point itself is its own nearest neighbour


def test_rot6d_round_trip_and_projection() -> None:
    R = Rotation.random(50, random_state=6).as_matrix()
    np.testing.assert_allclose(rot6d_to_matrix(matrix_to_rot6d(R)), R, atol=1e-12)
    noisy = matrix_to_rot6d(R) + np.random.default_rng(6).normal(0, 0.05, (50, 6))
    P = rot6d_to_matrix(noisy)
    np.testing.assert_allclose(P @ np.swapaxes(P, 1, 2), np.broadcast_to(np.eye(3), P.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-12)


def test_pose_vector_round_trip() -> None:
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.random(5, random_state=7).as_matrix()
    T[:, :3, 3] = np.random.default_rng(7).normal(size=(5, 3))
    v = pose_to_vec9(T)
    assert v.shape == (5, 9)
    np.testing.assert_allclose(vec9_to_pose(v), T, atol=1e-12)
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 4, 4\)"):
        pose_to_vec9(np.eye(3))


def test_image_preprocess_resizes_to_unit_range() -> None:
    img = np.zeros((60, 80, 3), dtype=np.uint8)
    img[:, :40] = 255
    out = preprocess_image(
        img, PreprocessConfig(crop_min_m=(0, 0, 0), crop_max_m=(1, 1, 1), image_hw=(30, 40))
    )
    assert out.shape == (3, 30, 40) and out.dtype == np.float32
    np.testing.assert_allclose(out[:, :, :20], 1.0)
    np.testing.assert_allclose(out[:, :, 20:], 0.0)
    with pytest.raises(ValueError, match=r"expected \(H, W, 3\)"):
        preprocess_image(img[..., 0], CFG)
