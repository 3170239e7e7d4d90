"""A participant's safety in the app: the stop works under whatever is open (help, the palette, a dialog with its
text field focused, the enrolment form, the reports) and reaches the runner within one control cycle; space does
the same where no text field has focus; quitting waits for the stop; a starved machine is said on screen, flagged
on the attempt, and a real participant's trial is refused at preflight with the figures."""

from __future__ import annotations

import asyncio
import json
import time

import pytest
from sqlalchemy import select

from studyapp.recording import read_recording
from studyapp.store.models import Attempt
from studyapp.study.participants import enrol
from studyapp.tui.app import StudyApp
from studyapp.tui.screens.enrol import EnrolScreen
from studyapp.tui.screens.help import HelpScreen
from studyapp.tui.screens.live import LiveTrialScreen
from studyapp.tui.screens.outcome import CorrectionScreen
from studyapp.tui.screens.reports import ReportsScreen
from studyapp.tui.screens.stop import StopDialog

from .conftest import FakeSession, fakes, open_session, wait_for


@pytest.fixture
def virtual(study):
    enrol(study, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="tester")
    return study


def sim_app(study, factory=None) -> StudyApp:
    def make(study, *, operator, on_event):
        return FakeSession(study, operator=operator, on_event=on_event, speed_mps=0.02, simulated=True)

    return StudyApp(study, operator="JS", session_factory=factory or make, simulated_backend=True)


async def start_trial(app, pilot) -> LiveTrialScreen:
    await pilot.pause()
    session = await open_session(app, pilot)
    await wait_for(pilot, lambda: session.checklist.ready, what="preflight")
    await pilot.press("s")

    def live_screen() -> LiveTrialScreen | None:
        # on a loaded machine a short trial can already have ended, and its stop dialog be on top
        return next((sc for sc in app.screen_stack if isinstance(sc, LiveTrialScreen)), None)

    await wait_for(pilot, lambda: live_screen() is not None, what="the live view")
    live = live_screen()
    await wait_for(pilot, lambda: live.state.telemetry_samples >= 2, what="telemetry")
    return live


def stop_event(study, attempt_id: int) -> dict:
    with study.read() as s:
        path = study.path / s.get(Attempt, attempt_id).recording_path
    return next(e for e in read_recording(path)["events"] if e["kind"] == "operator_stop")


async def open_the_correction_dialog(app, pilot) -> None:
    from studyapp.overview import AttemptView

    a = AttemptView(attempt_id=0, trial_id=0, number=1, status="completed", accepted=True, simulated=True,
                    operator="JS", started_at=None, termination_reason="stall", covered_arm_length_cm=30.0,
                    dressing_ratio=0.4, insertion_success=True, ratings={"comfort": 1, "freedom_of_movement": 2})  # fmt: skip
    person = app.screen.person
    app.push_screen(CorrectionScreen(a, person))
    await pilot.pause()
    app.screen.query_one("#reason").focus()  # a text field has the keys: space types, F2 still stops


OPENERS = {
    "help": lambda app, pilot: pilot.press("f1"),
    "palette": lambda app, pilot: pilot.press("ctrl+p"),
    "correction dialog": open_the_correction_dialog,
    "enrol form": lambda app, pilot: app.action_enrol() or pilot.pause(),
    "reports": lambda app, pilot: pilot.press("r"),
}
SHOWN = {
    "help": HelpScreen,
    "palette": None,  # Textual's CommandPalette
    "correction dialog": CorrectionScreen,
    "enrol form": EnrolScreen,
    "reports": ReportsScreen,
}


# space stops wherever no text field has focus; the palette and the correction dialog have one focused (space
# types into it there: test_space_types_into_a_focused_text_field_and_f2_still_stops)
CASES = [(opened, "f2") for opened in OPENERS] + [
    (opened, "space") for opened in OPENERS if opened not in ("palette", "correction dialog")
]


