"""The one SE(3) exponential and logarithm of the project (twist = (rho, omega): translation part first).

Rotations go through ``scipy.spatial.transform.Rotation`` (rotation vectors), which handles the small-angle
and near-pi cases; the translation part uses the closed-form left Jacobian of SO(3) and its inverse with
series expansions near zero, so ``exp(log(T)) == T`` to machine precision over the whole range.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Below this angle the closed forms lose digits to cancellation; their Taylor series are exact to ~1e-16.
_SMALL_ANGLE_RAD = 1e-4


def _check_T(T: np.ndarray, name: str = "T") -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected (4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains non-finite values")
    return T


def _check_xi(xi: np.ndarray) -> np.ndarray:
    xi = np.asarray(xi, dtype=np.float64)
    if xi.shape != (6,):
        raise ValueError(f"xi: expected (6,), got {xi.shape}")
    if not np.all(np.isfinite(xi)):
        raise ValueError("xi: contains non-finite values")
    return xi


def hat(omega: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) skew-symmetric matrix, hat(a) @ b == cross(a, b)."""
    w = np.asarray(omega, dtype=np.float64).reshape(3)
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _left_jacobian(omega: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(omega))
    W = hat(omega)
    W2 = W @ W
    if theta < _SMALL_ANGLE_RAD:
        a = 0.5 - theta**2 / 24.0
        b = 1.0 / 6.0 - theta**2 / 120.0
    else:
        a = (1.0 - np.cos(theta)) / theta**2
        b = (theta - np.sin(theta)) / theta**3
    return np.eye(3) + a * W + b * W2


def _left_jacobian_inverse(omega: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(omega))
    W = hat(omega)
    W2 = W @ W
    if theta < _SMALL_ANGLE_RAD:
        c = 1.0 / 12.0 + theta**2 / 720.0
    else:
        half = 0.5 * theta
        # 1/theta^2 - (1 + cos)/(2 theta sin), written with the half angle to stay finite up to pi.
        c = (1.0 - half / np.tan(half)) / theta**2
    return np.eye(3) - 0.5 * W + c * W2


def exp(xi: np.ndarray) -> np.ndarray:
    """Twist (6,) = (rho [m], omega [rad]) -> 4x4 homogeneous transform."""
    xi = _check_xi(xi)
    rho, omega = xi[:3], xi[3:]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(omega).as_matrix()
    T[:3, 3] = _left_jacobian(omega) @ rho
    return T


def log(T: np.ndarray) -> np.ndarray:
    """4x4 rigid transform -> twist (6,) = (rho [m], omega [rad]), with |omega| in [0, pi]."""
    T = _check_T(T)
    omega = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    rho = _left_jacobian_inverse(omega) @ T[:3, 3]
    return np.concatenate([rho, omega])


def norm(T: np.ndarray) -> float:
    """||Log T|| (Euclidean norm of the twist; metres and radians weighed equally, as in the paper)."""
    return float(np.linalg.norm(log(T)))


def power(T: np.ndarray, fraction: float) -> np.ndarray:
    """T^fraction = Exp(fraction * Log T): the geodesic from the identity, stopped at ``fraction``."""
    fraction = float(fraction)
    if not np.isfinite(fraction):
        raise ValueError(f"fraction: expected a finite number, got {fraction!r}")
    return exp(fraction * log(T))


def inverse(T: np.ndarray) -> np.ndarray:
    """Rigid inverse of a 4x4 transform (R^T, -R^T t)."""
    T = _check_T(T)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    T = _check_T(T)
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected (N, 3), got {points.shape}")
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_angle_rad(T: np.ndarray) -> float:
    """Angle of the rotation part of a 4x4 transform, in [0, pi]."""
    T = _check_T(T)
    return float(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec()))
