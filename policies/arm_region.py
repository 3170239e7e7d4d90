"""The uncovered arm region U and the region of interest R, read off the diffused scalar field.

The field's distance-like transform phi (about the geodesic distance from the shoulder) grows along the
uncovered arm in step with the distance travelled along the arm axis. The extraction:

1. the shoulder cap (near the source) and the first rings past it: a cylinder is fitted to them, which
   gives the arm's axis and radius where it leaves the shoulder;
2. a walk outward in shells of phi: each shell's points that are *continuous* in the field (phi as the
   axial advance predicts, allowing for the level sets' curl near the source) and *smooth* in shape (on the
   arm's radius, within the tube) form the next ring, which refits the tube (centre, radius; the axis
   through the last ring centres). Garment breaks both: the sleeve is reached only across its floating
   rim, so its field arrives late, and its surface lies outside the arm's radius; folds and wrinkles ruffle
   it; the garment body and the torso lie off the axis. The walk ends at the first shell without such a
   continuation (the garment boundary);
3. the arm's end is settled in thin slices along the tube (the last ring spreads over a shell or two of
   phi), and U is every point on the tube of the ring polyline up to there, plus the cap.

R is the ``roi_size`` points of U furthest along the axis (arc length along the ring polyline): the
outermost uncovered points next to the garment boundary.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numba
import numpy as np


@dataclass(frozen=True, kw_only=True)
class ArmRegionConfig:
    """Parameters of the walk (lengths in metres; phi is in metres too)."""

    roi_size: int = 96
    shell_m: float = 0.02
    cap_m: float = 0.10
    tube_radius_m: float = 0.085
    back_m: float = 0.03
    continuity_tol_m: float = 0.016
    radial_margin_m: float = 0.008
    min_shell_fraction: float = 0.5
    min_shell_points: int = 2
    patience: int = 1
    max_length_m: float = 0.9
    axis_window: int = 4
    init_m: float = 0.06
    radius_stiffness: float = 2.0
    inner_margin_m: float = 0.02
    slice_m: float = 0.008
    end_search_m: float = 0.12

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("roi_size", "min_shell_points", "patience", "axis_window"):
                if int(value) != value or int(value) < (1 if f.name == "roi_size" else 0):
                    raise ValueError(
                        f"{f.name}: expected a non-negative integer (>= 1 for roi_size), got {value!r}"
                    )
                object.__setattr__(self, f.name, int(value))
                continue
            value = float(value)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(
                    f"{f.name}: expected a positive finite number, got {getattr(self, f.name)!r}"
                )
            object.__setattr__(self, f.name, value)
        if not 0 < self.min_shell_fraction <= 1:
            raise ValueError(
                f"min_shell_fraction: expected a fraction in (0, 1], got {self.min_shell_fraction}"
            )
        if self.axis_window < 3:
            raise ValueError(f"axis_window: expected at least 3 ring centres, got {self.axis_window}")


_DEFAULT_CONFIG = ArmRegionConfig()


@dataclass(frozen=True)
class ArmRegions:
    """U and R of one cloud, with the walk's axis estimate.

    ``uncovered_mask`` (N,) bool; ``roi_indices`` (K,) int, K <= roi_size, ordered outermost first;
    ``axis_points`` (S, 3) the walk's ring centres (on the estimated axis) from the shoulder;
    ``axis_direction`` (3,) the arm axis at the ROI (pointing away from the shoulder); ``axial_m`` (N,) arc
    length along the ring polyline (NaN outside U); ``shoulder_direction`` (3,) the axis fitted where the
    arm leaves the shoulder (None if that fit failed): a good ``direction_hint`` for the next frame.
    ``boundary_reached``: the walk ended where the arm stops (continuity broken, or no more tube points),
    not at ``max_length_m``. ``complete`` is False when U held fewer than roi_size points or the walk never
    found the arm's end.
    """

    uncovered_mask: np.ndarray
    roi_indices: np.ndarray
    axis_points: np.ndarray
    axis_direction: np.ndarray
    axial_m: np.ndarray
    boundary_reached: bool
    complete: bool
    shoulder_direction: np.ndarray | None = None


# ------------------------------------------------------------------------------------ compiled steps
# The walk is sequential (each ring refits the tube the next shell is judged by) and works on rings of tens
# of points, where numpy's per-call overhead, not arithmetic, is the cost: its steps are compiled (numba,
# nopython, cached on disk beside this module; NUMBA_DISABLE_JIT=1 runs the very same code as plain Python,
# for a debugger). Sums run in index order; results agree with numpy's to rounding.

_jit = numba.njit(cache=True, nogil=True)


@_jit
def _unit(v: np.ndarray) -> np.ndarray:
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return v / n if n > 1e-12 else v.copy()


@_jit
def _plane_basis(d: np.ndarray) -> np.ndarray:
    """(3, 2): two unit columns e1, e2 spanning the plane normal to unit ``d``."""
    if abs(d[0]) < 0.9:  # a = x: e1 = a - (a . d) d
        a0, a1, a2 = 1.0 - d[0] * d[0], -d[0] * d[1], -d[0] * d[2]
    else:  # a = y
        a0, a1, a2 = -d[1] * d[0], 1.0 - d[1] * d[1], -d[1] * d[2]
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    E = np.empty((3, 2))
    E[0, 0], E[1, 0], E[2, 0] = a0 / n, a1 / n, a2 / n
    E[0, 1] = d[1] * E[2, 0] - d[2] * E[1, 0]
    E[1, 1] = d[2] * E[0, 0] - d[0] * E[2, 0]
    E[2, 1] = d[0] * E[1, 0] - d[1] * E[0, 0]
    return E


@_jit
def _in_plane(points: np.ndarray, centre: np.ndarray, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates (x, y) of ``points - centre`` along E's two columns. (m, 3) -> (m,), (m,)."""
    m = len(points)
    x, y = np.empty(m), np.empty(m)
    for i in range(m):
        r0, r1, r2 = points[i, 0] - centre[0], points[i, 1] - centre[1], points[i, 2] - centre[2]
        x[i] = r0 * E[0, 0] + r1 * E[1, 0] + r2 * E[2, 0]
        y[i] = r0 * E[0, 1] + r1 * E[1, 1] + r2 * E[2, 1]
    return x, y


