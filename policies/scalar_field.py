"""The arm-centric diffused scalar field: one implicit heat step from the shoulder over the observed cloud.

``diffuse`` is the paper's construction, straight: the robust point-cloud Laplacian (``robust_laplacian``:
positive semi-definite cotangent Laplacian L and lumped mass M of local tangent-plane triangulations, so the
paper's (M - tau C) is (M + tau L) here) and one sparse LU solve of (M + tau L) u = M u0, u0 = 1 at the
source. ``tau`` has units of area (m^2): the field falls off over a length of about sqrt(tau).

``knn_heat_field`` is the run-time variant used by the 50 Hz adaptation loop: the same heat step on a
Gaussian-weighted k-nearest-neighbour graph Laplacian, scaled to approximate the same Laplace-Beltrami
operator, built from one KD-tree query and factorised once per frame (banded Cholesky after reverse
Cuthill-McKee). Nothing carries over between frames: each is a fresh sample of a fresh depth
image, so no two share points, and the graph, its ordering and its factor are the cloud's own. The
benchmark measures how far its regions of interest agree with the straightforward construction.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

# Smallest field value kept before taking logarithms (the heat step reaches ~1e-30 at short tau and 1 m).
_TINY = 1e-300


def _check_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected (N, 3), got {points.shape}")
    if points.shape[0] < 4:
        raise ValueError(f"points: need at least 4 points, got {points.shape[0]}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points: contains non-finite values")
    return points


def _check_source(source_index: int, n: int) -> int:
    index = int(source_index)
    if not 0 <= index < n:
        raise ValueError(f"source_index: expected 0..{n - 1}, got {source_index}")
    return index


def _check_tau(tau: float) -> float:
    tau = float(tau)
    if not np.isfinite(tau) or tau <= 0.0:
        raise ValueError(f"tau: expected a positive diffusion time (m^2), got {tau!r}")
    return tau


def robust_laplacian_matrices(
    points: np.ndarray, n_neighbors: int = 30
) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """(L, M) of ``robust_laplacian.point_cloud_laplacian``: L PSD (N, N), M lumped diagonal mass (N, N)."""
    import robust_laplacian

    points = _check_points(points)
    L, M = robust_laplacian.point_cloud_laplacian(points, n_neighbors=int(n_neighbors))
    return sp.csr_matrix(L), sp.csr_matrix(M)


def heat_step(L: sp.spmatrix, M: sp.spmatrix, source_index: int, tau: float) -> np.ndarray:
    """u_tau = (M + tau L)^-1 M u0 with u0 the indicator of ``source_index``. (N,) float64."""
    n = L.shape[0]
    if L.shape != (n, n) or M.shape != (n, n):
        raise ValueError(f"L and M: expected square (N, N) matrices of one size, got {L.shape} and {M.shape}")
    source_index = _check_source(source_index, n)
    tau = _check_tau(tau)
    A = (sp.csc_matrix(M) + tau * sp.csc_matrix(L)).tocsc()
    rhs = np.asarray(M[:, [source_index]].todense()).ravel()
    return spla.splu(A, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}).solve(rhs)


def diffuse(points: np.ndarray, source_index: int, tau: float) -> np.ndarray:
    """The implicit heat step from the point at ``source_index`` over the cloud: (N, 3) metres -> (N,).

    Built the straightforward way (robust Laplacian of the whole cloud, sparse LU), every call.
    """
    points = _check_points(points)
    source_index = _check_source(source_index, len(points))
    tau = _check_tau(tau)
    L, M = robust_laplacian_matrices(points)
    return heat_step(L, M, source_index, tau)


def _knn(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(distances (N, k+1), indices (N, k+1)) of every point's k nearest neighbours, itself first."""
    import small_gicp

    # small_gicp's compiled KD-tree answers the batch query about twice as fast as scipy's here (and as
    # fast as a compiled uniform-grid search tried instead: 1.0-1.3 ms against its 0.97 at 1024 points).
    idx, sq = small_gicp.KdTree(points).batch_knn_search(points, k + 1)
    return np.sqrt(np.asarray(sq)), np.asarray(idx, dtype=np.int64)


