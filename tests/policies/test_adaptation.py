"""Registration, bounded correction and the trajectory adapter, on seeded synthetic arms."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.sim.synthetic_arm import (
    SensorConfig,
    SyntheticArmScene,
    random_garment,
    random_pose,
    random_rigid_motion,
    rigid_motion,
)
from policies import se3
from policies.adaptation import (
    AdapterConfig,
    ReferenceRegion,
    RegistrationConfig,
    TrajectoryAdapter,
    bounded_correction,
    correction_fraction,
    register,
)


def _errors(T_est: np.ndarray, T_true: np.ndarray, at: np.ndarray) -> tuple[float, float]:
    """Translation error (m) at the point ``at`` and rotation error (deg) of an estimated transform."""
    t = float(np.linalg.norm(se3.transform_points(T_est, at[None]) - se3.transform_points(T_true, at[None])))
    return t, float(np.degrees(se3.rotation_angle_rad(se3.inverse(T_est) @ T_true)))


def _pair(i: int, noise_m: float = 0.0, occluder_m: float = 0.0):
    """A labelled frame, the same scene moved by a random motion (<= 5 cm, 10 deg), and both regions."""
    rng = np.random.default_rng(100 + i)
    scene = SyntheticArmScene(
        garment=random_garment(rng),
        sensor=SensorConfig(noise_m=noise_m, occluder_radius_m=occluder_m),
        torso=bool(i % 2),
        seed=i,
    )
    pose = random_pose(rng)
    f1 = scene.render(pose, seed=10 + i)
    adapter = TrajectoryAdapter(shoulder_base_m=f1.landmarks_base["shoulder"])
    e1 = adapter.estimate_regions(f1.points_base)
    pivot = f1.points_base[e1.regions.roi_indices].mean(axis=0)
    T = random_rigid_motion(rng, max_translation_m=0.05, max_rotation_rad=np.deg2rad(10), pivot_base_m=pivot)
    f2 = scene.render(pose, T_base_motion=T, seed=50 + i)
    adapter.shoulder_base_m = f2.landmarks_base["shoulder"]
    e2 = adapter.estimate_regions(f2.points_base)
    return f1, f2, e1, e2, T, pivot


@pytest.fixture(scope="module")
def clean_pairs():
    return [_pair(i) for i in range(8)]


def test_known_motion_of_a_region_is_recovered_exactly(clean_pairs):
    for _, _, e1, _, T, pivot in clean_pairs:
        reg = register(e1.roi_points, se3.transform_points(T, e1.roi_points))
        assert reg.trusted and reg.converged and reg.inliers == len(e1.roi_points)
        t_err, r_err = _errors(reg.T_current_reference, T, pivot)
        assert t_err < 0.003 and r_err < 1.0
        assert reg.rmse_m < 1e-3


def test_library_defaults_would_not_do(clean_pairs):
    # small_gicp.align's numpy defaults voxelise at 0.25 m: a ~100-point arm region collapses and the
    # estimate is useless; register() sets the resolution for centimetre clouds.
    import small_gicp

    _, _, e1, _, T, pivot = clean_pairs[0]
    moved = se3.transform_points(T, e1.roi_points)
    naive = small_gicp.align(moved, e1.roi_points)
    t_naive, _ = _errors(np.asarray(naive.T_target_source), T, pivot)
    t_ours, _ = _errors(register(e1.roi_points, moved).T_current_reference, T, pivot)
    assert t_naive > 10 * max(t_ours, 1e-4)


def test_known_motion_of_the_arm_is_recovered_from_resampled_clean_frames(clean_pairs):
    # Two camera frames never share points. The whole uncovered arm (shoulder cap to boundary) pins all six
    # degrees of freedom: within 3 mm and 1 degree (median over the trials).
    errors = []
    for f1, f2, e1, e2, T, pivot in clean_pairs:
        reg = register(f1.points_base[e1.regions.uncovered_mask], f2.points_base[e2.regions.uncovered_mask])
        assert reg.trusted, reg.reason
        errors.append(_errors(reg.T_current_reference, T, pivot))
    t_med, r_med = np.median(np.asarray(errors), axis=0)
    assert t_med < 0.003 and r_med < 1.0


def _roi_errors(pairs):
    out = []
    for _, _, e1, e2, T, pivot in pairs:
        reg = register(e1.roi_points, e2.roi_points)
        out.append((*_errors(reg.T_estimate, T, pivot), reg.trusted))
    return np.asarray(out, dtype=float)


def test_roi_registration_degrades_gracefully_with_noise_and_occlusion(clean_pairs):
    # R_t -> R_{t+l} (96 points each, a short band of a near-tube, each frame cutting its own) is what the
    # adaptation registers: far looser than the whole arm (it slides along itself; between frames 5 cm and
    # 10 degrees apart the two cuts differ), worse with noise and occlusion, but bounded, and gross errors
    # do not pass as trusted.
    clean = _roi_errors(clean_pairs)
    noisy = _roi_errors([_pair(i, noise_m=0.002) for i in range(8)])
    occluded = _roi_errors([_pair(i, noise_m=0.002, occluder_m=0.03) for i in range(8)])
    med = [np.median(x[:, 0]) for x in (clean, noisy, occluded)]
    assert med[0] < 0.008
    assert med[1] < 0.010
    assert med[2] < 0.025
    assert med[0] <= med[2]
    for errs in (clean, noisy, occluded):
        trusted = errs[:, 2] > 0
        assert trusted.mean() >= 0.5
        assert np.all(errs[trusted, 0] < 0.03)


def test_registration_flags_what_it_cannot_trust():
    rng = np.random.default_rng(0)
    ref = rng.normal(scale=0.03, size=(96, 3))
    reg = register(ref, ref[:5])
    assert not reg.trusted and "too few points" in reg.reason
    np.testing.assert_array_equal(reg.T_current_reference, np.eye(4))
    far = register(ref, rng.normal(scale=0.03, size=(96, 3)) + np.array([0.5, 0.0, 0.0]))
    assert not far.trusted
    np.testing.assert_array_equal(far.T_current_reference, np.eye(4))
    with pytest.raises(ValueError, match=r"expected \(N, 3\)"):
        register(ref[:, :2], ref)
    with pytest.raises(ValueError, match="max_correspondence_distance_m"):
        RegistrationConfig(max_correspondence_distance_m=0.0)


def test_bounded_correction_bounds_the_step_and_keeps_its_direction():
    # Twists drawn at known norms, half inside the bound and half beyond it, so both branches run.
    rng = np.random.default_rng(5)
    rho, eps = 0.03, 1e-6
    for norm in (0.2 * rho, 0.5 * rho, 0.9 * rho, 0.99 * rho, 1.5 * rho, 3 * rho, 10 * rho, 30 * rho):
        direction = np.concatenate([rng.normal(size=3), rng.normal(scale=3.0, size=3)])
        T = se3.exp(norm * direction / np.linalg.norm(direction))
        assert se3.norm(T) == pytest.approx(norm, rel=1e-9)
        lam = correction_fraction(T, rho, eps)
        Tl = bounded_correction(T, rho, eps)
        if norm + eps <= rho:  # within the bound: applied whole
            assert lam == 1.0
            np.testing.assert_allclose(Tl, T, atol=1e-12)
        else:  # beyond it: shortened to the bound (less eps's sliver), never past it
            assert lam == pytest.approx(rho / (norm + eps), rel=1e-12)
            assert se3.norm(Tl) == pytest.approx(rho * norm / (norm + eps), rel=1e-9)
            assert se3.norm(Tl) <= rho
        # Same screw, shorter: Log T^lambda is lambda Log T.
        np.testing.assert_allclose(se3.log(Tl), lam * se3.log(T), atol=1e-12)
    np.testing.assert_allclose(bounded_correction(np.eye(4), 0.05, 1e-6), np.eye(4), atol=1e-15)
    with pytest.raises(ValueError, match="eps"):
        correction_fraction(np.eye(4), 0.1, 0.0)


def _across(motion_m, axis: np.ndarray) -> np.ndarray:
    """The part of a translation across the arm's axis: what a band of arm pins (its slide is dropped)."""
    v = np.asarray(motion_m, dtype=np.float64)
    return v - (v @ axis) * axis


