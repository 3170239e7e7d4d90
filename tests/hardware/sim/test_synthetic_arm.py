"""Synthetic arm clouds: seeded, labelled truthfully, moved as asked, degraded as asked."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hardware.sim.synthetic_arm import (
    ARM,
    GARMENT,
    OTHER,
    ArmGeometry,
    ArmPose,
    GarmentConfig,
    SensorConfig,
    SyntheticArmScene,
    farthest_point_indices,
    random_rigid_motion,
    rigid_motion,
)


@pytest.fixture(scope="module")
def scene() -> SyntheticArmScene:
    return SyntheticArmScene(seed=3)


@pytest.fixture(scope="module")
def frame(scene):
    return scene.render(seed=11)


def _distance_to_segment(points, a, b):
    ab = b - a
    t = np.clip((points - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def test_same_seed_same_frame_other_seed_other_points(scene, frame):
    again = scene.render(seed=11)
    other = scene.render(seed=12)
    np.testing.assert_array_equal(frame.points_base, again.points_base)
    np.testing.assert_array_equal(frame.labels, again.labels)
    assert frame.points_base.shape == (1024, 3)
    # Another camera frame samples the surfaces anew: no point is shared.
    d, _ = cKDTree(frame.points_base).query(other.points_base)
    assert np.min(d) > 0.0


def test_all_three_labels_and_the_truth_masks(frame):
    counts = np.bincount(frame.labels, minlength=3)
    assert counts[ARM] > 150 and counts[GARMENT] > 100 and counts[OTHER] > 0
    assert np.all(np.isnan(frame.arm_s_m[frame.labels == OTHER]))
    unc = frame.uncovered_arm_mask
    assert np.all(frame.arm_s_m[unc] < frame.boundary_s_m)
    band = frame.boundary_band_mask(96)
    assert band.sum() == 96 and np.all(unc[band])
    # The band is the uncovered arm nearest the boundary: nothing in U outside it is closer.
    assert frame.arm_s_m[band].min() >= frame.arm_s_m[unc & ~band].max()


def test_arm_inside_the_sleeve_is_hidden_and_the_sleeve_floats_off_the_skin(scene, frame):
    g = scene.garment
    arm = frame.labels == ARM
    hidden = arm & (frame.arm_s_m > g.boundary_s_m) & (frame.arm_s_m < g.boundary_s_m + g.sleeve_length_m)
    assert not hidden.any()
    marks = frame.landmarks_base
    # Upper-arm skin lies within the limb's radius of the shoulder-elbow segment; the sleeve over the
    # forearm lies outside the forearm's surface.
    upper = arm & (frame.arm_s_m > 0.05) & (frame.arm_s_m < 0.25)
    d_upper = _distance_to_segment(frame.points_base[upper], marks["shoulder"], marks["elbow"])
    assert d_upper.max() < 0.06 and d_upper.min() > 0.025
    sleeve = (frame.labels == GARMENT) & (frame.arm_s_m > 0.36) & (frame.arm_s_m < 0.5)
    d_sleeve = _distance_to_segment(frame.points_base[sleeve], marks["elbow"], marks["wrist"])
    assert d_sleeve.min() > scene.geometry.wrist_radius_m


def test_rigid_motion_moves_arm_garment_and_landmarks_not_the_torso(scene, frame):
    T = rigid_motion([0.0, 0.0, np.deg2rad(8.0)], [0.03, -0.02, 0.01], frame.landmarks_base["elbow"])
    moved = scene.render(T_base_motion=T, seed=12)
    for name, p in frame.landmarks_base.items():
        np.testing.assert_allclose(moved.landmarks_base[name], T[:3, :3] @ p + T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(moved.T_base_motion, T)
    # Moved arm points lie on the moved arm surface (a dense render of it, moved by T).
    dense = SyntheticArmScene(seed=3, sensor=SensorConfig(num_points=20000, dense_spacing_m=0.004)).render(
        seed=1
    )
    arm_dense = dense.points_base[dense.labels == ARM] @ T[:3, :3].T + T[:3, 3]
    d_arm, _ = cKDTree(arm_dense).query(moved.points_base[moved.labels == ARM])
    assert np.median(d_arm) < 0.004
    # The torso stays: its points are near the unmoved torso.
    torso_dense = dense.points_base[dense.labels == OTHER]
    d_torso, _ = cKDTree(torso_dense).query(moved.points_base[moved.labels == OTHER])
    assert np.median(d_torso) < 0.006


def test_articulation_moves_the_hand_about_the_elbow(scene):
    bent = dataclasses.replace(scene.neutral_pose, elbow_flex_rad=scene.neutral_pose.elbow_flex_rad + 0.5)
    a, b = scene.landmarks(scene.neutral_pose), scene.landmarks(bent)
    np.testing.assert_allclose(a["shoulder"], b["shoulder"])
    np.testing.assert_allclose(a["elbow"], b["elbow"])
    forearm = scene.geometry.forearm_length_m
    assert np.linalg.norm(b["wrist"] - b["elbow"]) == pytest.approx(forearm)
    assert np.linalg.norm(b["wrist"] - a["wrist"]) > 0.1


def test_noise_and_occlusion_degrade_the_cloud():
    clean_scene = SyntheticArmScene(seed=5, torso=False)
    dense = SyntheticArmScene(
        seed=5, torso=False, sensor=SensorConfig(num_points=20000, dense_spacing_m=0.004)
    )
    surface = cKDTree(dense.render(seed=2).points_base)
    clean = clean_scene.render(seed=7)
    noisy = SyntheticArmScene(seed=5, torso=False, sensor=SensorConfig(noise_m=0.004)).render(seed=7)
    d_clean, _ = surface.query(clean.points_base)
    d_noisy, _ = surface.query(noisy.points_base)
    assert np.median(d_noisy) > 1.5 * np.median(d_clean)
    occluded = SyntheticArmScene(seed=5, torso=False, sensor=SensorConfig(occluder_radius_m=0.05)).render(
        seed=7
    )
    # The occluder hides part of the band next to the garment boundary.
    assert occluded.boundary_band_mask(10_000).sum() < clean.boundary_band_mask(10_000).sum()


def test_body_models_scale_the_arm():
    slim, heavy = ArmGeometry.for_body_model("female_slim"), ArmGeometry.for_body_model("male_heavy")
    assert slim.total_length_m < heavy.total_length_m
    assert slim.elbow_radius_m < heavy.elbow_radius_m
    with pytest.raises(ValueError, match="body model"):
        ArmGeometry.for_body_model("giant")


def test_farthest_point_indices_are_unique_and_spread():
    rng = np.random.default_rng(0)
    pts = rng.random((2000, 3))
    idx = farthest_point_indices(pts, 100, rng)
    assert len(np.unique(idx)) == 100
    # FPS keeps points apart: the closest pair is far wider than in a random subset of the same size.
    d_fps, _ = cKDTree(pts[idx]).query(pts[idx], k=2)
    d_rand, _ = cKDTree(pts[:100]).query(pts[:100], k=2)
    assert d_fps[:, 1].min() > 2 * d_rand[:, 1].min()
    np.testing.assert_array_equal(farthest_point_indices(pts[:10], 100), np.arange(10))


def test_random_rigid_motion_respects_its_bounds():
    rng = np.random.default_rng(1)
    pivot = np.array([0.5, 0.1, 0.3])
    for _ in range(20):
        T = random_rigid_motion(
            rng, max_translation_m=0.05, max_rotation_rad=np.deg2rad(10), pivot_base_m=pivot
        )
        angle = np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))
        assert angle <= np.deg2rad(10) + 1e-12
        assert np.linalg.norm(T[:3, :3] @ pivot + T[:3, 3] - pivot) <= 0.05 + 1e-12
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    ("factory", "field"),
    [
        (lambda: ArmGeometry(forearm_length_m=-0.1), "forearm_length_m"),
        (lambda: GarmentConfig(min_gap_m=0.05, rim_gap_m=0.02), "min_gap_m"),
        (lambda: SensorConfig(dropout=1.0), "dropout"),
        (lambda: ArmPose(elbow_flex_rad=3.0), "elbow_flex_rad"),
    ],
)
def test_configs_name_the_bad_field(factory, field):
    with pytest.raises(ValueError, match=field):
        factory()
