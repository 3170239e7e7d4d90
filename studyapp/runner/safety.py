"""The safety supervisor: independent of the policy, it watches every robot state sample and decides to stop.

It is deliberately small and pure (no devices, no threads): the control loop calls ``check`` once per cycle with
the newest state and stops the robot in that same cycle when a verdict comes back.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, kw_only=True)
class SafetyLimits:
    max_joint_momentum_kgms: float
    max_tool_force_n: float
    stall_timeout_s: float
    # The robot counts as advancing when its TCP moved at least this far within the stall window.
    stall_min_motion_m: float = 0.01
    device_timeout_s: float = 0.5

    def __post_init__(self) -> None:
        for name in (
            "max_joint_momentum_kgms",
            "max_tool_force_n",
            "stall_timeout_s",
            "stall_min_motion_m",
            "device_timeout_s",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"SafetyLimits.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True, kw_only=True)
class SafetySample:
    """One robot-state sample as the supervisor sees it."""

    t_s: float  # monotonic time of the sample
    joint_momentum_kgms: float
    tool_force_n: float  # magnitude of the tool force
    tcp_position_m: np.ndarray  # (3,) base frame
    protective_stop: bool = False
    stop_message: str = ""  # the controller's reason ("tool force 142 N over 120 N"), if it gives one


@dataclass(frozen=True, kw_only=True)
class SafetyVerdict:
    """Why the trial must end now. `kind` is the termination reason code."""

    kind: str  # safety_momentum | safety_force | stall | protective_stop | device_fault
    value: float | None
    limit: float | None
    t_s: float
    message: str


@dataclass
class SafetySupervisor:
    limits: SafetyLimits
    _history: deque[tuple[float, np.ndarray]] = field(default_factory=deque)
    _started_s: float | None = None
    # where the TCP last moved the stall distance from, and when: the stall timer a live view shows
    _anchor: tuple[float, np.ndarray] | None = None

    def reset(self) -> None:
        self._history.clear()
        self._started_s = None
        self._anchor = None

    def stalled_for_s(self, now_s: float) -> float:
        """How long the TCP has stayed within the stall distance of where it last was (0 before any sample).
        The stall verdict itself looks at the whole window's extent; this is the timer a person watches."""
        return 0.0 if self._anchor is None else max(now_s - self._anchor[0], 0.0)

    def check(self, s: SafetySample) -> SafetyVerdict | None:
        lim = self.limits
        if s.protective_stop:
            return SafetyVerdict(
                kind="protective_stop",
                value=None,
                limit=None,
                t_s=s.t_s,
                message="the robot controller reports a protective stop"
                + (f": {s.stop_message}" if s.stop_message else ""),
            )
        if not np.isfinite(s.joint_momentum_kgms) or s.joint_momentum_kgms > lim.max_joint_momentum_kgms:
            return SafetyVerdict(
                kind="safety_momentum",
                value=float(s.joint_momentum_kgms),
                limit=lim.max_joint_momentum_kgms,
                t_s=s.t_s,
                message=f"joint momentum {s.joint_momentum_kgms:.1f} kg*m/s over "
                f"{lim.max_joint_momentum_kgms:g}",
            )
        if not np.isfinite(s.tool_force_n) or s.tool_force_n > lim.max_tool_force_n:
            return SafetyVerdict(
                kind="safety_force",
                value=float(s.tool_force_n),
                limit=lim.max_tool_force_n,
                t_s=s.t_s,
                message=f"tool force {s.tool_force_n:.1f} N over {lim.max_tool_force_n:g} N",
            )
        return self._stall(s)

    def _stall(self, s: SafetySample) -> SafetyVerdict | None:
        lim = self.limits
        if self._started_s is None:
            self._started_s = s.t_s
        p = np.asarray(s.tcp_position_m, dtype=float)
        if self._anchor is None or np.linalg.norm(p - self._anchor[1]) >= lim.stall_min_motion_m:
            self._anchor = (s.t_s, p)
        self._history.append((s.t_s, p))
        while self._history and self._history[0][0] < s.t_s - lim.stall_timeout_s:
            self._history.popleft()
        if s.t_s - self._started_s <= lim.stall_timeout_s:
            return None
        pts = np.stack([q for _, q in self._history])
        extent = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
        if extent < lim.stall_min_motion_m:
            return SafetyVerdict(
                kind="stall",
                value=extent,
                limit=lim.stall_min_motion_m,
                t_s=s.t_s,
                message=f"the robot moved {extent * 1000:.1f} mm in the last "
                f"{lim.stall_timeout_s:g} s (stalled)",
            )
        return None

    def device_check(
        self, now_s: float, last_frame_s: float | None, last_state_s: float | None
    ) -> SafetyVerdict | None:
        """A device fault: no camera frame or robot state within the device timeout."""
        for what, last in (("camera frame", last_frame_s), ("robot state", last_state_s)):
            if last is None or now_s - last > self.limits.device_timeout_s:
                age = float("inf") if last is None else now_s - last
                return SafetyVerdict(
                    kind="device_fault",
                    value=age,
                    limit=self.limits.device_timeout_s,
                    t_s=now_s,
                    message=f"no {what} for {age:.2f} s (timeout {self.limits.device_timeout_s:g} s)",
                )
        return None
