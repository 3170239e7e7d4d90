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

import dataclasses
from dataclasses import dataclass, fields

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


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else v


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
    norms = np.linalg.norm(vec, axis=1)
    vec = vec[norms > 1e-9] / norms[norms > 1e-9, None]
    if len(vec) == 0:
        return _unit(np.asarray(hint, dtype=np.float64)) if hint is not None else np.array([1.0, 0.0, 0.0])
    d = _unit(np.asarray(hint, dtype=np.float64)) if hint is not None else _unit(vec.mean(axis=0))
    for gate in (0.3, 0.6, 0.8):
        close = vec[vec @ d > gate]
        if len(close) == 0:
            break
        d = _unit(close.mean(axis=0))
    return d


def _plane_basis(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to unit ``d`` (no np.cross: it is slow on 3-vectors)."""
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ d) * d
    e1 /= np.sqrt(e1 @ e1)
    e2 = np.array([d[1] * e1[2] - d[2] * e1[1], d[2] * e1[0] - d[0] * e1[2], d[0] * e1[1] - d[1] * e1[0]])
    return e1, e2


def _circle_fit(
    points: np.ndarray, d: np.ndarray, trim: int = 2
) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Trimmed Kasa circle fit of points projected on the plane normal to ``d``.

    Returns (centre (3,), radius, inlier mask) or None when there are too few points or the fit degenerates.
    """
    if len(points) < 6:
        return None
    mean = points.mean(axis=0)
    e1, e2 = _plane_basis(d)
    rel = points - mean
    x, y = rel @ e1, rel @ e2
    rhs = x * x + y * y
    inl = np.ones(len(points), dtype=bool)
    for _ in range(trim + 1):
        A = np.column_stack([2 * x[inl], 2 * y[inl], np.ones(int(inl.sum()))])
        AtA = A.T @ A
        if abs(np.linalg.det(AtA)) < 1e-18:
            return None
        a, b, c = np.linalg.solve(AtA, A.T @ rhs[inl])
        r2 = c + a * a + b * b
        if not np.isfinite(r2) or r2 <= 0:
            return None
        r = float(np.sqrt(r2))
        dev = np.abs(np.hypot(x - a, y - b) - r)
        scale = max(2.5 * 1.4826 * float(np.median(dev[inl])), 0.004)
        new = dev < scale
        if new.sum() < 6 or np.array_equal(new, inl):
            break
        inl = new
    return mean + a * e1 + b * e2, r, inl


def _axis_direction(centres: list[np.ndarray], d: np.ndarray, window: int) -> np.ndarray:
    """The arm axis direction: least-squares line through the last ``window`` ring centres, oriented like d.

    Ring centres are the walk's estimates of points on the axis; a line through several of them is far
    steadier than the step between two.
    """
    if len(centres) < 2:
        return d
    c = np.asarray(centres[-window:])
    t = np.arange(len(c), dtype=np.float64)
    t -= t.mean()
    v = t @ c  # sum_i (t_i - mean t) c_i: the slope of c against the ring index
    n = float(np.sqrt(v @ v))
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
    e1, e2 = _plane_basis(d)
    rel = points - centre
    x, y = rel @ e1, rel @ e2
    rad = np.sqrt(x * x + y * y) + 1e-12
    U = np.stack([x / rad, y / rad, np.ones_like(x)])  # (3, m)
    m = len(x)
    H = U @ U.T
    H[0, 0] += 0.05 * m
    H[1, 1] += 0.05 * m
    H[2, 2] += radius_stiffness * m
    dx, dy, dr = np.linalg.solve(H, U @ (rad - radius))
    return centre + dx * e1 + dy * e2, float(radius + dr)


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
    full_points, points, phi = points, points[cand], phi[cand]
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
    dist_src = np.linalg.norm(centres - source, axis=1)
    spread = (0.5 * np.pi * r_here) ** 2 / (2.0 * np.maximum(dist_src[best], cfg.cap_m))
    late = phi - phi_here > cfg.continuity_tol_m + spread
    on = (radial - r_here < cfg.radial_margin_m) & (r_here - radial < cfg.inner_margin_m)
    mask[cand] = inside & on & ~late
    arc_all[cand] = arc
    del full_points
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
    for _ in range(iterations):
        e1, e2 = _plane_basis(d)
        ue1, ue2 = u @ e1, u @ e2
        J = np.column_stack([-ue1, -ue2, -along * ue1, -along * ue2, -np.ones_like(res)])
        H = J.T @ J
        delta = np.linalg.solve(H + damping * np.diag(np.diag(H) + 1e-12), -J.T @ res)
        c_t = c + delta[0] * e1 + delta[1] * e2
        d_t = _unit(d + delta[2] * e1 + delta[3] * e2)
        r_t = r + delta[4]
        res_t, along_t, u_t = residual(c_t, d_t, r_t)
        cost_t = float(res_t @ res_t)
        if cost_t < cost:
            c, d, r, res, along, u, cost = c_t, d_t, r_t, res_t, along_t, u_t, cost_t
            damping *= 0.3
        else:
            damping *= 10.0
    c = c + float(along.mean()) * d
    return c, d, r


def _init_tube(
    points: np.ndarray, phi: np.ndarray, cand: np.ndarray, d0: np.ndarray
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
        c0, r0 = pts.mean(axis=0), 0.04
    else:
        c0, r0 = circle[0], float(np.clip(circle[1], 0.02, 0.07))
    c, d, radius = _cylinder_fit(pts, c0, d0, r0)
    if d @ d0 < 0.7 or not 0.015 < radius < 0.075:
        return None
    del phi
    # Inliers among all candidates: on the fitted cylinder's surface.
    rel = points[cand] - c
    along = rel @ d
    dev = np.abs(np.sqrt(np.maximum(np.einsum("ij,ij->i", rel, rel) - along * along, 0.0)) - radius)
    cut = max(3.0 * 1.4826 * float(np.median(dev)), 0.004)
    return c, d, radius, cand[dev < cut]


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

    source = points[source_index]
    d = initial_direction(
        points, phi, source_index, lo_m=cfg.cap_m, hi_m=cfg.cap_m + 0.10, hint=direction_hint
    )
    accepted = np.zeros(n, dtype=bool)
    empty = ArmRegions(
        uncovered_mask=accepted,
        roi_indices=np.zeros(0, dtype=np.int64),
        axis_points=np.zeros((0, 3)),
        axis_direction=d,
        axial_m=np.full(n, np.nan),
        boundary_reached=False,
        complete=False,
    )

    # 1. The shoulder cap and the first rings, by distance from the source (the field's own offset near
    # the source depends on the discretisation): everything in the tube along the initial direction.
    init_hi = cfg.cap_m + cfg.init_m
    rel = points - source
    dist_src = np.sqrt(np.einsum("ij,ij->i", rel, rel))
    along0 = rel @ d
    radial0 = np.sqrt(np.maximum(dist_src**2 - along0 * along0, 0.0))
    tube0 = (radial0 < cfg.tube_radius_m) & (along0 > -cfg.back_m)
    # Near the source the field is the arm's (nothing else is that close in phi and space): the cap by phi
    # too keeps a torso that touches the shoulder out.
    phi_cap = (
        float(np.quantile(phi[tube0 & (dist_src < cfg.cap_m)], 0.9))
        if np.any(tube0 & (dist_src < cfg.cap_m))
        else 0.0
    )
    accepted[tube0 & (dist_src < cfg.cap_m) & (phi <= phi_cap + cfg.shell_m)] = True
    init_cand = np.flatnonzero(
        tube0 & (dist_src >= cfg.cap_m) & (dist_src < init_hi) & (phi < phi_cap + 2 * init_hi)
    )
    init = _init_tube(points, phi, init_cand, d)
    if init is None:
        accepted[init_cand] = True
        return dataclasses.replace(empty, uncovered_mask=accepted)
    axis_c, d, radius, init_idx = init
    shoulder_direction = d.copy()
    accepted[init_idx] = True
    last = init_idx[dist_src[init_idx] >= init_hi - cfg.shell_m]
    if len(last) < 3:
        last = init_idx
    centre = axis_c + float((points[last].mean(axis=0) - axis_c) @ d) * d
    phi_centre = float(phi[last].mean())
    slope = 1.0
    res0 = phi[last] - (phi_centre + slope * ((points[last] - centre) @ d))
    offset = float(np.partition(res0, len(res0) // 10)[len(res0) // 10])
    axis_pts: list[np.ndarray] = [centre.copy()]
    rings: list[tuple[np.ndarray, float, float]] = [(centre.copy(), radius, phi_centre)]
    phi_start = float(np.quantile(phi[last], 0.75))

    # 2. The walk: shell by shell of phi, points continuous with the arm's field and on the arm's tube.
    order = np.argsort(phi, kind="stable")
    points_sorted = points[order]  # shells are then contiguous slices, not gathers
    phi_sorted = phi[order]
    n_shells = int(np.ceil(cfg.max_length_m / cfg.shell_m))
    edges = phi_start + cfg.shell_m * np.arange(n_shells + 1)
    starts = np.searchsorted(phi_sorted, edges)
    gaps = 0
    boundary = False
    tol = cfg.continuity_tol_m
    for k in range(n_shells):
        lo, hi = starts[k], starts[k + 1]
        shell = order[lo:hi]
        rel = points_sorted[lo:hi] - centre
        along = rel @ d
        radial = np.sqrt(np.maximum(np.einsum("ij,ij->i", rel, rel) - along * along, 0.0))
        in_tube = (radial < cfg.tube_radius_m) & (along > -cfg.back_m)
        n_tube = int(np.count_nonzero(in_tube))
        if n_tube == 0:  # a gap in the data (occlusion, or past the end of the cloud)
            gaps += 1
            if gaps > cfg.patience:
                boundary = True  # the arm ends in the data, not at max_length_m
                break
            continue
        # Arm points of one shell spread along the axis where the level sets still curve round the source
        # (geodesic minus axial distance ~ (pi r / 2)^2 / (2 phi)); garment points arrive late.
        to_source = centre - source
        spread = (0.5 * np.pi * radius) ** 2 / (2.0 * max(float(np.sqrt(to_source @ to_source)), cfg.cap_m))
        excess = phi_sorted[lo:hi] - (phi_centre + offset) - slope * along
        # Garment lies outside the arm's radius, so the margin is tight outwards and loose inwards (the limb
        # narrows past the elbow and at the wrist, and the axis lags at a bend).
        dr = radial - radius
        keep = (
            in_tube
            & (dr < cfg.radial_margin_m)
            & (dr > -cfg.inner_margin_m)
            & (excess > -tol)
            & (excess < tol + spread)
        )
        take = shell[keep]
        ok = len(take) >= max(cfg.min_shell_points, cfg.min_shell_fraction * n_tube)
        if trace is not None:
            trace.append(
                {
                    "k": k,
                    "n": len(shell),
                    "n_tube": n_tube,
                    "take": len(take),
                    "ok": ok,
                    "radius": radius,
                    "slope": slope,
                    "offset": offset,
                    "res": np.round(np.sort(excess[in_tube]), 3),
                    "rad": np.round(np.sort(radial[in_tube] - radius), 3),
                }
            )
        if not ok:
            # Tube points that break continuity: the garment boundary. Its consistent points are the last
            # ring of arm (settled below); nothing after it is taken.
            accepted[take] = True
            boundary = True
            break
        gaps = 0
        accepted[take] = True
        pts = points_sorted[lo:hi][keep]
        mean = pts.sum(axis=0) / len(pts)
        axis_c, r_fit = _tube_update(
            pts, centre + float((mean - centre) @ d) * d, d, radius, cfg.radius_stiffness
        )
        new_centre = axis_c + float((mean - axis_c) @ d) * d
        phi_take = phi_sorted[lo:hi][keep]
        new_phi = float(phi_take.sum()) / len(phi_take)
        step = new_centre - centre
        advance = float(step @ d)
        if advance > 0.3 * cfg.shell_m:
            slope = float(np.clip(0.7 * slope + 0.3 * (new_phi - phi_centre) / advance, 0.8, 1.6))
            axis_pts.append(new_centre.copy())
            d = _axis_direction(axis_pts, d, cfg.axis_window)
            rings.append((new_centre.copy(), float(np.clip(r_fit, 0.015, 0.075)), new_phi))
        radius = float(np.clip(r_fit, 0.015, 0.075))
        centre, phi_centre = new_centre, new_phi
        res_take = phi_take - (phi_centre + slope * ((pts - centre) @ d))
        offset = float(np.partition(res_take, len(res_take) // 10)[len(res_take) // 10])

    # 3. The arm's end past the last ring, then U = the cap and first rings plus every point on the tube.
    a_end = _arm_end(points, phi, centre, d, radius, phi_centre, slope, cfg)
    end_centre = centre + (a_end + cfg.slice_m) * d
    rings.append((end_centre, radius, phi_centre + slope * (a_end + cfg.slice_m)))
    on_tube, arc = _tube_members(points, phi, rings, source, cfg)
    accepted |= on_tube
    accepted &= ~(
        ~on_tube & (arc > 0.0) & ~np.isin(np.arange(n), init_idx) & ~(tube0 & (dist_src < cfg.cap_m))
    )
    axial = np.full(n, np.nan)
    idx_u = np.flatnonzero(accepted)
    axial[idx_u] = arc[idx_u]
    order_u = idx_u[np.argsort(-axial[idx_u], kind="stable")]
    roi = order_u[: cfg.roi_size]
    return ArmRegions(
        uncovered_mask=accepted,
        roi_indices=roi,
        axis_points=np.asarray(axis_pts).reshape(-1, 3),
        axis_direction=d,
        axial_m=axial,
        boundary_reached=boundary,
        complete=bool(boundary and len(roi) == cfg.roi_size),
        shoulder_direction=shoulder_direction,
    )
