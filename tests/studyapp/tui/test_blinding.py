"""Blinding that holds: in a study whose protocol blinds the experimenter, every screen of the app, at 80x24 and at
120x40, shows method codes only and nothing that tells methods apart; unblinding takes a typed reason and is
recorded, and so is every later view of the key."""

from __future__ import annotations

import asyncio
import re

import pytest
from sqlalchemy import select
from textual.command import CommandList, CommandPalette

from protocols.vocabulary import METHODS
from studyapp.attempt import AttemptEnd, SimulatedOutcome
from studyapp.blinding import experimenter_blinded, method_key, unblind
from studyapp.errors import FieldError, StateError
from studyapp.reporting import make_study_report
from studyapp.store.models import AccessEntry
from studyapp.study.attempts import conclude_attempt, start_attempt
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows
from studyapp.tui.app import StudyApp
from studyapp.tui.screens.dashboard import DashboardScreen
from studyapp.tui.screens.demos import DemosScreen
from studyapp.tui.screens.enrol import EnrolScreen
from studyapp.tui.screens.help import HelpScreen
from studyapp.tui.screens.live import LiveTrialScreen
from studyapp.tui.screens.outcome import CorrectionScreen
from studyapp.tui.screens.participants import ParticipantsScreen
from studyapp.tui.screens.replay import ReplayScreen
from studyapp.tui.screens.reports import ReportsScreen
from studyapp.tui.screens.session import SessionScreen
from studyapp.tui.screens.stop import StopDialog

from .conftest import FakeSession, visible_text, wait_for

# Method names (keys and labels) and the words that tell a method with trajectory adaptation from one without.
NAMES = sorted({*METHODS, *METHODS.values()}, key=len, reverse=True)
REVEALING = [r"\bTA\b", r"adaptation", r"\btrusted\b", r"\bheld\b", r"\bcorrection\b", r"\bfresh\b", r"chunk",
             r"diffusion", r"LSTM", r"\bMPC\b", r"w/o"]  # fmt: skip
FORBIDDEN = re.compile(
    "|".join([*(rf"(?<![A-Za-z0-9]){re.escape(n)}(?![A-Za-z0-9])" for n in NAMES), *REVEALING]), re.IGNORECASE
)


def leaks(app) -> list[str]:
    return sorted({m.group(0) for m in FORBIDDEN.finditer(visible_text(app))})


@pytest.fixture
def blinded_study(study):
    """A canonical study (the experimenter blinded): a virtual participant with a trial committed by the
    simulator, one stopped by the operator, and a blinded report; a real participant enrolled too."""
    enrol(study, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="t")
    rows = schedule_rows(study, "P01")
    outcome = SimulatedOutcome(covered_arm_length_cm=50.0, insertion_success=True,
                               ratings={"freedom_of_movement": 1, "comfort": 2})  # fmt: skip
    for row, reason in zip(
        rows[:4], ["dressing_complete", "invalid_contact", "step_cap", "stall"], strict=True
    ):
        a = start_attempt(study, row.trial_id, backend="sim", simulated=True, actor="t")
        conclude_attempt(study, a, AttemptEnd(termination_reason=reason, outcome=outcome), actor="t")
    stopped = start_attempt(study, rows[4].trial_id, backend="sim", simulated=True, actor="t")
    conclude_attempt(
        study, stopped, AttemptEnd(termination_reason="operator_stop", outcome=outcome), actor="t"
    )
    make_study_report(study.path, blinded=True)
    assert experimenter_blinded(study)
    return study


def sim_factory(study, *, operator, on_event):
    return FakeSession(study, operator=operator, on_event=on_event, speed_mps=0.02, simulated=True)


async def walk(app, pilot, seen: dict[str, list[str]]) -> None:
    """Visit every screen and dialog a blinded experimenter can reach; record what each showed that it must not.
    Each look waits for the screen it names (and what that screen loads): a look at the wrong or an empty screen
    would find nothing to leak and prove nothing."""

    async def look(name: str, shows: type, ready=lambda screen: True) -> None:
        await wait_for(pilot, lambda: isinstance(app.screen, shows) and ready(app.screen), what=name)
        seen[name] = leaks(app)
        await pilot.press("f1")  # and the keys of that screen
        await wait_for(pilot, lambda: isinstance(app.screen, HelpScreen), what=f"{name} + help")
        seen[f"{name} + help"] = leaks(app)
        await pilot.press("escape")
        await wait_for(pilot, lambda: isinstance(app.screen, shows), what=f"back to {name}")

    await pilot.pause()
    await look("dashboard", DashboardScreen, lambda screen: screen.o is not None)
    await pilot.press("p")
    await look("participants", ParticipantsScreen, lambda screen: screen.people)
    await pilot.press("a")
    await look("enrol form", EnrolScreen)
    await pilot.press("escape")
    app.action_session("P01")
    await look("session", SessionScreen, lambda screen: screen.data is not None)
    session = app.screen
    session.query_one("#schedule").move_cursor(row=0)  # the trial the simulator committed
    await pilot.pause()
    await pilot.press("e")  # its correction dialog
    await look("correction dialog", CorrectionScreen)
    await pilot.press("escape")
    await pilot.press("v")  # its replay: drawn, or (no recording) the reason it cannot be
    await look("replay", ReplayScreen, lambda s: s.error or (s.replays and s._shown_picture is not None))
    await pilot.press("escape")
    await pilot.press("w")  # the stopped trial's question
    await look("stop dialog", StopDialog)
    app.screen.query_one("#why-mistake").value = True
    app.screen.query_one("#decision-rerun").value = True
    await pilot.pause()
    await pilot.press("ctrl+s")
    await wait_for(pilot, lambda: session.checklist is not None and session.checklist.ready, what="preflight")
    await pilot.press("g", "y")
    await pilot.press("s")
    await wait_for(pilot, lambda: isinstance(app.screen, LiveTrialScreen))
    live = app.screen
    await look("live view", LiveTrialScreen, lambda screen: screen.state.telemetry_samples >= 3)
    assert "tool force" in visible_text(app)  # the walk sees the live view's panel itself
    await pilot.press("r")
    await look("reports during a trial", ReportsScreen, lambda screen: screen.reports)
    await pilot.press("p", "f2")
    await wait_for(pilot, lambda: live.done, what="the stop")
    await look("stop dialog after the live trial", StopDialog)
    await pilot.press("escape")
    await look("live view, ended", LiveTrialScreen)
    await pilot.press("t")
    await look("demos and training", DemosScreen)
    await pilot.press("ctrl+p")
    await wait_for(pilot, lambda: _palette_listed(app), what="the command palette's commands")
    seen["palette"] = leaks(app)
    await pilot.press("escape")