@_jit
def _axial_radial(points: np.ndarray, centre: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance along the axis (centre, d) and from it, per point. (m, 3) -> (m,), (m,)."""
    m = len(points)
    along, radial = np.empty(m), np.empty(m)
    for i in range(m):
        r0, r1, r2 = points[i, 0] - centre[0], points[i, 1] - centre[1], points[i, 2] - centre[2]
        a = r0 * d[0] + r1 * d[1] + r2 * d[2]
        along[i] = a
        radial[i] = math.sqrt(max(r0 * r0 + r1 * r1 + r2 * r2 - a * a, 0.0))
    return along, radial


@_jit
def _median(x: np.ndarray) -> float:
    """np.median of a finite (m,) array, m >= 1."""
    s = np.sort(x)
    half = len(s) // 2
    return s[half] if len(s) % 2 else (s[half - 1] + s[half]) / 2


@_jit
def _quantile(x: np.ndarray, q: float) -> float:
    """np.quantile(x, q) with its default 'linear' method and its arithmetic. x (m,), m >= 1."""
    s = np.sort(x)
    n = len(s)
    v = (n - 1) * q
    lo = math.floor(v)
    if lo >= n - 1:
        return s[n - 1]
    g = v - lo
    diff = s[lo + 1] - s[lo]
    return s[lo + 1] - diff * (1 - g) if g >= 0.5 else s[lo] + diff * g


@_jit
def _low_offset(residual: np.ndarray) -> float:
    """A ring's 10th-percentile field residual (the order statistic, not interpolated)."""
    return np.sort(residual)[len(residual) // 10]


@_jit
def _det3(A: np.ndarray) -> float:
    return (
        A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
        - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
        + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0])
    )


@_jit
def _circle_fit(points: np.ndarray, d: np.ndarray, trim: int) -> tuple[bool, np.ndarray, float]:
    """Trimmed Kasa circle fit of points projected on the plane normal to ``d``.

    Returns (ok, centre (3,), radius); not ok when there are too few points or the fit degenerates.
    """
    m = len(points)
    mean = points.sum(axis=0) / m
    if m < 6:
        return False, mean, 0.0
    E = _plane_basis(d)
    x, y = _in_plane(points, mean, E)
    rhs = x * x + y * y
    inl = np.ones(m, dtype=np.bool_)
    a = b = r = 0.0
    for _ in range(trim + 1):
        AtA, Atb = np.zeros((3, 3)), np.zeros(3)
        for i in range(m):
            if inl[i]:
                f = (2.0 * x[i], 2.0 * y[i], 1.0)
                for j in range(3):
                    Atb[j] += f[j] * rhs[i]
                    for k in range(3):
                        AtA[j, k] += f[j] * f[k]
        if abs(_det3(AtA)) < 1e-18:
            return False, mean, 0.0
        a, b, c = np.linalg.solve(AtA, Atb)
        r2 = c + a * a + b * b
        if not math.isfinite(r2) or r2 <= 0:
            return False, mean, 0.0
        r = math.sqrt(r2)
        dev = np.abs(np.sqrt((x - a) ** 2 + (y - b) ** 2) - r)
        scale = max(2.5 * 1.4826 * _median(dev[inl]), 0.004)
        new = dev < scale
        if np.count_nonzero(new) < 6 or np.all(new == inl):
            break
        inl = new
    return True, mean + E[:, 0] * a + E[:, 1] * b, r


