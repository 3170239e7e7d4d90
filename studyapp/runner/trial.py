"""The trial state machine: preflight -> static insertion -> motion -> end -> outcome -> committed.

Headless: it drives a TrialBackend through the two-rate controller, lets the safety supervisor veto every cycle,
records everything into the attempt's recording, and reports progress only through events (``on_event``), so
the CLI and the TUI are faces that render what they are told.

Two pacings share one loop. ``lockstep`` (simulation dry-runs): the world advances one control period per tick
and waits for inference, so results do not depend on the machine's speed; the wall time each tick took is still
measured and a tick slower than its period is counted as a deadline the real-time loop would have missed.
``realtime`` (the rig, and ``bench loop``): ticks are paced by the wall clock and inference runs in a worker
thread; a late tick or a chunk that is not ready in time is a real miss.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from sqlalchemy import select

from policies.controller import ChunkPolicy, Controller, ControllerConfig, MotionAdapter
from policies.preprocess import farthest_point_sample
from studyapp.runner.backend import Scenario, TrialBackend
from studyapp.runner.recording import Recorder
from studyapp.runner.safety import SafetyLimits, SafetySample, SafetySupervisor, SafetyVerdict
from studyapp.runner.virtual_participant import TrialMeasures, rate
from studyapp.store.models import Attempt, Condition, SafetyEvent, Trial
from studyapp.study import StudyHandle, hold_attempt_lock, record_outcome, start_attempt

# Dressing is complete when the opening is within this distance of the shoulder joint (the shoulder cap and the
# gripper leave no room to go further): a ratio of 1 - 0.05 / arm length, 0.93-0.94 for adult arms.
COMPLETE_MARGIN_M = 0.05
HANDOVERS = ("bridge", "early", "hold")  # how a real-time chunk hands over to the next (LoopSettings)

END_REASONS = (
    "dressing_complete",
    "invalid_contact",
    "stall",
    "safety_force",
    "safety_momentum",
    "protective_stop",
    "operator_stop",
    "step_cap",
    "device_fault",
    "simulator_fault",
)


class PreflightError(RuntimeError):
    """The trial cannot start (no checkpoint, device not connected, ...); nothing was written, it stays pending."""


@dataclass(frozen=True)
class LoadedMethod:
    """A method ready to run: its policy, whether TA is on, and what it was loaded from."""

    policy: ChunkPolicy
    use_adaptation: bool
    checkpoint_sha256: str | None
    needs_image: bool = False
    checkpoint_path: str | None = None
    weights_of: str | None = None  # the method whose checkpoint this is (ours for ours_no_ta)
    prediction_horizon: int | None = None  # the method's own T_p / T_a (BC-LSTM: one action per call)
    execution_horizon: int | None = None
    observation_steps: int = 1  # T_o: a policy with more is handed the earlier observations too (history=)


MethodLoader = Callable[[str], LoadedMethod]  # raises PreflightError with a reason
AdapterFactory = Callable[[Scenario, TrialBackend], MotionAdapter]  # called after the backend is prepared


@dataclass(frozen=True)
class RunnerEvent:
    kind: str  # trial_started | phase | telemetry | safety | trial_finished | preflight_failed
    trial_id: int
    t_s: float
    data: dict[str, Any] = field(default_factory=dict)


class StopRequest:
    """Operator stop, available at every moment of a trial (set from any thread)."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = "operator_stop"

    def request(self, reason: str = "operator_stop") -> None:
        self.reason = reason
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def clear(self) -> None:
        self._event.clear()


@dataclass(frozen=True, kw_only=True)
class AttemptResult:
    trial_id: int
    attempt_id: int
    termination_reason: str
    dressing_ratio: float | None
    insertion_success: bool | None
    committed: bool  # outcome entered (simulation) vs awaiting the experimenter's measurement
    loop: dict[str, Any]  # achieved rates, latencies, deadline misses