@pytest.mark.parametrize(("opened", "key"), CASES)
def test_the_stop_works_under_whatever_is_open(virtual, opened, key) -> None:
    async def go() -> None:
        app = sim_app(virtual)
        async with app.run_test(size=(80, 24)) as pilot:
            live = await start_trial(app, pilot)
            await OPENERS[opened](app, pilot)
            await pilot.pause()
            if SHOWN[opened] is not None:
                assert isinstance(app.screen, SHOWN[opened]), app.screen
            assert app.screen is not live and app.trial_running
            # the stop state is shown there too (the palette is Textual's: the screen under it shows it)
            shows = app.screen if SHOWN[opened] is not None else app.screen_stack[-2]
            assert "F2" in str(shows.query_one("StopBar").render())
            await pilot.press(key)
            await wait_for(pilot, lambda: live.done, what="the trial's end")
            assert live.result.termination_reason == "operator_stop"
            assert stop_event(virtual, live.result.attempt_id)["ticks_after_request"] in (0, 1)

    asyncio.run(go())


def test_space_types_into_a_focused_text_field_and_f2_still_stops(virtual) -> None:
    async def go() -> None:
        app = sim_app(virtual)
        async with app.run_test(size=(80, 24)) as pilot:
            live = await start_trial(app, pilot)
            await open_the_correction_dialog(app, pilot)
            await pilot.press("a", "space", "b")
            assert app.screen.query_one("#reason").value == "a b" and not live.stop.is_set()
            await pilot.press("f2")
            await wait_for(pilot, lambda: live.done, what="the trial's end")
            assert live.result.termination_reason == "operator_stop"

    asyncio.run(go())


def test_a_stop_an_instant_before_a_scripted_contact_wins_the_end_reason(virtual) -> None:
    class ContactAt(fakes.FakeWorld):
        """The contact comes at 1.0 s; the operator's stop arrives in the tick the loop would see it."""

        app: StudyApp | None = None

        def send_target(self, T):
            if self.t >= 1.0 and self.app is not None and self.app.active_stop is not None:
                self.app.active_stop.request()  # what F2 does, at this instant of the loop
            return super().send_target(T)

    world = ContactAt(speed_mps=0.02, simulated=True, name="fake")
    world.faults.invalid_contact_at_s = 1.0

    def make(study, *, operator, on_event):
        session = FakeSession(study, operator=operator, on_event=on_event, simulated=True)
        session.world = world
        session.runner.executor.backend = world
        return session

    async def go() -> None:
        app = sim_app(virtual, factory=make)
        world.app = app
        async with app.run_test(size=(80, 24)) as pilot:
            live = await start_trial(app, pilot)
            await wait_for(pilot, lambda: live.done, what="the trial's end")
            assert live.result.termination_reason == "operator_stop"

    asyncio.run(go())


def test_quitting_during_a_trial_says_to_stop_first_and_quits_after(virtual) -> None:
    async def go() -> None:
        app = sim_app(virtual)
        async with app.run_test(size=(80, 24)) as pilot:
            live = await start_trial(app, pilot)
            await pilot.press("ctrl+q")
            await pilot.pause()
            assert app.is_running and not live.stop.is_set()
            assert any("stop it first" in n.message for n in app._notifications)
            await pilot.press("f2")
            await wait_for(pilot, lambda: isinstance(app.screen, StopDialog), what="the stop's question")
            await pilot.press("escape", "enter")  # decide later; back to the session
            await pilot.press("ctrl+q")
            await wait_for(pilot, lambda: not app.is_running, what="the app to close")

    asyncio.run(go())


def test_the_stop_with_nothing_moving_is_harmless_and_says_so(virtual) -> None:
    async def go() -> None:
        app = sim_app(virtual)
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause()
            await pilot.press("f2", "f2")
            assert sum("nothing is moving" in n.message for n in app._notifications) == 2

    asyncio.run(go())


