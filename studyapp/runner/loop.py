"""The control loop of one trial, in parts with one job each.

A tick: install a finished chunk -> sense (robot state, camera frame) -> safety check (stops the robot in this
cycle) -> operator stop -> ask for a chunk when one is due -> command (policy action + adaptation) -> record ->
operator stop again (a stop that came during the tick wins over what the world shows next) -> end rules (the
protocol's) -> live events -> pacing. ``ControlLoop.run`` is that sequence; each part is a method
or an object below, and everything a tick carries to the next is in :class:`LoopState`.

Every rate and latency is measured with the wall clock (``time.perf_counter_ns``) by :class:`LoopTimer`; the
backend's clock (simulated time in simulation) only decides what the controller does and when the trial ends.
In lockstep pacing the world waits for the computation, so the wall-clock figures say how long the work took,
not whether the loop kept its rate; in real time they are the loop's real rates.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hardware.contracts import RobotState
from policies.controller import ChunkPolicy, Command, Controller
from policies.preprocess import farthest_point_sample
from studyapp.attempt import SafetyRecord
from studyapp.recording import Recorder
from studyapp.runner.backend import CameraSample, GroundTruth, TrialBackend
from studyapp.runner.events import (
    CORRECTION_CODES,
    CorrectionState,
    Limits,
    LoopRates,
    PhaseChanged,
    RunnerEvent,
    SafetyStop,
    Telemetry,
)
from studyapp.runner.safety import SafetySample, SafetySupervisor, SafetyVerdict
from studyapp.runner.timing import TimingRules

TICK_PARTS = ("sense", "safety", "control", "record", "truth", "advance")


def _ms(ns: int) -> float:
    return ns / 1e6


def _pct(values: list[float] | np.ndarray, q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


# ---------------------------------------------------------------------------------------------------------------
@dataclass
class LoopState:
    """What one tick hands the next."""

    phase: str = "static_insertion"
    tick: int = 0
    now_s: float = 0.0  # the backend's clock, since the trial started
    t_motion_s: float | None = None
    inserted: bool = False
    reason: str | None = None
    state: RobotState | None = None
    frame: CameraSample | None = None
    frame_wall_ns: int = 0  # when the current frame was sensed
    camera_silent: bool = False  # the backend has no current frame this tick (the camera stopped delivering)
    holding: bool = False  # the robot is held (stopped) until the camera delivers again
    adaptation_lost: str | None = None  # the adaptation died and the protocol lets the trial go on without it
    sampled: np.ndarray | None = None  # the current frame's observation cloud (FPS), when computed
    last_frame_s: float | None = None
    last_state_s: float | None = None
    gt: GroundTruth | None = None
    dislodged_since_s: float | None = None  # the garment has been off the arm since (the backend's clock)
    in_contact: bool = False  # an invalid contact is going on (counted once per onset)
    invalid_contacts: int = 0
    peak_force_n: float = 0.0
    force_motion_n: list[float] = field(default_factory=list)
    last_command: Command | None = None
    correction: CorrectionState = "off"
    chunk_sim_s: list[float] = field(default_factory=list)  # when each chunk was installed, backend clock
    duration_s: float = 0.0  # the backend's clock from the trial's start to the loop's end
    # an operator stop: how long after the request the loop stopped the robot, and in how many tick starts
    stop_latency_ms: float | None = None
    stop_ticks: int | None = None


# ---------------------------------------------------------------------------------------------------------------
class LoopTimer:
    """Wall-clock measurements of the loop (``perf_counter_ns``): tick starts and busy times, where each tick's
    time went, chunk installs, fresh corrections, inference and adaptation latencies, cloud-to-command ages."""

    def __init__(self, window_ticks: int = 60) -> None:
        self.tick_start_ns: list[int] = []
        self.busy_ms: list[float] = []
        self.parts_ms: dict[str, list[float]] = {k: [] for k in TICK_PARTS}
        self.chunk_ns: list[int] = []
        self.fresh_ns: list[int] = []
        self.inference_ms: list[float] = []
        self.ta_ms: list[float] = []  # compute time of each fresh correction
        self.ta_age_ms: list[float] = []  # its cloud sensed -> the command that used it
        self.request_lead_ms: list[float] = []
        self.late_ticks = 0
        self.end_ns: int | None = None
        self._marks: dict[str, int] = {}
        self._window: collections.deque[tuple[int, int, int]] = collections.deque(maxlen=window_ticks)
        self._fresh_before = self._chunks_before = 0

    def start_tick(self) -> int:
        t = time.perf_counter_ns()
        self.tick_start_ns.append(t)
        self._marks = {"start": t}
        return t

    def mark(self, name: str) -> None:
        self._marks[name] = time.perf_counter_ns()

    def end_tick(self) -> None:
        """The tick's work is done (before pacing): its busy time and parts."""
        m = self._marks
        m["end"] = time.perf_counter_ns()
        self.busy_ms.append(_ms(m["end"] - m["start"]))
        bounds = ("start", "sensed", "checked", "commanded", "recorded", "end")
        for part, a, z in zip(TICK_PARTS, bounds, bounds[1:], strict=False):
            self.parts_ms[part].append(_ms(m[z] - m[a]))
        self._window.append((m["start"], len(self.fresh_ns), len(self.chunk_ns)))

    def advanced(self, ms: float) -> None:
        self.parts_ms["advance"].append(ms)

    def chunk_installed(self, inference_ms: float) -> None:
        self.chunk_ns.append(time.perf_counter_ns())
        self.inference_ms.append(inference_ms)

    def fresh_correction(self, compute_ms: float, age_ms: float) -> None:
        self.fresh_ns.append(time.perf_counter_ns())
        self.ta_ms.append(compute_ms)
        self.ta_age_ms.append(age_ms)

    @property
    def window_full(self) -> bool:
        """A whole window of ticks (about a second) has been measured."""
        return len(self._window) == self._window.maxlen

    def recent_rates(self) -> tuple[float | None, float | None, float | None]:
        """(tick, fresh-correction, chunk) rates in Hz over the last window of ticks, by the wall clock."""
        if len(self._window) < 2:
            return None, None, None
        (t0, f0, c0), (t1, f1, c1) = self._window[0], self._window[-1]
        span_s = (t1 - t0) / 1e9
        if span_s <= 0:
            return None, None, None
        return (len(self._window) - 1) / span_s, (f1 - f0) / span_s, (c1 - c0) / span_s

    def figures(self, *, period_s: float, fresh_counted: bool) -> dict[str, Any]:
        """The attempt's wall-clock figures (the keys ``bench loop --json`` prints)."""
        starts = np.asarray(self.tick_start_ns, dtype=np.int64)
        end = self.end_ns or time.perf_counter_ns()
        wall_s = (end - starts[0]) / 1e9 if starts.size else 0.0
        periods = np.diff(starts) / 1e6 if starts.size > 1 else np.array([])
        chunks = np.asarray(self.chunk_ns, dtype=np.int64)
        ticks = len(self.busy_ms)
        return {
            "clock": "wall (time.perf_counter_ns)",
            "wall_s": wall_s,
            "ticks": ticks,
            "control_rate_hz": ticks / wall_s if wall_s > 0 else None,
            "tick_period_ms_p50": _pct(periods, 50),
            "tick_period_ms_p95": _pct(periods, 95),
            "tick_period_ms_max": float(periods.max()) if periods.size else None,
            "tick_ms_p50": _pct(self.busy_ms, 50),
            "tick_ms_p95": _pct(self.busy_ms, 95),
            "tick_ms_p99": _pct(self.busy_ms, 99),
            "deadline_period_ms": period_s * 1000.0,
            "late_ticks": self.late_ticks,
            "late_tick_fraction": self.late_ticks / ticks if ticks else None,
            "chunks": len(self.chunk_ns),
            "chunk_rate_hz": (len(chunks) - 1) / ((chunks[-1] - chunks[0]) / 1e9)
            if len(chunks) > 1 and chunks[-1] > chunks[0]
            else None,
            "inference_ms_p50": _pct(self.inference_ms, 50),
            "inference_ms_p95": _pct(self.inference_ms, 95),
            "adaptation_rate_hz": len(self.fresh_ns) / wall_s if fresh_counted and wall_s > 0 else None,
            "ta_ms_p50": _pct(self.ta_ms, 50),
            "ta_ms_p95": _pct(self.ta_ms, 95),
            "ta_ms_p99": _pct(self.ta_ms, 99),
            "ta_age_ms_p50": _pct(self.ta_age_ms, 50),
            "ta_age_ms_p95": _pct(self.ta_age_ms, 95),
            "request_lead_ms_p50": _pct(self.request_lead_ms, 50),
            "tick_parts_ms": {
                k: {"p50": _pct(v, 50), "p95": _pct(v, 95), "mean": float(np.mean(v)) if v else None}
                for k, v in self.parts_ms.items()
            },
        }


