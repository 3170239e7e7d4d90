"""The diffused scalar field: the heat step's invariants, the sign convention, and the run-time variant."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.stats import spearmanr

from hardware.sim.synthetic_arm import SensorConfig, SyntheticArmScene, farthest_point_indices
from policies.scalar_field import (
    KnnHeatField,
    diffuse,
    distance_like,
    heat_step,
    knn_heat_field,
    knn_laplacian,
    rank_normalise,
    robust_laplacian_matrices,
)


@pytest.fixture(scope="module")
def arm_frame():
    return SyntheticArmScene(seed=2, torso=False).render(seed=5)


@pytest.fixture(scope="module")
def plane():
    rng = np.random.default_rng(0)
    dense = np.c_[rng.uniform(0, 0.3, (12000, 2)), np.zeros(12000)]
    return dense[farthest_point_indices(dense, 900, rng)]


def _source(frame) -> int:
    return int(np.argmin(np.linalg.norm(frame.points_base - frame.landmarks_base["shoulder"], axis=1)))


def _second_moment_laplacian(points, L, mass):
    """Per point: (L f_i)_i / m_i for f_i = |x - p_i|^2 (Delta f_i = 4, gradient zero at p_i)."""
    C = -L.tocoo()
    off = C.row != C.col
    d2 = np.sum((points[C.row[off]] - points[C.col[off]]) ** 2, axis=1)
    return -np.bincount(C.row[off], weights=C.data[off] * d2, minlength=len(points)) / mass


def test_robust_laplacian_is_psd_with_lumped_mass(arm_frame):
    L, M = robust_laplacian_matrices(arm_frame.points_base)
    x = np.random.default_rng(1).normal(size=L.shape[0])
    assert x @ (L @ x) > 0  # positive semi-definite: the paper's (M - tau C) is (M + tau L) here
    np.testing.assert_allclose(L @ np.ones(L.shape[0]), 0.0, atol=1e-10)
    assert (M - sp.diags(M.diagonal())).nnz == 0 and np.all(M.diagonal() > 0)


def test_heat_step_conserves_heat_and_peaks_at_the_source(arm_frame):
    pts = arm_frame.points_base
    src = _source(arm_frame)
    L, M = robust_laplacian_matrices(pts)
    u = heat_step(L, M, src, 1e-3)
    # 1^T (M + tau L) u = 1^T M u0 and 1^T L = 0: the implicit step neither makes nor loses heat.
    assert float(M.diagonal() @ u) == pytest.approx(float(M.diagonal()[src]), rel=1e-9)
    assert int(np.argmax(u)) == src
    assert np.all(u > -1e-12)


@pytest.mark.parametrize("field", ["robust", "knn"])
def test_field_decreases_along_the_arm_and_follows_geodesic_distance(arm_frame, field):
    pts, src, tau = arm_frame.points_base, _source(arm_frame), 1e-3
    u = diffuse(pts, src, tau) if field == "robust" else knn_heat_field(pts, src, tau)
    assert int(np.argmax(u)) == src
    arm = arm_frame.uncovered_arm_mask
    s = arm_frame.arm_s_m[arm]
    assert spearmanr(u[arm], s).statistic < -0.95
    # Short diffusion: Varadhan's transform grows about one metre per metre along the arm.
    phi = distance_like(u, tau, src)
    far = s > 0.08
    slope = np.polyfit(s[far], phi[arm][far], 1)[0]
    assert 0.8 < slope < 1.35


def test_knn_laplacian_is_a_scaled_laplace_beltrami(plane):
    L, m = knn_laplacian(plane, 8)
    np.testing.assert_allclose((L - L.T).toarray(), 0.0, atol=1e-15)
    np.testing.assert_allclose(L @ np.ones(len(plane)), 0.0, atol=1e-12)
    assert np.linalg.eigvalsh(L.toarray()).min() > -1e-10
    inner = np.all((plane[:, :2] > 0.06) & (plane[:, :2] < 0.24), axis=1)
    # The weak form: L f = -m Delta f, the same convention and scale as robust_laplacian's.
    lap_knn = np.median(_second_moment_laplacian(plane, L, m)[inner])
    Lr, Mr = robust_laplacian_matrices(plane)
    lap_robust = np.median(_second_moment_laplacian(plane, Lr, Mr.diagonal())[inner])
    assert lap_knn == pytest.approx(-4.0, rel=0.05)
    assert lap_robust == pytest.approx(-4.0, rel=0.05)
    assert m.sum() == pytest.approx(0.09, rel=0.1)  # the patch's area


def test_banded_cholesky_matches_a_sparse_lu(arm_frame):
    pts, src = arm_frame.points_base, _source(arm_frame)
    for tau in (1e-4, 1e-2):
        L, m = knn_laplacian(pts, 8)
        rhs = np.zeros(len(pts))
        rhs[src] = m[src]
        u_lu = spla.splu((sp.diags(m) + tau * L).tocsc()).solve(rhs)
        field = KnnHeatField(pts, tau, 8)
        np.testing.assert_allclose(field.solve(src), u_lu, rtol=1e-8, atol=1e-14)
        assert field.bandwidth < len(pts) // 4  # the reordering found a narrow band


def test_rank_normalise():
    r = rank_normalise(np.array([0.3, 5.0, -1.0, 0.3]))
    np.testing.assert_allclose(r, [0.5, 1.0, 0.0, 0.5])


def test_arguments_are_checked(arm_frame):
    pts = arm_frame.points_base
    with pytest.raises(ValueError, match=r"expected \(N, 3\)"):
        diffuse(pts[:, :2], 0, 1e-3)
    with pytest.raises(ValueError, match="source_index"):
        diffuse(pts, len(pts), 1e-3)
    with pytest.raises(ValueError, match="tau"):
        knn_heat_field(pts, 0, 0.0)
    small = SyntheticArmScene(seed=2, sensor=SensorConfig(num_points=64)).render(seed=1).points_base
    assert diffuse(small, 0, 1e-3).shape == (64,)


def test_the_run_time_field_reports_where_its_time_went(arm_frame):
    field = KnnHeatField(arm_frame.points_base, 1e-3, 8)
    field.solve(_source(arm_frame))
    assert set(field.timings_ms) == {"knn", "graph", "order", "factor", "solve"}
    assert all(v >= 0 for v in field.timings_ms.values())
