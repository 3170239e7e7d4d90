"""A scripted dressing expert for the simulator: align the opening in front of the hand, then slide it along the
arm's centreline to the shoulder. It reads privileged state (the arm's landmarks); policies never may.

Used for simulated demonstrations and as the good/bad reference approaches in tests: ``lateral_offset_m``
and ``tilt_rad`` make deliberately misaligned approaches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hardware.contracts import ArmLandmarks, RobotState
from hardware.sim.geometry import (
    cross3,
    frame_from_z,
    normalize,
    polyline_arclength,
    pose,
    rotation_about,
    rotation_exp,
    rotation_log,
)

UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, kw_only=True)
class ExpertConfig:
    pre_insertion_distance_m: float = 0.10  # where alignment ends, in front of the hand tip
    align_speed_mps: float = 0.20
    align_angular_speed_rad_s: float = 0.8
    advance_speed_mps: float = 0.10
    lead_m: float = 0.04  # the commanded point runs at most this far ahead of the TCP's own progress
    # stop this short of the shoulder joint: 2 cm past the shoulder line (ground_truth.SHOULDER_LINE_M, 5 cm), so
    # the opening crosses the line and the trial ends dressing_complete at ratio 1 before the expert stops
    end_margin_m: float = 0.03
    align_tolerance_m: float = 0.012
    align_tolerance_rad: float = math.radians(6.0)
    elbow_blend_m: float = 0.08  # turn the opening over the elbow within +/- this arc length
    lateral_offset_m: float = 0.0  # deliberate misalignment, perpendicular to the arm (horizontal)
    vertical_offset_m: float = 0.0
    tilt_rad: float = 0.0  # deliberate misorientation about the opening's x axis
    lookahead_s: float = 1.0 / 15.0  # aim where a moving arm will be one control period ahead (0: off)
    # plan on the arm as first seen and never look again: the same expert as if the arm were still (the
    # feasibility ceiling's counterpart: what a policy that ignores the motion could at best do)
    static_plan: bool = False

    def __post_init__(self) -> None:
        for name in ("pre_insertion_distance_m", "align_speed_mps", "align_angular_speed_rad_s", "advance_speed_mps",
                     "lead_m", "align_tolerance_m"):  # fmt: skip
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        if self.end_margin_m < 0 or self.elbow_blend_m < 0:
            raise ValueError("end_margin_m/elbow_blend_m: expected >= 0")


class ScriptedExpert:
    """Call :meth:`act` once per control step with the robot state and the arm landmarks; it returns the next
    TCP target (4, 4). ``phase`` is ``"align"``, ``"advance"`` or ``"done"``."""

    def __init__(self, config: ExpertConfig | None = None) -> None:
        self.config = config or ExpertConfig()
        self.reset()

    def reset(self) -> None:
        self.phase = "align"
        self._s_cmd: float | None = None
        self._last_t: float | None = None
        self._last_lm: ArmLandmarks | None = None
        self._first_lm: ArmLandmarks | None = None

    def _predict(self, lm: ArmLandmarks) -> ArmLandmarks:
        """Extrapolate the landmarks linearly by ``lookahead_s`` from the last two observations."""
        prev, self._last_lm = self._last_lm, lm
        h = self.config.lookahead_s
        if prev is None or h <= 0 or lm.timestamp_s <= prev.timestamp_s:
            return lm
        a = h / (lm.timestamp_s - prev.timestamp_s)
        if all(np.array_equal(getattr(lm, n), getattr(prev, n)) for n in ("elbow", "hand_tip")):
            return lm
        return ArmLandmarks(
            timestamp_s=lm.timestamp_s + h,
            **{
                n: getattr(lm, n) + a * (getattr(lm, n) - getattr(prev, n))
                for n in ("shoulder", "elbow", "wrist", "hand_tip")
            },
            joint_positions_rad=lm.joint_positions_rad
            + a * (lm.joint_positions_rad - prev.joint_positions_rad),
            arm_length_m=lm.arm_length_m,
        )

    @property
    def done(self) -> bool:
        return self.phase == "done"

    # ---- the path along the arm
    @staticmethod
    def _line(lm: ArmLandmarks) -> tuple[np.ndarray, np.ndarray]:
        line = lm.centreline()
        return line, polyline_arclength(line)

    def path_point(self, lm: ArmLandmarks, s_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Point (3,) and smoothed dressing direction (3,) at arc length ``s_m`` from the hand tip (negative: in
        front of the hand)."""
        line, s = self._line(lm)
        fore = normalize(line[1] - line[0])  # hand tip -> wrist (= forearm direction)
        upper = normalize(line[3] - line[2])  # elbow -> shoulder
        if s_m <= 0:
            return line[0] + s_m * fore, fore
        i = int(np.clip(np.searchsorted(s, s_m, side="right") - 1, 0, len(line) - 2))
        t = normalize(line[i + 1] - line[i])
        point = line[i] + (min(s_m, s[-1]) - s[i]) * t
        b = self.config.elbow_blend_m
        s_elbow = s[2]
        if b > 0 and abs(s_m - s_elbow) < b:
            a = (s_m - s_elbow + b) / (2 * b)
            a = a * a * (3 - 2 * a)  # smoothstep
            t = normalize((1 - a) * fore + a * upper)
        return point, t

    def progress_m(self, lm: ArmLandmarks, position: np.ndarray) -> float:
        """Arc length of the path point nearest to ``position`` (negative in front of the hand)."""
        line, s = self._line(lm)
        fore = normalize(line[1] - line[0])
        best_s, best_d = float((position - line[0]) @ fore), np.inf
        if best_s < 0:
            best_d = float(np.linalg.norm(line[0] + best_s * fore - position))
        for i in range(len(line) - 1):
            seg = line[i + 1] - line[i]
            L = float(np.linalg.norm(seg))
            u = float(np.clip((position - line[i]) @ seg / max(L * L, 1e-12), 0.0, 1.0))
            d = float(np.linalg.norm(line[i] + u * seg - position))
            if d < best_d:
                best_d, best_s = d, float(s[i] + u * L)
        return best_s

    def _target(self, lm: ArmLandmarks, s_m: float) -> np.ndarray:
        c = self.config
        point, t = self.path_point(lm, s_m)
        R = frame_from_z(t, UP)
        if c.tilt_rad:
            R = rotation_about(R[:, 0], c.tilt_rad) @ R
        side = cross3(UP, t)
        side = normalize(side) if float(side @ side) > 1e-12 else R[:, 1]
        point = point + c.lateral_offset_m * side + c.vertical_offset_m * UP
        return pose(R, point)

    # ---- one control step
    def act(self, state: RobotState, lm: ArmLandmarks) -> np.ndarray:
        c = self.config
        dt = 1.0 / 15.0 if self._last_t is None else max(1e-3, state.timestamp_s - self._last_t)
        self._last_t = state.timestamp_s
        if c.static_plan:
            self._first_lm = self._first_lm or lm
            lm = self._first_lm
        else:
            lm = self._predict(lm)
        L = lm.arm_length_m
        s_end = L - c.end_margin_m
        if self.phase == "align":
            target = self._target(lm, -c.pre_insertion_distance_m)
            T = state.T_base_tcp
            err = float(np.linalg.norm(T[:3, 3] - target[:3, 3]))
            cosang = float(np.clip(T[:3, 2] @ target[:3, 2], -1.0, 1.0))
            if err < c.align_tolerance_m and math.acos(cosang) < c.align_tolerance_rad:
                self.phase = "advance"
                self._s_cmd = -c.pre_insertion_distance_m
            else:
                return _step_toward(T, target, c.align_speed_mps * dt, c.align_angular_speed_rad_s * dt)
        if self.phase == "advance":
            assert self._s_cmd is not None
            s_now = self.progress_m(lm, state.T_base_tcp[:3, 3])
            self._s_cmd = min(self._s_cmd + c.advance_speed_mps * dt, s_now + c.lead_m, s_end)
            if self._s_cmd >= s_end - 1e-6 and s_now >= s_end - 0.01:
                self.phase = "done"
            return self._target(lm, self._s_cmd)
        return self._target(lm, s_end)


