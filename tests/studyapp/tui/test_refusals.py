"""Nothing refused in silence: on every screen, each of the screen's and the app's own keys that cannot act in the
state at hand, pressed, says why (a notification), and F1 lists the app's own keys (none of Textual's) with that
reason beside the ones that cannot act."""

from __future__ import annotations

import asyncio
import time

from studyapp.study.participants import enrol
from studyapp.tui.app import StudyApp, _parse
from studyapp.tui.screens.demos import DemosScreen
from studyapp.tui.screens.help import HelpScreen, own_bindings
from studyapp.tui.screens.live import LiveTrialScreen
from studyapp.tui.screens.reports import ReportsScreen

from .conftest import fake_factory, open_session, visible_text, wait_for

NOT_PRESSED = {"escape", "ctrl+q", "ctrl+p"}  # they close, quit or open what has its own test


async def press_every_refused_key(app, pilot, where: str) -> list[str]:
    """Press each key of this screen and of the app that cannot act now; return those that said nothing."""
    screen, silent = app.screen, []
    for node in (screen, app):
        for b in own_bindings(node):
            key = b.key.split(",")[0].strip()
            if key in NOT_PRESSED or node.check_action(*_parse(b.action)) is True:
                continue
            before = {id(n) for n in app._notifications}
            await pilot.press(key)
            await _answered(pilot, screen, before)
            said = [n.message for n in app._notifications if id(n) not in before]
            if app.screen is not screen:
                silent.append(f"{where}: {key} acted although refused")
                app.pop_screen() if len(app.screen_stack) > 1 else None
            elif not said or not all(m.strip() for m in said):
                silent.append(f"{where}: {key} ({b.action}) said nothing")
    return silent


async def _answered(pilot, screen, before: set[int], timeout_s: float = 5.0) -> None:
    """Until the key said something (a new notification) or acted (another screen), or ``timeout_s`` passed: a
    refusal is said at once, so only a silent key waits the deadline out, and the test then reports it."""
    app, end = pilot.app, time.monotonic() + timeout_s
    while time.monotonic() < end:
        if app.screen is not screen or any(id(n) not in before for n in app._notifications):
            return
        await pilot.pause(0.02)


def test_every_key_that_cannot_act_says_why_on_every_screen(study) -> None:
    async def go() -> list[str]:
        silent: list[str] = []
        app = StudyApp(
            study, operator="JS", session_factory=fake_factory(speed_mps=0.02), simulated_backend=False
        )
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause()
            await wait_for(pilot, lambda: app.screen.o is not None, what="the dashboard")
            silent += await press_every_refused_key(app, pilot, "dashboard, empty study")
            await pilot.press("p")
            silent += await press_every_refused_key(app, pilot, "participants, nobody enrolled")
            await pilot.press("r")
            await wait_for(pilot, lambda: isinstance(app.screen, ReportsScreen), what="the reports screen")
            silent += await press_every_refused_key(app, pilot, "reports, none yet")
            await pilot.press("t")
            await wait_for(pilot, lambda: isinstance(app.screen, DemosScreen), what="the demos screen")
            silent += await press_every_refused_key(app, pilot, "demos, not recording")
            enrol(study, sex="f", height_cm=165, arm_length_cm=70, actor="t")
            session = await open_session(app, pilot)
            await wait_for(
                pilot, lambda: session.checklist.checks["machine"].ok is not None, what="preflight"
            )
            silent += await press_every_refused_key(app, pilot, "session, preflight not ticked")
            await pilot.press("g", "y", "s")
            live = app.screen
            assert isinstance(live, LiveTrialScreen)
            await wait_for(pilot, lambda: live.state.telemetry_samples >= 1)
            silent += await press_every_refused_key(app, pilot, "live view, running")
            await pilot.press("f2")
            await wait_for(pilot, lambda: live.done)
        return silent

    assert asyncio.run(go()) == []


def test_help_lists_the_apps_own_keys_with_the_reason_and_no_textual_internals(study) -> None:
    async def go() -> str:
        app = StudyApp(study, operator="JS", session_factory=fake_factory(), simulated_backend=False)
        async with app.run_test(size=(80, 40)) as pilot:
            await pilot.pause()
            await pilot.press("p", "f1")
            await wait_for(pilot, lambda: isinstance(app.screen, HelpScreen), what="the help screen")
            return visible_text(app)

    text = asyncio.run(go())
    for internal in ("Copy selected text", "Scroll Left", "Focus Next", "(not now)"):
        assert internal not in text
    assert (
        "Enrol" in text and "STOP the robot" in text and "hardware emergency stop" in " ".join(text.split())
    )
    # a key that cannot act carries its reason, wrapped in its column rather than cut: every word of it is there
    lines = [
        line
        for line in text.splitlines()
        if "Withdraw" in line or "nobody" in line or "participant (a)" in line
    ]
    assert any("nobody is" in line for line in lines) and any("participant (a)" in line for line in lines), (
        lines
    )
