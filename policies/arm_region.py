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

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.linalg import lapack as _lapack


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


# ------------------------------------------------------------------------------- small dense helpers
# The walk works on rings of tens of points; at that size numpy's per-call overhead, not arithmetic, is the
# cost. These helpers give the same results as their numpy counterparts with fewer calls.


def _unit(v: np.ndarray) -> np.ndarray:
    n = math.sqrt(float(v @ v))
    return v / n if n > 1e-12 else v


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b for a small dense system: LAPACK's gesv, as np.linalg.solve calls it, without the
    wrapper's checks (which cost more than a 5x5 solve)."""
    _, _, x, info = _lapack.dgesv(A, b)
    if info > 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return x


def _quantile(x: np.ndarray, q: float) -> float:
    """np.quantile(x, q) (its default 'linear' method, same arithmetic) from one partial sort. x (m,), m >= 1."""
    n = len(x)
    v = (n - 1) * q
    lo = math.floor(v)
    if lo >= n - 1:
        return float(np.max(x))
    part = np.partition(x, (lo, lo + 1))
    a, b = float(part[lo]), float(part[lo + 1])
    g = v - lo
    diff = b - a
    return b - diff * (1 - g) if g >= 0.5 else a + diff * g


def _median(x: np.ndarray) -> float:
    """np.median(x) of a finite (m,) array, m >= 1, from one partial sort."""
    n = len(x)
    half = n // 2
    if n % 2:
        return float(np.partition(x, half)[half])
    part = np.partition(x, (half - 1, half))
    return (float(part[half - 1]) + float(part[half])) / 2


