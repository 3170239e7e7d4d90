"""Sampling-based model-predictive control over end-effector action sequences: the cross-entropy method.

The planner knows nothing of garments: it samples H-step sequences of small end-effector increments around
its current mean (translation in the base frame, rotation as a base-frame rotation vector), turns them into
absolute target poses from the measured one, asks a :class:`WorldModel` what would follow, keeps the
``elites`` cheapest and refits a diagonal Gaussian to them, ``iterations`` times. The plan handed out is the
final mean; its first target is the one to execute, and the rest warm-starts the next step's plan (shifted
by one, the last increment repeated), as in CEM/MPPI practice. Diff-MPC plugs its learned garment-dynamics
model in as the world model; tests plug in hand-written ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from policies.preprocess import pose_to_vec9


@dataclass(frozen=True, kw_only=True)
class MPCConfig:
    horizon: int = 4  # planned steps at the control rate
    samples: int = 64
    iterations: int = 3
    elites: int = 8
    init_std_m: float = 0.008  # per step and axis
    init_std_rad: float = 0.04
    min_std_m: float = 0.001
    min_std_rad: float = 0.005
    max_step_m: float = 0.015  # per control step: 0.225 m/s at 15 Hz, the expert's range
    max_step_rad: float = 0.08
    w_progress: float = 1.0  # predicted dressing ratio at the horizon (reward)
    w_value: float = 1.0  # predicted dressing ratio two seconds beyond it (reward)
    w_contact: float = 1.0  # summed predicted probability of invalid garment-body contact (cost)
    w_effort: float = 0.02  # summed squared increments relative to the step limits (cost)

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.samples < 2 or self.iterations < 1:
            raise ValueError(
                f"horizon >= 1, samples >= 2 and iterations >= 1 expected, got "
                f"{self.horizon}, {self.samples}, {self.iterations}"
            )
        if not 1 <= self.elites <= self.samples:
            raise ValueError(f"elites: expected 1..samples={self.samples}, got {self.elites}")
        for name in ("init_std_m", "init_std_rad", "min_std_m", "min_std_rad", "max_step_m", "max_step_rad"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        for name in ("w_progress", "w_value", "w_contact", "w_effort"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Prediction:
    """What a world model expects of K candidate sequences: ``progress`` (K,) dressing ratio after the last
    step, ``value`` (K,) the ratio expected some time later, ``contact`` (K, H) probability of invalid
    garment-body contact after each step."""

    progress: np.ndarray
    value: np.ndarray
    contact: np.ndarray


class WorldModel(Protocol):
    def rollout(self, T_base_tcp: np.ndarray, targets: np.ndarray) -> Prediction:
        """``T_base_tcp`` (4, 4) the measured pose; ``targets`` (K, H, 4, 4) the candidate target poses."""
        ...


def increments_to_targets(T_base_tcp: np.ndarray, increments: np.ndarray) -> np.ndarray:
    """(K, H, 6) increments [dx, dy, dz, rx, ry, rz] (base frame) -> (K, H, 4, 4) absolute targets, each
    applied to the previous target, starting from ``T_base_tcp``."""
    k, h, _ = increments.shape
    out = np.empty((k, h, 4, 4))
    out[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    position = np.broadcast_to(T_base_tcp[:3, 3], (k, 3)).copy()
    rotation = Rotation.from_matrix(np.broadcast_to(T_base_tcp[:3, :3], (k, 3, 3)))
    for i in range(h):
        position = position + increments[:, i, :3]
        rotation = Rotation.from_rotvec(increments[:, i, 3:]) * rotation
        out[:, i, :3, :3] = rotation.as_matrix()
        out[:, i, :3, 3] = position
    return out


class CEMPlanner:
    """Stateful between steps of one trial (the warm start); call :meth:`reset` at its start. ``model`` is
    the world model to plan through, or given per call (a learned one is built around each observation)."""

    def __init__(self, model: WorldModel | None = None, config: MPCConfig | None = None) -> None:
        self.model = model
        self.config = config or MPCConfig()
        c = self.config
        self._limit = np.array([c.max_step_m] * 3 + [c.max_step_rad] * 3)
        self._init_std = np.array([c.init_std_m] * 3 + [c.init_std_rad] * 3)
        self._min_std = np.array([c.min_std_m] * 3 + [c.min_std_rad] * 3)
        self.reset()

    def reset(self) -> None:
        self._mean = np.zeros((self.config.horizon, 6))

    def cost(self, increments: np.ndarray, prediction: Prediction) -> np.ndarray:
        """(K,) cost of each candidate: effort and contact against predicted progress."""
        c = self.config
        effort = ((increments / self._limit) ** 2).sum(axis=(1, 2))
        return (
            -c.w_progress * prediction.progress
            - c.w_value * prediction.value
            + c.w_contact * prediction.contact.sum(axis=1)
            + c.w_effort * effort
        )

    def plan(
        self, T_base_tcp: np.ndarray, rng: np.random.Generator, model: WorldModel | None = None
    ) -> np.ndarray:
        """(H, 4, 4) planned targets from the measured pose; the first is to be executed now."""
        c = self.config
        model = model or self.model
        if model is None:
            raise ValueError("CEMPlanner.plan: no world model given")
        T_base_tcp = np.asarray(T_base_tcp, dtype=np.float64)
        mean, std = self._mean.copy(), np.broadcast_to(self._init_std, (c.horizon, 6)).copy()
        for _ in range(c.iterations):
            noise = rng.standard_normal((c.samples, c.horizon, 6))
            noise[0] = 0.0  # the current mean is always a candidate
            increments = np.clip(mean + std * noise, -self._limit, self._limit)
            targets = increments_to_targets(T_base_tcp, increments)
            costs = self.cost(increments, model.rollout(T_base_tcp, targets))
            elite = np.argsort(costs)[: c.elites]
            mean = increments[elite].mean(axis=0)
            std = np.maximum(increments[elite].std(axis=0), self._min_std)
        self._mean = np.concatenate([mean[1:], mean[-1:]])  # warm start: shift by one step
        return increments_to_targets(T_base_tcp, mean[None])[0]

    def plan_vec9(
        self, T_base_tcp: np.ndarray, rng: np.random.Generator, model: WorldModel | None = None
    ) -> np.ndarray:
        """(H, 9) [x, y, z, rot6d] planned targets, the policies' action representation."""
        return pose_to_vec9(self.plan(T_base_tcp, rng, model))
