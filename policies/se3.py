"""The one SE(3) exponential and logarithm of the project (twist = (rho, omega): translation part first).

Rotations go through unit quaternions with scipy's ``Rotation`` arithmetic (Markley's well-conditioned
matrix-to-quaternion, series near zero), written out in scalars: the adaptation takes several logarithms
per 50 Hz step, and scipy's per-call overhead was most of their cost (same results, to the bit, on 20,000
rotations near 0, near pi and between). The translation part uses the closed-form left Jacobian of SO(3) and
its inverse with series expansions near zero, so ``exp(log(T)) == T`` to machine precision over the whole
range.
"""

from __future__ import annotations

import math

import numpy as np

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


def _quaternion_of(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix: Markley's method (the largest of the trace
    and the diagonal picks the well-conditioned formula), as scipy's Rotation.from_matrix."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    trace = r00 + r11 + r22
    diag = (r00, r11, r22)
    i = max(range(3), key=diag.__getitem__)
    if diag[i] > trace:  # (ties go to the diagonal, as argmax over (r00, r11, r22, trace) does)
        m = ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22))
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [0.0, 0.0, 0.0, 0.0]
        q[i] = 1.0 - trace + 2.0 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[k] = m[k][i] + m[i][k]
        q[3] = m[k][j] - m[j][k]
    else:
        q = [r21 - r12, r02 - r20, r10 - r01, 1.0 + trace]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[3] < 0:
        n = -n
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def _rotvec_of(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,), angle in [0, pi], of a rotation matrix (scipy's as_rotvec arithmetic)."""
    x, y, z, w = _quaternion_of(R)
    angle = 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    if angle <= 1e-3:  # Taylor series of angle / sin(angle / 2)
        a2 = angle * angle
        scale = 2.0 + a2 / 12.0 + 7.0 * a2 * a2 / 2880.0
    else:
        scale = angle / math.sin(angle / 2.0)
    return np.array([scale * x, scale * y, scale * z])


def _matrix_of(omega: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector (scipy's from_rotvec(...).as_matrix() arithmetic)."""
    o0, o1, o2 = float(omega[0]), float(omega[1]), float(omega[2])
    angle = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
    if angle <= 1e-3:  # Taylor series of sin(angle / 2) / angle
        a2 = angle * angle
        scale = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
    else:
        scale = math.sin(angle / 2.0) / angle
    x, y, z, w = scale * o0, scale * o1, scale * o2, math.cos(angle / 2.0)
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array(
        [
            [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
            [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
            [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2],
        ]
    )


def exp(xi: np.ndarray) -> np.ndarray:
    """Twist (6,) = (rho [m], omega [rad]) -> 4x4 homogeneous transform."""
    xi = _check_xi(xi)
    rho, omega = xi[:3], xi[3:]
    T = np.eye(4)
    T[:3, :3] = _matrix_of(omega)
    T[:3, 3] = _left_jacobian(omega) @ rho
    return T


def log(T: np.ndarray) -> np.ndarray:
    """4x4 rigid transform -> twist (6,) = (rho [m], omega [rad]), with |omega| in [0, pi]."""
    T = _check_T(T)
    omega = _rotvec_of(T[:3, :3])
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
    return float(np.linalg.norm(_rotvec_of(T[:3, :3])))