def _palette_listed(app) -> bool:
    """The command palette is open with the commands it offers listed (its providers answer asynchronously)."""
    return isinstance(app.screen, CommandPalette) and app.screen.query_one(CommandList).option_count > 0


@pytest.mark.parametrize("size", [(80, 24), (120, 40)])
def test_no_screen_of_a_blinded_study_names_a_method_or_tells_methods_apart(blinded_study, size) -> None:
    seen: dict[str, list[str]] = {}

    async def go() -> None:
        app = StudyApp(blinded_study, operator="JS", session_factory=sim_factory, simulated_backend=True)
        async with app.run_test(size=size) as pilot:
            await walk(app, pilot, seen)

    asyncio.run(go())
    assert len(seen) >= 20, sorted(seen)
    assert {k: v for k, v in seen.items() if v} == {}


def test_the_walk_would_see_a_method_name(blinded_study) -> None:
    # the check can fail: with the experimenter unblinded, the reports screen names the methods
    unblind(blinded_study, "end of the study's data collection", actor="PI")
    make_study_report(blinded_study.path)

    async def go() -> list[str]:
        app = StudyApp(blinded_study, operator="JS", session_factory=sim_factory, simulated_backend=True)
        async with app.run_test(size=(120, 40)) as pilot:
            await pilot.pause()
            await pilot.press("r")
            await wait_for(pilot, lambda: isinstance(app.screen, ReportsScreen) and app.screen.reports)
            return leaks(app)

    assert set(asyncio.run(go())) & set(NAMES)


def test_unblinding_needs_a_reason_and_every_look_at_the_key_is_recorded(blinded_study) -> None:
    with pytest.raises(StateError, match="blinded for the experimenter"):
        method_key(blinded_study, actor="JS")
    with pytest.raises(FieldError, match="say why"):
        unblind(blinded_study, "  ", actor="JS")
    assert experimenter_blinded(blinded_study)
    u = unblind(blinded_study, "interim safety review", actor="PI")
    assert (u.actor, u.reason) == ("PI", "interim safety review") and not experimenter_blinded(blinded_study)
    with pytest.raises(StateError, match="already unblinded"):
        unblind(blinded_study, "again", actor="PI")
    key = method_key(blinded_study, actor="JS", why="checking the analysis")
    assert sorted(key.values()) == sorted(blinded_study.protocol.spec.methods)
    with blinded_study.read() as s:
        log = [(e.kind, e.actor, e.reason) for e in s.scalars(select(AccessEntry).order_by(AccessEntry.id))]
    assert log == [("unblind", "PI", "interim safety review"), ("key_view", "JS", "checking the analysis")]


def test_unblinding_in_the_app_takes_a_typed_reason_and_a_confirmation(blinded_study) -> None:
    async def go() -> None:
        app = StudyApp(blinded_study, operator="JS", session_factory=sim_factory, simulated_backend=True)
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.pause()
            await pilot.press("r")
            await wait_for(pilot, lambda: isinstance(app.screen, ReportsScreen), what="the reports screen")
            await pilot.press("u")
            dialog = app.screen
            assert app.focused is dialog.query_one("#reason")
            dialog.query_one("#reason").value = "data lock"
            dialog._unblind()  # no confirmation typed: refused
            assert "type UNBLIND" in str(dialog.query_one("#error").render()) and app.blinded
            dialog.query_one("#confirm").value = "UNBLIND"
            dialog._unblind()
            await wait_for(pilot, lambda: not app.blinded, what="the study unblinded")
            assert app.screen.refusal("unblind", ()) == "the study is unblinded already"
        with blinded_study.read() as s:
            kinds = [e.kind for e in s.scalars(select(AccessEntry).order_by(AccessEntry.id))]
        assert kinds[0] == "unblind"

    asyncio.run(go())
