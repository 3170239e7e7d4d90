"""The experimenter's day, driven by keys through the pilot: enrol, preflight, a real-time trial on the runner's
fake backend (telemetry arrives, the stop key ends it mid-way), outcome entry with read-back, a correction through
the audit trail, the schedule advancing, and a restarted app resuming where the study stands."""

from __future__ import annotations

import asyncio

from sqlalchemy import select

from studyapp.overview import attempt_audit, trial_attempts
from studyapp.store.models import AuditEntry, Participant
from studyapp.study.participants import list_participants
from studyapp.study.schedule import schedule_rows
from studyapp.tui.app import StudyApp
from studyapp.tui.screens.enrol import EnrolScreen
from studyapp.tui.screens.live import LiveTrialScreen
from studyapp.tui.screens.operator import OperatorScreen
from studyapp.tui.screens.outcome import CorrectionScreen, OutcomeScreen, ReadBackScreen
from studyapp.tui.screens.session import SessionScreen

from .conftest import fake_factory, wait_for


def make_app(study, **kw) -> StudyApp:
    kw.setdefault("operator", "JS")
    return StudyApp(
        study, session_factory=kw.pop("factory", fake_factory(speed_mps=0.02)), simulated_backend=False, **kw
    )


def test_the_operator_is_asked_and_becomes_the_actor_of_enrolment(study) -> None:
    asyncio.run(_operator_and_enrolment(study))


async def _operator_and_enrolment(study) -> None:
    app = make_app(study, operator=None)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        assert isinstance(app.screen, OperatorScreen)
        await pilot.press("enter")  # nothing typed: refused, still asking
        assert isinstance(app.screen, OperatorScreen)
        await pilot.press("A", "B", "enter")
        assert app.operator == "AB"
        await pilot.press("p", "a")
        form = app.screen
        assert isinstance(form, EnrolScreen)
        form.query_one("#sex").value = "f"
        form.query_one("#height").value = "300"  # out of range: refused in the form, nothing written
        form.query_one("#arm").value = "70"
        await pilot.press("ctrl+s")
        assert isinstance(app.screen, EnrolScreen)
        assert "between 50 and 250" in str(form.query_one("#error").render())
        assert list_participants(study) == []
        form.query_one("#height").value = "165"
        await pilot.press("ctrl+s")
        await pilot.pause()
        assert not isinstance(app.screen, EnrolScreen), str(form.query_one("#error").render())
    (p,) = list_participants(study)
    assert p.pseudonym == "P01" and p.height_cm == 165
    with study.read() as s:
        row = s.scalars(select(Participant)).one()
        assert row.consent_obtained_by == "AB" and row.consent_form_version == "1.0"
        actors = set(s.scalars(select(AuditEntry.actor).where(AuditEntry.table_name == "participants")).all())
    assert actors == {"AB"}


def test_a_session_runs_stops_records_corrects_and_resumes(enrolled) -> None:
    asyncio.run(_session(enrolled))