class Starved(fakes.FakeWorld):
    """A machine too busy for the loop: each tick's sensing takes longer than a control period."""

    def robot_state(self):
        time.sleep(0.025)
        return super().robot_state()


def test_a_starved_loop_says_so_on_screen_and_the_attempt_is_flagged(virtual) -> None:
    def make(study, *, operator, on_event):
        session = FakeSession(study, operator=operator, on_event=on_event, simulated=True)
        session.runner.executor.backend = Starved(speed_mps=0.02, simulated=True, name="fake")
        return session

    async def go() -> None:
        app = sim_app(virtual, factory=make)
        async with app.run_test(size=(80, 24)) as pilot:
            live = await start_trial(app, pilot)
            await wait_for(pilot, lambda: "DEGRADED" in str(live.query_one("#figures").render()), timeout_s=30,
                           what="the live view to say the timing is degraded")  # fmt: skip
            await pilot.press("f2")
            await wait_for(pilot, lambda: live.done)
        with virtual.read() as s:
            a = s.get(Attempt, live.result.attempt_id)
            assert a.timing_degraded is True and "late ticks" in json.loads(a.timing_json)["problems"][0]

    asyncio.run(go())


class SlowPolicy(fakes.TowardShoulder):
    def predict_poses(self, points_base, T_base_tcp):
        time.sleep(0.4)  # more than the bridge hand-over's 267 ms for a chunk
        return super().predict_poses(points_base, T_base_tcp)


def test_a_real_participants_trial_is_refused_at_preflight_when_the_machine_is_too_slow(enrolled) -> None:
    def make(study, *, operator, on_event):
        session = FakeSession(study, operator=operator, on_event=on_event)
        session.runner.executor.load_method = fakes.loader_for(SlowPolicy())
        return session

    async def go() -> None:
        app = StudyApp(enrolled, operator="JS", session_factory=make, simulated_backend=False)
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause()
            session = await open_session(app, pilot)
            await wait_for(pilot, lambda: session.checklist.checks["machine"].ok is not None, timeout_s=30)
            machine = session.checklist.checks["machine"]
            assert (
                machine.ok is False and "a network chunk takes" in machine.note and "267 ms" in machine.note
            )
            await pilot.press("g", "y", "s")
            assert app.screen is session  # refused, with the figures on the checklist
            assert "network chunk takes" in str(session.query_one("#checklist").render())

    asyncio.run(go())


def test_a_virtual_participants_trial_runs_on_a_slow_machine_and_says_so(virtual) -> None:
    def make(study, *, operator, on_event):
        session = FakeSession(study, operator=operator, on_event=on_event, simulated=True)
        session.runner.executor.load_method = fakes.loader_for(SlowPolicy())
        return session

    async def go() -> None:
        app = sim_app(virtual, factory=make)
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause()
            session = await open_session(app, pilot)
            await wait_for(pilot, lambda: session.checklist.ready, timeout_s=30)
            assert "too slow now" in session.checklist.checks["machine"].note

    asyncio.run(go())


def test_the_access_log_records_the_engineering_panel(virtual) -> None:
    from studyapp.store.models import AccessEntry

    async def go() -> None:
        app = sim_app(virtual)
        async with app.run_test(size=(80, 24)) as pilot:
            live = await start_trial(app, pilot)
            assert not live.query_one("#engineering-panel").display
            await pilot.press("e")  # blinded: it asks first
            await pilot.press("y")
            await wait_for(pilot, lambda: live.engineering, what="the panel")
            await wait_for(pilot, lambda: "correction" in str(live.query_one("#engineering-panel").render()))
            await pilot.press("f2")
            await wait_for(pilot, lambda: live.done)
        with virtual.read() as s:
            (e,) = s.scalars(select(AccessEntry)).all()
            assert (
                e.kind == "engineering_panel" and e.actor == "JS" and e.attempt_id == live.result.attempt_id
            )

    asyncio.run(go())