@_jit
def _cylinder_residual(
    points: np.ndarray, c: np.ndarray, d: np.ndarray, r: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance to the axis minus the radius (m,), axial position (m,), unit radial direction (m, 3)."""
    m = len(points)
    res, along, u = np.empty(m), np.empty(m), np.empty((m, 3))
    for i in range(m):
        r0, r1, r2 = points[i, 0] - c[0], points[i, 1] - c[1], points[i, 2] - c[2]
        a = r0 * d[0] + r1 * d[1] + r2 * d[2]
        f0, f1, f2 = r0 - a * d[0], r1 - a * d[1], r2 - a * d[2]
        dist = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2) + 1e-12
        res[i], along[i] = dist - r, a
        u[i, 0], u[i, 1], u[i, 2] = f0 / dist, f1 / dist, f2 / dist
    return res, along, u


@_jit
def _cylinder_fit(
    points: np.ndarray, c0: np.ndarray, d0: np.ndarray, r0: float, iterations: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt fit of a cylinder to points: (point on axis near their centroid, direction, radius).

    Residual: distance to the axis minus the radius. Parameters: the axis point moved in the plane normal
    to d, the axis tilted (d + t1 e1 + t2 e2, renormalised) and the radius; analytic Jacobian (a tilt
    moves the axis at axial position a by a t).
    """
    c, d, r = c0.copy(), _unit(d0), r0
    damping = 1e-3
    res, along, u = _cylinder_residual(points, c, d, r)
    cost = res @ res
    m = len(points)
    J = np.empty((m, 5))
    for _ in range(iterations):
        E = _plane_basis(d)
        ue = u @ E
        for i in range(m):
            J[i, 0], J[i, 1] = -ue[i, 0], -ue[i, 1]
            J[i, 2], J[i, 3] = -along[i] * ue[i, 0], -along[i] * ue[i, 1]
            J[i, 4] = -1.0
        H = J.T @ J
        A = H.copy()
        for j in range(5):
            A[j, j] += damping * (H[j, j] + 1e-12)
        delta = np.linalg.solve(A, -(J.T @ res))
        c_t = c + E[:, 0] * delta[0] + E[:, 1] * delta[1]
        d_t = _unit(d + E[:, 0] * delta[2] + E[:, 1] * delta[3])
        r_t = r + delta[4]
        res_t, along_t, u_t = _cylinder_residual(points, c_t, d_t, r_t)
        cost_t = res_t @ res_t
        if cost_t < cost:
            c, d, r, res, along, u, cost = c_t, d_t, r_t, res_t, along_t, u_t, cost_t
            damping *= 0.3
        else:
            damping *= 10.0
    return c + (along.sum() / m) * d, d, r


@_jit
def _tube_update(
    points: np.ndarray, centre: np.ndarray, d: np.ndarray, radius: float, radius_stiffness: float
) -> tuple[np.ndarray, float]:
    """Refit the tube's centre (in the plane normal to d) and radius to one ring of points, linearised.

    radial_i - R ~ u_i . dc + dR (u_i the unit radial direction), with a ridge on dR: a ring seen from one
    side pins the centre well but trades radius against the centre offset towards the camera, so the radius
    may only drift (the limb tapers slowly). One Gauss-Newton step: the ring's points are already within
    the radial margin of the previous tube.
    """
    E = _plane_basis(d)
    x, y = _in_plane(points, centre, E)
    m = len(x)
    H, g = np.zeros((3, 3)), np.zeros(3)
    for i in range(m):
        rad = math.sqrt(x[i] * x[i] + y[i] * y[i]) + 1e-12
        f = (x[i] / rad, y[i] / rad, 1.0)
        for j in range(3):
            g[j] += f[j] * (rad - radius)
            for k in range(3):
                H[j, k] += f[j] * f[k]
    H[0, 0] += 0.05 * m
    H[1, 1] += 0.05 * m
    H[2, 2] += radius_stiffness * m
    dx, dy, dr = np.linalg.solve(H, g)
    return centre + E[:, 0] * dx + E[:, 1] * dy, radius + dr


@_jit
def _axis_direction(axis_pts: np.ndarray, count: int, d: np.ndarray, window: int) -> np.ndarray:
    """The arm axis direction: least-squares line through the last ``window`` of the ``count`` ring centres
    in ``axis_pts``, oriented like d.

    Ring centres are the walk's estimates of points on the axis; a line through several of them is far
    steadier than the step between two.
    """
    if count < 2:
        return d
    m = min(count, window)
    v = np.zeros(3)
    for i in range(m):  # sum_i (t_i - mean t) c_i: the slope of c against the ring index
        v += (i - (m - 1) / 2.0) * axis_pts[count - m + i]
    n = math.sqrt(v @ v)
    if n < 1e-12:
        return d
    v = v / n
    return v if v @ d >= 0 else -v


# The walk's settings as one tuple the compiled walk takes (lengths in metres).
class _WalkParams(NamedTuple):
    shell_m: float
    cap_m: float
    tube_radius_m: float
    back_m: float
    continuity_tol_m: float
    radial_margin_m: float
    inner_margin_m: float
    min_shell_fraction: float
    min_shell_points: int
    patience: int
    axis_window: int
    radius_stiffness: float


@functools.lru_cache(maxsize=16)
def _walk_params(cfg: ArmRegionConfig) -> _WalkParams:
    return _WalkParams(*(getattr(cfg, f) for f in _WalkParams._fields))


@_jit
def _shell_keep(
    pts: np.ndarray, phi: np.ndarray, centre: np.ndarray, d: np.ndarray, radius: float, phi_centre: float,
    offset: float, slope: float, source: np.ndarray, p: _WalkParams,
) -> tuple[np.ndarray, int]:  # fmt: skip
    """One shell's points on the arm: (keep mask (m,), points inside the tube).

    Continuous: phi as the axial advance predicts; smooth: on the arm's radius, inside the tube.
    """
    along, radial = _axial_radial(pts, centre, d)
    # Arm points of one shell spread along the axis where the level sets still curve round the source
    # (geodesic minus axial distance ~ (pi r / 2)^2 / (2 phi)); garment points arrive late.
    to_source = centre - source
    spread = (0.5 * np.pi * radius) ** 2 / (2.0 * max(math.sqrt(to_source @ to_source), p.cap_m))
    tol = p.continuity_tol_m
    keep = np.zeros(len(pts), dtype=np.bool_)
    n_tube = 0
    for i in range(len(pts)):
        if not (radial[i] < p.tube_radius_m and along[i] > -p.back_m):
            continue
        n_tube += 1
        excess = phi[i] - (phi_centre + offset) - slope * along[i]
        # Garment lies outside the arm's radius, so the margin is tight outwards and loose inwards (the
        # limb narrows past the elbow and at the wrist, and the axis lags at a bend).
        dr = radial[i] - radius
        keep[i] = dr < p.radial_margin_m and dr > -p.inner_margin_m and -tol < excess < tol + spread
    return keep, n_tube


@_jit
def _walk_shells(
    points_sorted: np.ndarray, phi_sorted: np.ndarray, order: np.ndarray, starts: np.ndarray,
    source: np.ndarray, centre: np.ndarray, d: np.ndarray, radius: float, phi_centre: float, offset: float,
    p: _WalkParams, accepted: np.ndarray, axis_pts: np.ndarray, rings: np.ndarray, stats: np.ndarray,
) -> tuple[bool, int, int, int, np.ndarray, np.ndarray, float, float, float]:  # fmt: skip
    """Step 2: shell by shell of phi (shell k: ``starts[k]:starts[k+1]`` of the phi-sorted cloud), the points
    continuous with the arm's field and on the arm's tube, until the first shell without such a continuation.

    Marks them in ``accepted``; appends ring centres to ``axis_pts`` (holding 1) and rings (centre, radius,
    phi) to ``rings`` (holding 1); one row per walked shell to ``stats`` (k, points, tube points, taken, ok,
    radius, slope, offset). Returns (boundary: the walk ended where the arm stops in the data, rather than
    at max_length_m; axis points; rings; stats rows; and the last ring's centre, d, radius, phi, slope).
    """
    slope = 1.0
    n_axis, n_rings, n_stats, gaps = 1, 1, 0, 0
    for k in range(len(starts) - 1):
        lo, hi = starts[k], starts[k + 1]
        pts, phi = points_sorted[lo:hi], phi_sorted[lo:hi]
        keep, n_tube = _shell_keep(pts, phi, centre, d, radius, phi_centre, offset, slope, source, p)
        if n_tube == 0:  # a gap in the data (occlusion, or past the end of the cloud)
            gaps += 1
            if gaps > p.patience:
                return True, n_axis, n_rings, n_stats, centre, d, radius, phi_centre, slope
            continue
        take = order[lo:hi][keep]
        ok = len(take) >= max(p.min_shell_points, p.min_shell_fraction * n_tube)
        row = stats[n_stats]
        row[0], row[1], row[2], row[3], row[4] = k, hi - lo, n_tube, len(take), 1.0 if ok else 0.0
        row[5], row[6], row[7] = radius, slope, offset
        n_stats += 1
        accepted[take] = True
        if not ok:
            # Tube points that break continuity: the garment boundary. Its consistent points are the last
            # ring of arm (settled in step 3); nothing after it is taken.
            return True, n_axis, n_rings, n_stats, centre, d, radius, phi_centre, slope
        gaps = 0
        # The next ring: refit the tube to the accepted points; where it advanced along the axis, the
        # field's slope, the axis and the polyline follow.
        ring, phi_ring = pts[keep], phi[keep]
        mean = ring.sum(axis=0) / len(ring)
        axis_c, r_fit = _tube_update(ring, centre + ((mean - centre) @ d) * d, d, radius, p.radius_stiffness)
        new_centre = axis_c + ((mean - axis_c) @ d) * d
        new_phi = phi_ring.sum() / len(phi_ring)
        advance = (new_centre - centre) @ d
        radius = min(max(r_fit, 0.015), 0.075)
        if advance > 0.3 * p.shell_m:
            slope = min(max(0.7 * slope + 0.3 * (new_phi - phi_centre) / advance, 0.8), 1.6)
            axis_pts[n_axis] = new_centre
            n_axis += 1
            d = _axis_direction(axis_pts, n_axis, d, p.axis_window)
            rings[n_rings, :3], rings[n_rings, 3], rings[n_rings, 4] = new_centre, radius, new_phi
            n_rings += 1
        centre, phi_centre = new_centre, new_phi
        offset = _low_offset(phi_ring - (phi_centre + slope * ((ring - centre) @ d)))
    return False, n_axis, n_rings, n_stats, centre, d, radius, phi_centre, slope


@_jit
def _tube_members(
    points: np.ndarray, phi: np.ndarray, rings: np.ndarray, source: np.ndarray, p: _WalkParams
) -> tuple[np.ndarray, np.ndarray]:
    """Points on the tube of the ring polyline ``rings`` (S+1, 5: centre, radius, phi), not late in the field:
    (mask (N,), arc length along the polyline (N,), -inf where not projected).

    Every point is projected on its nearest polyline segment; it belongs to the arm when its distance to the
    axis matches the interpolated ring radius and its phi is not late against the interpolated ring phi.
    Only points in the polyline's bounding box (grown by the tube radius) can be on the tube.
    """
    n, s = len(points), len(rings) - 1
    centres = rings[:, :3]
    lo = np.empty(3)
    hi = np.empty(3)
    for j in range(3):
        lo[j] = centres[:, j].min() - p.tube_radius_m
        hi[j] = centres[:, j].max() + p.tube_radius_m
    seg = centres[1:] - centres[:-1]
    seg_len = np.empty(s)
    cum = np.zeros(s + 1)
    spread_den = np.empty(s + 1)
    for j in range(s):
        seg_len[j] = max(math.sqrt(seg[j] @ seg[j]), 1e-9)
        cum[j + 1] = cum[j] + seg_len[j]
    for j in range(s + 1):
        to_source = centres[j] - source
        spread_den[j] = 2.0 * max(math.sqrt(to_source @ to_source), p.cap_m)
    mask = np.zeros(n, dtype=np.bool_)
    arc = np.full(n, -np.inf)
    for i in range(n):
        q0, q1, q2 = points[i, 0], points[i, 1], points[i, 2]
        if not (lo[0] <= q0 <= hi[0] and lo[1] <= q1 <= hi[1] and lo[2] <= q2 <= hi[2]):
            continue
        best, best_dist, best_t = 0, np.inf, 0.0
        for j in range(s):
            r0, r1, r2 = q0 - centres[j, 0], q1 - centres[j, 1], q2 - centres[j, 2]
            t = (r0 * seg[j, 0] + r1 * seg[j, 1] + r2 * seg[j, 2]) / seg_len[j] ** 2
            t = min(max(t, 0.0), 1.0)
            f0, f1, f2 = r0 - t * seg[j, 0], r1 - t * seg[j, 1], r2 - t * seg[j, 2]
            dist = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
            if dist < best_dist:
                best, best_dist, best_t = j, dist, t
        tb = best_t
        arc[i] = cum[best] + tb * seg_len[best]
        # Only the ends of the polyline may be "projected past": points beyond the last centre are out.
        if (best == 0 and tb <= 0.0) or (best == s - 1 and tb >= 1.0):
            continue
        r_here = rings[best, 3] * (1 - tb) + rings[best + 1, 3] * tb
        phi_here = rings[best, 4] * (1 - tb) + rings[best + 1, 4] * tb
        spread = (0.5 * np.pi * r_here) ** 2 / spread_den[best]
        late = phi[i] - phi_here > p.continuity_tol_m + spread
        on = best_dist - r_here < p.radial_margin_m and r_here - best_dist < p.inner_margin_m
        mask[i] = on and not late
    return mask, arc


# ------------------------------------------------------------------------------------ the three steps


def initial_direction(
    points: np.ndarray,
    phi: np.ndarray,
    source_index: int,
    *,
    lo_m: float,
    hi_m: float,
    hint: np.ndarray | None,
) -> np.ndarray:
    """The arm's direction leaving the shoulder: robust mean of unit vectors from the source to the points
    whose phi is in [lo_m, hi_m] (the arm there is a tube; clutter at the same phi spreads in all directions
    and is gated out by angle)."""
    origin = points[source_index]
    sel = (phi >= lo_m) & (phi <= hi_m)
    vec = points[sel] - origin
    norms = np.sqrt(np.einsum("ij,ij->i", vec, vec))
    ok = norms > 1e-9
    vec = vec[ok] / norms[ok, None]
    if len(vec) == 0:
        return _unit(np.asarray(hint, dtype=np.float64)) if hint is not None else np.array([1.0, 0.0, 0.0])
    d = _unit(np.asarray(hint, dtype=np.float64)) if hint is not None else _unit(vec.sum(axis=0) / len(vec))
    for gate in (0.3, 0.6, 0.8):
        close = vec[vec @ d > gate]
        if len(close) == 0:
            break
        d = _unit(close.sum(axis=0) / len(close))
    return d


def _init_tube(
    points: np.ndarray, cand: np.ndarray, d0: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray] | None:
    """The tube just past the shoulder cap from its candidate points: (point on axis, direction, radius, inliers).

    A cylinder fitted to the candidates: the circle fit of their projection along the initial direction
    seeds it, and the fit also corrects that direction (biased: the source sits on one side of the arm, so
    the field also grows round the arm away from it).
    """
    if len(cand) < 8:
        return None
    # 64 points are plenty for five parameters; the fit's cost grows with the points.
    cand_fit = cand[np.linspace(0, len(cand) - 1, 64).astype(np.int64)] if len(cand) > 64 else cand
    pts = points[cand_fit]
    ok, c0, r0 = _circle_fit(pts, d0, 2)
    r0 = min(max(r0, 0.02), 0.07) if ok else 0.04  # (not ok: c0 is the points' centroid)
    c, d, radius = _cylinder_fit(pts, c0, d0, r0, 6)
    if d @ d0 < 0.7 or not 0.015 < radius < 0.075:
        return None
    # Inliers among all candidates: on the fitted cylinder's surface.
    dev = np.abs(_axial_radial(points[cand], c, d)[1] - radius)
    cut = max(3.0 * 1.4826 * float(np.median(dev)), 0.004)
    return c, d, radius, cand[dev < cut]


@dataclass(frozen=True)
class _Start:
    """Step 1's result: the cap's mask, the first tube's inliers, the axis fitted where the arm leaves the
    shoulder, and where the walk starts (the tube's last ring: centre on the axis, radius, phi there and the
    ring's low field offset; the first phi shell edge)."""

    cap: np.ndarray
    init_idx: np.ndarray
    shoulder_direction: np.ndarray
    centre: np.ndarray
    radius: float
    phi_centre: float
    offset: float
    phi_start: float


def _shoulder_start(
    points: np.ndarray, phi: np.ndarray, source_index: int, d: np.ndarray, cfg: ArmRegionConfig,
    accepted: np.ndarray,
) -> tuple[_Start | None, np.ndarray]:  # fmt: skip
    """Step 1: the shoulder cap and the first rings, by distance from the source (the field's own offset near
    the source depends on the discretisation): everything in the tube along the initial direction. Marks
    them in ``accepted``; returns the start (None if no tube fits) and the initial tube's candidates."""
    source = points[source_index]
    init_hi = cfg.cap_m + cfg.init_m
    rel = points - source
    dist_src = np.sqrt(np.einsum("ij,ij->i", rel, rel))
    along0 = rel @ d
    radial0 = np.sqrt(np.maximum(dist_src**2 - along0 * along0, 0.0))
    tube0 = (radial0 < cfg.tube_radius_m) & (along0 > -cfg.back_m)
    # Near the source the field is the arm's (nothing else is that close in phi and space): the cap by phi
    # too keeps a torso that touches the shoulder out.
    cap = tube0 & (dist_src < cfg.cap_m)
    phi_cap = float(_quantile(phi[cap], 0.9)) if np.any(cap) else 0.0
    accepted[cap & (phi <= phi_cap + cfg.shell_m)] = True
    init_cand = np.flatnonzero(
        tube0 & (dist_src >= cfg.cap_m) & (dist_src < init_hi) & (phi < phi_cap + 2 * init_hi)
    )
    init = _init_tube(points, init_cand, d)
    if init is None:
        return None, init_cand
    axis_c, d, radius, init_idx = init
    accepted[init_idx] = True
    last = init_idx[dist_src[init_idx] >= init_hi - cfg.shell_m]
    if len(last) < 3:
        last = init_idx
    pts_last, phi_last = points[last], phi[last]
    centre = axis_c + float((pts_last.sum(axis=0) / len(last) - axis_c) @ d) * d
    phi_centre = float(phi_last.sum()) / len(last)
    offset = float(_low_offset(phi_last - (phi_centre + 1.0 * ((pts_last - centre) @ d))))
    start = _Start(
        cap=cap, init_idx=init_idx, shoulder_direction=d.copy(), centre=centre, radius=float(radius),
        phi_centre=phi_centre, offset=offset, phi_start=float(_quantile(phi_last, 0.75)),
    )  # fmt: skip
    return start, init_cand


def _arm_end(
    points: np.ndarray,
    phi: np.ndarray,
    centre: np.ndarray,
    d: np.ndarray,
    radius: float,
    phi_centre: float,
    slope: float,
    cfg: ArmRegionConfig,
) -> float:
    """Where the arm ends along the axis past the walk's last ring centre (metres along d).

    The last ring of arm spreads over a shell or two of phi (level sets tilt), so the phi walk alone would
    end it wherever a shell edge falls. Thin slices along the tube decide instead: a slice is arm while most
    of its tube points lie on the arm's radius and the field does not mark them late (garment).
    """
    along, radial = _axial_radial(points, centre, d)
    in_tube = (radial < cfg.tube_radius_m) & (along > -cfg.shell_m)
    on_arm = (radial - radius < cfg.radial_margin_m) & (radius - radial < cfg.inner_margin_m)
    late = phi - (phi_centre + slope * along) > cfg.continuity_tol_m + cfg.shell_m
    good = in_tube & on_arm & ~late
    edges = cfg.slice_m * np.arange(int(np.ceil(cfg.end_search_m / cfg.slice_m)) + 1) - cfg.shell_m
    slice_of = np.searchsorted(edges, along, side="right") - 1
    valid = in_tube & (slice_of >= 0) & (slice_of < len(edges) - 1)
    n_slices = len(edges) - 1
    tube_count = np.bincount(slice_of[valid], minlength=n_slices)
    good_count = np.bincount(slice_of[valid & good], minlength=n_slices)
    fails = (good_count < cfg.min_shell_fraction * tube_count) | (tube_count == 0)
    fails[edges[:-1] < 0.0] = False  # behind the last centre the walk has decided already
    first = int(np.argmax(fails)) if np.any(fails) else n_slices
    if first == 0:
        return 0.0
    in_last = valid & good & (slice_of == first - 1)
    if not np.any(in_last):
        return float(edges[first])
    return float(np.max(along[in_last]))


def extract_regions(
    points: np.ndarray,
    phi: np.ndarray,
    source_index: int,
    config: ArmRegionConfig | None = None,
    *,
    direction_hint: np.ndarray | None = None,
    trace: list[dict] | None = None,
) -> ArmRegions:
    """U and R from the cloud (N, 3) and the field's distance-like transform ``phi`` (N,), see the module.

    ``direction_hint`` (3,) seeds the arm's direction at the shoulder; ``trace``, if a list, receives one
    dict per walked shell (k, n, n_tube, take, ok and the tube's radius, slope and offset it was judged by).
    """
    cfg = config or _DEFAULT_CONFIG
    points = np.ascontiguousarray(points, dtype=np.float64)
    phi = np.ascontiguousarray(phi, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected (N, 3), got {points.shape}")
    n = len(points)
    if phi.shape != (n,):
        raise ValueError(f"phi: expected ({n},), got {phi.shape}")
    source_index = int(source_index)
    if not 0 <= source_index < n:
        raise ValueError(f"source_index: expected 0..{n - 1}, got {source_index}")

    d = initial_direction(
        points, phi, source_index, lo_m=cfg.cap_m, hi_m=cfg.cap_m + 0.10, hint=direction_hint
    )
    accepted = np.zeros(n, dtype=bool)
    start, init_cand = _shoulder_start(points, phi, source_index, d, cfg, accepted)
    if start is None:
        accepted[init_cand] = True
        return ArmRegions(
            uncovered_mask=accepted,
            roi_indices=np.zeros(0, dtype=np.int64),
            axis_points=np.zeros((0, 3)),
            axis_direction=d,
            axial_m=np.full(n, np.nan),
            boundary_reached=False,
            complete=False,
        )
    return _walk_and_read_off(points, phi, points[source_index], start, cfg, accepted, trace)


def _walk_and_read_off(
    points: np.ndarray, phi: np.ndarray, source: np.ndarray, start: _Start, cfg: ArmRegionConfig,
    accepted: np.ndarray, trace: list[dict] | None,
) -> ArmRegions:  # fmt: skip
    """Step 2, the walk (compiled: :func:`_walk_shells`), then step 3: the arm's end past the last ring, U =
    the cap and first rings plus every point on the tube of the ring polyline, and R = U's ``roi_size``
    points furthest along it."""
    order = np.argsort(phi, kind="stable")
    n_shells = int(np.ceil(cfg.max_length_m / cfg.shell_m))
    edges = start.phi_start + cfg.shell_m * np.arange(n_shells + 1)
    phi_sorted = phi[order]
    starts = np.searchsorted(phi_sorted, edges)
    axis_pts, rings = np.empty((n_shells + 1, 3)), np.empty((n_shells + 2, 5))
    axis_pts[0], rings[0, :3], rings[0, 3:] = start.centre, start.centre, (start.radius, start.phi_centre)
    stats = np.empty((n_shells, 8))
    boundary, n_axis, n_rings, n_stats, centre, d, radius, phi_centre, slope = _walk_shells(
        points[order], phi_sorted, order, starts, source, start.centre, start.shoulder_direction,
        start.radius, start.phi_centre, start.offset, _walk_params(cfg), accepted, axis_pts, rings, stats,
    )  # fmt: skip
    if trace is not None:
        keys = ("k", "n", "n_tube", "take", "ok", "radius", "slope", "offset")
        trace.extend({k: v for k, v in zip(keys, row.tolist(), strict=True)} for row in stats[:n_stats])
    reach = _arm_end(points, phi, centre, d, radius, phi_centre, slope, cfg) + cfg.slice_m
    rings[n_rings, :3], rings[n_rings, 3:] = centre + reach * d, (radius, phi_centre + slope * reach)
    on_tube, arc = _tube_members(points, phi, rings[: n_rings + 1], source, _walk_params(cfg))
    accepted |= on_tube
    kept_anyway = start.cap.copy()  # the cap and the first tube's inliers stay even off the polyline's tube
    kept_anyway[start.init_idx] = True
    accepted &= ~(~on_tube & (arc > 0.0) & ~kept_anyway)
    axial = np.full(len(points), np.nan)
    idx_u = np.flatnonzero(accepted)
    axial[idx_u] = arc[idx_u]
    roi = idx_u[np.argsort(-axial[idx_u], kind="stable")][: cfg.roi_size]
    return ArmRegions(
        uncovered_mask=accepted,
        roi_indices=roi,
        axis_points=axis_pts[:n_axis].copy(),
        axis_direction=d,
        axial_m=axial,
        boundary_reached=bool(boundary),
        complete=bool(boundary and len(roi) == cfg.roi_size),
        shoulder_direction=start.shoulder_direction,
    )
