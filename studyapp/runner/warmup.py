"""Preflight's warm-up: can this machine, as loaded now, run the method at the protocol's rates?

Before a trial starts, the method's network predicts a few chunks and (for a method with trajectory adaptation)
the adaptation registers a few dozen frames of a synthetic moving arm, timed by the wall clock. Nothing moves: the
robot is not commanded. A chunk must arrive before the current chunk's predicted actions run out (the bridge
hand-over: (T_p - T_a) action periods), and an adaptation step must fit in one period of the protocol's
fresh-correction rate. A real participant's trial is refused when either misses, with the measured figures; a
virtual participant's trial is warned about and may run (its timing is flagged on the attempt if the loop misses).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocols.schema import ProtocolSpec
from studyapp.runner.timing import TimingRules

CHUNKS = 5  # timed network chunks (after one untimed)
TA_STEPS = 36  # timed adaptation steps (after four untimed)


@dataclass(frozen=True, kw_only=True)
class WarmUp:
    inference_ms_p95: float
    inference_budget_ms: float
    ta_ms_p95: float | None  # None: the method runs without trajectory adaptation
    ta_budget_ms: float | None
    problems: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        return not self.problems

    def summary(self) -> str:
        ta = (
            ""
            if self.ta_ms_p95 is None
            else f", adaptation step p95 {self.ta_ms_p95:.1f} ms of {self.ta_budget_ms:.0f}"
        )
        return f"network chunk p95 {self.inference_ms_p95:.0f} ms of {self.inference_budget_ms:.0f}{ta}"


def _frames(n: int, seed: int = 0) -> tuple[list[Any], np.ndarray]:
    import dataclasses

    from hardware.sim.synthetic_arm import ArmMotion, GarmentConfig, SensorConfig, SyntheticArmScene

    garment = GarmentConfig(boundary_s_m=0.34)
    scene = SyntheticArmScene(garment=garment, sensor=SensorConfig(num_points=1024), torso=True, seed=seed)
    motion = ArmMotion(frequency_hz=0.5, sleeve_speed_mps=0.03)
    frames = []
    for i in range(n):
        t = i / 50.0
        pose, T = motion.pose_at(scene.neutral_pose, t)
        g = dataclasses.replace(garment, boundary_s_m=garment.boundary_s_m - motion.sleeve_speed_mps * t)
        frames.append(scene.render(pose, T_base_motion=T, garment=g, seed=seed * 100003 + i))
    return frames, frames[0].landmarks_base["shoulder"]


def _p95(values: list[float]) -> float:
    return float(np.percentile(values, 95)) if values else 0.0


def time_inference(policy: Any, frame: Any) -> float:
    """p95 of one chunk's prediction by this policy (its own process, where it runs in one), ms."""
    T = np.eye(4)
    T[:3, 3] = frame.landmarks_base["wrist"] + np.array([0.0, 0.0, 0.1])
    times = []
    for i in range(CHUNKS + 1):
        t0 = time.perf_counter()
        policy.predict_poses(frame.points_base, T)
        if i:
            times.append((time.perf_counter() - t0) * 1e3)
    return _p95(times)


def time_adaptation(spec: ProtocolSpec, frames: list[Any], shoulder: np.ndarray) -> float:
    """p95 of one trajectory-adaptation step on the protocol's settings, ms (this process, one thread)."""
    from policies.adaptation import AdapterConfig, TrajectoryAdapter
    from studyapp.runtime import single_threaded_blas

    single_threaded_blas()
    config = AdapterConfig().with_overrides(spec.control.adaptation.overrides())
    adapter = TrajectoryAdapter(shoulder_base_m=shoulder, config=config)
    times = []
    for i, frame in enumerate(frames):
        if i % spec.control.execution_horizon == 0:
            adapter.new_chunk(frame.landmarks_base["elbow"] + np.outer(np.arange(4), [0.0, 0.01, 0.0]))
        t0 = time.perf_counter()
        adapter.step(frame.points_base)
        if i >= 4:
            times.append((time.perf_counter() - t0) * 1e3)
    return _p95(times)


def warm_up(
    spec: ProtocolSpec, policy: Any, *, use_adaptation: bool, prediction_horizon: int | None = None
) -> WarmUp:
    """Time the method's network and adaptation on this machine and judge them against the protocol's rates."""
    c = spec.control
    t_p = prediction_horizon or c.prediction_horizon
    budget = max(t_p - c.execution_horizon, 1) / c.chunk_rate_hz * 1000.0
    frames, shoulder = _frames(TA_STEPS + 4 if use_adaptation else 1)
    inference = time_inference(policy, frames[0])
    problems = []
    if inference > budget:
        problems.append(
            f"a network chunk takes {inference:.0f} ms (p95), more than the {budget:.0f} ms it has"
        )
    ta = ta_budget = None
    if use_adaptation:
        rules = TimingRules.of(spec, use_adaptation=True)
        assert rules.min_fresh_correction_hz is not None
        ta_budget = 1000.0 / rules.min_fresh_correction_hz
        ta = time_adaptation(spec, frames, shoulder)
        if ta > ta_budget:
            problems.append(
                f"an adaptation step takes {ta:.1f} ms (p95), more than the {ta_budget:.0f} ms of the protocol's "
                f"{rules.min_fresh_correction_hz:g} Hz"
            )
    return WarmUp(
        inference_ms_p95=inference,
        inference_budget_ms=budget,
        ta_ms_p95=ta,
        ta_budget_ms=ta_budget,
        problems=tuple(problems),
    )