def test_adapter_moves_pending_targets_with_the_arm_and_keeps_orientation():
    scene = SyntheticArmScene(seed=7, torso=False)
    f0 = scene.render(seed=1)
    shift = rigid_motion([0, 0, 0], [0.0, 0.0, 0.012])  # the arm rises 12 mm
    f1 = scene.render(T_base_motion=shift, seed=2)
    f2 = scene.render(T_base_motion=rigid_motion([0, 0, 0], [0.0, 0.0, 0.07]), seed=3)  # a leap: capped
    adapter = TrajectoryAdapter(shoulder_base_m=f0.landmarks_base["shoulder"], config=AdapterConfig(rho=0.05))
    targets = f0.landmarks_base["elbow"] + np.outer(np.arange(4), [0.0, -0.01, 0.05])
    orientations = np.tile(np.eye(3), (4, 1, 1))
    with pytest.raises(RuntimeError, match="new_chunk"):
        adapter.step(f0.points_base)
    adapter.new_chunk(targets, orientations)
    first = adapter.step(f0.points_base)  # takes the reference: no correction
    np.testing.assert_allclose(first.positions_base, targets)
    assert first.registration is None and first.roi_size == 96
    axis = adapter.reference.regions.axis_direction
    second = adapter.step(f1.points_base)
    assert second.registration is not None and second.registration.trusted
    assert second.positions_base.shape == (3, 3)
    moved = (second.positions_base - targets[1:]).mean(axis=0)
    # The band pins the motion across the arm; its slide along the arm is dropped (a near-tube's cut). This
    # seeded case: 1.0 mm off the motion across the arm, 0.5 mm along it, 0.4 degrees (10 % short fails).
    assert np.linalg.norm(moved - _across([0.0, 0.0, 0.012], axis)) < 0.0015
    assert abs(moved @ axis) < 0.0015
    assert second.lambda_ == 1.0 and se3.rotation_angle_rad(second.T_applied) < np.deg2rad(1.0)
    assert second.orientations is not None
    np.testing.assert_array_equal(second.orientations, orientations[1:])
    stages = {"field", "region", "registration", "projection", "total"}
    field_parts = {f"field_{p}" for p in ("knn", "graph", "order", "factor", "solve")}
    assert set(second.timings_ms) == stages | field_parts  # the run-time field's own parts too
    # The shoulder estimate rides along with the registration (here within its 2 cm tracking limit): 2.2 mm
    # off the arm's motion across itself, carried 30 cm from the band.
    shoulder0 = f0.landmarks_base["shoulder"]
    np.testing.assert_allclose(
        adapter.shoulder_base_m, se3.transform_points(second.T_applied, shoulder0[None])[0], atol=1e-12
    )
    assert np.linalg.norm(adapter.shoulder_base_m - shoulder0 - _across([0.0, 0.0, 0.012], axis)) < 0.003
    third = adapter.step(f2.points_base)
    # The bound holds in the arm-centric frame (origin at the reference region's centroid).
    shift = np.eye(4)
    shift[:3, 3] = adapter.reference.roi_points.mean(axis=0)
    assert se3.norm(se3.inverse(shift) @ third.T_applied @ shift) <= 0.05 + 1e-9
    assert third.lambda_ < 1.0
    adapter.step(f1.points_base)
    with pytest.raises(RuntimeError, match="steps"):
        adapter.step(f1.points_base)


