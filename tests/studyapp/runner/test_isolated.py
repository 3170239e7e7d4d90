"""Inference in its own process gives exactly the in-process policy's chunk for the same seed and observation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studyapp.runner.isolated import ProcessPolicy
from studyapp.runner.methods import BUNDLED_DIR, PolicyAdapter

CKPT = BUNDLED_DIR / "dp3.pt"


def test_process_policy_matches_in_process_policy() -> None:
    import torch

    from policies.policy import Policy

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    points = rng.uniform((0.3, -0.2, -0.1), (0.9, 0.7, 0.5), (3000, 3)).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = (0.7, 0.1, 0.4)
    local = PolicyAdapter(Policy.load(Path(CKPT), seed=3))
    remote = ProcessPolicy(str(CKPT), "dp3", seed=3)
    try:
        for p in (local, remote):
            p.reset(5)
        a, b = local.predict_poses(points, T), remote.predict_poses(points, T)
        assert a.shape == (8, 4, 4)
        np.testing.assert_allclose(a, b, atol=1e-5)
        with pytest.raises(RuntimeError, match="inference process"):
            remote.predict_poses(
                np.zeros((0, 3), np.float32), T
            )  # an empty cloud: the child's error surfaces
    finally:
        remote.close()
    assert not remote._proc.is_alive()


def _wait_for_fresh(adapter, points, timeout_s: float = 20.0, t_s: float | None = None):
    """Call ``correction`` like the control loop does, tick after tick, until a fresh result comes back."""
    import time

    end = time.perf_counter() + timeout_s
    while time.perf_counter() < end:
        T, diag = adapter.correction(points, t_s=t_s)
        if diag["fresh"]:
            return T, diag
        time.sleep(0.002)
    raise AssertionError("no fresh correction")


def test_process_adapter_matches_the_in_process_adapter_and_never_mixes_references() -> None:
    from hardware.sim.synthetic_arm import SyntheticArmScene, rigid_motion
    from policies.adaptation import TrajectoryAdapter
    from studyapp.runner.isolated import ProcessAdapter

    scene = SyntheticArmScene(seed=8, torso=False)
    f0 = scene.render(seed=1)
    f1 = scene.render(T_base_motion=rigid_motion([0, 0, 0], [0.01, 0, 0]), seed=2)
    f2 = scene.render(T_base_motion=rigid_motion([0, 0, 0], [0.0, 0.0, 0.015]), seed=3)
    shoulder = f0.landmarks_base["shoulder"]
    local = TrajectoryAdapter(shoulder_base_m=shoulder)
    remote = ProcessAdapter(niceness=0).start_trial(shoulder)
    try:
        local.set_reference(f0.points_base)
        remote.set_reference(f0.points_base)
        # Before the child has answered, the correction is the identity and not fresh: it never blocks.
        T, diag = remote.correction(f1.points_base)
        assert not diag["fresh"] and diag["async"]
        np.testing.assert_array_equal(T, np.eye(4))
        # the first correction is the newest cloud the child has, the reference itself, against itself
        T_first, _ = _wait_for_fresh(remote, f1.points_base)
        np.testing.assert_allclose(T_first, np.eye(4), atol=1e-9)
        T_remote, diag = _wait_for_fresh(remote, f1.points_base)
        T_local, diag_local = local.correction(f1.points_base)
        np.testing.assert_allclose(T_remote, T_local, atol=1e-9)
        assert diag["trusted"] == diag_local["trusted"] and diag["compute_ms"] > 0 and diag["age_ms"] > 0
        # the same result is returned again (not fresh) until a new cloud has been registered
        T_again, diag_again = remote.correction(f1.points_base)
        assert not diag_again["fresh"]
        np.testing.assert_array_equal(T_again, T_remote)

        # A new chunk's reference: a correction still in flight against the old one is dropped; the child
        # registers the newest frame it has to the new reference at once, then each new frame to it.
        remote.correction(f2.points_base)  # in flight against f0
        remote.set_reference(f2.points_base)
        T, diag = remote.correction(f2.points_base)
        assert not diag["fresh"]
        np.testing.assert_array_equal(T, np.eye(4))
        T_switch, _ = _wait_for_fresh(remote, f2.points_base)
        # the child's steps, in the child's order: the frame in flight, then the cloud of the chunk (not
        # announced by observe(), so announced by set_reference), which is also the newest it has
        local.correction(f2.points_base)
        e2 = local.estimate_regions(f2.points_base)
        local.correction_for(e2)
        local.set_reference(estimate=e2)
        np.testing.assert_allclose(T_switch, local.correction_for(e2)[0], atol=1e-9)
        T_new, _ = _wait_for_fresh(remote, f1.points_base)
        e1 = local.estimate_regions(f1.points_base)
        np.testing.assert_allclose(T_new, local.correction_for(e1)[0], atol=1e-9)
        assert np.linalg.norm(T_new[:3, 3]) > 0.005  # f1 really moved against f2

        # observe(): a chunk's observation, registered like a frame while the network samples; its regions
        # become the reference when the chunk arrives, and the newest frame (that observation) is registered
        # to it at once
        remote.observe(f0.points_base)
        T_seen, _ = _wait_for_fresh(remote, f1.points_base)
        e0 = local.estimate_regions(f0.points_base)
        np.testing.assert_allclose(T_seen, local.correction_for(e0)[0], atol=1e-9)  # f0 against f2
        remote.set_reference(f0.points_base)
        T_switch, _ = _wait_for_fresh(remote, f1.points_base)
        local.set_reference(estimate=e0)
        np.testing.assert_allclose(T_switch, local.correction_for(e0)[0], atol=1e-9)
        assert np.linalg.norm(T_switch[:3, 3]) < 1e-3  # a cloud against itself
        # then a new frame (the same points, a new camera frame), f1, against f0
        T_next, _ = _wait_for_fresh(remote, f1.points_base.copy())
        np.testing.assert_allclose(T_next, local.correction(f1.points_base)[0], atol=1e-9)

        # a fresh trial starts from a fresh adapter in the child
        remote.start_trial(shoulder)
        T, diag = remote.correction(f1.points_base)
        np.testing.assert_array_equal(T, np.eye(4))
        T, diag = _wait_for_fresh(remote, f1.points_base)  # no reference yet: this cloud becomes it
        np.testing.assert_array_equal(T, np.eye(4))
        assert diag["reason"] == "reference set"
        # the child's errors surface as the runner's own
        remote.set_reference(np.full((50, 3), np.nan))
        with pytest.raises(RuntimeError, match="adaptation process"):
            _wait_for_fresh(remote, f1.points_base)
    finally:
        remote.close()
    assert not remote._proc.is_alive()


def test_the_clouds_times_reach_the_childs_speed_check() -> None:
    # A region leaping 10 cm in one 17 ms frame is refused in the child as in-process: the times go along.
    from hardware.sim.synthetic_arm import SyntheticArmScene, rigid_motion
    from policies.adaptation import AdapterConfig
    from studyapp.runner.isolated import ProcessAdapter

    scene = SyntheticArmScene(seed=7, torso=False)
    f0 = scene.render(seed=1)
    f1 = scene.render(T_base_motion=rigid_motion([0, 0, 0], [0.0, 0.0, 0.01]), seed=2)
    f2 = scene.render(T_base_motion=rigid_motion([0, 0, 0], [0.0, 0.0, 0.10]), seed=3)
    remote = ProcessAdapter(AdapterConfig(rho=1.0), niceness=0).start_trial(f0.landmarks_base["shoulder"])
    try:
        remote.observe(f0.points_base, t_s=0.0)
        remote.set_reference(f0.points_base)
        _wait_for_fresh(remote, f1.points_base, t_s=1 / 60)  # the reference against itself comes first
        T1, d1 = _wait_for_fresh(remote, f1.points_base, t_s=1 / 60)
        assert d1["trusted"] and T1[2, 3] > 0.005
        T2, d2 = _wait_for_fresh(remote, f2.points_base, t_s=2 / 60)
        assert not d2["trusted"] and d2["held"] and "too fast" in d2["reason"]
        np.testing.assert_allclose(T2, T1)
        T3, d3 = _wait_for_fresh(remote, f2.points_base.copy(), t_s=0.2)  # the same leap, at an arm's speed
        assert d3["trusted"] and T3[2, 3] > 0.08
    finally:
        remote.close()
