"""Arm motion patterns as joint trajectories q(t) = (shoulder, elbow) in radians. Numpy only, seeded, pure.

Interpretation of the paper's patterns (it gives no formulas; ours, documented here):

* ``displace_DDD`` (8 directions, DDD degrees): the joint vector moves along the direction
  (cos DDD, sin DDD) of the (shoulder, elbow) plane from its start posture at joint speed ``speed_rad_s``
  (the norm of the joint velocity), bouncing between the edges of the 45 degree joint ranges. The hand
  moves in the arm's plane, in a direction set by DDD.
* ``rotate_cw`` / ``rotate_ccw``: the joint vector runs a circle through the start posture (radius
  0.25 rad, clockwise or anticlockwise in the (shoulder, elbow) plane) at joint speed ``speed_rad_s``;
  clipped to the ranges where a posture near an edge pushes the circle out.
* canonical study motions (``up_and_down`` ... ``object_receiving``): smooth periodic joint trajectories
  whose peak joint speed is ``speed_rad_s``; each prefers a motion plane (vertical or horizontal), see
  :data:`PREFERRED_PLANE_ROLL_RAD`.
* capability swings (``swing_horizontal`` / ``swing_vertical``): shoulder sinusoid with peak-to-peak hand
  displacement ``amplitude_cm`` at ``frequency_hz``. 60-100 cm swings need more than the benchmark's
  45 degree shoulder range, so a swing's own range is +/- its amplitude about the start posture (up to
  +/- 80 degrees); this is stated in :attr:`MotionTrajectory.shoulder_range_rad`.

Speed 0 (or pattern ``static``) holds the start posture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hardware.sim.arm_model import ELBOW_RANGE_RAD, SHOULDER_RANGE_RAD
from protocols.vocabulary import CANONICAL_MOTIONS, CAPABILITY_MOTIONS, SIM_PATTERNS

# the study's vocabulary (pure python) is the one list of names
CANONICAL = CANONICAL_MOTIONS
CAPABILITY = CAPABILITY_MOTIONS
ALL_PATTERNS = ("static", *CANONICAL, *SIM_PATTERNS, *CAPABILITY)

VERTICAL, HORIZONTAL = 0.0, math.pi / 2
PREFERRED_PLANE_ROLL_RAD: dict[str, float | None] = {
    "up_and_down": VERTICAL,
    "side_to_side": HORIZONTAL,
    "back_and_forth": HORIZONTAL,
    "waving": VERTICAL,
    "phone_use": VERTICAL,
    "object_receiving": VERTICAL,
    "swing_horizontal": HORIZONTAL,
    "swing_vertical": VERTICAL,
}
ROTATION_RADIUS_RAD = 0.25
MAX_SWING_RAD = math.radians(80.0)


@dataclass(frozen=True, kw_only=True)
class MotionSpec:
    """Which motion and how fast. ``seed`` picks the phase/direction variations of the canonical motions."""

    pattern: str = "static"
    speed_rad_s: float = 1.0
    amplitude_cm: float | None = None
    frequency_hz: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.pattern not in ALL_PATTERNS:
            raise ValueError(f"pattern: expected one of {ALL_PATTERNS}, got {self.pattern!r}")
        if not (math.isfinite(self.speed_rad_s) and 0.0 <= self.speed_rad_s <= 6.0):
            raise ValueError(f"speed_rad_s: expected 0 .. 6 rad/s, got {self.speed_rad_s}")
        if self.pattern in CAPABILITY:
            if self.amplitude_cm is None or not (0 < self.amplitude_cm <= 150):
                raise ValueError(
                    f"amplitude_cm: a swing needs 0 < amplitude_cm <= 150, got {self.amplitude_cm}"
                )
            if self.frequency_hz is None or not (0 < self.frequency_hz <= 3):
                raise ValueError(
                    f"frequency_hz: a swing needs 0 < frequency_hz <= 3, got {self.frequency_hz}"
                )


class MotionTrajectory:
    """q(t) for t >= 0 seconds since the motion started; q(0) is the start posture."""

    def __init__(self, spec: MotionSpec, q0_rad: np.ndarray, arm_length_m: float) -> None:
        self.spec = spec
        self.q0 = np.asarray(q0_rad, dtype=float).copy()
        if self.q0.shape != (2,):
            raise ValueError(f"q0_rad: expected (2,), got {self.q0.shape}")
        self.shoulder_range_rad = SHOULDER_RANGE_RAD
        self.elbow_range_rad = ELBOW_RANGE_RAD
        self.lo = np.array([SHOULDER_RANGE_RAD[0], ELBOW_RANGE_RAD[0]])
        self.hi = np.array([SHOULDER_RANGE_RAD[1], ELBOW_RANGE_RAD[1]])
        self.q0 = np.clip(self.q0, self.lo, self.hi)
        self.peak_speed_rad_s = spec.speed_rad_s
        p = spec.pattern
        self._fn = self._static
        if p == "static" or (spec.speed_rad_s == 0.0 and p not in CAPABILITY):
            self.peak_speed_rad_s = 0.0
        elif p.startswith("displace_"):
            self._setup_displace(math.radians(int(p.split("_")[1])))
        elif p in ("rotate_cw", "rotate_ccw"):
            self._setup_rotate(clockwise=p == "rotate_cw")
        elif p in CAPABILITY:
            self._setup_swing(arm_length_m)
        else:
            self._setup_canonical(p)

    # ---- evaluation
    def q(self, t_s: float) -> np.ndarray:
        return self._fn(max(0.0, float(t_s)))

    def qdot(self, t_s: float, h: float = 1e-4) -> np.ndarray:
        return (self.q(t_s + h) - self.q(max(0.0, t_s - h))) / (t_s + h - max(0.0, t_s - h))

    def _static(self, t: float) -> np.ndarray:
        return self.q0.copy()

    # ---- displacement: ping-pong along a line through q0
    def _setup_displace(self, angle: float) -> None:
        d = np.array([math.cos(angle), math.sin(angle)])
        d[np.abs(d) < 1e-12] = 0.0
        # the line q0 + s d meets the box at s_min <= 0 <= s_max
        s_max, s_min = np.inf, -np.inf
        for i in range(2):
            if d[i] > 0:
                s_max = min(s_max, (self.hi[i] - self.q0[i]) / d[i])
                s_min = max(s_min, (self.lo[i] - self.q0[i]) / d[i])
            elif d[i] < 0:
                s_max = min(s_max, (self.lo[i] - self.q0[i]) / d[i])
                s_min = max(s_min, (self.hi[i] - self.q0[i]) / d[i])
        if s_max - s_min < 1e-6:
            return
        if s_max < 1e-6:  # starting on the far edge: go back first
            d, s_min, s_max = -d, -s_max, -s_min
        self._d, self._s_min, self._s_max = d, s_min, s_max
        self._fn = self._displace

    def _displace(self, t: float) -> np.ndarray:
        v = self.spec.speed_rad_s
        span = self._s_max - self._s_min
        # unfold: from s=0 go to s_max, back to s_min, forward to s_max ...
        x = (v * t - self._s_min) % (2 * span)
        s = self._s_min + (x if x <= span else 2 * span - x)
        return np.clip(self.q0 + s * self._d, self.lo, self.hi)

    # ---- rotation: a circle through q0
    def _setup_rotate(self, clockwise: bool) -> None:
        mid = 0.5 * (self.lo + self.hi)
        e = self.q0 - mid
        e = e / np.linalg.norm(e) if np.linalg.norm(e) > 1e-6 else np.array([1.0, 0.0])
        self._rho = ROTATION_RADIUS_RAD
        self._c = self.q0 - self._rho * e
        self._phi0 = math.atan2(e[1], e[0])
        self._sign = -1.0 if clockwise else 1.0
        self._fn = self._rotate

    def _rotate(self, t: float) -> np.ndarray:
        phi = self._phi0 + self._sign * self.spec.speed_rad_s / self._rho * t
        return np.clip(self._c + self._rho * np.array([math.cos(phi), math.sin(phi)]), self.lo, self.hi)

    # ---- capability swings: shoulder sinusoid by amplitude and frequency
    def _setup_swing(self, arm_length_m: float) -> None:
        amp_m = self.spec.amplitude_cm / 100.0  # peak to peak at the hand
        self._A = min(MAX_SWING_RAD, 0.5 * amp_m / arm_length_m)
        self._w = 2 * math.pi * self.spec.frequency_hz
        self.shoulder_range_rad = (self.q0[0] - self._A, self.q0[0] + self._A)
        self.lo = np.array([self.shoulder_range_rad[0], self.lo[1]])
        self.hi = np.array([self.shoulder_range_rad[1], self.hi[1]])
        self.peak_speed_rad_s = self._A * self._w
        self._fn = self._swing

    def _swing(self, t: float) -> np.ndarray:
        return self.q0 + np.array([self._A * math.sin(self._w * t), 0.0])

    # ---- canonical motions: smooth periodic joint paths within the ranges
    def _setup_canonical(self, p: str) -> None:
        rng = np.random.default_rng(self.spec.seed)
        v = self.spec.speed_rad_s
        lo, hi = self.lo, self.hi
        q0 = self.q0
        # each motion: a waypoint to visit and come back from (a raised-cosine there-and-back), or an oscillation
        if p in ("up_and_down", "side_to_side"):
            self._osc(joint=0, amp=0.5 * (hi[0] - lo[0]) * (0.8 + 0.2 * rng.random()), v=v)
        elif p == "waving":
            self._osc(joint=1, amp=math.radians(15.0), v=v)
        elif p == "back_and_forth":
            # elbow flex/extend with shoulder counter-rotation: the hand moves along the arm axis
            self._osc(joint=1, amp=0.5 * (hi[1] - lo[1]), v=v, coupled=-0.5)
        elif p == "phone_use":
            self._there_and_back(np.array([min(hi[0], q0[0] + math.radians(10.0)), hi[1]]), v, hold_s=2.0)
        elif p == "object_receiving":
            self._there_and_back(np.array([hi[0], lo[1]]), v, hold_s=1.0)
        else:  # pragma: no cover - guarded by MotionSpec
            raise ValueError(p)

    def _osc(self, joint: int, amp: float, v: float, coupled: float = 0.0) -> None:
        amp = min(amp, 0.5 * (self.hi[joint] - self.lo[joint]))
        # oscillate around the posture, shifted just enough to stay within the range (so q(0) = q0)
        centre = float(np.clip(self.q0[joint], self.lo[joint] + amp, self.hi[joint] - amp))
        # combined joint speed norm of (coupled, 1) * A w must equal v at its peak
        w = v / (amp * math.hypot(1.0, coupled)) if amp > 0 else 0.0
        ratio = np.clip((self.q0[joint] - centre) / amp, -1.0, 1.0) if amp > 0 else 0.0
        phase0 = math.asin(ratio)
        other = 1 - joint

        def fn(t: float) -> np.ndarray:
            q = self.q0.copy()
            qj = centre + amp * math.sin(w * t + phase0)
            q[joint] = qj
            q[other] = self.q0[other] + coupled * (qj - self.q0[joint])
            return np.clip(q, self.lo, self.hi)

        self._fn = fn

    def _there_and_back(self, target: np.ndarray, v: float, hold_s: float) -> None:
        target = np.clip(target, self.lo, self.hi)
        delta = target - self.q0
        dist = float(np.linalg.norm(delta))
        if dist < 1e-6:
            return
        # raised cosine s(t) = (1 - cos(pi t / T)) / 2 has peak speed pi / (2T): choose T for peak v
        T = math.pi * dist / (2 * v)
        period = 2 * T + 2 * hold_s

        def fn(t: float) -> np.ndarray:
            x = t % period
            if x < T:
                s = 0.5 * (1 - math.cos(math.pi * x / T))
            elif x < T + hold_s:
                s = 1.0
            elif x < 2 * T + hold_s:
                s = 0.5 * (1 + math.cos(math.pi * (x - T - hold_s) / T))
            else:
                s = 0.0
            return self.q0 + s * delta

        self._fn = fn
