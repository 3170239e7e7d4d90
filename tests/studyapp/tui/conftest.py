"""The TUI on real studies in temporary folders, its trials run by the real TrialRunner on the runner tests'
kinematic fake backend (a real-time trial of a few seconds), so the pilot tests walk the flow in seconds."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from studyapp.study.folders import create_study
from studyapp.study.handle import StudyHandle
from studyapp.study.participants import enrol

_spec = importlib.util.spec_from_file_location(
    "runner_fakes", Path(__file__).parents[1] / "runner" / "conftest.py"
)
fakes = importlib.util.module_from_spec(_spec)
sys.modules["runner_fakes"] = fakes  # dataclasses look their module up
_spec.loader.exec_module(fakes)  # type: ignore[union-attr]


class FakeSession:
    """TrialSession's interface over a TrialRunner on the fake world (a rig-like, not simulated, backend)."""

    def __init__(self, study: StudyHandle, *, operator: str, on_event, speed_mps: float = 0.3,
                 simulated: bool = False) -> None:  # fmt: skip
        from studyapp.runner.executor import LoopSettings
        from studyapp.runner.trial import TrialRunner

        self.world = fakes.FakeWorld(speed_mps=speed_mps, simulated=simulated, name="fake")
        self.runner = TrialRunner(study, self.world, fakes.loader_for(fakes.TowardShoulder()),
                                  lambda scenario, backend, **kw: fakes.MeanShiftAdapter(**kw),
                                  settings=LoopSettings(pacing="realtime"), on_event=on_event,
                                  operator=operator)  # fmt: skip
        self.closed = False

    def preflight(self, trial_id: int) -> Any:
        return self.runner.preflight(trial_id)[1]

    def warm_up(self, trial_id: int, loaded: Any) -> Any:
        # the real warm-up of the fake policy; the real adaptation's timing is this machine's, not the test's
        # (tests of the machine check give it a slow policy instead)
        from studyapp.runner.warmup import warm_up

        return warm_up(self.runner.study.protocol.spec, loaded.policy, use_adaptation=False)

    def run_trial(self, trial_id: int, stop: Any = None) -> Any:
        return self.runner.run_trial(trial_id, stop)

    def close(self) -> None:
        self.closed = True


def fake_factory(**kw):
    def make(study, *, operator, on_event):
        return FakeSession(study, operator=operator, on_event=on_event, **kw)

    return make


@pytest.fixture
def study_dir(tmp_path: Path) -> Path:
    return tmp_path / "study"


@pytest.fixture
def study(study_dir: Path) -> Iterator[StudyHandle]:
    s = create_study(study_dir, "canonical_motion", seed=7, actor="tester")
    yield s
    s.close()


@pytest.fixture
def enrolled(study: StudyHandle) -> StudyHandle:
    enrol(study, sex="f", height_cm=165, arm_length_cm=70, handedness="right", actor="tester")
    return study


class ScriptedSession:
    """Plays a fixed run of typed runner events, then holds the trial until it is stopped: a live view that is
    the same on every run (for snapshots). The attempt is opened and closed in the store as the runner does."""

    def __init__(self, study: StudyHandle, *, operator: str, on_event, samples: int = 40) -> None:
        self.study, self.operator, self.on_event, self.samples = study, operator, on_event, samples
        self.played = __import__("threading").Event()

    def preflight(self, trial_id: int) -> Any:
        return None

    def warm_up(self, trial_id: int, loaded: Any) -> Any:
        from studyapp.runner.warmup import WarmUp

        return WarmUp(inference_ms_p95=30.0, inference_budget_ms=267.0, ta_ms_p95=None, ta_budget_ms=None)

    def run_trial(self, trial_id: int, stop) -> Any:
        import math

        from studyapp.runner import events as ev
        from studyapp.runner.trial import AttemptResult
        from studyapp.study.attempts import finish_attempt, start_attempt
        from studyapp.study.schedule import schedule_rows

        code = next(r.method_code for r in schedule_rows(self.study) if r.trial_id == trial_id)
        attempt = start_attempt(self.study, trial_id, backend="fake", actor=self.operator)
        limits = ev.Limits(max_tool_force_n=120.0, max_joint_momentum_kgms=20.0, stall_timeout_s=5.0)
        self.on_event(ev.TrialStarted(trial_id=trial_id, attempt_id=attempt, method_code=code, pacing="realtime",
                                      control_rate_hz=60.0, limits=limits))  # fmt: skip
        rates = ev.LoopRates(tick_hz=60.0, fresh_correction_hz=52.5, chunk_hz=3.8, late_ticks=0, stale_commands=0,
                             ticks=600)  # fmt: skip
        for i in range(self.samples):
            t = 0.1 * i
            phase = "motion" if t >= 1.0 else "static_insertion"
            if i == 10:
                self.on_event(ev.PhaseChanged(trial_id=trial_id, t_s=t, phase="motion"))
            self.on_event(ev.Telemetry(trial_id=trial_id, t_s=t, phase=phase, dressing_ratio=min(0.9, 0.02 * i),
                                       tool_force_n=10 + 8 * math.sin(i / 3), joint_momentum_kgms=2 + math.cos(i / 4),
                                       limits=limits, stall_s=0.0, correction="fresh", correction_mm=3.2,
                                       correction_deg=0.4, rates=rates, tcp_m=(0.4, 0.0, 1.0)))  # fmt: skip
        self.played.set()
        while not stop.is_set():
            __import__("time").sleep(0.01)
        self.on_event(ev.TrialFinished(trial_id=trial_id, attempt_id=attempt, t_s=4.0, reason="operator_stop",
                                       inserted=True, dressing_ratio=None))  # fmt: skip
        finish_attempt(self.study, attempt, termination_reason="operator_stop", actor=self.operator)
        return AttemptResult(trial_id=trial_id, attempt_id=attempt, termination_reason="operator_stop", awaiting="decision",
                             dressing_ratio=None, insertion_success=None, committed=False, loop={})  # fmt: skip

    def close(self) -> None:
        pass


def scripted_factory(**kw):
    def make(study, *, operator, on_event):
        return ScriptedSession(study, operator=operator, on_event=on_event, **kw)

    return make


async def wait_for(pilot, condition, timeout_s: float = 20.0, what: str = "condition") -> None:
    """Let the app run until `condition()` holds (the worker threads need real time, not only pauses)."""
    import time

    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await pilot.pause(0.05)


async def open_session(app, pilot, pseudonym: str = "P01"):
    """Open ``pseudonym``'s session screen and return it once its preflight checklist exists."""
    from studyapp.tui.screens.session import SessionScreen

    app.action_session(pseudonym)
    await wait_for(
        pilot,
        lambda: isinstance(app.screen, SessionScreen) and app.screen.checklist is not None,
        what=f"{pseudonym}'s session screen",
    )
    return app.screen


def visible_text(app) -> str:
    """Everything the terminal shows now, as text (the screenshot's characters)."""
    import html
    import re

    svg = app.export_screenshot()
    body = re.sub(r"<style.*?</style>", " ", svg, flags=re.S)
    return html.unescape(re.sub(r"<[^>]+>", "", body)).replace("\xa0", " ")