def test_the_arms_slide_along_itself_is_dropped_and_its_motion_across_kept():
    # 1 cm along the arm (which lies along -y here) and 12 mm up: with the slide suppressed the targets move
    # across the arm only (seeded: 0.1 mm along, 2.1 mm off across); unsuppressed, GICP does see 10 mm of it.
    scene = SyntheticArmScene(seed=7, torso=False)
    f0 = scene.render(seed=1)
    f1 = scene.render(T_base_motion=rigid_motion([0, 0, 0], [0.0, 0.01, 0.012]), seed=2)
    targets = f0.landmarks_base["elbow"] + np.outer(np.arange(4), [0.0, -0.01, 0.05])
    moved = {}
    for suppress in (True, False):
        config = AdapterConfig(rho=0.05, suppress_slide=suppress)
        adapter = TrajectoryAdapter(shoulder_base_m=f0.landmarks_base["shoulder"], config=config)
        adapter.new_chunk(targets)
        adapter.step(f0.points_base)
        axis = adapter.reference.regions.axis_direction
        step = adapter.step(f1.points_base)
        assert step.registration is not None and step.registration.trusted
        moved[suppress] = (step.positions_base - targets[1:]).mean(axis=0)
    assert abs(moved[True] @ axis) < 0.001
    assert np.linalg.norm(moved[True] - _across([0.0, 0.01, 0.012], axis)) < 0.003
    assert abs(moved[False] @ axis) > 0.005


def test_an_empty_view_gives_no_correction():
    scene = SyntheticArmScene(seed=7, torso=False)
    f0 = scene.render(seed=1)
    adapter = TrajectoryAdapter(shoulder_base_m=f0.landmarks_base["shoulder"])
    adapter.set_reference(f0.points_base)
    T, diag = adapter.correction(np.zeros((0, 3)))
    np.testing.assert_array_equal(T, np.eye(4))
    assert not diag["trusted"] and diag["roi_size"] == 0


