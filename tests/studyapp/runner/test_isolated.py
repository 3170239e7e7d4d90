"""Inference in its own process gives exactly the in-process policy's chunk for the same seed and observation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from studyapp.runner.isolated import ProcessPolicy
from studyapp.runner.methods import BUNDLED_DIR, PolicyAdapter

CKPT = BUNDLED_DIR / "dp3.pt"


@pytest.mark.skipif(not CKPT.is_file(), reason="no bundled dp3 checkpoint")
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
