"""Small vectorised geometry for the simulator: rotations, signed distances to capsules and boxes, crossings of a
polyline with a closed ring, and the triangle meshes the world renders. Numpy, and scipy's Rotation for the
rotation exp/log.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross's generality costs ~15 us a call; this is called per substep)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def normalize(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    if v.ndim == 1:
        n = math.sqrt(float(v @ v))
        return v / max(n, eps)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps)


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about ``axis`` (normalised here)."""
    return rotation_exp(normalize(axis) * float(angle_rad))


def frame_from_z(z_axis: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose z column is ``z_axis`` and whose x column is ``x_hint`` made orthogonal to it."""
    z = normalize(z_axis)
    x_hint = np.asarray(x_hint, dtype=np.float64)
    x = x_hint - float(x_hint @ z) * z
    if float(x @ x) < 1e-12:  # hint parallel to z: any perpendicular will do
        x = cross3(z, np.array([1.0, 0.0, 0.0]))
        if float(x @ x) < 1e-12:
            x = cross3(z, np.array([0.0, 1.0, 0.0]))
    x = normalize(x)
    R = np.empty((3, 3))
    R[:, 0], R[:, 1], R[:, 2] = x, cross3(z, x), z
    return R


def pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def quat_xyzw_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w), pybullet's order, of a rotation matrix."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return (float(x), float(y), float(z), float(w))


# The rotation exp/log of the hardware side is scipy's (hardware must not import policies/se3.py, the policy
# side's): its log goes through the quaternion, so it keeps full precision at zero and at a half turn, where an
# arccos of the trace loses half the digits (~1e-8 rad).


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of a rotation matrix (3, 3)."""
    return float(Rotation.from_matrix(R).magnitude())


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix (3, 3): axis times angle, the angle in [0, pi]."""
    return Rotation.from_matrix(R).as_rotvec()


def rotation_exp(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a rotation vector (3,) (axis times angle, rad)."""
    return Rotation.from_rotvec(np.asarray(w, dtype=np.float64).reshape(3)).as_matrix()


# ------------------------------------------------------------------------------------------- distances


def closest_on_segment(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points on segment ab to each of ``points`` (N, 3): returns (closest (N, 3), t (N,) in [0, 1])."""
    ab = b - a
    denom = float(ab @ ab)
    t = np.zeros(points.shape[0]) if denom < 1e-18 else np.clip((points - a) @ ab / denom, 0.0, 1.0)
    return a + t[:, None] * ab, t


def capsule_sdf(points: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """Signed distance (N,) from points to the capsule (segment ab, radius); negative inside."""
    c, _ = closest_on_segment(points, a, b)
    return np.linalg.norm(points - c, axis=1) - radius


def box_sdf(points: np.ndarray, center: np.ndarray, R: np.ndarray, half_extents: np.ndarray) -> np.ndarray:
    """Signed distance (N,) from points to an oriented box (columns of R are its axes)."""
    q = np.abs((points - center) @ R) - half_extents
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(np.max(q, axis=1), 0.0)
    return outside + inside


def segment_segment_closest(
    p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closest points between segments p1q1 and p2q2 (Ericson, Real-Time Collision Detection 5.1.9)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    if a <= 1e-18 and e <= 1e-18:
        return p1.copy(), p2.copy()
    if a <= 1e-18:
        s, t = 0.0, float(np.clip(f / e, 0.0, 1.0))
    else:
        c = float(d1 @ r)
        if e <= 1e-18:
            t, s = 0.0, float(np.clip(-c / a, 0.0, 1.0))
        else:
            b = float(d1 @ d2)
            denom = a * e - b * b
            s = float(np.clip((b * f - c * e) / denom, 0.0, 1.0)) if denom > 1e-18 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t, s = 0.0, float(np.clip(-c / a, 0.0, 1.0))
            elif t > 1.0:
                t, s = 1.0, float(np.clip((b - c) / a, 0.0, 1.0))
    return p1 + s * d1, p2 + t * d2


# -------------------------------------------------------------------------------- polyline / ring crossing


def polyline_arclength(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (M,) of a polyline (M, 3), starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def point_at_arclength(points: np.ndarray, s_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Point and unit tangent of a polyline at arc length ``s_m`` (extrapolated linearly past both ends)."""
    s = polyline_arclength(points)
    i = int(np.clip(np.searchsorted(s, s_m, side="right") - 1, 0, len(points) - 2))
    tangent = normalize(points[i + 1] - points[i])
    return points[i] + (s_m - s[i]) * tangent, tangent


def _point_in_polygon_2d(pt: np.ndarray, poly: np.ndarray) -> bool:
    """Even-odd rule: is the 2-D point inside the closed polygon (M, 2)?"""
    x, y = pt
    xs, ys = poly[:, 0], poly[:, 1]
    xj, yj = np.roll(xs, 1), np.roll(ys, 1)
    cond = (ys > y) != (yj > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = (xj - xs) * (y - ys) / (yj - ys) + xs
    return bool(np.count_nonzero(cond & (x < x_cross)) % 2 == 1)


def ring_frame(ring: np.ndarray, normal_hint: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and unit normal (3,) of a closed ring of points (M, 3); the normal follows ``normal_hint``."""
    c = ring.mean(axis=0)
    _, _, vt = np.linalg.svd(ring - c, full_matrices=False)
    n = vt[2]
    if normal_hint is not None and float(n @ normal_hint) < 0:
        n = -n
    return c, n


def polyline_ring_crossings(
    polyline: np.ndarray, ring: np.ndarray, normal_hint: np.ndarray | None = None
) -> list[tuple[float, bool, np.ndarray]]:
    """Where a polyline (M, 3) crosses the plane of a closed ring (K, 3).

    Returns a list of (arc length along the polyline, inside the ring polygon?, crossing point). The ring
    may be a sampled circle (the rigid opening) or a deformed cloth hem; its plane is the best-fit plane.
    """
    c, n = ring_frame(ring, normal_hint)
    u = normalize(ring[0] - c - ((ring[0] - c) @ n) * n)
    v = cross3(n, u)
    poly2 = np.column_stack([(ring - c) @ u, (ring - c) @ v])
    s = polyline_arclength(polyline)
    d = (polyline - c) @ n
    out: list[tuple[float, bool, np.ndarray]] = []
    for i in range(len(polyline) - 1):
        d0, d1 = d[i], d[i + 1]
        if (d0 > 0) == (d1 > 0) or d0 == d1:
            continue
        t = d0 / (d0 - d1)
        p = polyline[i] + t * (polyline[i + 1] - polyline[i])
        pt2 = np.array([(p - c) @ u, (p - c) @ v])
        out.append((float(s[i] + t * (s[i + 1] - s[i])), _point_in_polygon_2d(pt2, poly2), p))
    return out


def circle_points(
    center: np.ndarray, normal: np.ndarray, radius: float, n: int = 32, x_hint=None
) -> np.ndarray:
    """(n, 3) points on a circle."""
    R = frame_from_z(normal, np.array([1.0, 0.0, 0.0]) if x_hint is None else x_hint)
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return center + radius * (np.cos(a)[:, None] * R[:, 0] + np.sin(a)[:, None] * R[:, 1])


# ----------------------------------------------------------------------------------------------- meshes


def tube_mesh(
    radii_m: np.ndarray, z_m: np.ndarray, n_around: int, double_sided: bool = False, twist: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """An open tube: ring k at height ``z_m[k]`` (increasing or decreasing) with radius ``radii_m[k]``, its
    triangles facing outward (``double_sided`` adds the inward-facing copies).

    Alternate rings are rotated by half a step (``twist``) so the triangles are close to equilateral, which
    keeps pybullet's deformable solver well conditioned. Returns vertices (R*n_around, 3) and triangles (T, 3).
    """
    radii_m, z_m = np.asarray(radii_m, float), np.asarray(z_m, float)
    verts = []
    for k, (r, z) in enumerate(zip(radii_m, z_m, strict=True)):
        off = (0.5 if (twist and k % 2) else 0.0) * 2 * np.pi / n_around
        a = np.arange(n_around) * 2 * np.pi / n_around + off
        verts.append(np.column_stack([r * np.cos(a), r * np.sin(a), np.full(n_around, z)]))
    V = np.concatenate(verts)
    tris = []
    for k in range(len(z_m) - 1):
        for j in range(n_around):
            a0, a1 = k * n_around + j, k * n_around + (j + 1) % n_around
            b0, b1 = (k + 1) * n_around + j, (k + 1) * n_around + (j + 1) % n_around
            # counter-clockwise seen from outside (pybullet's TinyRenderer culls back faces)
            if twist and k % 2:  # this ring is rotated forward: connect to the next ring's j+1
                tris += [(a0, a1, b1), (a0, b1, b0)]
            else:
                tris += [(a0, a1, b0), (a1, b1, b0)]
    F = np.array(tris, dtype=np.int64)
    if len(z_m) > 1 and z_m[-1] < z_m[0]:  # built downward: the same triangles face inward, turn them
        F = F[:, ::-1]
    if double_sided:
        F = np.concatenate([F, F[:, ::-1]])
    return V, F


def capsule_mesh(
    radius: float, length: float, n_around: int = 24, n_cap: int = 6
) -> tuple[np.ndarray, np.ndarray]:
    """A closed capsule mesh along +z centred at the origin (cylinder length ``length`` between cap centres)."""
    rings_z, rings_r = [], []
    for i in range(n_cap, 0, -1):  # bottom cap
        phi = np.pi / 2 * i / n_cap
        rings_z.append(-length / 2 - radius * np.sin(phi))
        rings_r.append(radius * np.cos(phi))
    rings_z += [-length / 2, length / 2] if length > 0 else [0.0]
    rings_r += [radius, radius] if length > 0 else [radius]
    for i in range(1, n_cap + 1):
        phi = np.pi / 2 * i / n_cap
        rings_z.append(length / 2 + radius * np.sin(phi))
        rings_r.append(radius * np.cos(phi))
    # the first and last rings collapse to poles: replace them by single vertices
    V, F = tube_mesh(np.array(rings_r[1:-1]), np.array(rings_z[1:-1]), n_around, twist=False)
    n_body = V.shape[0]
    bottom, top = n_body, n_body + 1
    V = np.concatenate([V, [[0, 0, rings_z[0]], [0, 0, rings_z[-1]]]])
    last = (len(rings_z) - 3) * n_around
    caps = []
    for j in range(n_around):
        j1 = (j + 1) % n_around
        caps.append((bottom, j1, j))
        caps.append((top, last + j, last + j1))
    F = np.concatenate([F, np.array(caps, dtype=np.int64)])
    return V, F


def box_mesh(half_extents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    hx, hy, hz = half_extents
    V = np.array(
        [[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
    )
    F = np.array(
        [
            (0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
            (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3),
        ],
        dtype=np.int64,
    )  # fmt: skip
    return V, F


def torus_mesh(ring_radius: float, tube_radius: float, n_ring: int = 32, n_tube: int = 8):
    """A hoop in the xy plane around +z."""
    verts = []
    for i in range(n_ring):
        a = 2 * np.pi * i / n_ring
        c, s = np.cos(a), np.sin(a)
        for j in range(n_tube):
            b = 2 * np.pi * j / n_tube
            r = ring_radius + tube_radius * np.cos(b)
            verts.append((r * c, r * s, tube_radius * np.sin(b)))
    tris = []
    for i in range(n_ring):
        for j in range(n_tube):
            a0 = i * n_tube + j
            a1 = i * n_tube + (j + 1) % n_tube
            b0 = ((i + 1) % n_ring) * n_tube + j
            b1 = ((i + 1) % n_ring) * n_tube + (j + 1) % n_tube
            tris += [(a0, b0, b1), (a0, b1, a1)]
    return np.array(verts), np.array(tris, dtype=np.int64)


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) of a triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    return np.unique(e, axis=0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (V, 3) of a triangle mesh."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = np.cross(b - a, c - a)
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def write_obj(path, vertices: np.ndarray, faces: np.ndarray, normals: bool = False) -> None:
    """Wavefront .obj; with ``normals`` smooth vertex normals are written too (for shading)."""
    with open(path, "w") as f:
        for v in vertices:
            f.write(f"v {v[0]:.6f} {v[1]:.6f} {v[2]:.6f}\n")
        if normals:
            for n in vertex_normals(vertices, faces):
                f.write(f"vn {n[0]:.5f} {n[1]:.5f} {n[2]:.5f}\n")
            for t in faces:
                f.write(f"f {t[0] + 1}//{t[0] + 1} {t[1] + 1}//{t[1] + 1} {t[2] + 1}//{t[2] + 1}\n")
        else:
            for t in faces:
                f.write(f"f {t[0] + 1} {t[1] + 1} {t[2] + 1}\n")
