"""The experimenter's day, driven by keys through the pilot: enrol (a bad value shown at its field), preflight, a
real-time trial on the runner's fake backend, the stop and its explanation (counts, or runs again as a new
attempt), outcome entry with labelled levels read back before commit, a correction of a rating by its labels
through the audit trail, and a restarted app resuming where the study stands."""

from __future__ import annotations

import asyncio

from sqlalchemy import select

from studyapp.overview import attempt_audit, trial_attempts
from studyapp.store.models import AuditEntry, Note, Participant
from studyapp.study.participants import list_participants
from studyapp.study.schedule import schedule_rows
from studyapp.tui.app import StudyApp
from studyapp.tui.screens.enrol import EnrolScreen
from studyapp.tui.screens.live import LiveTrialScreen
from studyapp.tui.screens.operator import OperatorScreen
from studyapp.tui.screens.outcome import CorrectionScreen, OutcomeScreen, ReadBackScreen
from studyapp.tui.screens.session import SessionScreen
from studyapp.tui.screens.stop import StopDialog

from .conftest import fake_factory, open_session, wait_for


def make_app(study, **kw) -> StudyApp:
    kw.setdefault("operator", "JS")
    return StudyApp(
        study, session_factory=kw.pop("factory", fake_factory(speed_mps=0.02)), simulated_backend=False, **kw
    )


def text(widget) -> str:
    return str(widget.render())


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
        assert app.focused is form.query_one("#sex")  # the first field has the keys: none is lost
        form.query_one("#sex").value = "f"
        form.query_one("#height").value = "300"  # out of range: refused at its field, in the form's words
        form.query_one("#arm").value = "70"
        await pilot.press("ctrl+s")
        assert isinstance(app.screen, EnrolScreen)
        error = text(form.query_one("#height-error"))
        assert "height must be between 50 and 250 cm, got 300 cm" in error and "--" not in error
        assert app.focused is form.query_one("#height")
        assert list_participants(study) == []
        form.query_one("#height").value = "165"
        await pilot.press("ctrl+s")
        await pilot.pause()
        assert not isinstance(app.screen, EnrolScreen)
    (p,) = list_participants(study)
    assert p.pseudonym == "P01" and p.height_cm == 165 and p.kind == "real"
    with study.read() as s:
        row = s.scalars(select(Participant)).one()
        assert row.consent_obtained_by == "AB" and row.consent_form_version == "1.0"
        actors = set(s.scalars(select(AuditEntry.actor).where(AuditEntry.table_name == "participants")).all())
    assert actors == {"AB"}


async def _to_a_running_trial(app, pilot) -> LiveTrialScreen:
    await pilot.pause()
    session = await open_session(app, pilot)
    await wait_for(pilot, lambda: session.checklist.checks["machine"].ok is not None, what="preflight")
    await pilot.press("s")  # garment and participant not confirmed: refused, and it says why
    assert app.screen is session
    assert any("confirm garment on the gripper" in n.message for n in app._notifications), [
        n.message for n in app._notifications
    ]
    await pilot.press("g", "y")
    assert session.check_action("start", ()) is True
    await pilot.press("s")
    live = app.screen
    assert isinstance(live, LiveTrialScreen)
    await wait_for(pilot, lambda: live.state.telemetry_samples >= 3, what="telemetry")
    return live


def test_a_stop_that_counts_leads_to_the_outcome_a_correction_and_a_resume(enrolled) -> None:
    asyncio.run(_stop_counts(enrolled))