class Pacer:
    """Real time: sleep to the next period boundary of the wall clock; a tick that overran it is late. Far
    behind (more than a period), the schedule is re-anchored instead of bursting to catch up. Lockstep: no
    sleep; a tick whose work took longer than a period counts as a deadline the real-time loop would miss."""

    def __init__(self, period_s: float, realtime: bool, timer: LoopTimer) -> None:
        self.period_ns = round(period_s * 1e9)
        self.realtime = realtime
        self.timer = timer
        self._next_ns = time.perf_counter_ns()

    def wait(self) -> None:
        t = self.timer
        if not self.realtime:
            if t.busy_ms and t.busy_ms[-1] > self.period_ns / 1e6:
                t.late_ticks += 1
            return
        self._next_ns += self.period_ns
        slack_ns = self._next_ns - time.perf_counter_ns()
        if slack_ns > 0:
            time.sleep(slack_ns / 1e9)
            return
        t.late_ticks += 1
        if slack_ns < -self.period_ns:
            self._next_ns = time.perf_counter_ns()


# ---------------------------------------------------------------------------------------------------------------
class ChunkSource:
    """Asks the policy for chunks: inline in lockstep (the world waits), in a worker thread in real time (the
    network itself may be in another process, behind that thread); keeps the observation history a policy
    with T_o > 1 is handed (the observations one action period apart before the current one, as its
    demonstrations paired consecutive 15 Hz steps)."""

    def __init__(
        self,
        policy: ChunkPolicy,
        *,
        realtime: bool,
        observation_steps: int,
        dt_action_s: float,
        rate_hz: float,
    ) -> None:
        self.policy = policy
        self.obs_steps = max(int(observation_steps), 1)
        self.dt_action_s = dt_action_s
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference") if realtime else None
        self._pending: Future | None = None
        self.failure: str | None = None  # the policy failed under a request (its process died, it raised)
        self._pending_obs: tuple[float, np.ndarray, float] | None = None  # request time, cloud, its exposure
        keep = max(1, round((self.obs_steps - 1) * dt_action_s * rate_hz) + 2)
        self._recent: collections.deque[tuple[float, np.ndarray, np.ndarray, np.ndarray | None]] = (
            collections.deque(maxlen=keep)
        )

    @property
    def busy(self) -> bool:
        return self._pending is not None

    def remember(self, now_s: float, frame: CameraSample, state: RobotState) -> None:
        if self.obs_steps > 1:
            self._recent.append((now_s, frame.points_base, state.T_base_tcp, frame.image))

    def history_at(self, now_s: float) -> list[tuple] | None:
        if self.obs_steps == 1:
            return None
        out = []
        for j in range(self.obs_steps - 1, 0, -1):  # oldest first
            t_j = now_s - j * self.dt_action_s
            past = [r for r in self._recent if r[0] <= t_j + 1e-9]
            if past:  # the newest observation at or before t - j dt; none yet at a trial's start
                out.append(past[-1][1:])
        return out

    def request(
        self, now_s: float, frame: CameraSample, state: RobotState, cloud: np.ndarray
    ) -> tuple[np.ndarray, float] | None:
        """Ask for a chunk from this observation: the poses and latency at once (lockstep), or None (later)."""
        args = (self.policy, frame.points_base, state.T_base_tcp, frame.image, self.history_at(now_s))
        if self._pool is None:
            return timed_predict(*args)
        self._pending_obs = (now_s, cloud, frame.t_s)
        self._pending = self._pool.submit(timed_predict, *args)
        return None

    def finished(self) -> tuple[float, np.ndarray, float, np.ndarray, float] | None:
        """A chunk the worker has finished: (request time, cloud, cloud time, poses, latency ms), or None."""
        if self._pending is None or not self._pending.done():
            return None
        try:
            poses, latency_ms = self._pending.result()
        except Exception as exc:  # never raised into the tick: fault() says it, and the trial ends on it
            self._pending = None
            self.failure = str(exc) if str(exc).startswith("the ") else f"the policy failed: {exc!r}"
            return None
        assert self._pending_obs is not None
        self._pending = None
        return (*self._pending_obs, poses, latency_ms)

    def fault(self) -> str | None:
        """Why no chunk can come any more (the policy's process died, or it failed under a request), or None."""
        return self.failure or _fault_of(self.policy)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