def _step_toward(T: np.ndarray, target: np.ndarray, max_m: float, max_rad: float) -> np.ndarray:
    """At most ``max_m`` and ``max_rad`` of the way from pose T to ``target``."""
    d = target[:3, 3] - T[:3, 3]
    dist = float(np.linalg.norm(d))
    w = rotation_log(target[:3, :3] @ T[:3, :3].T)
    ang = float(np.linalg.norm(w))
    a = min(1.0, max_m / dist if dist > 1e-12 else 1.0, max_rad / ang if ang > 1e-12 else 1.0)
    return pose(rotation_exp(a * w) @ T[:3, :3], T[:3, 3] + a * d)


@dataclass(frozen=True, kw_only=True)
class ExplorationConfig:
    """How far :class:`ExploratoryExpert` strays from the clean expert (model-based training data needs
    actions the clean expert never takes, and their consequences: misses, contact, stalls)."""

    misalign_prob: float = 0.4  # per episode: approach with a deliberate offset and tilt
    max_lateral_offset_m: float = 0.03
    max_vertical_offset_m: float = 0.025
    max_tilt_rad: float = math.radians(12.0)
    advance_speed_range_mps: tuple[float, float] = (0.05, 0.16)
    noise_std_m: float = 0.004  # stationary std of an Ornstein-Uhlenbeck offset on the target position
    noise_std_rad: float = 0.03  # ... and on its orientation
    noise_tau_s: float = 0.6
    excursion_prob: float = 0.02  # per step: start a straight exploratory excursion
    excursion_steps: tuple[int, int] = (3, 12)
    excursion_step_m: float = 0.008  # per control step

    def __post_init__(self) -> None:
        if not 0.0 <= self.misalign_prob <= 1.0 or not 0.0 <= self.excursion_prob <= 1.0:
            raise ValueError("misalign_prob/excursion_prob: expected probabilities in [0, 1]")
        lo, hi = self.advance_speed_range_mps
        if not 0 < lo <= hi:
            raise ValueError(f"advance_speed_range_mps: expected 0 < lo <= hi, got {lo, hi}")
        if self.noise_tau_s <= 0 or self.noise_std_m < 0 or self.noise_std_rad < 0:
            raise ValueError("noise_tau_s > 0 and noise stds >= 0 expected")
        if not 1 <= self.excursion_steps[0] <= self.excursion_steps[1]:
            raise ValueError(f"excursion_steps: expected 1 <= lo <= hi, got {self.excursion_steps}")