# What the k-NN truncation loses of the kernel's second moment, measured: on farthest-point-sampled planar
# patches it is 1 / 0.87 at k = 8 (the default; 0.91 would be the continuum cut at the k-th neighbour), so
# that L f / m = -Delta f there within a few per cent (tests/policies/test_scalar_field.py).
_KNN_GAIN = 1.15


def _knn_weights(points: np.ndarray, k: int, neighbors: tuple[np.ndarray, np.ndarray] | None):
    """Directed k-NN edges (rows, cols, weights) of the scaled Gaussian graph and the lumped mass (N,).

    For a surface sampled with area ``m`` per point (density rho = 1/m), the graph sum
    sum_j w_ij (f_j - f_i) with w_ij = exp(-|p_i - p_j|^2 / h^2) tends to (pi h^4 / 4) rho Delta f, so
    C_ij = 4 w_ij / (pi h^4 rho^2) gives the weak form m Delta f: the same quantity as robust_laplacian's
    L, which keeps tau's meaning (m^2) the same in both. Area per point from the k-NN disc, bandwidth h half
    the k-NN radius (the kernel is e^-4 at the cut), both per point and symmetrised per edge, so an edge's
    weight is the same from either end. Returns each undirected edge once: (i, j, weight).
    """
    n = len(points)
    dist, idx = _knn(points, k) if neighbors is None else neighbors
    dist, idx = np.asarray(dist)[:, 1:], np.asarray(idx)[:, 1:]
    kk = dist.shape[1]
    r_k = np.maximum(dist[:, -1], 1e-9)
    mass = np.pi * r_k**2 / (kk + 1)
    h2 = 0.25 * r_k**2
    h2_ij = 0.5 * (h2[:, None] + h2[idx])
    m_ij = 0.5 * (mass[:, None] + mass[idx])
    c = (4.0 * _KNN_GAIN / np.pi) * np.exp(-(dist**2) / h2_ij) * m_ij**2 / h2_ij**2
    rows = np.repeat(np.arange(n), kk)
    cols = idx.ravel()
    # The undirected graph: every edge found from either end, once (its weight is the same from both).
    # An edge found from both ends is kept from its lower end only; a dense mark table is cheaper than a
    # sort at these sizes.
    if n <= 4096:
        found = np.zeros((n, n), dtype=bool)
        found[rows, cols] = True
        keep = ~(found[cols, rows] & (rows > cols))
        return rows[keep], cols[keep], c.ravel()[keep], mass
    lo, hi = np.minimum(rows, cols), np.maximum(rows, cols)
    _, first = np.unique(lo * n + hi, return_index=True)
    return lo[first], hi[first], c.ravel()[first], mass