def _fault_of(part: Any) -> str | None:
    """A part's own report that it can no longer work (studyapp.runner.isolated: its child process died)."""
    fault = getattr(part, "fault", None)
    return fault() if callable(fault) else None


def timed_predict(
    policy: ChunkPolicy,
    points: np.ndarray,
    T: np.ndarray,
    image: np.ndarray | None,
    history: list[tuple] | None = None,
) -> tuple[np.ndarray, float]:
    """The policy's chunk and how long it took (wall clock, ms)."""
    t = time.perf_counter_ns()
    if history is not None:
        poses = policy.predict_poses(points, T, image, history=history)
    elif image is not None:
        poses = policy.predict_poses(points, T, image)
    else:
        poses = policy.predict_poses(points, T)
    return poses, _ms(time.perf_counter_ns() - t)


# ---------------------------------------------------------------------------------------------------------------
# How long the garment must stay off the arm before the trial ends on it. On the scripted expert (bench motion,
# seed 101, 8 scenarios at each of 0, 1, 2 rad/s) the simulator never saw it come off, not even for a step, so
# there is no flicker to absorb; and a sleeve that slid off sideways cannot go back on (only a hand going back
# in through the opening counts as in). The grace lets a hand that slipped back out over its tip go back in.
DISLODGED_GRACE_S = 0.2