async def _stop_counts(study) -> None:
    first, second = (r.trial_id for r in schedule_rows(study, "P01")[:2])
    app = make_app(study)
    async with app.run_test(size=(80, 24)) as pilot:
        live = await _to_a_running_trial(app, pilot)
        assert "RUNNING" in app.stop_line and "F2" in app.stop_line
        await pilot.press("space")
        await wait_for(pilot, lambda: live.done, what="the stop")
        assert live.result.termination_reason == "operator_stop" and live.result.awaiting == "decision"
        await wait_for(pilot, lambda: isinstance(app.screen, StopDialog), what="the stop's question")
        dialog = app.screen
        assert app.focused is dialog.query_one("#why")
        await pilot.press("ctrl+s")  # nothing chosen: said at the field
        assert "choose why" in text(dialog.query_one("#why-error"))
        dialog.query_one("#why-participant_asked").value = True
        dialog.query_one("#decision-counts").value = True
        dialog.query_one("#note").value = "felt the sleeve pull"
        await pilot.press("ctrl+s")
        await wait_for(pilot, lambda: isinstance(app.screen, OutcomeScreen), what="the outcome form")
        form = app.screen
        assert app.focused is form.query_one("#covered")
        form.query_one("#covered").value = "35"
        await pilot.pause()
        assert "0.500" in text(form.query_one("#ratio"))  # 35 of a 70 cm arm, by the study layer's ratio
        await pilot.click("#ins-yes")
        await pilot.press("ctrl+s")
        assert "choose a level" in text(form.query_one("#ratings-error"))
        labels = [str(b.label) for b in form.query_one("#comfort").query("RadioButton")]
        assert labels[0] == "0 Very comfortable" and labels[5] == "5 Very uncomfortable"
        form.query_one("#freedom_of_movement").query("RadioButton")[1].value = True
        form.query_one("#comfort").query("RadioButton")[2].value = True
        form.query_one("#notes").value = "sleeve caught at the elbow"
        await pilot.press("ctrl+s")
        assert isinstance(app.screen, ReadBackScreen)
        assert "2 (Slightly comfortable)" in text(app.screen.query_one("#readback"))
        await pilot.press("ctrl+s")
        await wait_for(pilot, lambda: isinstance(app.screen, SessionScreen) and app.screen.current is not None
                       and app.screen.current.trial_id == second, what="the next trial")  # fmt: skip
        session = app.screen
        (a,) = trial_attempts(study, first)
        assert a.status == "completed" and a.dressing_ratio == 0.5
        assert a.stop_reason == "participant_asked" and a.stop_decision == "counts"
        assert (
            a.ratings == {"comfort": 2, "freedom_of_movement": 1} and not a.simulated and a.operator == "JS"
        )
        with study.read() as s:
            notes = sorted(n.text for n in s.scalars(select(Note)))
        assert notes == ["felt the sleeve pull", "sleeve caught at the elbow"]

        # A correction of a rating, by its labelled levels, its current one marked, through the audit trail.
        session.query_one("#schedule").move_cursor(row=0)
        await pilot.pause()
        await pilot.press("e")
        fix = app.screen
        assert isinstance(fix, CorrectionScreen)
        fix.query_one("#field").value = "comfort"
        await pilot.pause()
        assert "now: 2 (Slightly comfortable)" in text(fix.query_one("#current"))
        levels = fix.query_one("#level-comfort")
        assert fix.query_one("#level-comfort-box").display and levels.pressed_index == 2
        levels.query("RadioButton")[4].value = True
        await pilot.pause()
        fix.query_one("#reason").value = ""
        fix.action_save()
        assert "say why" in text(fix.query_one("#error"))
        fix.query_one("#reason").value = "participant corrected themselves"
        fix.action_save()
        await pilot.pause()
        assert fix.query_one("#audit").row_count >= 1
        await pilot.press("escape")
    (a,) = trial_attempts(study, first)
    assert a.ratings["comfort"] == 4
    (change,) = [e for e in attempt_audit(study, a.attempt_id) if e.what == "Comfort"]
    assert (change.old_value, change.new_value) == ("2 (Slightly comfortable)", "4 (Uncomfortable)")
    assert change.actor == "JS" and change.reason == "participant corrected themselves"

    # Restart: the app opens where the study stands, and names trials by their number in the schedule.
    again = make_app(study, operator="KL")
    async with again.run_test(size=(80, 24)) as pilot:
        await wait_for(pilot, lambda: "Next" in text(again.screen.query_one("#next")), what="the dashboard")
        assert "P01's trial 2 " in text(again.screen.query_one("#next"))
        await pilot.press("n")  # the key does what the text says
        await wait_for(
            pilot, lambda: isinstance(again.screen, SessionScreen) and again.screen.data is not None
        )
        assert again.screen.current.trial_id == second and again.screen.current.number == 2
        assert "1/28 done" in text(again.screen.query_one("#who"))


