"""Extrinsic calibration math: the rigid transform that best maps camera points onto robot-base points (Kabsch /
Umeyama without scale, by SVD), and the sphere fit that finds a calibration sphere's centre in a depth cloud.

Pure numpy on arrays checked at the boundary; what a calibration *is* (stored, dated, too old) is the
application's business (studyapp.rig.calibration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _points(name: str, p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: contains non-finite values")
    return p


@dataclass(frozen=True, kw_only=True)
class RigidFit:
    T_target_source: np.ndarray  # (4, 4)
    residuals_m: np.ndarray  # (N,) distance of each mapped source point from its target point

    @property
    def rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_m**2)))

    @property
    def max_m(self) -> float:
        return float(self.residuals_m.max())


def fit_rigid(points_source: np.ndarray, points_target: np.ndarray) -> RigidFit:
    """Least-squares R, t with ``target ~ R @ source + t`` (Kabsch, reflection excluded). (N, 3), (N, 3), N >= 3
    and not collinear (the rotation about the line would be undetermined)."""
    src, dst = _points("points_source", points_source), _points("points_target", points_target)
    if src.shape != dst.shape:
        raise ValueError(f"points_source/points_target: shapes differ, {src.shape} vs {dst.shape}")
    if src.shape[0] < 3:
        raise ValueError(f"need at least 3 point pairs, got {src.shape[0]}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    A, B = src - mu_s, dst - mu_d
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[1] < 1e-6 * max(sv[0], 1e-12) or sv[1] < 1e-4:
        raise ValueError("the source points are (nearly) collinear: spread the poses out in all directions")
    U, _, Vt = np.linalg.svd(A.T @ B)
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = mu_d - R @ mu_s
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    residuals = np.linalg.norm(src @ R.T + t - dst, axis=1)
    return RigidFit(T_target_source=T, residuals_m=residuals)


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Algebraic least-squares sphere through (N, 3) points, N >= 4: (centre (3,), radius, RMS of the points'
    distance from the surface)."""
    p = _points("points", points)
    if p.shape[0] < 4:
        raise ValueError(f"fit_sphere: need at least 4 points, got {p.shape[0]}")
    A = np.column_stack([2.0 * p, np.ones(len(p))])
    b = np.sum(p**2, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    centre = sol[:3]
    r2 = sol[3] + centre @ centre
    if r2 <= 0:
        raise ValueError("fit_sphere: the points do not lie on a sphere")
    radius = float(np.sqrt(r2))
    rms = float(np.sqrt(np.mean((np.linalg.norm(p - centre, axis=1) - radius) ** 2)))
    return centre, radius, rms


def nearest_blob(points_camera: np.ndarray, depth_band_m: float = 0.06) -> np.ndarray:
    """The points within ``depth_band_m`` of the nearest return along the optical axis (camera frame, z forward):
    the calibration sphere held closest to the camera. (N, 3) -> (M, 3)."""
    p = _points("points_camera", points_camera)
    p = p[p[:, 2] > 0]
    if len(p) == 0:
        raise ValueError("nearest_blob: the cloud is empty")
    z0 = np.percentile(p[:, 2], 0.5)  # robust against a few flying pixels
    near = p[p[:, 2] <= z0 + depth_band_m]
    # keep the connected part around the nearest point (a crude single-link cut in the image plane)
    c = near[np.argmin(near[:, 2])]
    return near[np.linalg.norm(near[:, :2] - c[:2], axis=1) <= 2.5 * depth_band_m]
