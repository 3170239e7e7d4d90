"""A kinematic model of the UR10e: forward kinematics, damped least-squares IK, speed limits and joint momentum.

Published values (Universal Robots, "DH parameters for calculations of kinematics and dynamics",
universal-robots.com/articles/ur/application-installation/dh-parameters-for-calculations-of-kinematics-and-dynamics/,
UR10e row; and the UR10e technical specifications sheet):

* standard DH: a = [0, -0.6127, -0.57155, 0, 0, 0] m, d = [0.1807, 0, 0, 0.17415, 0.11985, 0.11655] m,
  alpha = [pi/2, 0, 0, pi/2, -pi/2, 0];
* link masses [7.369, 13.051, 3.989, 2.1, 1.98, 0.615] kg and centres of mass (in each link's DH frame)
  [0.021, 0, 0.027], [0.38, 0, 0.158], [0.24, 0, 0.068], [0, 0.007, 0.018], [0, 0.007, 0.018], [0, 0, -0.026] m;
* joint speed limits: base and shoulder 120 deg/s, elbow and wrists 180 deg/s; reach 1.3 m.

The simulator's base frame is the DH base frame (the UR controller's "base" is this frame turned by pi about
z). The arm is *kinematic*: the TCP follows commanded targets within the speed limits and the joints are
recovered by IK; no joint torques are simulated. Joint momentum is our definition, the sum over links of
mass times centre-of-mass speed (kg m/s), an approximation of what the UR safety system limits, uncalibrated.
"""

from __future__ import annotations

import math

import numpy as np

from hardware.sim.geometry import rotation_log

DH_A = np.array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0])
DH_D = np.array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655])
DH_ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])
LINK_MASS_KG = np.array([7.369, 13.051, 3.989, 2.1, 1.98, 0.615])
LINK_COM_M = np.array(
    [
        [0.021, 0.0, 0.027],
        [0.38, 0.0, 0.158],
        [0.24, 0.0, 0.068],
        [0.0, 0.007, 0.018],
        [0.0, 0.007, 0.018],
        [0, 0, -0.026],
    ]
)
JOINT_SPEED_LIMIT_RAD_S = np.radians([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
REACH_M = 1.3


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array(
        [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1.0]]
    )


def link_frames(q_rad: np.ndarray) -> np.ndarray:
    """(7, 4, 4): T_base_link_i for i = 0 (base) .. 6 (flange)."""
    q = np.asarray(q_rad, dtype=float)
    if q.shape != (6,):
        raise ValueError(f"q_rad: expected (6,), got {q.shape}")
    frames = np.empty((7, 4, 4))
    frames[0] = np.eye(4)
    for i in range(6):
        frames[i + 1] = frames[i] @ _dh(q[i], DH_D[i], DH_A[i], DH_ALPHA[i])
    return frames


def forward(q_rad: np.ndarray, T_flange_tcp: np.ndarray | None = None) -> np.ndarray:
    """T_base_tcp (4, 4) (the flange when ``T_flange_tcp`` is None)."""
    T = link_frames(q_rad)[6]
    return T if T_flange_tcp is None else T @ T_flange_tcp


def com_positions(q_rad: np.ndarray) -> np.ndarray:
    """(6, 3) link centres of mass in the base frame."""
    F = link_frames(q_rad)[1:]
    return np.einsum("nij,nj->ni", F[:, :3, :3], LINK_COM_M) + F[:, :3, 3]


def joint_momentum_kgms(q_prev: np.ndarray, q_now: np.ndarray, dt_s: float) -> float:
    """Sum over links of mass * |centre-of-mass velocity| (finite difference over ``dt_s``)."""
    if dt_s <= 0:
        return 0.0
    v = (com_positions(q_now) - com_positions(q_prev)) / dt_s
    return float(LINK_MASS_KG @ np.linalg.norm(v, axis=1))


def jacobian(q_rad: np.ndarray, T_flange_tcp: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Geometric Jacobian (6, 6) of the TCP (linear rows first) and T_base_tcp."""
    F = link_frames(q_rad)
    T = F[6] if T_flange_tcp is None else F[6] @ T_flange_tcp
    p = T[:3, 3]
    J = np.empty((6, 6))
    for i in range(6):
        z = F[i][:3, 2]
        o = F[i][:3, 3]
        r = p - o
        J[:3, i] = (z[1] * r[2] - z[2] * r[1], z[2] * r[0] - z[0] * r[2], z[0] * r[1] - z[1] * r[0])
        J[3:, i] = z
    return J, T


def pose_error(T_target: np.ndarray, T_now: np.ndarray) -> np.ndarray:
    """(6,) position error and rotation error (axis-angle, base frame) from ``T_now`` to ``T_target``."""
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T_now[:3, 3]
    e[3:] = rotation_log(T_target[:3, :3] @ T_now[:3, :3].T)
    return e


def inverse(
    T_target: np.ndarray,
    q_seed: np.ndarray,
    T_flange_tcp: np.ndarray | None = None,
    *,
    iterations: int = 30,
    tol_m: float = 1e-5,
    tol_rad: float = 1e-4,
    damping: float = 0.02,
) -> tuple[np.ndarray, bool]:
    """Damped least-squares IK from ``q_seed``; returns (q, converged)."""
    q = np.asarray(q_seed, dtype=float).copy()
    lam2 = damping**2
    for _ in range(iterations):
        J, T = jacobian(q, T_flange_tcp)
        e = pose_error(T_target, T)
        if np.linalg.norm(e[:3]) < tol_m and np.linalg.norm(e[3:]) < tol_rad:
            return q, True
        dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
        step = np.abs(dq).max()
        if step > 0.5:  # keep Newton steps small far from the solution
            dq *= 0.5 / step
        q += dq
    J, T = jacobian(q, T_flange_tcp)
    e = pose_error(T_target, T)
    return q, bool(np.linalg.norm(e[:3]) < 10 * tol_m and np.linalg.norm(e[3:]) < 10 * tol_rad)


def limit_joint_step(dq: np.ndarray, dt_s: float) -> float:
    """Largest fraction in (0, 1] of the joint step ``dq`` that respects the joint speed limits over ``dt_s``."""
    ratio = np.abs(dq) / (JOINT_SPEED_LIMIT_RAD_S * dt_s)
    worst = float(ratio.max())
    return 1.0 if worst <= 1.0 else 1.0 / worst


def link_segments(q_rad: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Capsules (start, end, radius) between consecutive DH origins, base to flange: a drawing of the arm for
    the camera (the real links are offset along the joint axes; the robot never collides in this model)."""
    o = link_frames(q_rad)[:, :3, 3]
    radii = (0.075, 0.065, 0.055, 0.045, 0.045, 0.04)
    return [(o[i].copy(), o[i + 1].copy(), radii[i]) for i in range(6)]
