"""Speed caps on a stream of TCP targets, applied at each call's *real* period (pure functions over 4x4 poses).

A cap written as "one nominal period of motion per call" lets a caller that calls faster than the nominal rate
move the robot faster than the cap (the runner calls at 60 Hz, so a 15 Hz clamp allowed 4x the speed). Here the
allowance of a call is the time that really passed since the previous one, so the commanded path never moves
faster than the cap however irregular the calls are. Rotations go through scipy's rotation vectors.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from hardware.contracts import check_pose


def step_toward(
    T_from: np.ndarray, T_to: np.ndarray, *, max_distance_m: float, max_angle_rad: float
) -> np.ndarray:
    """The pose on the way from ``T_from`` to ``T_to`` no more than ``max_distance_m`` and ``max_angle_rad``
    away from ``T_from`` (translation and rotation clamped separately, each keeping its direction). (4, 4)."""
    d = T_to[:3, 3] - T_from[:3, 3]
    dist = float(np.linalg.norm(d))
    if dist > max_distance_m:
        d = d * (max_distance_m / dist) if dist > 0 else d
    w = Rotation.from_matrix(T_to[:3, :3] @ T_from[:3, :3].T).as_rotvec()
    angle = float(np.linalg.norm(w))
    if angle > max_angle_rad:
        w = w * (max_angle_rad / angle)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(w).as_matrix() @ T_from[:3, :3]
    out[:3, 3] = T_from[:3, 3] + d
    return out


def pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation metres, rotation angle radians) between two poses."""
    dist = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    angle = float(np.linalg.norm(Rotation.from_matrix(T_b[:3, :3] @ T_a[:3, :3].T).as_rotvec()))
    return dist, angle


@dataclass(frozen=True, kw_only=True)
class SpeedCaps:
    max_tcp_speed_mps: float
    max_tcp_angular_speed_rad_s: float
    # A call after a longer pause than this is allowed only this much time's motion: a caller that stalled
    # must not have "saved up" a jump.
    max_gap_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("max_tcp_speed_mps", "max_tcp_angular_speed_rad_s", "max_gap_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {v}")


class TargetLimiter:
    """Clamps each target to what the caps allow in the time since the previous call, from the previous
    *accepted* target (the commanded path), and says what it accepted.

    ``reset(T)`` anchors it (to the measured pose at connect, after a stop or a protective stop); the first call
    after a reset may move only ``max_gap_s`` worth. Two calls at the same instant allow no motion.
    """

    def __init__(self, caps: SpeedCaps, clock: Callable[[], float] = time.monotonic) -> None:
        self.caps = caps
        self.clock = clock
        self._T: np.ndarray | None = None
        self._t: float | None = None

    @property
    def anchored(self) -> bool:
        return self._T is not None

    @property
    def last_target(self) -> np.ndarray | None:
        return None if self._T is None else self._T.copy()

    def reset(self, T_base_tcp: np.ndarray, now_s: float | None = None) -> None:
        self._T = check_pose(T_base_tcp, "T_base_tcp").copy()
        self._t = self.clock() if now_s is None else now_s

    def limit(self, T_target: np.ndarray, now_s: float | None = None) -> tuple[np.ndarray, float]:
        """(the accepted target (4, 4), the real period it was allowed for, seconds)."""
        if self._T is None or self._t is None:
            raise RuntimeError("TargetLimiter.limit before reset(): anchor it to the measured pose first")
        T_target = check_pose(T_target, "T_base_tcp")
        now = self.clock() if now_s is None else now_s
        dt = min(max(now - self._t, 0.0), self.caps.max_gap_s)
        sent = step_toward(
            self._T,
            T_target,
            max_distance_m=self.caps.max_tcp_speed_mps * dt,
            max_angle_rad=self.caps.max_tcp_angular_speed_rad_s * dt,
        )
        self._T, self._t = sent, now
        return sent.copy(), dt