@dataclass(frozen=True, kw_only=True)
class LoopSettings:
    # 60 Hz: >= the paper's 50 Hz adaptation, and a whole number of ticks (4) per 15 Hz chunk, so chunks really
    # come at 15 Hz (at 50 Hz they would come every 4 ticks = 80 ms, i.e. 12.5 Hz).
    control_rate_hz: float = 60.0
    pacing: Literal["lockstep", "realtime"] = "lockstep"
    telemetry_every: int = 6  # post a telemetry event to the faces every N ticks
    observation_points: int = 1024  # the adaptation's (and the recording's) cloud: FPS of the cropped frame
    # One torch thread for inference: the control loop needs the other core, and OpenMP threads that spin
    # against a busy core made a 30 ms chunk take 300-1200 ms (measured on this 2-core machine).
    inference_threads: int = 1
    # Real time: how one chunk hands over to the next while the network samples (lockstep has no wait).
    # "bridge" (default): ask for the next chunk when the current one's T_a actions have run, and meanwhile keep
    #   commanding the current chunk's next predicted actions (T_a..T_p-1), as diffusion_policy's real-robot
    #   loop does: a chunk per T_a actions (3.75 Hz), no hold, no extra inference.
    # "early": ask early by the measured inference latency so the next chunk is there when T_a actions end
    #   (chunks then come faster than T_a actions, ~5 Hz, and the network and adaptation share the cores more).
    # "hold": ask when T_a actions end and hold the last target meanwhile (~one inference latency per chunk).
    # Measured in simulation (bench loop, 2 cores, bundled Ours, see the issue notes): bridge 52 Hz fresh
    # corrections, < 0.2 % late ticks, < 1 % stale commands (the first chunk's wait); early 51 Hz with ~5 Hz
    # chunks (more inference); hold 41 Hz with 25 % of commands stale. The DART-trained Ours dresses with all
    # three; policies trained on clean demonstrations only hovered short of the shoulder when asked early.
    handover: str = "bridge"

    def __post_init__(self) -> None:
        if self.handover not in HANDOVERS:
            raise ValueError(f"LoopSettings.handover must be one of {HANDOVERS}, got {self.handover!r}")
        if not 1 <= self.control_rate_hz <= 1000:
            raise ValueError(f"LoopSettings.control_rate_hz must be in [1, 1000], got {self.control_rate_hz}")


def scenario_for_trial(study: StudyHandle, trial_id: int) -> tuple[Scenario, str]:
    """The scenario (condition + participant + caps) and the method of a trial."""
    spec = study.protocol.spec
    with study.read() as s:
        t = s.get(Trial, trial_id)
        if t is None:
            raise PreflightError(f"no trial {trial_id}")
        cond: Condition = t.condition
        p = cond.slot.participant
        if p is None:
            raise PreflightError(f"trial {trial_id}: slot {cond.slot.slot} has no participant enrolled")
        params = json.loads(cond.params_json)
        max_duration = spec.termination.sim_max_steps / spec.control.chunk_rate_hz
        return (
            Scenario(
                garment=cond.garment,
                motion=cond.motion,
                motion_seed=cond.motion_seed,
                height_cm=p.height_cm,
                arm_length_cm=p.arm_length_cm,
                sex=p.sex,
                body_model=params.get("body_model") or cond.slot.body_model,
                speed_rad_s=params.get("speed_rad_s"),
                amplitude_cm=params.get("amplitude_cm"),
                frequency_hz=params.get("frequency_hz"),
                shoulder_deg=params.get("shoulder_deg"),
                elbow_deg=params.get("elbow_deg"),
                max_duration_s=max_duration,
            ),
            t.method,
        )


