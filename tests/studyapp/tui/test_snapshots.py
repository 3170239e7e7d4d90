"""The main screens pinned with pytest-textual-snapshot at 80x24 and 120x40: a study made with a fixed seed, a
fixed operator, no clock on screen, a fixed "today" (the enrol form's consent date defaults to it), and the live
view fed a scripted run of runner events (the same every time).
Update after an intended change with `pytest tests/studyapp/tui/test_snapshots.py --snapshot-update`."""

from __future__ import annotations

import datetime

import pytest
from textual.widgets import Static

from studyapp.live import motion_cue
from studyapp.tui.app import StudyApp
from studyapp.tui.screens.live import LiveTrialScreen
from studyapp.tui.screens.session import SessionScreen

from .conftest import scripted_factory, wait_for

SIZES = [(80, 24), (120, 40)]


class _SnapshotDay(datetime.date):
    """The day the snapshots were drawn: the enrol form shows today's date, and a snapshot must not depend on
    the day the tests run."""

    @classmethod
    def today(cls) -> _SnapshotDay:
        return cls(2026, 12, 18)


@pytest.fixture(autouse=True)
def _fixed_today(monkeypatch: pytest.MonkeyPatch) -> None:
    from studyapp.tui.screens import enrol

    monkeypatch.setattr(enrol, "date", _SnapshotDay)


def make_app(study) -> StudyApp:
    app = StudyApp(study, operator="JS", session_factory=scripted_factory(), simulated_backend=False)
    # No toasts in a snapshot: each is posted from an event that lands when it lands and expires on its own
    # timer, so a loaded machine drew one in one run and not the next; what they say is tested in test_flow,
    # test_safety and test_refusals.
    app.notify = lambda *args, **kwargs: None
    return app


async def _session(pilot) -> None:
    pilot.app.action_session("P01")
    await wait_for(
        pilot,
        lambda: (
            isinstance(pilot.app.screen, SessionScreen)
            and pilot.app.screen.checklist is not None
            and pilot.app.screen.checklist.checks["machine"].ok is not None
        ),
    )
    await pilot.press("g", "y")


async def _live(pilot) -> None:
    await _session(pilot)
    await pilot.press("s")
    app = pilot.app
    await wait_for(
        pilot, lambda: isinstance(app.screen, LiveTrialScreen) and app.screen.state.telemetry_samples == 40
    )
    # the cue panel redraws on its own timer: wait until it shows the cue of the state the events left
    await wait_for(
        pilot, lambda: _cue_shown(app.screen) == _cue_due(app.screen), what="the cue of the last event"
    )


def _cue_due(screen: LiveTrialScreen) -> list[str]:
    s = screen.state
    delay_s = screen.app.study.protocol.spec.phases.motion_delay_s or 0.0
    cue = motion_cue(screen.row.motion, s.phase, s.t_s, s.t_motion_s, delay_s)
    return [cue.headline, cue.beat, cue.detail]


def _cue_shown(screen: LiveTrialScreen) -> list[str]:
    return [str(screen.query_one(f"#cue-{part}", Static).content) for part in ("headline", "beat", "detail")]


async def _stopped(pilot) -> None:
    from studyapp.tui.screens.stop import StopDialog

    await _live(pilot)
    await pilot.press("space")
    await wait_for(pilot, lambda: isinstance(pilot.app.screen, StopDialog))  # why, and does it count?
    await pilot.pause()


async def _outcome(pilot) -> None:
    from studyapp.tui.screens.outcome import OutcomeScreen

    await _stopped(pilot)
    pilot.app.screen.query_one("#why-participant_asked").value = True
    pilot.app.screen.query_one("#decision-counts").value = True
    await pilot.pause()
    await pilot.press("ctrl+s")
    await wait_for(pilot, lambda: isinstance(pilot.app.screen, OutcomeScreen))
    await pilot.pause()


async def _dashboard(pilot) -> None:
    """The dashboard with its overview read (in a worker: a snapshot before it lands shows an empty frame)."""
    from studyapp.tui.screens.dashboard import DashboardScreen

    app = pilot.app
    await wait_for(
        pilot, lambda: isinstance(app.screen, DashboardScreen) and app.screen.o is not None, what="overview"
    )


async def _participants(pilot) -> None:
    from studyapp.tui.screens.participants import ParticipantsScreen

    await _dashboard(pilot)
    await pilot.press("p")
    await wait_for(
        pilot,
        lambda: isinstance(pilot.app.screen, ParticipantsScreen) and pilot.app.screen.people,
        what="the participants",
    )


async def _enrol(pilot) -> None:
    await _participants(pilot)
    await pilot.press("a")


async def _enrol_error(pilot) -> None:
    await _enrol(pilot)
    form = pilot.app.screen
    form.query_one("#sex").value = "f"
    form.query_one("#height").value = "300"
    form.query_one("#arm").value = "70"
    await pilot.press("ctrl+s")
    await pilot.pause()


async def _help(pilot) -> None:
    from studyapp.tui.screens.help import HelpScreen

    await _dashboard(pilot)
    await pilot.press("f1")
    await wait_for(pilot, lambda: isinstance(pilot.app.screen, HelpScreen), what="help")


async def _live_help(pilot) -> None:
    await _live(pilot)
    await pilot.press("f1")
    await pilot.pause()


def _settled(before):
    """Run ``before``, then hold every text cursor still (a blinking one is caught on or off by chance), wait for
    the tables' columns to settle, and let the screen draw what it now shows."""

    async def run(pilot) -> None:
        from textual.widgets import DataTable, Input, TextArea

        await (before or _dashboard)(pilot)
        for screen in pilot.app.screen_stack:
            for widget in screen.query("Input, TextArea"):
                if isinstance(widget, Input | TextArea):
                    widget.cursor_blink = False
        # a table sizes its columns to new rows when the app is next idle; a busy machine drew one before that
        await wait_for(
            pilot,
            lambda: not any(t._require_update_dimensions for t in pilot.app.screen.query(DataTable)),
            what="the tables' columns sized to their rows",
        )
        await pilot.pause()
        await pilot.pause()

    return run


SCREENS = {
    "dashboard": None,
    "participants": _participants,
    "enrol": _enrol,
    "enrol-error": _enrol_error,
    "session": _session,
    "live": _live,
    "stopped": _stopped,
    "outcome": _outcome,
    "help": _help,
    "live-help": _live_help,
}


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
@pytest.mark.parametrize("screen", list(SCREENS))
def test_screen(snap_compare, enrolled, screen, size) -> None:
    assert snap_compare(make_app(enrolled), terminal_size=size, run_before=_settled(SCREENS[screen]))