@dataclass(frozen=True, kw_only=True)
class EndRules:
    """When a trial ends besides safety and the operator: the protocol's rules and the trial's caps."""

    complete_ratio: float  # the dressing ratio at which the sleeve counts as on
    end_on_invalid_contact: bool  # the protocol's termination.end_on_invalid_contact
    max_duration_s: float | None  # simulation's step cap, in seconds of the backend's clock
    dislodged_grace_s: float = DISLODGED_GRACE_S

    def truth(self, gt: GroundTruth, state: LoopState) -> str | None:
        """The ground truth's end, if any: a simulator fault, an invalid contact (where the protocol ends on
        one), the sleeve on, or the sleeve off the arm for longer than the grace period."""
        if gt.fault:
            return "simulator_fault"
        if gt.invalid_contact and self.end_on_invalid_contact:
            return "invalid_contact"
        if gt.dressing_ratio >= self.complete_ratio:
            return "dressing_complete"
        if self.dislodged(gt, state):
            return "garment_dislodged"
        return None

    def dislodged(self, gt: GroundTruth, state: LoopState) -> bool:
        """Whether the garment has been off the arm for the grace period (``state`` keeps since when)."""
        if not gt.dislodged:
            state.dislodged_since_s = None
            return False
        if state.dislodged_since_s is None:
            state.dislodged_since_s = state.now_s
        return state.now_s - state.dislodged_since_s >= self.dislodged_grace_s - 1e-9

    def capped(self, state: LoopState, simulated: bool) -> bool:
        return self.max_duration_s is not None and simulated and state.now_s >= self.max_duration_s


