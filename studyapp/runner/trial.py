"""Trials of one study run in this process: the plan read from the store, preflight (nothing written when it
fails), the attempt opened with its lock, the executor's run (studyapp/runner/executor.py) and the end committed
by the study layer. The store side of an attempt; the executor beside it touches no store.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select

from studyapp.runner.backend import Scenario, TrialBackend
from studyapp.runner.events import PreflightFailed, RunnerEvent
from studyapp.runner.executor import (
    AdapterFactory,
    Execution,
    LoadedMethod,
    LoopSettings,
    MethodLoader,
    PreflightError,
    StopRequest,
    TrialExecutor,
    TrialPlan,
)
from studyapp.store.models import Condition, MethodCode, Trial
from studyapp.study.attempts import conclude_attempt, open_attempt
from studyapp.study.handle import StudyHandle


@dataclass(frozen=True, kw_only=True)
class AttemptResult:
    trial_id: int
    attempt_id: int
    termination_reason: str
    dressing_ratio: float | None
    insertion_success: bool | None
    committed: bool  # the outcome committed (simulation) with it
    # what the attempt waits for now: "decision" (an operator stop: why, and counts or runs again), "outcome"
    # (the experimenter's measurement), None (nothing: committed, or sent back to run again)
    awaiting: str | None = None
    loop: dict[str, Any]  # achieved rates, latencies, deadline misses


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
                motion_delay_s=spec.phases.motion_delay_s,
                motion_ramp_s=spec.phases.motion_ramp_s,
                shoulder_line_m=spec.outcomes.shoulder_line_cm / 100.0,
            ),
            t.method,
        )


class TrialRunner:
    """Runs trials of one study in this process: the plan read from the store, preflight (nothing written on a
    failure), the attempt opened and its lock held, the executor's run, and the end committed by the study
    layer (``conclude_attempt``: one transaction)."""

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
        self.operator = operator
        self.executor = TrialExecutor(
            study.protocol, backend, load_method, adapter_factory, settings=settings, on_event=on_event
        )

    @property
    def backend(self) -> TrialBackend:
        return self.executor.backend

    @property
    def load_method(self) -> MethodLoader:
        return self.executor.load_method

    @property
    def settings(self) -> LoopSettings:
        return self.executor.settings

    def warm_up(self, trial_id: int, loaded: LoadedMethod):  # -> studyapp.runner.warmup.WarmUp
        """Time the trial's method on this machine now (nothing moves); see studyapp/runner/warmup.py."""
        from studyapp.runner.warmup import warm_up

        return warm_up(
            self.study.protocol.spec,
            loaded.policy,
            use_adaptation=loaded.use_adaptation,
            prediction_horizon=loaded.prediction_horizon,
        )

    def preflight(self, trial_id: int) -> tuple[TrialPlan, LoadedMethod]:
        """The trial's plan, its method loaded and the backend connected; PreflightError (with the reason, also
        as an event) when it cannot start. Writes nothing."""
        try:
            plan = plan_trial(self.study, trial_id)
            return plan, self.executor.preflight(plan)
        except PreflightError as exc:
            self.executor.on_event(PreflightFailed(trial_id=trial_id, reason=str(exc)))
            raise

    def run_trial(
        self, trial_id: int, stop: StopRequest | None = None, *, rerun: bool = False
    ) -> AttemptResult:
        """Run one attempt of a pending trial to its end. Preflight failures raise PreflightError, writing nothing."""
        stop = stop or StopRequest()
        ex = self.executor
        plan, loaded = self.preflight(trial_id)
        controller = ex.prepare(plan, loaded)
        if stop.is_set():  # stopped while the trial was being prepared: it never started, nothing is written
            raise PreflightError(f"{stop.reason} before the trial started")
        # the attempt's lock is taken before it commits as running: no recovery ever sees it without one
        attempt_id, lock = open_attempt(
            self.study,
            trial_id,
            backend=ex.backend.name,
            tier=ex.backend.tier,
            simulated=ex.backend.simulated,
            rerun=rerun,
            actor=self.operator,
        )
        try:
            done = ex.execute(plan, loaded, controller, attempt_id, self.study.path, stop)
            return commit_execution(self.study, trial_id, attempt_id, done, actor=self.operator)
        finally:
            lock.close()


def plan_trial(study: StudyHandle, trial_id: int) -> TrialPlan:
    scenario, method = scenario_for_trial(study, trial_id)
    with study.read() as s:
        code = s.scalar(select(MethodCode.code).where(MethodCode.method == method))
    # the blinded code is what a face shows while participants can see it
    return TrialPlan(trial_id=trial_id, method=method, method_code=code, scenario=scenario)


def commit_execution(
    study: StudyHandle, trial_id: int, attempt_id: int, done: Execution, *, actor: str | None
) -> AttemptResult:
    """Hand an executed attempt's end to the study layer; in simulation the measured outcome commits with it."""
    concluded = conclude_attempt(study, attempt_id, done.end, actor=actor)
    awaiting = {"stopped": "decision", "awaiting_outcome": "outcome"}.get(concluded.status)
    return AttemptResult(
        trial_id=trial_id,
        attempt_id=attempt_id,
        termination_reason=done.end.termination_reason,
        dressing_ratio=concluded.dressing_ratio,
        insertion_success=done.inserted if done.simulated else None,
        committed=concluded.status == "completed",
        awaiting=awaiting,
        loop=done.loop,
    )


def recording_dir(study: StudyHandle, attempt_id: int) -> Path:
    return study.path / f"recordings/a{attempt_id:06d}"
