"""U and R on labelled synthetic clouds: the garment is rejected, the ROI is the band at the boundary."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hardware.sim.synthetic_arm import (
    GARMENT,
    SensorConfig,
    SyntheticArmScene,
    random_garment,
    random_pose,
)
from policies.arm_region import ArmRegionConfig, extract_regions
from policies.scalar_field import diffuse, distance_like, knn_heat_field

TAU = 1e-3


def _scenes(n: int):
    rng = np.random.default_rng(2024)
    out = []
    for i in range(n):
        scene = SyntheticArmScene(
            garment=random_garment(rng),
            sensor=SensorConfig(noise_m=0.002 if i % 2 else 0.0),
            torso=bool(i % 3),
            seed=i,
        )
        out.append(scene.render(random_pose(rng), seed=100 + i))
    return out


@pytest.fixture(scope="module")
def frames():
    return _scenes(8)


def _regions(frame, field: str):
    pts = frame.points_base
    src = int(np.argmin(np.linalg.norm(pts - frame.landmarks_base["shoulder"], axis=1)))
    u = diffuse(pts, src, TAU) if field == "robust" else knn_heat_field(pts, src, TAU)
    return extract_regions(pts, distance_like(u, TAU, src), src)


@pytest.mark.parametrize("field", ["knn", "robust"])
def test_roi_is_the_uncovered_band_next_to_the_garment_boundary(frames, field):
    purity = []
    for frame in frames:
        reg = _regions(frame, field)
        roi = reg.roi_indices
        assert len(roi) == 96
        band = frame.boundary_band_mask(2 * 96)
        purity.append(band[roi].mean())
    # The target is on the mean; no frame may fail outright (a fold touching the skin at the rim can let a
    # few sleeve points in).
    assert np.mean(purity) >= 0.9, purity
    assert min(purity) >= 0.8, purity


@pytest.mark.parametrize("field", ["knn", "robust"])
def test_uncovered_region_excludes_the_garment_and_covers_the_arm(frames, field):
    for frame in frames:
        U = _regions(frame, field).uncovered_mask
        assert (frame.labels[U] == GARMENT).mean() < 0.03
        # Most of the uncovered arm past the shoulder cap is found (the cap's edge and occluded bits not).
        arm = frame.uncovered_arm_mask & (frame.arm_s_m > 0.08)
        assert U[arm].mean() > 0.8


def test_roi_is_ordered_outermost_first_and_ends_at_the_boundary(frames):
    reg = _regions(frames[0], "knn")
    axial = reg.axial_m[reg.roi_indices]
    assert np.all(np.diff(axial) <= 0)
    assert np.all(np.isnan(reg.axial_m[~reg.uncovered_mask]))
    s = frames[0].arm_s_m[reg.roi_indices]
    assert frames[0].boundary_s_m - np.nanmax(s) < 0.02


def test_the_walk_stops_at_the_sleeve_not_at_the_hand(frames):
    # Without the boundary test the tube would run on over the sleeve: U's far end is the boundary.
    for frame in frames[:4]:
        reg = _regions(frame, "knn")
        s_u = frame.arm_s_m[reg.uncovered_mask]
        assert np.nanmax(s_u) < frame.boundary_s_m + 0.02
        assert reg.boundary_reached


def test_no_arm_no_region():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.2, 0.2, (500, 3))
    phi = np.linalg.norm(pts - pts[0], axis=1)
    reg = extract_regions(pts, phi, 0)
    assert not reg.complete
    assert len(reg.roi_indices) <= 96


def test_config_and_shapes_are_checked(frames):
    with pytest.raises(ValueError, match="shell_m"):
        ArmRegionConfig(shell_m=0.0)
    with pytest.raises(ValueError, match="roi_size"):
        dataclasses.replace(ArmRegionConfig(), roi_size=0)
    pts = frames[0].points_base
    with pytest.raises(ValueError, match="phi"):
        extract_regions(pts, np.zeros(3), 0)


def test_the_compiled_walk_is_the_python_it_is_written_in(frames, monkeypatch):
    # The walk's steps are numba-compiled; run as the plain Python they are written in (what
    # NUMBA_DISABLE_JIT=1 does), they must give the same regions: typing, integer and ordering slips in the
    # compiled code would show here.
    import numba

    from policies import arm_region

    compiled = [_regions(frame, "knn") for frame in frames[:3]]
    replaced = []
    for name, value in list(vars(arm_region).items()):
        if isinstance(value, numba.core.registry.CPUDispatcher):
            monkeypatch.setattr(arm_region, name, value.py_func)
            replaced.append(name)
    assert {"_walk_shells", "_tube_members", "_cylinder_fit"} <= set(replaced)
    for frame, fast in zip(frames[:3], compiled, strict=True):
        slow = _regions(frame, "knn")
        np.testing.assert_array_equal(slow.uncovered_mask, fast.uncovered_mask)
        np.testing.assert_array_equal(slow.roi_indices, fast.roi_indices)
        np.testing.assert_allclose(slow.axis_points, fast.axis_points, atol=1e-12)


def test_the_order_statistics_are_numpys():
    from policies.arm_region import _median, _quantile

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 10, 11, 97):
        x = rng.normal(size=n)
        assert _median(x) == np.median(x)
        for q in (0.0, 0.1, 0.5, 0.75, 0.9, 1.0):
            assert _quantile(x, q) == pytest.approx(np.quantile(x, q), rel=1e-15, abs=1e-15)


def test_the_cylinder_fit_recovers_a_cylinder_seen_from_one_side():
    from policies.arm_region import _cylinder_fit

    rng = np.random.default_rng(6)
    axis = np.array([0.8, 0.6, 0.0])
    e1, e2 = np.array([-0.6, 0.8, 0.0]), np.array([0.0, 0.0, 1.0])
    s, a = rng.uniform(-0.05, 0.05, 80), rng.uniform(0.0, np.pi, 80)  # half the circumference
    centre = np.array([0.3, -0.1, 0.5])
    pts = centre + s[:, None] * axis + 0.04 * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
    c, d, r = _cylinder_fit(
        pts, centre + 0.01 * e2, np.array([1.0, 0.5, 0.1]) / np.linalg.norm([1, 0.5, 0.1]), 0.03, 6
    )
    assert r == pytest.approx(0.04, abs=1e-4)
    assert abs(d @ axis) > 0.9999
    off = (c - centre) - ((c - centre) @ axis) * axis
    assert np.linalg.norm(off) < 1e-4