# ---------------------------------------------------------------------------------------------------------------
class ControlLoop:
    """One trial's loop over a prepared backend and controller; ``run()`` returns when the trial ended, with
    the robot stopped. Events go to ``on_event``, samples to the recorder."""

    def __init__(
        self,
        *,
        trial_id: int,
        backend: TrialBackend,
        controller: Controller,
        chunks: ChunkSource,
        supervisor: SafetySupervisor,
        rules: EndRules,
        recorder: Recorder,
        stop: Any,  # StopRequest
        on_event: Callable[[RunnerEvent], None],
        realtime: bool,
        control_rate_hz: float,
        observation_points: int,
        telemetry_every: int,
        use_adaptation: bool,
        timing: TimingRules | None = None,
        on_adaptation_fault: str = "end",  # "end": a device fault; "continue": on without TA (recorded)
    ) -> None:
        self.trial_id = trial_id
        self.b = backend
        self.controller = controller
        self.chunks = chunks
        self.supervisor = supervisor
        self.rules = rules
        self.rec = recorder
        self.stop = stop
        self.on_event = on_event
        self.realtime = realtime
        self.period_s = 1.0 / control_rate_hz
        self.n_obs = observation_points
        self.telemetry_every = telemetry_every
        self.use_adaptation = use_adaptation
        self.on_adaptation_fault = on_adaptation_fault
        self.timing = timing if realtime else None  # lockstep trials are not judged on their rates
        self.async_ta = bool(getattr(controller.adapter, "asynchronous", False))
        if self.async_ta:
            controller.adapter.wait = not realtime  # lockstep waits for the adaptation as for the network
        lim = supervisor.limits
        self.limits = Limits(
            max_tool_force_n=lim.max_tool_force_n,
            max_joint_momentum_kgms=lim.max_joint_momentum_kgms,
            stall_timeout_s=lim.stall_timeout_s,
        )
        self.s = LoopState(correction="off" if not use_adaptation else "repeated")
        self.timer = LoopTimer(window_ticks=round(control_rate_hz))
        self.safety_records: list[SafetyRecord] = []  # the attempt's safety events, as the store keeps them
        self._sent: np.ndarray | None = None  # what the backend really sent this tick
        self._late_recorded = 0  # late ticks counted when the last telemetry row was recorded

    # -- the tick ------------------------------------------------------------------------------------------------
    def run(self) -> LoopState:
        # Load the sampler's library (open3d, ~0.8 s) now, not inside the first chunk request's tick.
        self.cloud_of(np.random.default_rng(0).random((self.n_obs + 1, 3)))
        s, t = self.s, self.timer
        pacer = Pacer(self.period_s, self.realtime, t)
        t0 = self.b.now_s()
        try:
            while s.reason is None:
                t.start_tick()
                s.now_s = self.b.now_s() - t0
                self.install_finished_chunk()
                self.sense()
                t.mark("sensed")
                if self.check_safety() or self.check_operator_stop():
                    break
                t.mark("checked")
                self.request_chunk()
                self.command()
                t.mark("commanded")
                self.record()
                t.mark("recorded")
                if self.check_operator_stop():  # requested during this tick: it wins over a contact seen next
                    break
                self.apply_end_rules()
                self.post_telemetry()
                t.end_tick()
                s.tick += 1
                pacer.wait()
                self.advance()
        finally:
            t.end_ns = time.perf_counter_ns()
            self.b.stop_robot()
            self.chunks.close()
            s.duration_s = self.b.now_s() - t0
        if s.gt is None:  # stopped before the first tick measured it: the world as the trial left it
            s.gt = self.b.ground_truth()
        return s

    # -- the parts -----------------------------------------------------------------------------------------------
    def cloud_of(self, points: np.ndarray) -> np.ndarray:
        """The observation cloud of a frame, by the one preprocessing path's sampler."""
        return farthest_point_sample(points, self.n_obs).astype(np.float32)

    def install_finished_chunk(self) -> None:
        """A chunk the network has finished is installed first thing, before sensing: an adaptation process
        then registers its newest frame to the new reference while this tick senses, and the switch tick
        already commands a fresh correction."""
        done = self.chunks.finished()
        if done is None:
            return
        t_req, cloud, cloud_t, poses, latency_ms = done
        self._accept(t_req, poses, cloud, cloud_t, latency_ms)

    def _accept(self, t_req: float, poses: np.ndarray, cloud: np.ndarray, cloud_t: float, ms: float) -> None:
        self.controller.inference_took(ms / 1000.0)
        if self.controller.request_lead_s:
            self.timer.request_lead_ms.append(self.controller.request_lead_s * 1000.0)
        if self.controller.accept_chunk(t_req, poses, cloud, cloud_t):
            self.timer.chunk_installed(ms)
            self.s.chunk_sim_s.append(self.s.now_s)
            self.rec.record("clouds", t_obs_s=t_req, points_base=cloud)

    def sense(self) -> None:
        s = self.s
        s.state = self.b.robot_state()
        frame = self.b.camera_frame()
        s.camera_silent = frame is None
        if frame is not None:
            s.holding = False
        if frame is not None and frame is not s.frame:
            s.frame, s.last_frame_s, s.frame_wall_ns = frame, s.now_s, time.perf_counter_ns()
            # One FPS per new frame (the policy still gets the raw frame and crops/samples it itself exactly
            # as in training). An asynchronous adapter samples the frames it registers itself; a frame is then
            # sampled here only for a chunk's reference.
            s.sampled = None if self.async_ta else self.cloud_of(frame.points_base)
        elif frame is not None:
            s.last_frame_s = s.now_s
        if s.state is not None:
            s.last_state_s = s.now_s
            if s.frame is not None:
                self.chunks.remember(s.now_s, s.frame, s.state)

    def check_safety(self) -> bool:
        """The supervisor's verdict on this cycle; on one the robot is stopped in this same cycle. A camera
        silent past its timeout is a fault; without robot state there is nothing to watch the limits on, so a
        missing state is a fault at once."""
        s = self.s
        verdict = None
        if s.tick > 0:
            verdict = self.supervisor.device_check(
                s.now_s, s.last_frame_s, s.last_state_s if s.state is not None else None
            )
        if verdict is None:
            verdict = self.check_processes()
        if verdict is None and s.state is not None:
            force = float(np.linalg.norm(s.state.tool_force_n))
            s.peak_force_n = max(s.peak_force_n, force)
            if s.phase == "motion":
                s.force_motion_n.append(force)
            verdict = self.supervisor.check(
                SafetySample(
                    t_s=s.now_s,
                    joint_momentum_kgms=s.state.joint_momentum_kgms,
                    tool_force_n=force,
                    tcp_position_m=s.state.T_base_tcp[:3, 3],
                    protective_stop=s.state.is_stopped,
                    stop_message=s.state.safety_message,
                )
            )
        if verdict is None:
            return False
        self.b.stop_robot()  # in this same cycle, before anything else
        s.reason = verdict.kind
        self.rec.flush()  # the telemetry window around the event is on disk before anything else happens
        # the one copy of the verdict's fields: the recording's event, the live stop and the store's row
        record = SafetyRecord.of(verdict)
        self.rec.event("safety", record.t_s, **record.event_data())
        self.safety_records.append(record)
        self.on_event(SafetyStop.of(self.trial_id, record))
        return True

    def check_processes(self) -> SafetyVerdict | None:
        """A process the trial depends on is gone (the policy's or the adaptation's child: killed, out of
        memory), checked every cycle: a device fault naming it, the robot stopped in this cycle. Where the
        protocol lets a trial go on without the adaptation, its loss switches TA off instead (recorded)."""
        s = self.s
        problem = self.chunks.fault()
        if problem is None and s.adaptation_lost is None:
            problem = _fault_of(self.controller.adapter)
            if problem is not None and self.on_adaptation_fault == "continue":
                # The dead adapter stays in place: it holds its last correction to the current chunk's end and
                # gives none to the next (a chunk's own observation needs none), so the target never jumps.
                s.adaptation_lost, problem = problem, None
                self.rec.event("adaptation_lost", s.now_s, message=s.adaptation_lost, trial_goes_on=True)
        if problem is None:
            return None
        return SafetyVerdict(kind="device_fault", value=None, limit=None, t_s=s.now_s, message=problem)

    def check_operator_stop(self) -> bool:
        if not self.stop.is_set():
            return False
        self.b.stop_robot()
        s, requested = self.s, getattr(self.stop, "requested_ns", None)
        s.reason = self.stop.reason
        if requested is not None:
            s.stop_latency_ms = _ms(time.perf_counter_ns() - requested)
            # tick starts since the request: 0 (seen in the tick it arrived in) or 1 (the next one)
            s.stop_ticks = sum(1 for t0 in reversed(self.timer.tick_start_ns[-4:]) if t0 >= requested)
        self.rec.event(
            "operator_stop", s.now_s, latency_ms=s.stop_latency_ms, ticks_after_request=s.stop_ticks
        )
        return True

    def request_chunk(self) -> None:
        s, c = self.s, self.controller
        if s.camera_silent:  # never a chunk from an observation the camera no longer delivers
            return
        if self.chunks.busy or s.frame is None or s.state is None or not c.wants_chunk(s.now_s):
            return
        c.mark_requested(s.now_s)
        if s.sampled is None:
            s.sampled = self.cloud_of(s.frame.points_base)
        if self.async_ta:  # the adaptation process estimates the reference while the network samples
            c.adapter.observe(s.sampled, frame=s.frame.points_base, t_s=s.frame.t_s)
        done = self.chunks.request(s.now_s, s.frame, s.state, s.sampled)
        if done is not None:  # lockstep: the world waited for it
            self._accept(s.now_s, done[0], s.sampled, s.frame.t_s, done[1])

    def command(self) -> None:
        """The controller's target for now (the chunk's action, corrected by the adaptation), sent."""
        s = self.s
        if s.camera_silent:
            self.hold()
            return
        t_ta = time.perf_counter_ns()
        frame = s.frame
        cloud = frame.points_base if self.async_ta and frame is not None else s.sampled
        cmd = self.controller.command(s.now_s, cloud, None if frame is None else frame.t_s)
        s.correction = self._correction_state(cmd, t_ta)
        s.last_command = cmd
        self._sent = self.b.send_target(cmd.T_base_target) if cmd.T_base_target is not None else None

    def hold(self) -> None:
        """The stale-observation rule: while the camera delivers no current frame nothing is commanded (no
        chunk's action, no correction of one), and the robot is stopped where it is, once; the device check
        ends the trial when the silence outlasts its timeout, and a frame that comes back first resumes it."""
        s, c = self.s, self.controller
        if not s.holding:
            self.b.stop_robot()
            s.holding = True
            self.rec.event("observation_stale", s.now_s, last_frame_s=s.last_frame_s)
        c.stats["commands"] += 1
        c.stats["stale_commands"] += 1
        s.last_command = Command(None, None, -1.0, np.eye(4), {"stale": True})
        s.correction = "stale" if self.use_adaptation else "off"
        self._sent = None

    def _correction_state(self, cmd: Command, t_ta_ns: int) -> CorrectionState:
        if not self.use_adaptation or self.s.adaptation_lost is not None:
            return "off"
        if cmd.T_base_target is None:
            return "stale"
        d = cmd.diagnostics
        if d.get("async"):  # computed in the adaptation process: count each result once
            if not d.get("fresh"):
                return "repeated"
            self.timer.fresh_correction(float(d["compute_ms"]), float(d["age_ms"]))
        else:
            now = time.perf_counter_ns()
            self.timer.fresh_correction(_ms(now - t_ta_ns), _ms(now - self.s.frame_wall_ns))
        return "held" if d.get("held") else "fresh"

    def record(self) -> None:
        s, cmd = self.s, self.s.last_command
        assert cmd is not None
        if s.state is not None:
            self.rec.record(
                "telemetry",
                t_s=s.now_s,
                T_base_tcp=s.state.T_base_tcp,
                T_base_target=self._sent if self._sent is not None else np.full((4, 4), np.nan),
                correction=cmd.correction,
                tool_force_n=s.state.tool_force_n,
                joint_momentum_kgms=s.state.joint_momentum_kgms,
                stale=bool(cmd.T_base_target is None),
                phase=1 if s.phase == "motion" else 0,
                # for a replay: progress (NaN where nothing measures it, the rig), the stall timer, whether the
                # tick started late, the correction's state (an index of events.CORRECTION_CODES)
                dressing_ratio=s.gt.dressing_ratio if s.gt is not None else np.nan,
                stall_s=self.supervisor.stalled_for_s(s.now_s),
                late=self.timer.late_ticks > self._late_recorded,
                correction_state=CORRECTION_CODES.index(s.correction),
            )
            self._late_recorded = self.timer.late_ticks
        if s.correction in ("fresh", "held"):
            self.rec.record("adaptation", t_s=s.now_s, **_numeric(cmd.diagnostics))

    def apply_end_rules(self) -> None:
        """Ground truth (simulation), insertion (the motion starts), the step cap."""
        s, b = self.s, self.b
        s.gt = gt = b.ground_truth()
        if gt is not None:
            if gt.invalid_contact and not s.in_contact:  # counted and recorded at each onset
                s.invalid_contacts += 1
                self.rec.event(
                    "invalid_contact",
                    s.now_s,
                    contact=gt.invalid_contact_kind,
                    ends=self.rules.end_on_invalid_contact,
                )
            s.in_contact = gt.invalid_contact
            end = self.rules.truth(gt, s)
            if end is not None:
                s.reason = end
                if end == "simulator_fault":
                    self.rec.event("simulator_fault", s.now_s, fault=gt.fault)
                if end == "garment_dislodged":
                    self.rec.event("garment_dislodged", s.now_s, off_since_s=s.dislodged_since_s)
                if end != "dressing_complete":
                    b.stop_robot()
                return
        if s.phase == "static_insertion" and b.insertion_detected():
            s.inserted, s.phase, s.t_motion_s = True, "motion", s.now_s
            b.start_motion()
            self.rec.event("phase", s.now_s, phase="motion")
            self.on_event(PhaseChanged(trial_id=self.trial_id, t_s=s.now_s, phase="motion"))
        if self.rules.capped(s, b.simulated):
            s.reason = "step_cap"

    def post_telemetry(self) -> None:
        s = self.s
        if s.tick % self.telemetry_every or s.state is None:
            return
        tick_hz, fresh_hz, chunk_hz = self.timer.recent_rates()
        corr = s.last_command.correction if s.last_command is not None else np.eye(4)
        angle = float(np.degrees(np.arccos(np.clip((np.trace(corr[:3, :3]) - 1) / 2, -1.0, 1.0))))
        self.on_event(
            Telemetry(
                trial_id=self.trial_id,
                t_s=s.now_s,
                phase=s.phase,  # type: ignore[arg-type]
                dressing_ratio=s.gt.dressing_ratio if s.gt is not None else None,
                tool_force_n=float(np.linalg.norm(s.state.tool_force_n)),
                joint_momentum_kgms=float(s.state.joint_momentum_kgms),
                limits=self.limits,
                stall_s=self.supervisor.stalled_for_s(s.now_s),
                correction=s.correction,
                correction_mm=float(np.linalg.norm(corr[:3, 3]) * 1000.0),
                correction_deg=angle,
                rates=LoopRates(
                    tick_hz=tick_hz,
                    fresh_correction_hz=fresh_hz if self.use_adaptation else None,
                    chunk_hz=chunk_hz,
                    late_ticks=self.timer.late_ticks,
                    stale_commands=self.controller.stats["stale_commands"],
                    ticks=s.tick + 1,
                    timing_problems=self.timing_problems(fresh_hz),
                ),
                tcp_m=tuple(float(x) for x in s.state.T_base_tcp[:3, 3]),  # type: ignore[arg-type]
            )
        )

    def timing_problems(self, fresh_hz: float | None) -> tuple[str, ...] | None:
        """The protocol's rates the loop has missed so far (None in lockstep); judged once a window of ticks
        (about a second) has been measured, not on a trial's first few ticks (the first chunk's wait)."""
        if self.timing is None:
            return None
        if not self.timer.window_full:
            return ()
        return self.timing.problems(
            ticks=self.s.tick + 1,
            late_ticks=self.timer.late_ticks,
            stale_commands=self.controller.stats["stale_commands"],
            fresh_correction_hz=fresh_hz,
        )

    def advance(self) -> None:
        """The simulator's physics between ticks (a no-op on the rig, where time just passes)."""
        t = time.perf_counter_ns()
        self.b.advance(self.period_s)
        self.timer.advanced(_ms(time.perf_counter_ns() - t))

    # -- the figures ---------------------------------------------------------------------------------------------
    def figures(self) -> dict[str, Any]:
        """Wall-clock figures, the simulated-time ones beside them, and where the adaptation's clouds went."""
        s, c = self.s, self.controller
        out = self.timer.figures(period_s=self.period_s, fresh_counted=self.use_adaptation)
        out["stale_commands"] = c.stats["stale_commands"]
        out["stale_fraction"] = c.stats["stale_commands"] / max(c.stats["commands"], 1)
        sim_s = s.duration_s
        gaps = np.diff(s.chunk_sim_s)
        out["sim"] = {  # by the backend's clock: in simulation, what the schedule did, whatever the machine
            "duration_s": sim_s,
            "control_rate_hz": s.tick / sim_s if sim_s > 0 else None,
            "chunk_rate_hz": len(gaps) / float(gaps.sum()) if gaps.size and gaps.sum() > 0 else None,
            "adaptation_rate_hz": len(self.timer.fresh_ns) / sim_s
            if sim_s > 0 and self.use_adaptation
            else None,
        }
        if s.adaptation_lost is not None:
            out["adaptation_lost"] = s.adaptation_lost
        counts = getattr(c.adapter, "counts", None) if self.async_ta else None
        if (
            counts is not None
        ):  # where the clouds went (ProcessAdapter): what a fresh-correction rate is made of
            out["adaptation_counts"] = dict(counts)
        return out


def _numeric(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if isinstance(v, bool | int | float | np.ndarray | np.generic)}
