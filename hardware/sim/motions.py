"""Arm motion patterns as joint trajectories q(t) = (shoulder, elbow) in radians. Numpy only, seeded, pure.

Interpretation of the paper's patterns (it gives no formulas; ours, documented here). Speeds are the paper's:
the joint angular velocity, the norm of (shoulder, elbow) velocity, ``speed_rad_s`` at its peak.

* ``displace_DDD`` (8 directions, DDD degrees): the *hand* moves in the arm's plane in direction DDD
  (0 = the lifting direction, square to the shoulder-hand line; 90 = outward along that line; 180 = down;
  270 = inward) and back, out and back again: the joint vector runs a raised cosine
  q0 + A d (1 - cos wt) / 2 along the joint direction d = J(q0)^-1 e_DDD (normalised), A up to
  :data:`DISPLACE_AMPLITUDE_RAD`. So D and D + 180 trace opposite segments from the start posture (not one
  segment), every direction moves the hand its own way (a joint-space direction such as (-1, 1) nearly
  cancelled at the hand), and the turns are smooth (no instant velocity reversal).
* ``rotate_cw`` / ``rotate_ccw``: the joint vector runs a circle through the start posture (radius
  0.25 rad, clockwise or anticlockwise in the (shoulder, elbow) plane) at joint speed ``speed_rad_s``;
  clipped to the motion ranges where a posture near an edge pushes the circle out.
* canonical study motions (``up_and_down`` ... ``object_receiving``): smooth periodic joint trajectories
  whose peak joint speed is ``speed_rad_s``; each prefers a motion plane (vertical or horizontal), see
  :data:`PREFERRED_PLANE_ROLL_RAD`.
* capability swings (``swing_horizontal`` / ``swing_vertical``): shoulder sinusoid with peak-to-peak hand
  displacement ``amplitude_cm`` at ``frequency_hz``. 60-100 cm swings need more than the benchmark's
  45 degree shoulder range, so a swing's own range is +/- its amplitude about the start posture (up to
  +/- 80 degrees); this is stated in :attr:`MotionTrajectory.shoulder_range_rad`.

The benchmark's patterns move within the posture ranges widened by :data:`MOTION_MARGIN_RAD` (a person moves
beyond the 45 degrees the postures are drawn from; the elbow never hyperextends below 0). Every pattern waits
``delay_s`` after its start, then ramps in over ``ramp_s`` (its clock runs at a raised-cosine rate from 0 to 1,
so the joint speed rises smoothly from 0 and never exceeds ``speed_rad_s``).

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
DISPLACE_AMPLITUDE_RAD = math.radians(20.0)
MOTION_MARGIN_RAD = (math.radians(15.0), math.radians(30.0))  # shoulder both ways; elbow upward only
DEFAULT_RAMP_S = 0.4
# upper arm : forearm + hand, where a caller gives no segment lengths (the body models' mean split)
DEFAULT_SEGMENT_SHARE = 0.45


@dataclass(frozen=True, kw_only=True)
class MotionSpec:
    """Which motion and how fast. ``seed`` picks the phase/direction variations of the canonical motions."""

    pattern: str = "static"
    speed_rad_s: float = 1.0
    amplitude_cm: float | None = None
    frequency_hz: float | None = None
    seed: int = 0
    delay_s: float = 0.0  # after the motion is started, the arm waits this long ...
    ramp_s: float = DEFAULT_RAMP_S  # ... then comes up to speed over this long

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_s) and 0.0 <= self.delay_s <= 60.0):
            raise ValueError(f"delay_s: expected 0 .. 60 s, got {self.delay_s}")
        if not (math.isfinite(self.ramp_s) and 0.0 <= self.ramp_s <= 5.0):
            raise ValueError(f"ramp_s: expected 0 .. 5 s, got {self.ramp_s}")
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

    def __init__(
        self,
        spec: MotionSpec,
        q0_rad: np.ndarray,
        arm_length_m: float,
        segment_lengths_m: tuple[float, float] | None = None,
    ) -> None:
        """``segment_lengths_m``: (shoulder to elbow, elbow to hand tip), for the hand directions of the
        displacements (default: :data:`DEFAULT_SEGMENT_SHARE` of ``arm_length_m`` above the elbow)."""
        self.spec = spec
        self.q0 = np.asarray(q0_rad, dtype=float).copy()
        if self.q0.shape != (2,):
            raise ValueError(f"q0_rad: expected (2,), got {self.q0.shape}")
        if segment_lengths_m is None:
            segment_lengths_m = (
                DEFAULT_SEGMENT_SHARE * arm_length_m,
                (1 - DEFAULT_SEGMENT_SHARE) * arm_length_m,
            )
        self.segment_lengths_m = (float(segment_lengths_m[0]), float(segment_lengths_m[1]))
        if min(self.segment_lengths_m) <= 0:
            raise ValueError(f"segment_lengths_m: expected two lengths > 0, got {segment_lengths_m}")
        self.shoulder_range_rad = SHOULDER_RANGE_RAD
        self.elbow_range_rad = ELBOW_RANGE_RAD
        self.lo = np.array([SHOULDER_RANGE_RAD[0], ELBOW_RANGE_RAD[0]])
        self.hi = np.array([SHOULDER_RANGE_RAD[1], ELBOW_RANGE_RAD[1]])
        self.q0 = np.clip(self.q0, self.lo, self.hi)
        self.peak_speed_rad_s = spec.speed_rad_s
        self.amplitude_rad: float | None = None  # a displacement's reach from the start posture
        p = spec.pattern
        self._fn = self._static
        if p in SIM_PATTERNS:  # the benchmark's patterns move beyond the posture ranges (see the module)
            ms, me = MOTION_MARGIN_RAD
            self.lo = np.array([SHOULDER_RANGE_RAD[0] - ms, ELBOW_RANGE_RAD[0]])
            self.hi = np.array([SHOULDER_RANGE_RAD[1] + ms, ELBOW_RANGE_RAD[1] + me])
            self.shoulder_range_rad = (float(self.lo[0]), float(self.hi[0]))
            self.elbow_range_rad = (float(self.lo[1]), float(self.hi[1]))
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
        return self._fn(self.pattern_time_s(t_s))

    def pattern_time_s(self, t_s: float) -> float:
        """The pattern's own clock at ``t_s`` after the start: 0 through the delay, then running at a rate that
        rises as a raised cosine from 0 to 1 over the ramp (its integral), then 1."""
        tau = float(t_s) - self.spec.delay_s
        if tau <= 0.0:
            return 0.0
        R = self.spec.ramp_s
        if R <= 0.0:
            return tau
        if tau < R:
            return 0.5 * (tau - (R / math.pi) * math.sin(math.pi * tau / R))
        return 0.5 * R + (tau - R)

    def qdot(self, t_s: float, h: float = 1e-4) -> np.ndarray:
        return (self.q(t_s + h) - self.q(max(0.0, t_s - h))) / (t_s + h - max(0.0, t_s - h))

    def _static(self, t: float) -> np.ndarray:
        return self.q0.copy()

    # ---- displacement: the hand out in one direction and back, smoothly
    def _setup_displace(self, angle: float) -> None:
        l1, l2 = self.segment_lengths_m
        qs, qe = self.q0
        # planar hand position h(q) = l1 u(qs) + l2 u(qs + qe): its Jacobian in the (along, lift) frame of the
        # shoulder-hand line, so that direction 0 lifts the hand and 90 moves it outward
        J = np.array(
            [
                [-l1 * math.sin(qs) - l2 * math.sin(qs + qe), -l2 * math.sin(qs + qe)],
                [l1 * math.cos(qs) + l2 * math.cos(qs + qe), l2 * math.cos(qs + qe)],
            ]
        )
        h = np.array([l1 * math.cos(qs) + l2 * math.cos(qs + qe), l1 * math.sin(qs) + l2 * math.sin(qs + qe)])
        out = h / np.linalg.norm(h)
        lift = np.array([-out[1], out[0]])
        e = math.cos(angle) * lift + math.sin(angle) * out
        # damped inverse: near a straight elbow the hand cannot move outward; the joints then do what they can
        lam = 1e-3 * float(np.trace(J.T @ J))
        d = np.linalg.solve(J.T @ J + lam * np.eye(2), J.T @ e)
        d = d / np.linalg.norm(d)
        d[np.abs(d) < 1e-12] = 0.0
        room = np.inf  # how far q0 + s d (s >= 0) stays within the motion ranges
        for i in range(2):
            if d[i] > 0:
                room = min(room, (self.hi[i] - self.q0[i]) / d[i])
            elif d[i] < 0:
                room = min(room, (self.lo[i] - self.q0[i]) / d[i])
        A = float(min(DISPLACE_AMPLITUDE_RAD, room))
        self.amplitude_rad = A
        if A < 1e-6:
            self.peak_speed_rad_s = 0.0
            return
        self._d, self._A = d, A
        self._w = 2.0 * self.spec.speed_rad_s / A  # peak joint speed A w / 2 = v
        self._fn = self._displace

    def _displace(self, t: float) -> np.ndarray:
        s = 0.5 * self._A * (1.0 - math.cos(self._w * t))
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


def point_speeds_mps(traj: MotionTrajectory, q: np.ndarray, qdot: np.ndarray) -> tuple[float, float]:
    """Speeds (m/s) of the hand tip and the elbow of the planar arm at joints ``q`` (2,) moving at ``qdot`` (2,)."""
    l1, l2 = traj.segment_lengths_m
    qs, qe = float(q[0]), float(q[1])
    J = np.array(
        [
            [-l1 * math.sin(qs) - l2 * math.sin(qs + qe), -l2 * math.sin(qs + qe)],
            [l1 * math.cos(qs) + l2 * math.cos(qs + qe), l2 * math.cos(qs + qe)],
        ]
    )
    return float(np.linalg.norm(J @ qdot)), float(l1 * abs(qdot[0]))


def peak_speeds(traj: MotionTrajectory, duration_s: float = 10.0, dt_s: float = 0.005) -> dict[str, float]:
    """The largest joint speed (rad/s) and speeds at the hand tip and the elbow (m/s) over ``duration_s`` of
    the motion, sampled every ``dt_s``: where the opening is while it goes on (hand) and past the elbow."""
    t = np.arange(0.0, duration_s + dt_s, dt_s)
    q = np.array([traj.q(x) for x in t])
    qdot = np.diff(q, axis=0) / dt_s
    qm = 0.5 * (q[1:] + q[:-1])
    hand = elbow = 0.0
    for qi, vi in zip(qm, qdot, strict=True):
        h, e = point_speeds_mps(traj, qi, vi)
        hand, elbow = max(hand, h), max(elbow, e)
    return {
        "joint_rad_s": float(np.linalg.norm(qdot, axis=1).max()) if qdot.size else 0.0,
        "hand_mps": hand,
        "elbow_mps": elbow,
    }