class ExploratoryExpert:
    """The scripted expert with perturbations and exploratory actions (Diff-MPC's training data).

    Per episode: a random advance speed and, with ``misalign_prob``, a random approach offset and tilt. Per
    step: an Ornstein-Uhlenbeck offset on the expert's target (position and orientation) and, now and then,
    a straight excursion of a few steps in a random direction from where the TCP is. Reproducible from the
    generator it is given.
    """

    def __init__(self, rng: np.random.Generator, config: ExplorationConfig | None = None) -> None:
        self.rng = rng
        self.config = c = config or ExplorationConfig()
        misaligned = rng.random() < c.misalign_prob
        u = rng.uniform(-1.0, 1.0, size=3) if misaligned else np.zeros(3)
        self.expert = ScriptedExpert(
            ExpertConfig(
                advance_speed_mps=float(rng.uniform(*c.advance_speed_range_mps)),
                lateral_offset_m=float(u[0] * c.max_lateral_offset_m),
                vertical_offset_m=float(u[1] * c.max_vertical_offset_m),
                tilt_rad=float(u[2] * c.max_tilt_rad),
            )
        )
        self.misaligned = bool(misaligned)
        self._noise = OUPoseNoise(rng, c.noise_std_m, c.noise_std_rad, c.noise_tau_s)
        self._excursion_left = 0
        self._excursion_dir = np.zeros(3)

    @property
    def phase(self) -> str:
        return self.expert.phase

    def act(self, state: RobotState, lm: ArmLandmarks) -> np.ndarray:
        c = self.config
        target = self.expert.act(state, lm)  # always called: the expert keeps its own progress
        noisy = self._noise.apply(target, state.timestamp_s)
        if self._excursion_left == 0 and self.rng.random() < c.excursion_prob:
            lo, hi = c.excursion_steps
            self._excursion_left = int(self.rng.integers(lo, hi + 1))
            self._excursion_dir = normalize(self.rng.standard_normal(3))
        if self._excursion_left > 0:
            self._excursion_left -= 1
            T = state.T_base_tcp
            return pose(T[:3, :3], T[:3, 3] + c.excursion_step_m * self._excursion_dir)
        return noisy


class OUPoseNoise:
    """A temporally correlated (Ornstein-Uhlenbeck) offset on a pose target: position and rotation-vector
    components each with stationary std ``std_m`` / ``std_rad`` and time constant ``tau_s``."""

    def __init__(self, rng: np.random.Generator, std_m: float, std_rad: float, tau_s: float) -> None:
        if tau_s <= 0 or std_m < 0 or std_rad < 0:
            raise ValueError("tau_s > 0 and stds >= 0 expected")
        self.rng = rng
        self.sigma = np.array([std_m] * 3 + [std_rad] * 3)
        self.tau_s = tau_s
        self.offset = np.zeros(6)
        self._last_t: float | None = None

    def apply(self, target: np.ndarray, t_s: float) -> np.ndarray:
        """Advance the offset to time ``t_s`` and return ``target`` (4, 4) displaced by it."""
        dt = 1.0 / 15.0 if self._last_t is None else max(1e-3, t_s - self._last_t)
        self._last_t = t_s
        a = min(1.0, dt / self.tau_s)  # x <- (1 - a) x + sqrt(2a) sigma n keeps the std at sigma
        self.offset = (1.0 - a) * self.offset + math.sqrt(2.0 * a) * self.sigma * self.rng.standard_normal(6)
        return pose(rotation_exp(self.offset[3:]) @ target[:3, :3], target[:3, 3] + self.offset[:3])