def test_a_stop_that_runs_again_keeps_the_stopped_attempt_and_opens_a_new_one(enrolled) -> None:
    asyncio.run(_stop_rerun(enrolled))


async def _stop_rerun(study) -> None:
    first = schedule_rows(study, "P01")[0].trial_id
    app = make_app(study)
    async with app.run_test(size=(80, 24)) as pilot:
        live = await _to_a_running_trial(app, pilot)
        await pilot.press("f2")
        await wait_for(pilot, lambda: isinstance(app.screen, StopDialog), what="the stop's question")
        app.screen.query_one("#why-technical_problem").value = True
        app.screen.query_one("#decision-rerun").value = True
        await pilot.press("ctrl+s")
        await wait_for(
            pilot, lambda: app.screen is live and live.result.awaiting is None, what="back to the view"
        )
        await pilot.press("enter")
        await wait_for(
            pilot, lambda: isinstance(app.screen, SessionScreen) and app.screen.current is not None
        )
        session = app.screen
        assert session.current.trial_id == first and session.current.status == "pending"  # runs again
        await wait_for(
            pilot,
            lambda: session.checklist is not None and session.checklist.checks["machine"].ok is not None,
        )
        await pilot.press("g", "y", "s")
        rerun = app.screen
        assert isinstance(rerun, LiveTrialScreen)
        await wait_for(pilot, lambda: rerun.state.attempt_id is not None, what="the second attempt")
        await pilot.press("f2")
        await wait_for(pilot, lambda: isinstance(app.screen, StopDialog))
        await pilot.press("escape")  # later: the stop waits, and the dashboard says so
    attempts = trial_attempts(study, first)
    assert [(a.number, a.status, a.stop_decision) for a in attempts] == [
        (1, "aborted", "rerun"),
        (2, "stopped", None),
    ]


def test_a_real_participant_is_refused_on_the_simulated_backend(enrolled) -> None:
    asyncio.run(_refused(enrolled))


async def _refused(study) -> None:
    app = StudyApp(study, operator="JS", session_factory=fake_factory(), simulated_backend=True)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        session = await open_session(app, pilot)
        await wait_for(pilot, lambda: session.checklist.checks["participant"].ok is False, what="the refusal")
        assert "real participant" in session.checklist.refusal
        await pilot.press("y")  # ticking by hand does not undo the refusal, and it says why
        assert session.check_action("start", ()) is None
        assert any("real participant" in n.message for n in app._notifications)
        assert "real participant" in text(session.query_one("#checklist"))  # wrapped, not cut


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
        live = await _to_a_running_trial(app, pilot)
        assert live.check_action("confirm", ("insertion",)) is True
        await pilot.press("i", "k")
        assert rig.calls == ["insertion", "dressed"]
        await pilot.press("f2")
        await wait_for(pilot, lambda: live.done, what="the stop")
        assert live.check_action("confirm", ("dressed",)) is None  # greyed once the trial ended


def test_in_simulation_there_is_nothing_for_the_operator_to_confirm(enrolled) -> None:
    async def go() -> None:
        app = make_app(enrolled)
        async with app.run_test(size=(80, 24)) as pilot:
            live = await _to_a_running_trial(app, pilot)
            assert live.check_action("confirm", ("insertion",)) is False  # hidden: the simulator knows itself
            await pilot.press("i")  # pressed anyway: it says why
            assert any("the simulator sees insertion" in n.message for n in app._notifications)
            await pilot.press("f2")
            await wait_for(pilot, lambda: live.done, what="the stop")

    asyncio.run(go())
