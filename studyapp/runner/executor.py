"""One attempt's execution: preflight (the method loaded, the backend connected), the controller, the recording
and the control loop, ending in an :class:`Execution` that the study layer commits. Touches no store: the same code
runs in this process (studyapp/runner/trial.py's TrialRunner), in a local pool worker and in a Ray task
(studyapp/runner/worker.py), so a worker never loads the store or SQLAlchemy.

Headless: it drives a TrialBackend through the two-rate controller, lets the safety supervisor veto every cycle,
records everything into the attempt's recording, and reports progress only through events (``on_event``), so
the CLI and the TUI are faces that render what they are told.

Two pacings share one loop (studyapp/runner/loop.py). ``lockstep`` (simulation dry-runs): the world advances one
control period per tick and waits for inference, so results do not depend on the machine's speed; the wall time
each tick took is still measured and a tick slower than its period is counted as a deadline the real-time loop
would have missed. ``realtime`` (``run``, the rig, ``bench loop``): ticks are paced by the wall clock and
inference runs behind a worker thread (in its own process when isolated); a late tick or a chunk that is not
ready in time is a real miss.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from policies.controller import HANDOVERS, ChunkPolicy, Controller, ControllerConfig, Handover, MotionAdapter
from protocols.schema import Protocol
from studyapp.attempt import AttemptEnd, SimulatedOutcome
from studyapp.recording import Recorder
from studyapp.runner.backend import Scenario, TrialBackend
from studyapp.runner.events import Limits, RunnerEvent, TrialFinished, TrialStarted
from studyapp.runner.loop import ChunkSource, ControlLoop, EndRules, LoopState
from studyapp.runner.safety import SafetyLimits, SafetySupervisor
from studyapp.runner.timing import TimingRules
from studyapp.runner.virtual_participant import TrialMeasures, rate

# Dressing is complete when the opening reaches the protocol's shoulder line, where the simulator's ratio is 1
# (hardware.sim.ground_truth). On the rig the ratio is the experimenter's measurement and ends nothing.
COMPLETE_RATIO = 1.0


class PreflightError(RuntimeError):
    """The trial cannot start (no checkpoint, device not connected, ...); nothing was written, it stays pending."""


class CheckpointProblem(PreflightError):
    """The method cannot be loaded: no checkpoint, one that does not load, one for another method."""


class BackendProblem(PreflightError):
    """The backend (the rig's devices, the simulator) did not connect."""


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
# Called after the backend is prepared, as ``factory(scenario, backend)``; where the protocol sets the adaptation's
# bound or trust gate ([control.adaptation]) as ``factory(scenario, backend, config=AdapterConfig)``.
AdapterFactory = Callable[..., MotionAdapter]


class StopRequest:
    """Operator stop, available at every moment of a trial (set from any thread). The first request is the one
    that counts (its wall-clock time is kept, so the loop can say how soon it acted); repeating it is harmless."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = "operator_stop"
        self.requested_ns: int | None = None  # time.perf_counter_ns() of the first request

    def request(self, reason: str = "operator_stop") -> None:
        if self._event.is_set():
            return
        self.reason = reason
        self.requested_ns = time.perf_counter_ns()
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def clear(self) -> None:
        self._event.clear()
        self.requested_ns = None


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
    # Real time: how one chunk hands over to the next while the network samples (policies.controller.Handover:
    # bridge, early or hold; lockstep has no wait).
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


@dataclass(frozen=True, kw_only=True)
class TrialPlan:
    """What a trial is, read from the store before it runs: all an executor needs besides its backend."""

    trial_id: int
    method: str
    method_code: str | None
    scenario: Scenario


@dataclass(frozen=True, kw_only=True)
class Execution:
    """What running one attempt produced, before the store knows of it (a worker hands this back)."""

    end: AttemptEnd  # the recording's path is relative to the study folder
    inserted: bool
    dressing_ratio_gt: float | None
    simulated: bool
    loop: dict[str, Any]


class TrialExecutor:
    """Runs one planned attempt on a backend and writes its recording, and touches no store: the same code
    in this process (``TrialRunner``), in a local pool worker and in a Ray task (studyapp/runner/engines.py).

    The shape of an attempt: ``_controller`` -> ``_recorder`` -> ``ControlLoop.run`` (studyapp/runner/loop.py)
    -> the recording sealed -> the ``Execution`` (the attempt's end, as the study layer will commit it)."""

    def __init__(
        self,
        protocol: Protocol,
        backend: TrialBackend,
        load_method: MethodLoader,
        adapter_factory: AdapterFactory | None,
        *,
        settings: LoopSettings | None = None,
        on_event: Callable[[RunnerEvent], None] | None = None,
    ) -> None:
        self.protocol = protocol
        self.backend = backend
        self.load_method = load_method
        self.adapter_factory = adapter_factory
        self.settings = settings or LoopSettings()
        self.on_event = on_event or (lambda e: None)
        spec = protocol.spec
        # A protocol may set how long the camera or the robot may stay silent before a device fault
        # ([termination] device_timeout_s) and whether a trial goes on without the adaptation when its process
        # dies ([control] on_adaptation_fault = "end" | "continue"); left out: 0.5 s, and the trial ends.
        device_timeout_s = spec.termination.device_timeout_s
        self.limits = SafetyLimits(
            max_joint_momentum_kgms=spec.safety.max_joint_momentum_kgms,
            max_tool_force_n=spec.safety.max_tool_force_n,
            stall_timeout_s=spec.termination.stall_timeout_s,
            **({"device_timeout_s": device_timeout_s} if device_timeout_s is not None else {}),
        )
        self.on_adaptation_fault = spec.control.on_adaptation_fault
        self.control = spec.control
        self.end_on_invalid_contact = spec.termination.end_on_invalid_contact

    @property
    def realtime(self) -> bool:
        return self.settings.pacing == "realtime"

    def preflight(self, plan: TrialPlan) -> LoadedMethod:
        try:
            loaded = self.load_method(plan.method)
        except CheckpointProblem:
            raise
        except PreflightError as exc:  # the loader's refusal: the method cannot be loaded
            raise CheckpointProblem(str(exc)) from exc
        try:
            self.backend.connect()
        except Exception as exc:  # a device that does not answer: the trial stays pending
            raise BackendProblem(f"backend {self.backend.name} did not connect: {exc}") from exc
        return loaded

    def prepare(self, plan: TrialPlan, loaded: LoadedMethod) -> Controller:
        """The backend at the trial's start and the method's controller (still nothing written)."""
        reset = getattr(loaded.policy, "reset", None)
        if reset is not None:
            reset(plan.scenario.motion_seed)  # the sampler's noise is reproducible per condition
        self.backend.prepare(plan.scenario)
        return self._controller(plan, loaded)

    def execute(
        self,
        plan: TrialPlan,
        loaded: LoadedMethod,
        controller: Controller,
        attempt_id: int,
        study_dir: Path,
        stop: StopRequest,
    ) -> Execution:
        """Run the prepared attempt to its end, its recording in ``study_dir/recordings/aNNNNNN``."""
        rec_rel = f"recordings/a{attempt_id:06d}"
        recorder = self._recorder(study_dir / rec_rel, plan, attempt_id, loaded, controller)
        self.on_event(
            TrialStarted(
                trial_id=plan.trial_id,
                attempt_id=attempt_id,
                method_code=plan.method_code,
                pacing=self.settings.pacing,
                control_rate_hz=self.settings.control_rate_hz,
                limits=_limits(self.limits),
            )
        )
        loop = self._loop(plan, loaded, controller, recorder, stop)
        state = loop.run()
        summary = self._summary(state, loop.figures())
        recorder.event("trial_finished", state.duration_s, reason=state.reason)
        self.on_event(
            TrialFinished(
                trial_id=plan.trial_id,
                attempt_id=attempt_id,
                t_s=state.duration_s,
                reason=str(state.reason),
                inserted=summary["inserted"],
                dressing_ratio=summary["dressing_ratio_gt"],
                loop=summary["loop"],
            )
        )
        sha = recorder.close(summary)
        return self._execution(plan, loaded, loop, summary, rec_rel, sha)

    # -----------------------------------------------------------------------------------------------------------
    def _controller(self, plan: TrialPlan, loaded: LoadedMethod) -> Controller:
        """The two-rate controller of this method. A chunk is predicted, then its first T_a actions run (the
        paper's execution horizon) while TA registers each step's region to the region of the chunk's own
        observation (Sec. IV-C, l = 0..T_a-1); only then is the next chunk due, handed over as the settings say."""
        dt_action = 1.0 / self.control.chunk_rate_hz
        t_a = loaded.execution_horizon or self.control.execution_horizon
        cfg = ControllerConfig(
            dt_action_s=dt_action,
            chunk_period_s=t_a * dt_action,
            execution_horizon=t_a,
            prediction_horizon=loaded.prediction_horizon or self.control.prediction_horizon,
            use_adaptation=loaded.use_adaptation,
        )
        adapter = None
        if loaded.use_adaptation:
            if self.adapter_factory is None:
                raise PreflightError(
                    f"{plan.method} needs trajectory adaptation but no adapter is configured"
                )
            adapter = self._adapter(plan)
        handover = (
            Handover(self.settings.handover, control_period_s=1.0 / self.settings.control_rate_hz)
            if self.realtime
            else None
        )
        return Controller(cfg, adapter, handover=handover)

    def _adapter(self, plan: TrialPlan) -> MotionAdapter:
        """The trial's adapter, configured as the protocol says: a protocol that sets the bound or the trust gate
        gets an adapter that runs them, or the trial does not start."""
        assert self.adapter_factory is not None
        from policies.adaptation import AdapterConfig

        overrides = self.control.adaptation.overrides()
        wanted = AdapterConfig().with_overrides(overrides)  # defaults where the protocol is silent
        adapter = self.adapter_factory(plan.scenario, self.backend, config=wanted)
        runs = getattr(adapter, "config", None)
        differ = {
            k: getattr(runs, k, None) for k in overrides if getattr(runs, k, None) != getattr(wanted, k)
        }
        if differ:
            raise PreflightError(
                f"the adapter runs {differ}, the protocol's [control.adaptation] asks {overrides}"
            )
        return adapter

    def _recorder(
        self, path: Path, plan: TrialPlan, attempt_id: int, loaded: LoadedMethod, controller: Controller
    ) -> Recorder:
        handover = self.settings.handover if self.realtime else "lockstep"
        return Recorder(
            path,
            {
                "trial_id": plan.trial_id,
                "attempt_id": attempt_id,
                "method": plan.method,
                "use_adaptation": loaded.use_adaptation,
                "checkpoint_sha256": loaded.checkpoint_sha256,
                "scenario": plan.scenario.__dict__,
                "backend": self.backend.name,
                "tier": self.backend.tier,
                "pacing": self.settings.pacing,
                "control_rate_hz": self.settings.control_rate_hz,
                "controller": {
                    **controller.config.__dict__,
                    "handover": handover,
                    "request_lead": "adaptive" if handover == "early" else 0.0,
                },
                "limits": self.limits.__dict__,
                "end_on_invalid_contact": self.end_on_invalid_contact,
                # every setting of the trajectory adaptation (bound, gates, speed check), when it runs
                "adaptation": _adapter_settings(controller.adapter),
                "protocol_sha256": self.protocol.sha256,
            },
        )

    def _loop(
        self,
        plan: TrialPlan,
        loaded: LoadedMethod,
        controller: Controller,
        recorder: Recorder,
        stop: StopRequest,
    ) -> ControlLoop:
        from studyapp.runtime import single_threaded_blas

        single_threaded_blas()  # the adaptation's factorisations are several times slower multi-threaded
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(self.settings.inference_threads)
        st = self.settings
        return ControlLoop(
            trial_id=plan.trial_id,
            backend=self.backend,
            controller=controller,
            chunks=ChunkSource(
                loaded.policy,
                realtime=self.realtime,
                observation_steps=loaded.observation_steps,
                dt_action_s=controller.config.dt_action_s,
                rate_hz=st.control_rate_hz,
            ),
            supervisor=SafetySupervisor(self.limits),
            rules=EndRules(
                complete_ratio=COMPLETE_RATIO,
                end_on_invalid_contact=self.end_on_invalid_contact,
                max_duration_s=plan.scenario.max_duration_s,
            ),
            recorder=recorder,
            stop=stop,
            on_event=self.on_event,
            realtime=self.realtime,
            control_rate_hz=st.control_rate_hz,
            observation_points=st.observation_points,
            telemetry_every=st.telemetry_every,
            use_adaptation=loaded.use_adaptation,
            timing=TimingRules.of(self.protocol.spec, use_adaptation=loaded.use_adaptation),
            on_adaptation_fault=self.on_adaptation_fault,
        )

    @staticmethod
    def _summary(state: LoopState, loop: dict[str, Any]) -> dict[str, Any]:
        gt = state.gt
        return {
            "operator_stop": None
            if state.stop_latency_ms is None
            else {"latency_ms": state.stop_latency_ms, "ticks_after_request": state.stop_ticks},
            "termination_reason": state.reason,
            "duration_s": state.duration_s,
            "ticks": state.tick,
            "inserted": bool(state.inserted or (gt is not None and gt.inserted)),
            "t_insertion_s": state.t_motion_s,
            "dressing_ratio_gt": gt.dressing_ratio if gt is not None else None,
            "peak_force_n": state.peak_force_n,
            "mean_force_motion_n": float(np.mean(state.force_motion_n)) if state.force_motion_n else 0.0,
            "invalid_contacts": state.invalid_contacts,
            "loop": loop,
        }

    def _execution(
        self,
        plan: TrialPlan,
        loaded: LoadedMethod,
        loop: ControlLoop,
        summary: dict[str, Any],
        rec_rel: str,
        sha: str,
    ) -> Execution:
        """The attempt's end as the study layer commits it; in simulation with the measured outcome and the
        virtual participant's ratings."""
        reason, gt, scenario = summary["termination_reason"], loop.s.gt, plan.scenario
        simulated = self.backend.simulated and gt is not None
        outcome = None
        if simulated:
            covered = float(np.clip(gt.dressing_ratio, 0.0, 1.0)) * scenario.arm_length_cm
            levels = rate(
                TrialMeasures(
                    mean_force_motion_n=summary["mean_force_motion_n"],
                    peak_force_n=summary["peak_force_n"],
                    termination_reason=reason,
                    dressing_ratio=covered / scenario.arm_length_cm,
                    invalid_contacts=summary["invalid_contacts"],
                )
            )
            outcome = SimulatedOutcome(
                covered_arm_length_cm=covered, insertion_success=summary["inserted"], ratings=levels
            )
        checkpoint = None
        if loaded.checkpoint_sha256:
            checkpoint = (
                loaded.weights_of or plan.method,
                loaded.checkpoint_path or "",
                loaded.checkpoint_sha256,
            )
        problems, figures = self._timing(loop, loaded, summary["loop"])
        end = AttemptEnd(
            termination_reason=reason,
            recording_path=rec_rel,
            recording_sha256=sha,
            checkpoint=checkpoint,
            safety_events=tuple(loop.safety_records),
            outcome=outcome,
            timing_problems=problems,
            timing_figures=figures,
        )
        return Execution(
            end=end,
            inserted=summary["inserted"],
            dressing_ratio_gt=summary["dressing_ratio_gt"],
            simulated=simulated,
            loop=summary["loop"],
        )

    def _timing(
        self, loop: ControlLoop, loaded: LoadedMethod, figures: dict[str, Any]
    ) -> tuple[tuple[str, ...] | None, dict[str, Any] | None]:
        """Whether the whole trial held the protocol's rates (real time only), and the figures it was judged on."""
        if not self.realtime:
            return None, None
        rules = TimingRules.of(self.protocol.spec, use_adaptation=loaded.use_adaptation)
        judged = {
            "ticks": int(figures.get("ticks") or 0),
            "late_ticks": int(figures.get("late_ticks") or 0),
            "stale_commands": int(figures.get("stale_commands") or 0),
            "fresh_correction_hz": figures.get("adaptation_rate_hz"),
        }
        problems = rules.problems(**judged)
        return problems, {
            **judged,
            "control_rate_hz": figures.get("control_rate_hz"),
            "rules": rules.__dict__,
        }


def _limits(lim: SafetyLimits) -> Limits:
    return Limits(
        max_tool_force_n=lim.max_tool_force_n,
        max_joint_momentum_kgms=lim.max_joint_momentum_kgms,
        stall_timeout_s=lim.stall_timeout_s,
    )


def _adapter_settings(adapter: Any) -> dict[str, Any] | None:
    config = getattr(adapter, "config", None)
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else None
