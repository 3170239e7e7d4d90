"""The app's UI thread blocked for 2 s in the middle of a real-time trial (a slow redraw, a stuck widget): the
control loop, in its worker thread, keeps its rate and keeps commanding, and the stop key still ends the trial
once the UI answers again."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from studyapp.preflight import AUTOMATIC
from studyapp.recording import read_recording
from studyapp.store.models import Attempt
from studyapp.tui.app import StudyApp
from studyapp.tui.screens.live import LiveTrialScreen

from .conftest import fake_factory, open_session, wait_for

BLOCK_S = 2.0


def test_a_blocked_ui_thread_costs_the_control_loop_nothing(enrolled) -> None:
    asyncio.run(_blocked(enrolled))


async def _blocked(study) -> None:
    app = StudyApp(
        study, operator="JS", session_factory=fake_factory(speed_mps=0.02), simulated_backend=False
    )
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        session = await open_session(app, pilot)
        await wait_for(  # what the app checks itself (the warm-up too); then the operator's two ticks
            pilot,
            lambda: all(session.checklist.checks[n].ok for n in AUTOMATIC),
            what="preflight",
            timeout_s=30,
        )
        await pilot.press("g", "y")
        await wait_for(pilot, lambda: session.checklist.ready, what="the operator's ticks")
        await pilot.press("s")
        live = app.screen
        assert isinstance(live, LiveTrialScreen)
        await wait_for(pilot, lambda: live.state.telemetry_samples >= 3, what="telemetry")
        t_block = time.perf_counter_ns()
        time.sleep(BLOCK_S)  # the UI thread (the app's event loop) does nothing at all for 2 s
        t_unblock = time.perf_counter_ns()
        await pilot.press("space")
        await wait_for(pilot, lambda: live.done, what="the stop")
        result = live.result
    assert result.termination_reason == "operator_stop"
    loop = result.loop
    # the loop ran on through the block: no tick period anywhere near the block's length, few late ticks
    # (a loaded shared machine delays many a tick a little; a loop the UI held would show one of ~2 s)
    assert loop["tick_period_ms_max"] < 0.5 * BLOCK_S * 1000, loop["tick_period_ms_max"]
    with study.read() as s:
        rel = s.get(Attempt, result.attempt_id).recording_path
    rec = read_recording(study.path / rel)
    tel = rec["streams"]["telemetry"]
    # every tick of the blocked span is there (the fake world's clock advances one period per tick), each
    # commanding a target: the arm kept being driven at the loop's rate, neither held nor frozen
    blocked_ticks = (t_unblock - t_block) / 1e9 * 60
    assert len(tel["t_s"]) >= 0.5 * blocked_ticks
    assert np.isfinite(tel["T_base_target"][:, 0, 3]).sum() >= 0.4 * blocked_ticks
    (stop,) = [e for e in rec["events"] if e["kind"] == "operator_stop"]
    assert stop["ticks_after_request"] in (0, 1)  # the stop acted in the cycle it came in, or the next
    assert tel["t_s"].max() <= stop["t_s"] + 1e-9  # nothing commanded after it