def _clip(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


def _plane_basis(d: np.ndarray) -> np.ndarray:
    """(3, 2): two unit columns e1, e2 spanning the plane normal to unit ``d``, so ``rel @ E`` gives both
    in-plane coordinates at once."""
    d0, d1, d2 = float(d[0]), float(d[1]), float(d[2])
    if abs(d0) < 0.9:  # a = x: e1 = a - (a . d) d
        a0, a1, a2 = 1.0 - d0 * d0, -d0 * d1, -d0 * d2
    else:  # a = y
        a0, a1, a2 = -d1 * d0, 1.0 - d1 * d1, -d1 * d2
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    a0, a1, a2 = a0 / n, a1 / n, a2 / n
    b0, b1, b2 = d1 * a2 - d2 * a1, d2 * a0 - d0 * a2, d0 * a1 - d1 * a0
    return np.array([[a0, b0], [a1, b1], [a2, b2]])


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


def _circle_fit(
    points: np.ndarray, d: np.ndarray, trim: int = 2
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Trimmed Kasa circle fit of points projected on the plane normal to ``d``.

    Returns (centre (3,), radius, inlier mask) or None when there are too few points or the fit degenerates.
    """
    if len(points) < 6:
        return None
    mean = points.sum(axis=0) / len(points)
    E = _plane_basis(d)
    xy = (points - mean) @ E
    x, y = xy[:, 0], xy[:, 1]
    rhs = x * x + y * y
    F = np.empty((len(points), 3))  # rows [2x, 2y, 1]
    F[:, :2] = 2 * xy
    F[:, 2] = 1.0
    inl = np.ones(len(points), dtype=bool)
    for _ in range(trim + 1):
        A = F[inl]
        AtA = A.T @ A
        if abs(_det3(AtA)) < 1e-18:
            return None
        a, b, c = _solve(AtA, A.T @ rhs[inl])
        r2 = c + a * a + b * b
        if not math.isfinite(r2) or r2 <= 0:
            return None
        r = math.sqrt(r2)
        dev = np.abs(np.hypot(x - a, y - b) - r)
        scale = max(2.5 * 1.4826 * _median(dev[inl]), 0.004)
        new = dev < scale
        if np.count_nonzero(new) < 6 or np.array_equal(new, inl):
            break
        inl = new
    return mean + E @ np.array([a, b]), r, inl


def _det3(A: np.ndarray) -> float:
    (a, b, c), (d, e, f), (g, h, i) = A.tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


# The centred ring index t - mean(t) for each window length: the axis fit's only constant.
_CENTRED_INDEX = {m: np.arange(m, dtype=np.float64) - (m - 1) / 2.0 for m in range(2, 65)}


def _axis_direction(centres: list[np.ndarray], d: np.ndarray, window: int) -> np.ndarray:
    """The arm axis direction: least-squares line through the last ``window`` ring centres, oriented like d.

    Ring centres are the walk's estimates of points on the axis; a line through several of them is far
    steadier than the step between two.
    """
    if len(centres) < 2:
        return d
    c = np.asarray(centres[-window:])
    t = _CENTRED_INDEX.get(len(c))
    if t is None:
        t = np.arange(len(c), dtype=np.float64) - (len(c) - 1) / 2.0
    v = t @ c  # sum_i (t_i - mean t) c_i: the slope of c against the ring index
    n = math.sqrt(float(v @ v))
    if n < 1e-12:
        return d
    v = v / n
    return v if v @ d >= 0 else -v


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
    xy = (points - centre) @ E
    rad = np.sqrt(np.einsum("ij,ij->i", xy, xy)) + 1e-12
    m = len(rad)
    F = np.empty((m, 4))  # rows [u_x, u_y, 1, radial - R]: one product gives the normal equations
    F[:, :2] = xy / rad[:, None]
    F[:, 2] = 1.0
    F[:, 3] = rad - radius
    G = F.T @ F
    H = G[:3, :3].copy()
    H[0, 0] += 0.05 * m
    H[1, 1] += 0.05 * m
    H[2, 2] += radius_stiffness * m
    dx, dy, dr = _solve(H, G[:3, 3].copy())
    return centre + E @ np.array([dx, dy]), float(radius + dr)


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
    rel = points - centre
    along = rel @ d
    radial = np.sqrt(np.maximum(np.einsum("ij,ij->i", rel, rel) - along * along, 0.0))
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


def _tube_members(
    points: np.ndarray,
    phi: np.ndarray,
    rings: list[tuple[np.ndarray, float, float]],
    source: np.ndarray,
    cfg: ArmRegionConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Points on the tube of the ring polyline, not late in the field: (mask (N,), arc length (N,)).

    Every point is projected on its nearest polyline segment; it belongs to the arm when its distance to the
    axis matches the interpolated ring radius and its phi is not late against the interpolated ring phi.
    """
    centres = np.asarray([r[0] for r in rings])
    radii = np.asarray([r[1] for r in rings])
    phis = np.asarray([r[2] for r in rings])
    # Only points near the polyline's bounding box can be on the tube; project just those.
    lo = centres.min(axis=0) - cfg.tube_radius_m
    hi = centres.max(axis=0) + cfg.tube_radius_m
    cand = np.flatnonzero(np.all((points >= lo) & (points <= hi), axis=1))
    mask = np.zeros(len(points), dtype=bool)
    arc_all = np.full(len(points), -np.inf)
    if len(cand) == 0:
        return mask, arc_all
    points, phi = points[cand], phi[cand]
    seg = np.diff(centres, axis=0)  # (S, 3)
    seg_len = np.sqrt(np.einsum("ij,ij->i", seg, seg))
    seg_len = np.maximum(seg_len, 1e-9)
    rel = points[:, None, :] - centres[None, :-1, :]  # (N, S, 3)
    t = np.clip(np.einsum("nsk,sk->ns", rel, seg) / seg_len**2, 0.0, 1.0)
    foot = rel - t[..., None] * seg[None]
    dist = np.sqrt(np.einsum("nsk,nsk->ns", foot, foot))
    best = np.argmin(dist, axis=1)
    rows = np.arange(len(points))
    tb = t[rows, best]
    radial = dist[rows, best]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    arc = cum[best] + tb * seg_len[best]
    r_here = radii[best] * (1 - tb) + radii[best + 1] * tb
    phi_here = phis[best] * (1 - tb) + phis[best + 1] * tb
    # Only the ends of the polyline may be "projected past": points beyond the last centre are out.
    inside = ~(((best == 0) & (tb <= 0.0)) | ((best == len(seg) - 1) & (tb >= 1.0)))
    dist_src = np.sqrt(np.einsum("ij,ij->i", centres - source, centres - source))
    spread = (0.5 * np.pi * r_here) ** 2 / (2.0 * np.maximum(dist_src[best], cfg.cap_m))
    late = phi - phi_here > cfg.continuity_tol_m + spread
    on = (radial - r_here < cfg.radial_margin_m) & (r_here - radial < cfg.inner_margin_m)
    mask[cand] = inside & on & ~late
    arc_all[cand] = arc
    return mask, arc_all


def _cylinder_fit(
    points: np.ndarray, c0: np.ndarray, d0: np.ndarray, r0: float, iterations: int = 6
) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt fit of a cylinder to points: (point on axis near their centroid, direction, radius).

    Residual: distance to the axis minus the radius. Parameters: the axis point moved in the plane normal
    to d, the axis tilted (d + t1 e1 + t2 e2, renormalised) and the radius; analytic Jacobian (a tilt
    moves the axis at axial position a by a t).
    """
    c, d, r = c0.copy(), _unit(d0), float(r0)
    damping = 1e-3

    def residual(c, d, r):
        rel = points - c
        along = rel @ d
        foot = rel - along[:, None] * d
        dist = np.sqrt(np.einsum("ij,ij->i", foot, foot)) + 1e-12
        return dist - r, along, foot / dist[:, None]

    res, along, u = residual(c, d, r)
    cost = float(res @ res)
    J = np.empty((len(points), 5))  # d residual / d (centre e1, e2, tilt e1, e2, radius)
    J[:, 4] = -1.0
    diagonal = np.arange(5)
    for _ in range(iterations):
        E = _plane_basis(d)
        ue = u @ E
        J[:, :2] = -ue
        J[:, 2:4] = -along[:, None] * ue
        H = J.T @ J
        A = H.copy()
        A[diagonal, diagonal] += damping * (H[diagonal, diagonal] + 1e-12)
        delta = _solve(A, -J.T @ res)
        c_t = c + E @ delta[:2]
        d_t = _unit(d + E @ delta[2:4])
        r_t = r + float(delta[4])
        res_t, along_t, u_t = residual(c_t, d_t, r_t)
        cost_t = float(res_t @ res_t)
        if cost_t < cost:
            c, d, r, res, along, u, cost = c_t, d_t, r_t, res_t, along_t, u_t, cost_t
            damping *= 0.3
        else:
            damping *= 10.0
    c = c + (float(along.sum()) / len(along)) * d
    return c, d, r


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
    circle = _circle_fit(pts, d0)
    if circle is None:
        c0, r0 = pts.sum(axis=0) / len(pts), 0.04
    else:
        c0, r0 = circle[0], _clip(float(circle[1]), 0.02, 0.07)
    c, d, radius = _cylinder_fit(pts, c0, d0, r0)
    if d @ d0 < 0.7 or not 0.015 < radius < 0.075:
        return None
    # Inliers among all candidates: on the fitted cylinder's surface.
    rel = points[cand] - c
    along = rel @ d
    dev = np.abs(np.sqrt(np.maximum(np.einsum("ij,ij->i", rel, rel) - along * along, 0.0)) - radius)
    cut = max(3.0 * 1.4826 * _median(dev), 0.004)
    return c, d, radius, cand[dev < cut]


# ------------------------------------------------------------------------------------------ the walk


@dataclass
class _Walk:
    """The walk's state after its last ring: the tube (a centre on the axis, the axis direction, the radius),
    the field there (phi at the centre, its slope per metre along the axis, the ring's low offset), the ring
    centres the axis is fitted through and the ring polyline (centre, radius, phi) U is read from."""

    centre: np.ndarray
    d: np.ndarray
    radius: float
    phi_centre: float
    slope: float
    offset: float
    axis_pts: list[np.ndarray]
    rings: list[tuple[np.ndarray, float, float]]


@dataclass(frozen=True)
class _Start:
    """Step 1's result: the cap's mask and its tube candidates (``tube0``, distances from the source), the
    first tube's inliers, the axis fitted where the arm leaves the shoulder, and the walk's first phi."""

    cap: np.ndarray
    dist_src: np.ndarray
    init_idx: np.ndarray
    shoulder_direction: np.ndarray
    phi_start: float


def _low_offset(residual: np.ndarray) -> float:
    """The ring's 10th-percentile field residual (the order statistic, not interpolated)."""
    k = len(residual) // 10
    return float(np.partition(residual, k)[k])


def _shoulder_start(
    points: np.ndarray, phi: np.ndarray, source_index: int, d: np.ndarray, cfg: ArmRegionConfig,
    accepted: np.ndarray,
) -> tuple[_Walk | None, _Start | None, np.ndarray]:  # fmt: skip
    """Step 1: the shoulder cap and the first rings, by distance from the source (the field's own offset near
    the source depends on the discretisation): everything in the tube along the initial direction. Marks
    them in ``accepted``; returns the walk's first state and the start (both None if no tube fits) and the
    initial tube's candidates."""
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
    phi_cap = _quantile(phi[cap], 0.9) if np.any(cap) else 0.0
    accepted[cap & (phi <= phi_cap + cfg.shell_m)] = True
    init_cand = np.flatnonzero(
        tube0 & (dist_src >= cfg.cap_m) & (dist_src < init_hi) & (phi < phi_cap + 2 * init_hi)
    )
    init = _init_tube(points, init_cand, d)
    if init is None:
        return None, None, init_cand
    axis_c, d, radius, init_idx = init
    accepted[init_idx] = True
    last = init_idx[dist_src[init_idx] >= init_hi - cfg.shell_m]
    if len(last) < 3:
        last = init_idx
    pts_last = points[last]
    centre = axis_c + float((pts_last.sum(axis=0) / len(last) - axis_c) @ d) * d
    phi_last = phi[last]
    phi_centre = float(phi_last.sum()) / len(last)
    offset = _low_offset(phi_last - (phi_centre + 1.0 * ((pts_last - centre) @ d)))
    walk = _Walk(
        centre=centre.copy(), d=d, radius=radius, phi_centre=phi_centre, slope=1.0, offset=offset,
        axis_pts=[centre.copy()], rings=[(centre.copy(), radius, phi_centre)],
    )  # fmt: skip
    start = _Start(
        cap=cap, dist_src=dist_src, init_idx=init_idx, shoulder_direction=d.copy(),
        phi_start=_quantile(phi_last, 0.75),
    )  # fmt: skip
    return walk, start, init_cand


def _shell_keep(
    walk: _Walk, pts: np.ndarray, phi: np.ndarray, source: np.ndarray, cfg: ArmRegionConfig
) -> tuple[np.ndarray, int, np.ndarray, np.ndarray]:
    """One shell's points on the arm: (keep mask, tube points counted, excess phi, radial distance).

    Continuous: phi as the axial advance predicts; smooth: on the arm's radius, inside the tube.
    """
    rel = pts - walk.centre
    along = rel @ walk.d
    radial = np.sqrt(np.maximum(np.einsum("ij,ij->i", rel, rel) - along * along, 0.0))
    in_tube = (radial < cfg.tube_radius_m) & (along > -cfg.back_m)
    n_tube = int(np.count_nonzero(in_tube))
    if n_tube == 0:
        return in_tube, 0, radial, radial
    # Arm points of one shell spread along the axis where the level sets still curve round the source
    # (geodesic minus axial distance ~ (pi r / 2)^2 / (2 phi)); garment points arrive late.
    to_source = walk.centre - source
    spread = (0.5 * np.pi * walk.radius) ** 2 / (
        2.0 * max(math.sqrt(float(to_source @ to_source)), cfg.cap_m)
    )
    excess = phi - (walk.phi_centre + walk.offset) - walk.slope * along
    # Garment lies outside the arm's radius, so the margin is tight outwards and loose inwards (the limb
    # narrows past the elbow and at the wrist, and the axis lags at a bend).
    dr = radial - walk.radius
    tol = cfg.continuity_tol_m
    keep = (
        in_tube
        & (dr < cfg.radial_margin_m)
        & (dr > -cfg.inner_margin_m)
        & (excess > -tol)
        & (excess < tol + spread)
    )
    return keep, n_tube, excess, radial


def _next_ring(walk: _Walk, pts: np.ndarray, phi_take: np.ndarray, cfg: ArmRegionConfig) -> None:
    """Move the walk to the ring of a shell's accepted points ``pts`` (m, 3), ``phi_take`` (m,): refit the
    tube, and where the ring advanced along the axis, the field's slope, the axis and the polyline."""
    d, centre = walk.d, walk.centre
    mean = pts.sum(axis=0) / len(pts)
    axis_c, r_fit = _tube_update(
        pts, centre + float((mean - centre) @ d) * d, d, walk.radius, cfg.radius_stiffness
    )
    new_centre = axis_c + float((mean - axis_c) @ d) * d
    new_phi = float(phi_take.sum()) / len(phi_take)
    advance = float((new_centre - centre) @ d)
    radius = _clip(r_fit, 0.015, 0.075)
    if advance > 0.3 * cfg.shell_m:
        walk.slope = _clip(0.7 * walk.slope + 0.3 * (new_phi - walk.phi_centre) / advance, 0.8, 1.6)
        walk.axis_pts.append(new_centre.copy())
        d = walk.d = _axis_direction(walk.axis_pts, d, cfg.axis_window)
        walk.rings.append((new_centre.copy(), radius, new_phi))
    walk.radius = radius
    walk.centre, walk.phi_centre = new_centre, new_phi
    walk.offset = _low_offset(phi_take - (new_phi + walk.slope * ((pts - new_centre) @ d)))


def _walk_shells(
    points: np.ndarray, phi: np.ndarray, source: np.ndarray, walk: _Walk, phi_start: float,
    cfg: ArmRegionConfig, accepted: np.ndarray, trace: list[dict] | None,
) -> bool:  # fmt: skip
    """Step 2: shell by shell of phi, the points continuous with the arm's field and on the arm's tube, until
    the first shell without such a continuation. Marks them in ``accepted``; returns whether the walk ended
    where the arm stops in the data (rather than at ``max_length_m``)."""
    order = np.argsort(phi, kind="stable")
    points_sorted = points[order]  # shells are then contiguous slices, not gathers
    phi_sorted = phi[order]
    n_shells = int(np.ceil(cfg.max_length_m / cfg.shell_m))
    edges = phi_start + cfg.shell_m * np.arange(n_shells + 1)
    starts = np.searchsorted(phi_sorted, edges).tolist()
    gaps = 0
    for k in range(n_shells):
        lo, hi = starts[k], starts[k + 1]
        pts, phi_shell = points_sorted[lo:hi], phi_sorted[lo:hi]
        keep, n_tube, excess, radial = _shell_keep(walk, pts, phi_shell, source, cfg)
        if n_tube == 0:  # a gap in the data (occlusion, or past the end of the cloud)
            gaps += 1
            if gaps > cfg.patience:
                return True  # the arm ends in the data, not at max_length_m
            continue
        take = order[lo:hi][keep]
        ok = len(take) >= max(cfg.min_shell_points, cfg.min_shell_fraction * n_tube)
        if trace is not None:
            in_tube = (radial < cfg.tube_radius_m) & (((pts - walk.centre) @ walk.d) > -cfg.back_m)
            trace.append(
                {
                    "k": k, "n": hi - lo, "n_tube": n_tube, "take": len(take), "ok": ok,
                    "radius": walk.radius, "slope": walk.slope, "offset": walk.offset,
                    "res": np.round(np.sort(excess[in_tube]), 3),
                    "rad": np.round(np.sort(radial[in_tube] - walk.radius), 3),
                }
            )  # fmt: skip
        accepted[take] = True
        if not ok:
            # Tube points that break continuity: the garment boundary. Its consistent points are the last
            # ring of arm (settled in step 3); nothing after it is taken.
            return True
        gaps = 0
        _next_ring(walk, pts[keep], phi_shell[keep], cfg)
    return False


def _read_off_regions(
    points: np.ndarray, phi: np.ndarray, source: np.ndarray, walk: _Walk, start: _Start, boundary: bool,
    cfg: ArmRegionConfig, accepted: np.ndarray,
) -> ArmRegions:  # fmt: skip
    """Step 3: the arm's end past the last ring, then U = the cap and first rings plus every point on the
    tube of the ring polyline; R = U's ``roi_size`` points furthest along it."""
    n = len(points)
    a_end = _arm_end(points, phi, walk.centre, walk.d, walk.radius, walk.phi_centre, walk.slope, cfg)
    reach = a_end + cfg.slice_m
    rings = [*walk.rings, (walk.centre + reach * walk.d, walk.radius, walk.phi_centre + walk.slope * reach)]
    on_tube, arc = _tube_members(points, phi, rings, source, cfg)
    accepted |= on_tube
    kept_anyway = start.cap.copy()  # the cap and the first tube's inliers stay even off the polyline's tube
    kept_anyway[start.init_idx] = True
    accepted &= ~(~on_tube & (arc > 0.0) & ~kept_anyway)
    axial = np.full(n, np.nan)
    idx_u = np.flatnonzero(accepted)
    axial[idx_u] = arc[idx_u]
    order_u = idx_u[np.argsort(-axial[idx_u], kind="stable")]
    roi = order_u[: cfg.roi_size]
    return ArmRegions(
        uncovered_mask=accepted,
        roi_indices=roi,
        axis_points=np.asarray(walk.axis_pts).reshape(-1, 3),
        axis_direction=walk.d,
        axial_m=axial,
        boundary_reached=boundary,
        complete=bool(boundary and len(roi) == cfg.roi_size),
        shoulder_direction=start.shoulder_direction,
    )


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
    dict per walked shell (for diagnosis).
    """
    cfg = config or ArmRegionConfig()
    points = np.asarray(points, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)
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
    walk, start, init_cand = _shoulder_start(points, phi, source_index, d, cfg, accepted)
    if walk is None or start is None:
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
    source = points[source_index]
    boundary = _walk_shells(points, phi, source, walk, start.phi_start, cfg, accepted, trace)
    return _read_off_regions(points, phi, source, walk, start, boundary, cfg, accepted)
