"""Exact farthest-point sampling, compiled: the same points as open3d's greedy sampler, a fraction of the work.

The greedy sampler (start at point 0; each step take the point farthest from those taken, the lowest index
among equals; stop when only duplicates are left) updates every point's distance at every step: M x N
distance evaluations. Here the points are first grouped into small spatial buckets (runs of a Z-order
curve); a bucket
whose bounding box is no closer to the newly taken point than the bucket's current farthest distance cannot
change, and is skipped (its box's distance is a lower bound of every member's, computed with the same
rounding: each axis gap is <= that member's, so the skip is exact). The distances and the tie-breaking are
open3d's (``PointCloud::FarthestPointDownSample``): squared distances (dx^2 + dy^2) + dz^2 in float64, the
first index wins a tie. :func:`policies.preprocess.farthest_point_sample` is the one caller.
"""

from __future__ import annotations

import numba
import numpy as np

_LEAF_POINTS = 32

_jit = numba.njit(cache=True, nogil=True)


@_jit
def _buckets(points: np.ndarray, leaf: int) -> tuple[np.ndarray, np.ndarray]:
    """Buckets of ``leaf`` points consecutive along a Z-order (Morton) curve, which keeps each compact:
    (order (N,) point indices grouped by bucket, bounds (B + 1,): bucket b is order[bounds[b] : bounds[b + 1]]).
    """
    n = len(points)
    lo = np.empty(3)
    scale = np.empty(3)
    for a in range(3):
        lo[a] = points[:, a].min()
        span = points[:, a].max() - lo[a]
        scale[a] = 1023.0 / span if span > 0 else 0.0
    code = np.empty(n, np.int64)
    for i in range(n):
        c = 0
        for a in range(3):
            q = int((points[i, a] - lo[a]) * scale[a])
            for bit in range(10):  # interleave the 10 bits of each axis
                c |= ((q >> bit) & 1) << (3 * bit + a)
        code[i] = c
    order = np.argsort(code, kind="mergesort")
    bounds = np.append(np.arange(0, n, leaf), n)
    return order, bounds


@_jit
def farthest_point_order(points: np.ndarray, num_points: int) -> np.ndarray:
    """Indices of the greedy farthest-point sample of ``points`` (N, 3) float64, in the order taken, starting
    at index 0; fewer than ``num_points`` when only duplicates of taken points are left. (K,) int64."""
    n = len(points)
    order, bounds = _buckets(points, _LEAF_POINTS)
    nb = len(bounds) - 1
    pts = points[order]  # bucket-contiguous copy
    dist = np.full(n, np.inf)
    lo = np.empty((nb, 3))
    hi = np.empty((nb, 3))
    far = np.full(nb, np.inf)  # each bucket's largest distance to the taken points
    far_at = np.empty(nb, np.int64)  # and the lowest original index that has it
    for b in range(nb):
        for a in range(3):
            lo[b, a] = pts[bounds[b] : bounds[b + 1], a].min()
            hi[b, a] = pts[bounds[b] : bounds[b + 1], a].max()
        far_at[b] = order[bounds[b] : bounds[b + 1]].min()
    taken = np.empty(num_points, np.int64)
    nxt = 0
    for t in range(num_points):
        taken[t] = nxt
        s0, s1, s2 = points[nxt, 0], points[nxt, 1], points[nxt, 2]
        for b in range(nb):
            if far[b] <= 0.0:
                continue  # every member already taken (or a duplicate of one)
            g0 = max(lo[b, 0] - s0, 0.0, s0 - hi[b, 0])
            g1 = max(lo[b, 1] - s1, 0.0, s1 - hi[b, 1])
            g2 = max(lo[b, 2] - s2, 0.0, s2 - hi[b, 2])
            if (g0 * g0 + g1 * g1) + g2 * g2 >= far[b]:
                continue  # no member is closer to the new point than to those taken before
            best, best_at = -1.0, n
            for e in range(bounds[b], bounds[b + 1]):
                d0, d1, d2 = pts[e, 0] - s0, pts[e, 1] - s1, pts[e, 2] - s2
                d = (d0 * d0 + d1 * d1) + d2 * d2
                if d < dist[e]:
                    dist[e] = d
                if dist[e] > best or (dist[e] == best and order[e] < best_at):
                    best, best_at = dist[e], order[e]
            far[b], far_at[b] = best, best_at
        best, nxt = 0.0, -1
        for b in range(nb):
            if far[b] > best or (far[b] == best and best > 0.0 and far_at[b] < nxt):
                best, nxt = far[b], far_at[b]
        if nxt < 0:  # only duplicates of taken points remain
            return taken[: t + 1]
    return taken