@dataclass(frozen=True, kw_only=True)
class DARTConfig:
    """The noise :class:`DARTExpert` injects into the executed actions. The default is about the size of the
    learned policies' own open-loop error on held-out postures (1.6-3 cm over a chunk)."""

    noise_std_m: float = 0.008
    noise_std_rad: float = 0.05
    noise_tau_s: float = 0.6
    align_tolerance_m: float = 0.025
    align_tolerance_rad: float = math.radians(12.0)


class DARTExpert:
    """DART (Laskey et al., 2017, "DART: Noise Injection for Robust Imitation Learning"): the scripted expert's
    targets are *executed* with injected correlated noise, so the demonstrations visit the states a policy
    drifts into, while each step is *labelled* with the clean expert's target from the state actually
    reached, which teaches the way back. :meth:`act` returns ``(executed, label)``."""

    def __init__(self, rng: np.random.Generator, config: DARTConfig | None = None) -> None:
        self.config = c = config or DARTConfig()
        # alignment judged loosely: the executed pose jitters by about the noise, which would otherwise keep
        # the expert aligning for many seconds; its labels pull the opening onto the arm's line while advancing
        self.expert = ScriptedExpert(
            ExpertConfig(align_tolerance_m=c.align_tolerance_m, align_tolerance_rad=c.align_tolerance_rad)
        )
        self._noise = OUPoseNoise(rng, c.noise_std_m, c.noise_std_rad, c.noise_tau_s)

    @property
    def phase(self) -> str:
        return self.expert.phase

    def act(self, state: RobotState, lm: ArmLandmarks) -> tuple[np.ndarray, np.ndarray]:
        label = self.expert.act(state, lm)
        return self._noise.apply(label, state.timestamp_s), label


@dataclass(frozen=True, kw_only=True)
class ExpertOutcome:
    """How a scripted trial ended (ground truth)."""

    steps: int
    dressing_ratio: float
    max_dressing_ratio: float
    insertion_success: bool
    invalid_contact: str | None
    protective_stop: str
    simulator_fault: str | None
    peak_force_n: float
    peak_momentum_kgms: float
    expert_phase: str

    @property
    def dressed(self) -> bool:
        """Dressed: inserted and the opening ended past the elbow most of the way to the shoulder (ratio >= 0.8)."""
        return self.insertion_success and self.dressing_ratio >= 0.8 and self.simulator_fault is None


def run_expert_trial(world, expert: ScriptedExpert, max_steps: int = 500, *, camera: bool = False,
                     stop_when_done: bool = True, on_step=None, end_on_invalid_contact: bool = True,
                     complete_ratio: float | None = None) -> ExpertOutcome:  # fmt: skip
    """Drive ``world`` (a reset :class:`~hardware.sim.world.PyBulletWorld`) with ``expert`` through the contracts
    until the expert is done, the robot stops itself, the world faults or ``max_steps`` pass; also at the first
    invalid contact (unless ``end_on_invalid_contact`` is off: the paper's simulation rule) and when the ratio
    reaches ``complete_ratio`` (the runner's completion line), if given."""
    expert.reset()
    peak_f = peak_p = max_ratio = 0.0
    steps = 0
    for steps in range(1, max_steps + 1):
        state = world.robot.get_state()
        lm = world.participant.landmarks()
        if camera:
            frame = world.camera.get_frame()
            if on_step is not None:
                on_step(steps, world, frame)
        elif on_step is not None:
            on_step(steps, world, None)
        world.robot.send_pose_target(expert.act(state, lm))
        fault = world.step()
        st = world.robot.get_state()
        gt = world.ground_truth.get()
        peak_f = max(peak_f, st.tool_force_magnitude_n)
        peak_p = max(peak_p, st.joint_momentum_kgms)
        max_ratio = max(max_ratio, gt.dressing_ratio)
        if fault or st.is_protective_stopped or (gt.invalid_contact and end_on_invalid_contact):
            break
        if complete_ratio is not None and gt.dressing_ratio >= complete_ratio:
            break
        if stop_when_done and expert.done:
            break
    st = world.robot.get_state()
    gt = world.ground_truth.get()
    return ExpertOutcome(
        steps=steps,
        dressing_ratio=gt.dressing_ratio,
        max_dressing_ratio=max_ratio,
        insertion_success=gt.insertion_success,
        invalid_contact=gt.invalid_contact_kind,
        protective_stop=st.safety_message if st.is_protective_stopped else "",
        simulator_fault=gt.simulator_fault,
        peak_force_n=peak_f,
        peak_momentum_kgms=peak_p,
        expert_phase=expert.phase,
    )