class TrialRunner:
    def __init__(
        self,
        study: StudyHandle,
        backend: TrialBackend,
        load_method: MethodLoader,
        adapter_factory: AdapterFactory | None,
        *,
        settings: LoopSettings | None = None,
        on_event: Callable[[RunnerEvent], None] | None = None,
        operator: str | None = None,
    ) -> None:
        self.study = study
        self.backend = backend
        self.load_method = load_method
        self.adapter_factory = adapter_factory
        self.settings = settings or LoopSettings()
        self.on_event = on_event or (lambda e: None)
        self.operator = operator
        spec = study.protocol.spec
        self.limits = SafetyLimits(
            max_joint_momentum_kgms=spec.safety.max_joint_momentum_kgms,
            max_tool_force_n=spec.safety.max_tool_force_n,
            stall_timeout_s=spec.termination.stall_timeout_s,
        )
        self.control = spec.control
        self._pending_safety: list[
            SafetyVerdict
        ] = []  # safety events of the running attempt, stored at commit

    # -----------------------------------------------------------------------------------------------------------
    def preflight(self, trial_id: int) -> tuple[Scenario, str, LoadedMethod]:
        scenario, method = scenario_for_trial(self.study, trial_id)
        loaded = self.load_method(method)  # raises PreflightError (e.g. checkpoint missing)
        try:
            self.backend.connect()
        except Exception as exc:  # a device that does not answer: the trial stays pending
            raise PreflightError(f"backend {self.backend.name} did not connect: {exc}") from exc
        return scenario, method, loaded

    def run_trial(
        self, trial_id: int, stop: StopRequest | None = None, *, rerun: bool = False
    ) -> AttemptResult:
        """Run one attempt of a pending trial to its end. Preflight failures raise PreflightError, writing nothing."""
        stop = stop or StopRequest()
        try:
            scenario, method, loaded = self.preflight(trial_id)
        except PreflightError as exc:
            self.on_event(RunnerEvent("preflight_failed", trial_id, 0.0, {"reason": str(exc)}))
            raise
        dt_action = 1.0 / self.control.chunk_rate_hz
        t_a = loaded.execution_horizon or self.control.execution_horizon
        # A chunk is predicted, then its first T_a actions run (the paper's execution horizon) while TA registers
        # each step's region to the region of the chunk's own observation (Sec. IV-C, l = 0..T_a-1); only then
        # is the next chunk due. Real time asks early, by the measured inference latency (see _loop), so the
        # next chunk is ready when this one ends.
        cfg = ControllerConfig(
            dt_action_s=dt_action,
            chunk_period_s=t_a * dt_action,
            execution_horizon=t_a,
            prediction_horizon=loaded.prediction_horizon or self.control.prediction_horizon,
            use_adaptation=loaded.use_adaptation,
        )
        reset = getattr(loaded.policy, "reset", None)
        if reset is not None:
            reset(scenario.motion_seed)  # the sampler's noise is reproducible per condition
        self.backend.prepare(scenario)
        adapter = None
        if loaded.use_adaptation:
            if self.adapter_factory is None:
                raise PreflightError(f"{method} needs trajectory adaptation but no adapter is configured")
            adapter = self.adapter_factory(scenario, self.backend)
        controller = Controller(cfg, adapter)

        attempt_id = start_attempt(
            self.study,
            trial_id,
            backend=self.backend.name,
            tier=self.backend.tier,
            simulated=self.backend.simulated,
            rerun=rerun,
            actor=self.operator,
        )
        lock = hold_attempt_lock(self.study, attempt_id)
        try:
            rec_rel = f"recordings/a{attempt_id:06d}"
            recorder = Recorder(
                self.study.path / rec_rel,
                {
                    "trial_id": trial_id,
                    "attempt_id": attempt_id,
                    "method": method,
                    "use_adaptation": loaded.use_adaptation,
                    "checkpoint_sha256": loaded.checkpoint_sha256,
                    "scenario": scenario.__dict__,
                    "backend": self.backend.name,
                    "tier": self.backend.tier,
                    "pacing": self.settings.pacing,
                    "control_rate_hz": self.settings.control_rate_hz,
                    "controller": {
                        **cfg.__dict__,
                        "handover": self.settings.handover
                        if self.settings.pacing == "realtime"
                        else "lockstep",
                        "request_lead": "adaptive"
                        if self.settings.pacing == "realtime" and self.settings.handover == "early"
                        else 0.0,
                    },
                    "limits": self.limits.__dict__,
                    # every setting of the trajectory adaptation (bound, gates, speed check), when it runs
                    "adaptation": _adapter_settings(adapter),
                    "protocol_sha256": self.study.protocol.sha256,
                },
            )
            self.on_event(
                RunnerEvent(
                    "trial_started",
                    trial_id,
                    0.0,
                    {"attempt_id": attempt_id, "method": method, "method_code": self._code(method)},
                )
            )
            outcome = self._loop(trial_id, scenario, loaded, controller, recorder, stop)
            outcome["loaded"] = loaded
            sha = recorder.close(outcome["summary"])
            return self._commit(trial_id, attempt_id, rec_rel, sha, scenario, outcome)
        finally:
            lock.close()

    # -----------------------------------------------------------------------------------------------------------
    def _loop(
        self,
        trial_id: int,
        scenario: Scenario,
        loaded: LoadedMethod,
        controller: Controller,
        rec: Recorder,
        stop: StopRequest,
    ) -> dict[str, Any]:
        from studyapp.runtime import single_threaded_blas

        single_threaded_blas()  # the adaptation's factorisations are several times slower multi-threaded
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(self.settings.inference_threads)
        b = self.backend
        period = 1.0 / self.settings.control_rate_hz
        realtime = self.settings.pacing == "realtime"
        supervisor = SafetySupervisor(self.limits)
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference") if realtime else None
        pending: Future | None = None
        pending_obs: tuple[float, np.ndarray, float] | None = None  # request time, cloud, its exposure
        phase = "static_insertion"
        t0 = b.now_s()
        t_motion = None
        inserted = False
        verdict: SafetyVerdict | None = None
        reason: str | None = None
        last_frame_s = last_state_s = None
        tick = 0
        peak_force = 0.0
        force_motion: list[float] = []
        tick_ms: list[float] = []
        infer_ms: list[float] = []
        ta_ms: list[float] = []  # compute time of each fresh correction
        ta_age_ms: list[float] = []  # cloud handed over -> correction in use (adaptation process only)
        ta_fresh = 0
        # where each tick's time goes: sensing (+ FPS), safety checks, chunks + adaptation + command,
        # recording, ground truth and events; and the simulator's advance between ticks
        parts_ms: dict[str, list[float]] = {
            k: [] for k in ("sense", "safety", "control", "record", "truth", "advance")
        }
        chunk_times: list[float] = []
        late_ticks = 0
        gt = None
        frame = None
        sampled: np.ndarray | None = None
        async_ta = bool(getattr(controller.adapter, "asynchronous", False))
        if async_ta:
            controller.adapter.wait = not realtime  # lockstep waits for the adaptation as for the network
        cc = controller.config
        # Real time: ask for the next chunk the slowest of the last few inference latencies plus a tick before
        # the current chunk's actions run out: at least one action early, at most half the chunk early (a
        # slow network must not turn into ever more chunks and slower inference). A chunk of T_a = 1 action
        # cannot be asked for early without re-planning every tick: such methods hold the last target while
        # they plan.
        max_lead = cc.chunk_period_s / 2 if cc.execution_horizon > 1 else 0.0

        def request_lead(latencies_ms: list[float]) -> float:
            recent = max(latencies_ms[-8:]) / 1000.0 if latencies_ms else cc.dt_action_s
            return float(np.clip(recent + period, min(cc.dt_action_s, max_lead), max_lead))

        leads_ms: list[float] = []
        ahead = realtime and self.settings.handover == "early"
        if ahead:
            controller.request_lead_s = request_lead([])
        if realtime and self.settings.handover == "bridge":
            controller.bridge_actions = cc.prediction_horizon - cc.execution_horizon
        n_obs = self.settings.observation_points
        # A policy with T_o > 1 is handed the observations one action period apart before the current one, as
        # its demonstrations paired consecutive 15 Hz steps (not the ones it was last asked about, a chunk ago).
        obs_steps = max(int(loaded.observation_steps), 1)
        recent: collections.deque[tuple[float, np.ndarray, np.ndarray, np.ndarray | None]] = (
            collections.deque(
                maxlen=max(1, round((obs_steps - 1) * cc.dt_action_s * self.settings.control_rate_hz) + 2)
            )
        )

        def history_at(t_now: float) -> list[tuple] | None:
            if obs_steps == 1:
                return None
            out = []
            for j in range(obs_steps - 1, 0, -1):  # oldest first
                t_j = t_now - j * cc.dt_action_s
                past = [r for r in recent if r[0] <= t_j + 1e-9]
                if past:  # the newest observation at or before t - j dt; none yet at a trial's start
                    out.append(past[-1][1:])
            return out

        def observation_cloud(f) -> np.ndarray:
            return farthest_point_sample(f.points_base, n_obs).astype(np.float32)

        # Load the sampler's library (open3d, ~0.8 s) now, not inside the first chunk request's tick.
        farthest_point_sample(np.random.default_rng(0).random((n_obs + 1, 3)), n_obs)

        complete_ratio = 1.0 - COMPLETE_MARGIN_M / (scenario.arm_length_cm / 100.0)
        wall_next = time.perf_counter()
        try:
            while reason is None:
                tick_start = time.perf_counter()
                now = b.now_s() - t0
                # A chunk the network has finished is installed first thing, before sensing: an adaptation
                # process then registers its newest frame to the new reference while this tick senses, and
                # the switch tick already commands a fresh correction.
                if pending is not None and pending.done():
                    poses, dt_ms = pending.result()
                    infer_ms.append(dt_ms)
                    if ahead:
                        controller.request_lead_s = request_lead(infer_ms)
                        leads_ms.append(controller.request_lead_s * 1000.0)
                    assert pending_obs is not None
                    t_req, cloud, cloud_t = pending_obs
                    if controller.accept_chunk(t_req, poses, cloud, cloud_t):
                        chunk_times.append(now)
                        rec.record("clouds", t_obs_s=t_req, points_base=cloud)
                    pending = None
                state = b.robot_state()
                new_frame = b.camera_frame()
                if new_frame is not None and new_frame is not frame:
                    frame, last_frame_s = new_frame, now
                    # One FPS per new frame, by the one preprocessing path (the policy still gets the raw frame
                    # and crops/samples it itself exactly as in training). An asynchronous adapter samples the
                    # frames it registers itself; here a frame is then sampled only for a chunk's reference.
                    sampled = None if async_ta else observation_cloud(frame)
                elif new_frame is not None:
                    last_frame_s = now
                if state is not None:
                    last_state_s = now
                    if obs_steps > 1 and frame is not None:
                        recent.append((now, frame.points_base, state.T_base_tcp, frame.image))
                t_sensed = time.perf_counter()
                # A camera silent past its timeout is a fault; without robot state there is nothing to watch
                # the safety limits on, so a missing state is a fault at once.
                verdict = None
                if tick > 0:
                    verdict = supervisor.device_check(
                        now, last_frame_s, last_state_s if state is not None else None
                    )
                if verdict is None and state is not None:
                    force = float(np.linalg.norm(state.tool_force_n))
                    peak_force = max(peak_force, force)
                    if phase == "motion":
                        force_motion.append(force)
                    verdict = supervisor.check(
                        SafetySample(
                            t_s=now,
                            joint_momentum_kgms=state.joint_momentum_kgms,
                            tool_force_n=force,
                            tcp_position_m=state.T_base_tcp[:3, 3],
                            protective_stop=state.protective_stop,
                        )
                    )
                if verdict is not None:
                    b.stop_robot()  # in this same cycle, before anything else
                    reason = verdict.kind
                    self._safety_event(rec, trial_id, verdict)
                    break
                if stop.is_set():
                    b.stop_robot()
                    reason = stop.reason
                    rec.event("operator_stop", now)
                    break

                t_checked = time.perf_counter()
                # -- chunks (15 Hz) ------------------------------------------------------------------------
                if (
                    pending is None
                    and frame is not None
                    and state is not None
                    and controller.wants_chunk(now)
                ):
                    controller.mark_requested(now)
                    obs_t, pts, T, img = now, frame.points_base, state.T_base_tcp, frame.image
                    hist = history_at(now)
                    if sampled is None:
                        sampled = observation_cloud(frame)
                    if async_ta:  # the adaptation process estimates the reference while the network samples
                        controller.adapter.observe(sampled, frame=frame.points_base, t_s=frame.t_s)
                    if realtime:
                        assert pool is not None
                        pending_obs = (obs_t, sampled, frame.t_s)
                        pending = pool.submit(_timed_predict, loaded.policy, pts, T, img, hist)
                    else:
                        poses, dt_ms = _timed_predict(loaded.policy, pts, T, img, hist)
                        infer_ms.append(dt_ms)
                        if controller.accept_chunk(obs_t, poses, sampled, frame.t_s):
                            chunk_times.append(now)
                            rec.record("clouds", t_obs_s=obs_t, points_base=sampled)

                # -- adaptation and command (50 Hz) ------------------------------------------------------
                t_ta = time.perf_counter()
                cmd = controller.command(
                    now,
                    frame.points_base if async_ta and frame is not None else sampled,
                    None if frame is None else frame.t_s,
                )
                fresh_correction = False
                if loaded.use_adaptation and cmd.T_base_target is not None:
                    d = cmd.diagnostics
                    if d.get("async"):  # computed in the adaptation process: count each result once
                        if d.get("fresh"):
                            fresh_correction = True
                            ta_ms.append(float(d["compute_ms"]))
                            ta_age_ms.append(float(d["age_ms"]))
                    else:
                        fresh_correction = True
                        ta_ms.append((time.perf_counter() - t_ta) * 1000.0)
                    ta_fresh += fresh_correction
                sent = None
                if cmd.T_base_target is not None:
                    sent = b.send_target(cmd.T_base_target)
                t_commanded = time.perf_counter()
                if state is not None:
                    rec.record(
                        "telemetry",
                        t_s=now,
                        T_base_tcp=state.T_base_tcp,
                        T_base_target=sent if sent is not None else np.full((4, 4), np.nan),
                        correction=cmd.correction,
                        tool_force_n=state.tool_force_n,
                        joint_momentum_kgms=state.joint_momentum_kgms,
                        stale=bool(cmd.T_base_target is None),
                        phase=1 if phase == "motion" else 0,
                    )
                if fresh_correction:
                    rec.record("adaptation", t_s=now, **_numeric(cmd.diagnostics))

                t_recorded = time.perf_counter()
                # -- ground truth, phases and ends --------------------------------------------------------
                gt = b.ground_truth()
                if gt is not None:
                    if gt.fault:
                        reason = "simulator_fault"
                        rec.event("simulator_fault", now, fault=gt.fault)
                        b.stop_robot()
                        break
                    if gt.invalid_contact:
                        reason = "invalid_contact"
                        rec.event("invalid_contact", now, contact=gt.invalid_contact_kind)
                        b.stop_robot()
                        break
                    if gt.dressing_ratio >= complete_ratio:
                        reason = "dressing_complete"
                        break
                if phase == "static_insertion" and b.insertion_detected():
                    inserted = True
                    phase, t_motion = "motion", now
                    b.start_motion()
                    rec.event("phase", now, phase="motion")
                    self.on_event(RunnerEvent("phase", trial_id, now, {"phase": "motion"}))
                if scenario.max_duration_s is not None and b.simulated and now >= scenario.max_duration_s:
                    reason = "step_cap"
                    break

                if tick % self.settings.telemetry_every == 0 and state is not None:
                    self.on_event(
                        RunnerEvent(
                            "telemetry",
                            trial_id,
                            now,
                            {
                                "phase": phase,
                                "tool_force_n": float(np.linalg.norm(state.tool_force_n)),
                                "joint_momentum_kgms": state.joint_momentum_kgms,
                                "dressing_ratio": gt.dressing_ratio if gt else None,
                                "tcp_m": state.T_base_tcp[:3, 3].tolist(),
                            },
                        )
                    )
                t_end = time.perf_counter()
                elapsed = t_end - tick_start
                tick_ms.append(elapsed * 1000.0)
                for part, a, z in (("sense", tick_start, t_sensed), ("safety", t_sensed, t_checked),
                                   ("control", t_checked, t_commanded), ("record", t_commanded, t_recorded),
                                   ("truth", t_recorded, t_end)):  # fmt: skip
                    parts_ms[part].append((z - a) * 1000.0)
                tick += 1
                if realtime:
                    wall_next += period
                    slack = wall_next - time.perf_counter()
                    if slack > 0:
                        time.sleep(slack)
                    else:
                        late_ticks += 1
                        if slack < -period:  # far behind: re-anchor instead of bursting to catch up
                            wall_next = time.perf_counter()
                t_advance = time.perf_counter()
                if not realtime and elapsed > period:
                    late_ticks += 1
                b.advance(period)  # the simulator's physics (a no-op on the rig, where time just passes)
                parts_ms["advance"].append((time.perf_counter() - t_advance) * 1000.0)
        finally:
            b.stop_robot()
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)
        duration = b.now_s() - t0
        ratio = gt.dressing_ratio if gt is not None else None
        loop = _loop_stats(tick_ms, infer_ms, ta_ms, chunk_times, duration, late_ticks, controller, period)
        loop["adaptation_rate_hz"] = ta_fresh / duration if loaded.use_adaptation and duration > 0 else None
        loop["ta_age_ms_p50"], loop["ta_age_ms_p95"] = _pct(ta_age_ms, 50), _pct(ta_age_ms, 95)
        loop["request_lead_ms_p50"] = _pct(leads_ms, 50)
        counts = getattr(controller.adapter, "counts", None) if async_ta else None
        if (
            counts is not None
        ):  # where the clouds went (ProcessAdapter): what a fresh-correction rate is made of
            loop["adaptation_counts"] = dict(counts)
        loop["tick_parts_ms"] = {
            k: {"p50": _pct(v, 50), "p95": _pct(v, 95), "mean": float(np.mean(v)) if v else None}
            for k, v in parts_ms.items()
        }
        summary = {
            "termination_reason": reason,
            "duration_s": duration,
            "ticks": tick,
            "inserted": bool(inserted or (gt is not None and gt.inserted)),
            "t_insertion_s": t_motion,
            "dressing_ratio_gt": ratio,
            "peak_force_n": peak_force,
            "mean_force_motion_n": float(np.mean(force_motion)) if force_motion else 0.0,
            "loop": loop,
        }
        rec.event("trial_finished", duration, reason=reason)
        self.on_event(RunnerEvent("trial_finished", trial_id, duration, {"reason": reason, "loop": loop}))
        return {"reason": reason, "summary": summary, "gt": gt}

    def _code(self, method: str) -> str | None:
        """The method's blinded code in this study (what a face shows while participants can see it)."""
        from studyapp.store.models import MethodCode

        with self.study.read() as s:
            return s.scalar(select(MethodCode.code).where(MethodCode.method == method))

    def _safety_event(self, rec: Recorder, trial_id: int, v: SafetyVerdict) -> None:
        rec.flush()  # the telemetry window around the event is on disk before anything else happens
        rec.event("safety", v.t_s, safety_kind=v.kind, value=v.value, limit=v.limit, message=v.message)
        self.on_event(RunnerEvent("safety", trial_id, v.t_s, {"kind": v.kind, "message": v.message}))
        self._pending_safety.append(v)

    # -----------------------------------------------------------------------------------------------------------
    def _commit(
        self,
        trial_id: int,
        attempt_id: int,
        rec_rel: str,
        sha: str,
        scenario: Scenario,
        outcome: dict[str, Any],
    ) -> AttemptResult:
        """Finish the attempt in one transaction; in simulation the measured outcome commits with it."""
        from datetime import UTC, datetime

        from studyapp.store.models import PolicyCheckpoint

        reason = outcome["reason"]
        summary = outcome["summary"]
        gt = outcome["gt"]
        safety, self._pending_safety = self._pending_safety, []
        simulated = self.backend.simulated and gt is not None
        ratio = covered = None
        with self.study.session(actor=self.operator, reason=f"attempt ended: {reason}") as s:
            a = s.scalars(select(Attempt).where(Attempt.id == attempt_id)).one()
            a.ended_at = datetime.now(UTC)
            a.termination_reason = reason
            a.recording_path = rec_rel
            a.recording_sha256 = sha
            loaded = outcome["loaded"]
            if (
                loaded.checkpoint_sha256
                and s.scalar(
                    select(PolicyCheckpoint.id).where(PolicyCheckpoint.sha256 == loaded.checkpoint_sha256)
                )
                is None
            ):  # the store knows every checkpoint any of its trials ran (reports list them)
                s.add(
                    PolicyCheckpoint(
                        method=loaded.weights_of or a.trial.method,
                        path=loaded.checkpoint_path or "",
                        sha256=loaded.checkpoint_sha256,
                    )
                )
            for v in safety:
                s.add(
                    SafetyEvent(
                        attempt_id=a.id,
                        t_s=v.t_s,
                        kind=v.kind,
                        value=v.value,
                        limit_value=v.limit,
                        details_json=json.dumps({"message": v.message}),
                    )
                )
            if simulated:
                covered = float(np.clip(gt.dressing_ratio, 0.0, 1.0)) * scenario.arm_length_cm
                levels = rate(
                    TrialMeasures(
                        mean_force_motion_n=summary["mean_force_motion_n"],
                        peak_force_n=summary["peak_force_n"],
                        termination_reason=reason,
                        dressing_ratio=covered / scenario.arm_length_cm,
                    )
                )
                protocol_scales = {r.key for r in self.study.protocol.spec.ratings}
                ratio = record_outcome(
                    self.study,
                    a,
                    covered_arm_length_cm=covered,
                    insertion_success=bool(summary["inserted"]),
                    ratings={k: v for k, v in levels.items() if k in protocol_scales},
                    simulated_ratings=True,
                )
            else:
                a.status = "awaiting_outcome"
                a.trial.status = "awaiting_outcome"
        return AttemptResult(
            trial_id=trial_id,
            attempt_id=attempt_id,
            termination_reason=reason,
            dressing_ratio=ratio,
            insertion_success=bool(summary["inserted"]) if simulated else None,
            committed=simulated,
            loop=summary["loop"],
        )