async def _session(study) -> None:
    first, second = (r.trial_id for r in schedule_rows(study, "P01")[:2])
    app = make_app(study)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        app.action_session("P01")
        await pilot.pause()
        session = app.screen
        assert isinstance(session, SessionScreen) and session.current.trial_id == first
        await wait_for(
            pilot, lambda: session.checks["backend"] and session.checks["checkpoint"], what="preflight"
        )
        assert session.check_action("start", ()) is None  # garment and participant not confirmed: greyed out
        await pilot.press("s")
        assert app.screen is session
        await pilot.press("g", "y")
        assert session.check_action("start", ()) is True
        await pilot.press("s")
        live = app.screen
        assert isinstance(live, LiveTrialScreen)
        await wait_for(pilot, lambda: live.state.telemetry_samples >= 3, what="telemetry")
        assert live.state.force_n is not None and live.state.max_force_n == 120.0
        assert (
            app.check_action("go", ("dashboard",)) is None
        )  # the live view stays in front while the robot moves
        await pilot.press("space")
        await wait_for(pilot, lambda: live.done, what="the stop")
        assert live.result.termination_reason == "operator_stop" and not live.result.committed
        await pilot.press("o")  # the live view hands over to outcome entry
        await pilot.pause()
        form = app.screen
        assert isinstance(form, OutcomeScreen)
        form.query_one("#covered").value = "35"
        await pilot.pause()
        assert "0.500" in str(form.query_one("#ratio").render())  # 35 of a 70 cm arm
        await pilot.click("#ins-yes")
        await pilot.press("ctrl+s")
        assert "choose a level" in str(form.query_one("#error").render())
        form.query_one("#freedom_of_movement").query("RadioButton")[1].value = True
        form.query_one("#comfort").query("RadioButton")[2].value = True
        form.query_one("#notes").value = "sleeve caught at the elbow"
        await pilot.press("ctrl+s")
        assert isinstance(app.screen, ReadBackScreen)
        assert "2 = Slightly comfortable" in str(app.screen.query_one("#readback").render())
        await pilot.press("ctrl+s")
        await pilot.pause()
        assert app.screen is session
        assert session.current.trial_id == second  # the schedule advanced
        (a,) = trial_attempts(study, first)
        assert (
            a.status == "completed"
            and a.dressing_ratio == 0.5
            and a.ratings == {"comfort": 2, "freedom_of_movement": 1}
        )
        assert not a.simulated and a.operator == "JS"

        # A correction later, through the audit trail, with a reason.
        session.query_one("#schedule").move_cursor(row=0)
        await pilot.pause()
        await pilot.press("e")
        fix = app.screen
        assert isinstance(fix, CorrectionScreen)
        fix.query_one("#field").value = "covered_arm_length_cm"
        fix.query_one("#value").value = "42"
        fix.query_one("#reason").value = ""
        fix.action_save()
        assert "reason" in str(fix.query_one("#error").render())
        fix.query_one("#reason").value = "re-measured with the tape"
        fix.action_save()
        await pilot.pause()
        assert fix.query_one("#audit").row_count >= 1
        await pilot.press("escape")
    (a,) = trial_attempts(study, first)
    assert a.covered_arm_length_cm == 42 and a.dressing_ratio == 0.6
    audit = [e for e in attempt_audit(study, a.attempt_id) if e.field == "covered_arm_length_cm"]
    assert (
        audit[-1].actor == "JS"
        and audit[-1].old_value == "35.0"
        and audit[-1].reason == "re-measured with the tape"
    )

    # Restart: the app opens where the study stands.
    again = make_app(study, operator="KL")
    async with again.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        assert "trial" in str(again.screen.query_one("#next").render())
        assert f"trial {second}" in str(again.screen.query_one("#next").render())
        again.action_session("P01")
        await pilot.pause()
        assert again.screen.current.trial_id == second
        assert "1/28 done" in str(again.screen.query_one("#who").render())


def test_a_real_participant_is_refused_on_the_simulated_backend(enrolled) -> None:
    asyncio.run(_refused(enrolled))


async def _refused(study) -> None:
    app = StudyApp(study, operator="JS", session_factory=fake_factory(), simulated_backend=True)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        app.action_session("P01")
        await pilot.pause()
        session = app.screen
        await wait_for(pilot, lambda: session.checks["participant"] is False, what="the refusal")
        assert "real participant" in session.check_notes["participant"]
        await pilot.press("y")  # ticking it by hand does not undo the refusal
        assert session.checks["participant"] is False and session.check_action("start", ()) is None


def test_on_the_rig_the_operator_confirms_insertion_and_dressing_from_the_live_view(enrolled) -> None:
    asyncio.run(_rig_confirmations(enrolled))


async def _rig_confirmations(study) -> None:
    from .conftest import FakeSession

    class Confirmations:  # the rig backend's operator hooks (studyapp.rig.backend.RigBackend)
        def __init__(self) -> None:
            self.calls: list[str] = []

        def confirm_insertion(self) -> None:
            self.calls.append("insertion")

        def confirm_dressed(self) -> None:
            self.calls.append("dressed")

    rig = Confirmations()

    def factory(study, *, operator, on_event):
        session = FakeSession(study, operator=operator, on_event=on_event, speed_mps=0.02)
        session.backend = rig
        return session

    app = make_app(study, factory=factory)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        app.action_session("P01")
        await pilot.pause()
        session = app.screen
        await wait_for(
            pilot, lambda: session.checks["backend"] and session.checks["checkpoint"], what="preflight"
        )
        await pilot.press("g", "y", "s")
        live = app.screen
        assert isinstance(live, LiveTrialScreen)
        await wait_for(pilot, lambda: live.state.telemetry_samples >= 2, what="telemetry")
        assert live.check_action("confirm", ("insertion",)) is True
        await pilot.press("i", "k")
        assert rig.calls == ["insertion", "dressed"]
        await pilot.press("space")
        await wait_for(pilot, lambda: live.done, what="the stop")
        assert live.check_action("confirm", ("dressed",)) is None  # greyed once the trial ended


def test_in_simulation_there_is_nothing_for_the_operator_to_confirm(enrolled) -> None:
    async def go() -> None:
        app = make_app(enrolled)
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause()
            app.action_session("P01")
            await pilot.pause()
            session = app.screen
            await wait_for(pilot, lambda: session.checks["backend"], what="preflight")
            await pilot.press("g", "y", "s")
            live = app.screen
            await wait_for(pilot, lambda: live.state.telemetry_samples >= 1, what="telemetry")
            assert live.check_action("confirm", ("insertion",)) is False  # hidden: the simulator knows itself
            await pilot.press("space")
            await wait_for(pilot, lambda: live.done, what="the stop")

    asyncio.run(go())