def test_adapter_meets_the_controllers_protocol():
    scene = SyntheticArmScene(seed=8, torso=False)
    f0, f1 = scene.render(seed=1), scene.render(T_base_motion=rigid_motion([0, 0, 0], [0.01, 0, 0]), seed=2)
    adapter = TrajectoryAdapter(shoulder_base_m=f0.landmarks_base["shoulder"])
    adapter.set_reference(f0.points_base)
    axis = adapter.reference.regions.axis_direction
    assert abs(axis[0]) < 0.1  # the arm lies along -y here: a 1 cm move in x is across it
    T, diag = adapter.correction(f1.points_base)
    assert T.shape == (4, 4) and diag["trusted"] and diag["lambda_"] == 1.0
    # The elbow follows the arm (this seeded case: 2.2 mm short of the 1 cm; the identity is 10 mm off).
    elbow = f0.landmarks_base["elbow"]
    elbow_moved = se3.transform_points(T, elbow[None])[0] - elbow
    assert np.linalg.norm(elbow_moved - _across([0.01, 0.0, 0.0], axis)) < 0.003


def test_adapter_config_is_checked():
    with pytest.raises(ValueError, match="field_method"):
        AdapterConfig(field_method="magic")
    with pytest.raises(ValueError, match="tau_m2"):
        AdapterConfig(tau_m2=-1.0)
    with pytest.raises(ValueError, match="shoulder_base_m"):
        TrajectoryAdapter(shoulder_base_m=[0.0, 1.0])


def _random_axes_and_motions(seed: int, translation_m: float, n: int = 10):
    """Seeded (unit axis, rigid motion, pivot) triples: rotations of ~0.4 rad, translations of ``translation_m``."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    for _ in range(n):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.4, size=3)).as_matrix()
        T[:3, 3] = rng.normal(scale=translation_m, size=3)
        yield axis, T, rng.normal(scale=0.5, size=3)


def test_remove_roll_keeps_the_swing_and_the_pivot():
    from scipy.spatial.transform import Rotation

    from policies.adaptation import remove_roll

    for axis, T, pivot in _random_axes_and_motions(seed=9, translation_m=0.02):
        out = remove_roll(T, axis, pivot)
        np.testing.assert_allclose(
            out[:3, :3] @ axis, T[:3, :3] @ axis, atol=1e-12
        )  # the axis moves as before
        np.testing.assert_allclose(
            se3.transform_points(out, pivot[None]), se3.transform_points(T, pivot[None])
        )
        twist = Rotation.from_matrix(out[:3, :3].T @ T[:3, :3]).as_rotvec()  # what was removed
        np.testing.assert_allclose(np.cross(twist, axis), 0.0, atol=1e-9)
    # A pure roll about the axis is removed entirely.
    roll = rigid_motion(0.3 * np.array([0.0, 0.0, 1.0]), [0.0, 0.0, 0.0], np.array([0.1, 0.2, 0.0]))
    np.testing.assert_allclose(remove_roll(roll, [0.0, 0.0, 1.0], [0.1, 0.2, 0.0]), np.eye(4), atol=1e-12)


def test_remove_slide_keeps_the_rotation_and_the_motion_across_the_axis():
    from policies.adaptation import remove_slide

    for axis, T, pivot in _random_axes_and_motions(seed=11, translation_m=0.05):
        out = remove_slide(T, axis, pivot)
        np.testing.assert_array_equal(out[:3, :3], T[:3, :3])
        before = se3.transform_points(T, pivot[None])[0] - pivot
        after = se3.transform_points(out, pivot[None])[0] - pivot
        assert abs(after @ axis) < 1e-12  # nothing along the axis
        np.testing.assert_allclose(after, before - (before @ axis) * axis, atol=1e-12)  # all across it
    # A slide along the axis alone is removed entirely; a move across it is kept whole.
    np.testing.assert_allclose(
        remove_slide(rigid_motion([0, 0, 0], [0.08, 0, 0]), [1.0, 0, 0], [0.3, 0, 0]), np.eye(4), atol=1e-12
    )
    up = rigid_motion([0, 0, 0], [0.0, 0.0, 0.03])
    np.testing.assert_allclose(remove_slide(up, [1.0, 0, 0], [0.3, 0, 0]), up)


def _bands(offset_m: float, seed: int = 3, n: int = 96):
    """Two regions of interest of one still arm: the n uncovered points nearest the garment boundary, and n
    points cut ``offset_m`` further toward the shoulder (two frames whose boundary fell at different
    places); and the arm's axis there."""
    frame = SyntheticArmScene(seed=seed, torso=False).render(seed=1)
    est = TrajectoryAdapter(shoulder_base_m=frame.landmarks_base["shoulder"]).estimate_regions(
        frame.points_base
    )
    s = est.regions.axial_m
    idx = np.flatnonzero(np.isfinite(s) & est.regions.uncovered_mask)
    order = idx[np.argsort(-s[idx])]  # from the boundary toward the shoulder
    start = int(np.flatnonzero(s[order] <= s[order[0]] - offset_m)[0])
    return (
        frame.points_base[order[:n]],
        frame.points_base[order[start : start + n]],
        est.regions.axis_direction,
    )


