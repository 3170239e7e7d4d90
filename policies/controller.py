"""The two-rate controller: action chunks from a policy (15 Hz) and the trajectory adaptation between them (>= 50 Hz).

Pure computation with time passed in, so the same object runs in simulation lockstep, in the real-time loop and
in tests. Every chunk is stamped with the time of the observation it was predicted from; action i of a chunk is
the target commanded during ``[t_obs + i * dt_action_s, t_obs + (i + 1) * dt_action_s)`` — exactly how the
demonstrations were recorded (a target per 15 Hz step) — and only the first ``execution_horizon`` actions are
used, plus, in real time, up to ``bridge_actions`` more of its predicted actions while the next chunk is being
computed (the next chunk is asked for when T_a actions have run). A chunk whose usable actions are all in the
past is stale and gives no command (the loop holds and counts a miss). Between actions the trajectory
adaptation re-projects the held target at the loop's own rate.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


class ChunkPolicy(Protocol):
    """Anything that turns an observation into a chunk of end-effector target poses."""

    def predict_poses(
        self, points_base: np.ndarray, T_base_tcp: np.ndarray, image: np.ndarray | None = None
    ) -> np.ndarray:
        """points_base (N, 3), T_base_tcp (4, 4), image (H, W, 3) for image methods -> (T_p, 4, 4) targets.

        A policy with several observation steps (T_o > 1) also takes ``history=``: the T_o - 1 earlier
        observations as (points_base, T_base_tcp, image) tuples, oldest first, one action period apart."""
        ...


class MotionAdapter(Protocol):
    """The trajectory adaptation as the controller uses it (policies.adaptation.TrajectoryAdapter meets it).

    An adapter that computes off the control thread (studyapp.runner.isolated.ProcessAdapter) says so with
    ``asynchronous = True``; the real-time loop then also tells it, through ``observe(points)``, the cloud of
    each chunk it requests, and hands it whole frames (it samples them itself).
    """

    def set_reference(self, points_base: np.ndarray, t_s: float | None = None) -> None:
        """Take the reference region R_t from the cloud the chunk was predicted from (``t_s``: its time)."""
        ...

    def correction(
        self, points_base: np.ndarray, t_s: float | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """The bounded correction T^lambda (4, 4) for the current cloud (``t_s``: its time), and diagnostics.

        The times are the clouds' own (their exposure, in any one clock): the adaptation checks with them
        that a correction does not move the arm faster than an arm moves."""
        ...


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    dt_action_s: float = 1.0 / 15.0  # spacing of actions inside a chunk (demonstrations at 15 Hz)
    chunk_period_s: float = 4.0 / 15.0  # how often a new chunk is asked for: after its T_a actions ran
    execution_horizon: int = 4  # T_a
    prediction_horizon: int = 8  # T_p
    use_adaptation: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.dt_action_s <= 1:
            raise ValueError(f"ControllerConfig.dt_action_s must be in (0, 1] s, got {self.dt_action_s}")
        if not 0 < self.chunk_period_s <= 5:
            raise ValueError(
                f"ControllerConfig.chunk_period_s must be in (0, 5] s, got {self.chunk_period_s}"
            )
        if not 1 <= self.execution_horizon <= self.prediction_horizon:
            raise ValueError(
                f"ControllerConfig.execution_horizon must be in [1, prediction_horizon={self.prediction_horizon}], "
                f"got {self.execution_horizon}"
            )


@dataclass(frozen=True)
class Command:
    """What the controller wants the robot to do now."""

    T_base_target: np.ndarray | None  # (4, 4); None: no fresh action (stale chunk) -> hold
    t_obs_s: float | None  # the observation time the action came from
    action_index: float  # fractional index into the chunk
    correction: np.ndarray  # (4, 4) T^lambda applied to the position (identity without TA)
    diagnostics: dict[str, Any]


HANDOVERS = ("bridge", "early", "hold")


@dataclass
class Handover:
    """How a chunk hands over to the next while the network samples (real time; lockstep never waits).

    ``bridge``: ask for the next chunk when the current one's T_a actions have run, and meanwhile keep
    commanding its next predicted actions (T_a..T_p-1), as diffusion_policy's real-robot loop does: a chunk per
    T_a actions, no hold, no extra inference. ``early``: ask early by the slowest of the last few inference
    latencies plus a control period, so the next chunk is there when T_a actions end (at least one action early,
    at most half a chunk: a slow network must not turn into ever more chunks and slower inference; a chunk of
    T_a = 1 cannot be asked for early). ``hold``: ask when T_a actions end and hold the last target meanwhile.
    """

    mode: str = "bridge"
    control_period_s: float = 1.0 / 60.0
    _latencies_s: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.mode not in HANDOVERS:
            raise ValueError(f"Handover.mode must be one of {HANDOVERS}, got {self.mode!r}")

    def bridge_actions(self, cfg: ControllerConfig) -> int:
        return cfg.prediction_horizon - cfg.execution_horizon if self.mode == "bridge" else 0

    def request_lead_s(self, cfg: ControllerConfig) -> float:
        if self.mode != "early":
            return 0.0
        max_lead = cfg.chunk_period_s / 2 if cfg.execution_horizon > 1 else 0.0
        recent = max(self._latencies_s[-8:]) if self._latencies_s else cfg.dt_action_s
        return float(np.clip(recent + self.control_period_s, min(cfg.dt_action_s, max_lead), max_lead))

    def inference_took(self, latency_s: float) -> None:
        self._latencies_s.append(latency_s)
        del self._latencies_s[:-8]


@dataclass
class Controller:
    config: ControllerConfig
    adapter: MotionAdapter | None = None
    _poses: np.ndarray | None = None  # (T_p, 4, 4)
    _t_obs: float | None = None
    _requested_at: float | None = None
    # How much earlier than ``chunk_period_s`` the next chunk is asked for, so it is ready when the current
    # chunk's actions run out (the real-time loop sets it from the measured inference latency; 0 in lockstep).
    request_lead_s: float = 0.0
    # How many predicted actions past T_a a chunk may still give while the next one is computed (the real-time
    # loop's "bridge" hand-over sets T_p - T_a; 0: hold at T_a).
    bridge_actions: int = 0
    stats: dict[str, int] = field(default_factory=lambda: {"chunks": 0, "stale_commands": 0, "commands": 0})
    # Real time: how chunks hand over (sets request_lead_s and bridge_actions); None in lockstep.
    handover: Handover | None = None

    def __post_init__(self) -> None:
        if self.config.use_adaptation and self.adapter is None:
            raise ValueError("ControllerConfig.use_adaptation is on but no adapter was given")
        if self.handover is not None:
            self.bridge_actions = self.handover.bridge_actions(self.config)
            self.request_lead_s = self.handover.request_lead_s(self.config)

    def inference_took(self, latency_s: float) -> None:
        """A chunk took this long to predict (real time): an ``early`` hand-over asks that much sooner."""
        if self.handover is not None:
            self.handover.inference_took(latency_s)
            self.request_lead_s = self.handover.request_lead_s(self.config)

    def reset(self) -> None:
        self._poses = self._t_obs = self._requested_at = None
        self.stats = {"chunks": 0, "stale_commands": 0, "commands": 0}

    def wants_chunk(self, now_s: float) -> bool:
        if self._requested_at is None:
            return True
        return now_s - self._requested_at >= self.config.chunk_period_s - self.request_lead_s - 1e-9

    def mark_requested(self, now_s: float) -> None:
        self._requested_at = now_s

    def accept_chunk(
        self,
        t_obs_s: float,
        poses: np.ndarray,
        points_base: np.ndarray | None = None,
        points_t_s: float | None = None,
    ) -> bool:
        """Install a chunk predicted from the observation at `t_obs_s`. An older chunk than the current is dropped.

        `points_base` is the cloud it was predicted from (the adaptation's reference), `points_t_s` that cloud's
        own time."""
        poses = np.asarray(poses, dtype=float)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < self.config.execution_horizon:
            # a BC-LSTM step gives one action: its controller runs with execution_horizon = 1
            raise ValueError(
                f"expected poses (T_p>={self.config.execution_horizon}, 4, 4), got {poses.shape}"
            )
        if self._t_obs is not None and t_obs_s <= self._t_obs:
            return False
        self._poses, self._t_obs = poses, t_obs_s
        if self.config.use_adaptation and self.adapter is not None and points_base is not None:
            self.adapter.set_reference(points_base, t_s=points_t_s)
        self.stats["chunks"] += 1
        return True

    def command(
        self, now_s: float, points_base: np.ndarray | None = None, points_t_s: float | None = None
    ) -> Command:
        """The target for time `now_s`, adapted to the newest cloud (`points_t_s` its own time) when TA is on."""
        eye = np.eye(4)
        self.stats["commands"] += 1
        if self._poses is None or self._t_obs is None:
            self.stats["stale_commands"] += 1
            return Command(None, None, -1.0, eye, {"stale": True})
        cfg = self.config
        k = (now_s - self._t_obs) / cfg.dt_action_s  # fractional action index at now
        i = max(int(np.floor(k + 1e-9)), 0)
        if i >= min(cfg.execution_horizon + max(self.bridge_actions, 0), len(self._poses)):
            self.stats["stale_commands"] += 1
            return Command(None, self._t_obs, k, eye, {"stale": True})
        target = self._poses[i]
        correction, diag = eye, {}
        if cfg.use_adaptation and self.adapter is not None and points_base is not None:
            correction, diag = self.adapter.correction(points_base, t_s=points_t_s)
            # TA moves the position only; the predicted orientation is kept (paper, Eq. 12).
            target = target.copy()
            target[:3, 3] = correction[:3, :3] @ target[:3, 3] + correction[:3, 3]
        return Command(target, self._t_obs, k, correction, {"stale": False, **diag})


PolicyFactory = Callable[[], ChunkPolicy]