def _adapter_settings(adapter: Any) -> dict[str, Any] | None:
    config = getattr(adapter, "config", None)
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else None


def _timed_predict(
    policy: ChunkPolicy,
    points: np.ndarray,
    T: np.ndarray,
    image: np.ndarray | None,
    history: list[tuple] | None = None,
) -> tuple[np.ndarray, float]:
    t = time.perf_counter()
    if history is not None:
        poses = policy.predict_poses(points, T, image, history=history)
    elif image is not None:
        poses = policy.predict_poses(points, T, image)
    else:
        poses = policy.predict_poses(points, T)
    return poses, (time.perf_counter() - t) * 1000.0


def _numeric(d: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, bool | int | float | np.ndarray | np.generic):
            out[k] = v
    return out


def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _loop_stats(
    tick_ms: list[float],
    infer_ms: list[float],
    ta_ms: list[float],
    chunk_times: list[float],
    duration_s: float,
    late_ticks: int,
    controller: Controller,
    period_s: float,
) -> dict[str, Any]:
    ticks = len(tick_ms)
    intervals = np.diff(chunk_times) if len(chunk_times) > 1 else np.array([])
    return {
        "ticks": ticks,
        "duration_s": duration_s,
        "control_rate_hz": ticks / duration_s if duration_s > 0 else None,
        "chunk_rate_hz": (len(intervals) / float(intervals.sum()))
        if intervals.size and intervals.sum() > 0
        else None,
        "chunks": len(chunk_times),
        "tick_ms_p50": _pct(tick_ms, 50),
        "tick_ms_p95": _pct(tick_ms, 95),
        "tick_ms_p99": _pct(tick_ms, 99),
        "inference_ms_p50": _pct(infer_ms, 50),
        "inference_ms_p95": _pct(infer_ms, 95),
        "ta_ms_p50": _pct(ta_ms, 50),
        "ta_ms_p95": _pct(ta_ms, 95),
        "ta_ms_p99": _pct(ta_ms, 99),
        "deadline_period_ms": period_s * 1000.0,
        "late_ticks": late_ticks,
        "late_tick_fraction": late_ticks / ticks if ticks else None,
        "stale_commands": controller.stats["stale_commands"],
        "stale_fraction": controller.stats["stale_commands"] / max(controller.stats["commands"], 1),
    }


def recording_dir(study: StudyHandle, attempt_id: int) -> Path:
    return study.path / f"recordings/a{attempt_id:06d}"