def test_a_band_cut_further_along_a_still_arm_does_not_pass_for_motion():
    # Along a near-tube the centroids of two bands say where each was cut, not where the arm went. Started
    # from them, GICP can stay there and pass its own checks: here (one seeded case, as the simulator's
    # still-arm trials showed) 11 cm of motion on an arm that did not move. Aligned across the axis only,
    # the start is right and the estimate is not trusted. (GICP can still slide a band along itself from
    # there; the speed check below is what bounds such a jump.)
    first, second, axis = _bands(0.12)
    centre = first.mean(axis=0)

    def moved(T):
        return float(np.linalg.norm(se3.transform_points(T, centre[None])[0] - centre))

    full = ReferenceRegion(first).register(second)
    assert full.trusted and moved(full.T_current_reference) > 0.10
    lateral = ReferenceRegion(first, axis=axis).register(second)
    assert not lateral.trusted and moved(lateral.T_current_reference) == 0.0
    with pytest.raises(ValueError, match="axis"):
        ReferenceRegion(first, axis=np.zeros(3))


def test_a_jump_no_arm_makes_is_not_trusted_and_the_last_correction_is_held():
    scene = SyntheticArmScene(seed=7, torso=False)
    f0 = scene.render(seed=1)
    f1 = scene.render(T_base_motion=rigid_motion([0, 0, 0], [0.0, 0.0, 0.01]), seed=2)  # 1 cm in 17 ms
    leap = rigid_motion([0, 0, 0], [0.0, 0.0, 0.10])  # 10 cm one frame later: 5.4 m/s
    f2 = scene.render(T_base_motion=leap, seed=3)
    cfg = AdapterConfig(rho=1.0, max_region_speed_m_s=3.0, speed_slack_m=0.01)
    adapter = TrajectoryAdapter(shoulder_base_m=f0.landmarks_base["shoulder"], config=cfg)
    adapter.set_reference(f0.points_base, t_s=0.0)
    T1, d1 = adapter.correction(f1.points_base, t_s=1 / 60)
    assert d1["trusted"] and not d1["held"]
    T2, d2 = adapter.correction(f2.points_base, t_s=2 / 60)
    assert not d2["trusted"] and d2["held"] and "too fast" in d2["reason"]
    assert d2["registration"].trusted  # GICP itself found the leap fine: only its speed is refused
    np.testing.assert_allclose(T2, T1)  # held, not snapped back to the identity
    # The same leap 0.1 s later is an arm's speed (1 m/s): it is followed.
    T3, d3 = adapter.correction(f2.points_base, t_s=1 / 60 + 0.1)
    assert d3["trusted"], d3["reason"]
    assert T3[2, 3] == pytest.approx(0.10, abs=0.02)
    # Without times, or with the check off, nothing is refused for its speed.
    for config, t in ((cfg, None), (AdapterConfig(rho=1.0, max_region_speed_m_s=0.0), 2 / 60)):
        other = TrajectoryAdapter(shoulder_base_m=f0.landmarks_base["shoulder"], config=config)
        other.set_reference(f0.points_base, t_s=None if t is None else 0.0)
        other.correction(f1.points_base, t_s=None if t is None else 1 / 60)
        assert other.correction(f2.points_base, t_s=t)[1]["trusted"]
    # A new reference starts from the identity again.
    adapter.set_reference(f2.points_base, t_s=1.0)
    T4, _ = adapter.correction(np.zeros((0, 3)), t_s=1.02)
    np.testing.assert_array_equal(T4, np.eye(4))


def test_only_the_bound_and_the_trust_gate_may_be_overridden_at_run_time() -> None:
    from policies.adaptation import AdapterConfig

    base = AdapterConfig()
    assert base.with_overrides(None) is base and base.with_overrides({}) is base
    cfg = base.with_overrides({"rho": 0.25, "max_region_speed_m_s": 0})
    assert (cfg.rho, cfg.max_region_speed_m_s, cfg.speed_slack_m) == (0.25, 0.0, base.speed_slack_m)
    assert cfg.tau_m2 == base.tau_m2  # the rest as it was
    with pytest.raises(ValueError, match="tau_m2"):
        base.with_overrides({"tau_m2": 1e-2})
    with pytest.raises(ValueError, match="rho"):
        base.with_overrides({"rho": -1.0})
