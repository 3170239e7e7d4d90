"""The Fig. 6 metrics: zero for a frame against itself, growing with a misregistration."""

from __future__ import annotations

import numpy as np
import pytest

from hardware.sim.synthetic_arm import SyntheticArmScene
from policies.tau_study import matched_scalar_rmse, symmetric_nn_rmse, tau_metrics


@pytest.fixture(scope="module")
def frame():
    return SyntheticArmScene(seed=4, torso=False).render(seed=2)


def _src(frame) -> int:
    return int(np.argmin(np.linalg.norm(frame.points_base - frame.landmarks_base["shoulder"], axis=1)))


def test_helpers():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 3))
    assert symmetric_nn_rmse(a, a) == 0.0
    assert symmetric_nn_rmse(a, a + np.array([0.01, 0.0, 0.0])) == pytest.approx(0.01, rel=0.05)
    assert np.isnan(symmetric_nn_rmse(a, np.zeros((0, 3))))
    v = rng.random(50)
    assert matched_scalar_rmse(a, v, a, v) == 0.0
    assert matched_scalar_rmse(a, v, a, v + 0.1) == pytest.approx(0.1)


@pytest.mark.parametrize("field", ["robust", "knn"])
def test_a_frame_against_itself_scores_zero(frame, field):
    m = tau_metrics(frame.points_base, _src(frame), frame.points_base, _src(frame), 1e-3, field_method=field)
    assert m.registration.trusted
    assert m.registration_rmse_m < 1e-6
    assert m.scalar_rmse < 1e-9


def test_a_resampled_moved_frame_scores_above_zero_and_in_range(frame):
    scene = SyntheticArmScene(seed=4, torso=False)
    moved = scene.render(
        T_base_motion=np.array([[1, 0, 0, 0.01], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), seed=3
    )
    m = tau_metrics(frame.points_base, _src(frame), moved.points_base, _src(moved), 1e-3)
    # Independent samplings at ~1 cm spacing: a few millimetres of residual, ranks close but not equal.
    assert 0.001 < m.registration_rmse_m < 0.015
    assert 0.0 < m.scalar_rmse < 0.2