def knn_laplacian(
    points: np.ndarray, k: int = 8, *, neighbors: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[sp.csr_matrix, np.ndarray]:
    """A Gaussian k-NN graph Laplacian scaled to the weak Laplace-Beltrami operator, and the lumped mass.

    See ``_knn_weights`` for the scaling. ``neighbors`` = (distances (N, k+1), indices (N, k+1)) from a
    KD-tree query that includes the point itself. Returns (L (N, N) PSD CSR, m (N,) mass in m^2).
    """
    points = _check_points(points)
    n = len(points)
    rows, cols, w, mass = _knn_weights(points, k, neighbors)
    r = np.concatenate([rows, cols])
    c = np.concatenate([cols, rows])
    v = np.concatenate([w, w])
    degree = np.bincount(r, weights=v, minlength=n)
    L = sp.csr_matrix(
        (
            np.concatenate([-v, degree]),
            (np.concatenate([r, np.arange(n)]), np.concatenate([c, np.arange(n)])),
        ),
        shape=(n, n),
    )
    return L, mass


class KnnHeatField:
    """The run-time heat step: scaled k-NN graph Laplacian, one KD-tree query and one factorisation per cloud.

    ``field = KnnHeatField(points, tau); u = field.solve(source_index)``. (M + tau L) is symmetric positive
    definite and, on a limb-shaped cloud, has a narrow band once reordered by reverse Cuthill-McKee, so it is
    factorised by a banded Cholesky (LAPACK), faster here than a general sparse LU or an envelope Cholesky
    (measured: the band's blocked kernels beat the envelope's shorter inner products). The graph and its
    banded storage are built by compiled kernels (:mod:`numba`) straight from the k-NN query; the factor is
    kept, so more sources on the same cloud cost two triangular solves each. The weights are
    :func:`knn_laplacian`'s (the readable construction the tests compare this one with). (Run BLAS
    single-threaded: on a busy 2-core machine OpenBLAS's threads make this factorisation several times
    slower.)
    """

    def __init__(self, points: np.ndarray, tau: float, k: int = 8) -> None:
        import scipy.linalg as sla
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        points = _check_points(points)
        self.tau = _check_tau(tau)
        n = self.n = len(points)
        t0 = time.perf_counter_ns()
        dist, idx = _knn(points, k)
        t1 = time.perf_counter_ns()
        indptr, indices, data, self.mass = _heat_system(dist, idx, self.tau, _KNN_GAIN)
        t2 = time.perf_counter_ns()
        A = sp.csr_matrix((data, indices, indptr), shape=(n, n))
        self._perm = np.asarray(reverse_cuthill_mckee(A, symmetric_mode=True), dtype=np.int64)
        inv = np.empty(n, dtype=np.int64)
        inv[self._perm] = np.arange(n)
        t3 = time.perf_counter_ns()
        ab = _upper_band(indptr, indices, data, inv)
        self.bandwidth = ab.shape[0] - 1
        self._chol = sla.cholesky_banded(ab, lower=False, check_finite=False)
        # where the field's time went (wall-clock ms): k-NN query, graph, ordering, factorisation (+ solve)
        self.timings_ms = {
            "knn": (t1 - t0) / 1e6,
            "graph": (t2 - t1) / 1e6,
            "order": (t3 - t2) / 1e6,
            "factor": (time.perf_counter_ns() - t3) / 1e6,
        }
        self._inv = inv

    def solve(self, source_index: int) -> np.ndarray:
        import scipy.linalg as sla

        source_index = _check_source(source_index, self.n)
        t0 = time.perf_counter_ns()
        rhs = np.zeros(self.n)
        rhs[self._inv[source_index]] = self.mass[source_index]
        x = sla.cho_solve_banded((self._chol, False), rhs, check_finite=False)
        self.timings_ms["solve"] = (time.perf_counter_ns() - t0) / 1e6
        return x[self._inv]


# ------------------------------------------------------------------------------------ compiled kernels

_jit = numba.njit(cache=True, nogil=True)


@_jit
def _heat_system(
    dist: np.ndarray, idx: np.ndarray, tau: float, gain: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(M + tau L) of :func:`_knn_weights`' graph as CSR (indptr, indices, data) and the lumped mass (N,).

    ``dist``, ``idx`` (N, k+1): the k-NN query, each point itself first. Every undirected edge once (an edge
    found from both ends is kept from its lower end), then both directions and the diagonal, row by row.
    """
    n, k = dist.shape[0], dist.shape[1] - 1
    mass, h2 = np.empty(n), np.empty(n)
    for i in range(n):
        r_k = max(dist[i, k], 1e-9)
        mass[i] = np.pi * r_k**2 / (k + 1)
        h2[i] = 0.25 * r_k**2
    lo, hi, w = np.empty(n * k, np.int64), np.empty(n * k, np.int64), np.empty(n * k)
    m = 0
    for i in range(n):
        for a in range(1, k + 1):
            j = idx[i, a]
            if j < i and _lists(idx, j, i):
                continue  # found from j, its lower end, as well
            h2_ij = 0.5 * (h2[i] + h2[j])
            m_ij = 0.5 * (mass[i] + mass[j])
            d = dist[i, a]
            lo[m], hi[m] = i, j
            w[m] = (4.0 * gain / np.pi) * math.exp(-(d**2) / h2_ij) * m_ij**2 / h2_ij**2
            m += 1
    count = np.ones(n, np.int64)  # the diagonal
    degree = np.zeros(n)
    for e in range(m):
        count[lo[e]] += 1
        count[hi[e]] += 1
        degree[lo[e]] += w[e]
        degree[hi[e]] += w[e]
    indptr = np.zeros(n + 1, np.int64)
    indptr[1:] = np.cumsum(count)
    fill = indptr[:-1].copy()
    indices, data = np.empty(indptr[n], np.int64), np.empty(indptr[n])
    for i in range(n):
        indices[fill[i]], data[fill[i]] = i, mass[i] + tau * degree[i]
        fill[i] += 1
    for e in range(m):
        for a, b in ((lo[e], hi[e]), (hi[e], lo[e])):
            indices[fill[a]], data[fill[a]] = b, -tau * w[e]
            fill[a] += 1
    return indptr, indices, data, mass


@_jit
def _lists(idx: np.ndarray, j: int, i: int) -> bool:
    """Whether point j's neighbour list (row j of the k-NN query, itself first) holds i."""
    for b in range(1, idx.shape[1]):  # noqa: SIM110 (numba compiles no any() of a generator)
        if idx[j, b] == i:
            return True
    return False


@_jit
def _upper_band(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, inv: np.ndarray) -> np.ndarray:
    """The symmetric CSR matrix reordered by the permutation whose inverse is ``inv``, in LAPACK's upper
    banded storage (bandwidth + 1, N): ab[bw + p - q, q] = A'[p, q] for p <= q."""
    n = len(inv)
    bw = 0
    for i in range(n):
        for e in range(indptr[i], indptr[i + 1]):
            bw = max(bw, abs(inv[i] - inv[indices[e]]))
    ab = np.zeros((bw + 1, n))
    for i in range(n):
        p = inv[i]
        for e in range(indptr[i], indptr[i + 1]):
            q = inv[indices[e]]
            if p <= q:
                ab[bw + p - q, q] += data[e]
    return ab


def knn_heat_field(points: np.ndarray, source_index: int, tau: float, k: int = 8) -> np.ndarray:
    """The heat step on the scaled k-NN graph Laplacian (the run-time variant of :func:`diffuse`). (N,)."""
    return KnnHeatField(points, tau, k).solve(source_index)


def distance_like(u: np.ndarray, tau: float, source_index: int) -> np.ndarray:
    """Varadhan's transform sqrt(tau) * log(u_source / u): about the geodesic distance (m) from the source
    for short tau; 0 at the source, increasing away from it. (N,) -> (N,)."""
    u = np.asarray(u, dtype=np.float64)
    if u.ndim != 1:
        raise ValueError(f"u: expected (N,), got {u.shape}")
    tau = _check_tau(tau)
    source_index = _check_source(source_index, len(u))
    ref = max(float(u[source_index]), _TINY)
    return np.sqrt(tau) * (np.log(ref) - np.log(np.maximum(u, _TINY)))


def rank_normalise(u: np.ndarray) -> np.ndarray:
    """Ranks scaled to [0, 1] (1 = largest value, at the source), ties averaged. (N,) -> (N,)."""
    u = np.asarray(u, dtype=np.float64)
    if u.ndim != 1 or len(u) < 2:
        raise ValueError(f"u: expected (N,) with N >= 2, got {u.shape}")
    from scipy.stats import rankdata

    return (rankdata(u, method="average") - 1.0) / (len(u) - 1.0)
