"""The replay screen driven with Pilot in the real app: a sealed, an interrupted and a tampered recording, each with
the right timeline, the end marker at the recorded tick and the right warning; scrubbing, events, play; two
attempts on one axis; blinding behind the engineering panel."""

from __future__ import annotations

import asyncio
import time

import pytest
from textual_image.widget import HalfcellImage

from studyapp.replay.synthetic import SyntheticTrial, add_synthetic_attempt
from studyapp.replay.timeline import Timeline
from studyapp.study.folders import create_study
from studyapp.study.participants import enrol
from studyapp.study.schedule import schedule_rows
from studyapp.tui.app import StudyApp
from studyapp.tui.screens.replay import STEP_S, Readout, ReplayScreen, TimelineView

TA_WORDS = ("trusted", "held", "fresh", "adaptation", "repeated", "correction", "region")


@pytest.fixture(autouse=True)
def _halfcells(monkeypatch) -> None:
    monkeypatch.setattr(ReplayScreen, "cloud_widget", HalfcellImage)  # the terminal's own choice varies


@pytest.fixture
def study(tmp_path):
    s = create_study(tmp_path / "study", "canonical_motion", seed=7, actor="tester")
    enrol(s, sex="f", height_cm=165, arm_length_cm=70, simulated=True, actor="tester")
    yield s
    s.close()


@pytest.fixture
def trials(study) -> list[int]:
    return [r.trial_id for r in schedule_rows(study, "P01")]


def _text(widget) -> str:
    if isinstance(widget, TimelineView):  # drawn line by line
        return widget.plain()
    rendered = widget.render()
    return getattr(rendered, "plain", str(rendered))


def screen_text(screen) -> str:
    """Everything the replay screen shows in words (its timelines, readout, status, warnings, caption)."""
    parts = [_text(w) for w in screen.query("TimelineView, Readout, Static")]
    return "\n".join(parts)


def lanes(view: TimelineView) -> dict[str, str]:
    """The view's rendered lanes by label: the text after the label column."""
    out = {}
    for line in _text(view).splitlines()[1:]:
        out[line[:6].strip()] = line[7:]
    return out


async def opened(app: StudyApp, attempt_ids, **kw) -> ReplayScreen:
    screen = ReplayScreen(app.study, attempt_ids, **{"blinded": True, **kw})
    app.push_screen(screen)

    # open: refused with its error, or loaded and drawn once (the draw after the first refresh makes its picture)
    # with each timeline laid out (it draws its lanes to its width: a loaded machine read one still 0 wide)
    def drawn() -> bool:
        views = list(screen.query(TimelineView))
        return bool(views) and all(v.size.width > 0 and _text(v).splitlines()[0].strip() for v in views)

    await wait_for_pilot(
        app, lambda: screen.error or (screen.replays and screen._shown_picture is not None and drawn())
    )
    return screen


async def wait_for_pilot(app, condition, timeout_s: float = 20.0, what: str = "the replay to open") -> None:
    t0 = time.monotonic()
    while not condition():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)


def _said(app, words: str) -> bool:
    return any(words in n.message for n in app._notifications)


def run(study, body, size=(100, 32)) -> None:
    async def go() -> None:
        app = StudyApp(study, operator="JS", simulated_backend=False)
        async with app.run_test(size=size) as pilot:
            await pilot.pause()
            await body(app, pilot)

    asyncio.run(go())


# -- sealed, interrupted, tampered ---------------------------------------------------------------------------------
def test_a_sealed_recording_shows_its_timeline_and_its_end_at_the_recorded_tick(study, trials) -> None:
    a = add_synthetic_attempt(study, trials[0], SyntheticTrial(steps=120, end="safety_force"))

    async def body(app, pilot) -> None:
        screen = await opened(app, [a])
        view = screen.query_one(TimelineView)
        tl = screen.replays[0].timeline
        assert not screen.query_one("#warnings").display  # sealed and matching: nothing to warn about
        got = lanes(view)
        assert set(got) >= {"t", "phase", "ratio", "force", "moment", "stall", "corr.", "loop", "events"}
        width = len(got["events"])
        end_col = Timeline.column(tl.end.t_s, width, tl.t_end_s)
        assert got["events"][end_col] == "S" and got["events"].rstrip()[-1] == "S"  # the stop, at its instant
        last_tick_col = Timeline.column(tl.t_s[tl.end.tick], width, tl.t_end_s)
        assert got["force"][last_tick_col] == "█" and got["force"][0] == "▁"  # the force climbed to its limit
        assert "ended at 7.98 s: SAFETY STOP safety_force: tool force 123.4 N" in _text(view).splitlines()[0]
        # it opens at the end: the readout is the last recorded tick's
        readout = _text(screen.query_one(Readout))
        assert f"tick {tl.end.tick} of {tl.ticks - 1}" in readout and "SAFETY STOP" in readout
        await pilot.press("home")
        assert screen.cursor_s == 0.0 and "tick 0 of" in _text(screen.query_one(Readout))
        await pilot.press("right", "right")
        assert screen.cursor_s == pytest.approx(2 * STEP_S)
        await pilot.press("n")  # the first event: the hand in the sleeve
        assert screen.cursor_s == pytest.approx(1.5) and "motion phase begins" in _text(
            screen.query_one(Readout)
        )
        await pilot.press("end")
        assert screen.cursor_s == tl.end.t_s

    run(study, body)


def test_an_interrupted_recording_says_so_and_replays_to_its_last_whole_chunk(study, trials) -> None:
    a = add_synthetic_attempt(study, trials[0], SyntheticTrial(steps=120, chunk_rows=16), state="interrupted")

    async def body(app, pilot) -> None:
        screen = await opened(app, [a])
        warning = _text(screen.query_one("#warnings"))
        assert screen.query_one("#warnings").display
        assert "attempt 1: INTERRUPTED: not sealed; replayed up to its last whole chunk" in warning
        view = screen.query_one(TimelineView)
        tl = screen.replays[0].timeline
        assert _text(view).splitlines()[0].strip().startswith(f"no end recorded: stops at {tl.end.t_s:.2f} s")
        assert tl.ticks % 16 == 0 and tl.t_s[-1] <= 0.6 * 120 * 4 / 60
        got = lanes(view)
        assert got["events"][Timeline.column(tl.end.t_s, len(got["events"]), tl.t_end_s)] == "┆"

    run(study, body)


def test_a_tampered_recording_is_shown_with_its_warning(study, trials) -> None:
    a = add_synthetic_attempt(
        study, trials[0], SyntheticTrial(steps=90, end="invalid_contact"), state="tampered"
    )

    async def body(app, pilot) -> None:
        screen = await opened(app, [a])
        warning = _text(screen.query_one("#warnings"))
        assert "FAILS VERIFICATION: telemetry/000001.npz does not match its checksum" in warning
        got = lanes(screen.query_one(TimelineView))
        tl = screen.replays[0].timeline
        assert got["events"][Timeline.column(tl.end.t_s, len(got["events"]), tl.t_end_s)] == "C"
        assert tl.end.reason == "invalid_contact"

    run(study, body)


def test_an_attempt_that_cannot_be_replayed_says_why(study) -> None:
    async def body(app, pilot) -> None:
        screen = await opened(app, [999])
        assert "cannot replay: no attempt 999 in this study" in _text(screen.query_one("#status"))
        await pilot.press("right")  # a key that cannot act says why rather than nothing
        assert any("no attempt 999" in n.message for n in app._notifications)

    run(study, body)


# -- two attempts, play ----------------------------------------------------------------------------------------------
def test_two_attempts_of_a_trial_share_one_time_axis(study, trials) -> None:
    stopped = add_synthetic_attempt(study, trials[0], SyntheticTrial(steps=60, end="operator_stop"))
    rerun = add_synthetic_attempt(study, trials[0], SyntheticTrial(steps=150, end="dressing_complete"))

    async def body(app, pilot) -> None:
        screen = await opened(app, [stopped, rerun])
        first, second = screen.query(TimelineView)
        a, b = lanes(first), lanes(second)
        assert a["t"] == b["t"]  # one axis
        short = screen.replays[0].timeline
        col = Timeline.column(short.end.t_s, len(a["events"]), screen.t_axis_s)
        assert a["events"][col] == "O" and a["phase"][col + 2 :].strip() == ""  # the stopped one ends early
        assert b["events"].rstrip()[-1] == "■"
        assert _text(first).startswith("▶ attempt 1") and "attempt 2" in _text(second)
        assert screen.cursor_s == short.end.t_s  # opened where the first one ended
        await pilot.press("down")
        assert screen.selected == 1 and _text(second).startswith("▶ attempt 2")
        await pilot.press("end")
        assert screen.cursor_s == screen.replays[1].timeline.end.t_s
        await pilot.press("p")  # events of both attempts: the stop of the first
        assert screen.cursor_s == pytest.approx(short.end.t_s)

    run(study, body, size=(120, 40))


def test_play_moves_the_cursor_at_recorded_pace(study, trials) -> None:
    a = add_synthetic_attempt(study, trials[0], SyntheticTrial(steps=120, end="step_cap"))

    async def body(app, pilot) -> None:
        screen = await opened(app, [a])
        await pilot.press("home")
        t0 = time.monotonic()
        await pilot.press("k")
        await pilot.pause(0.6)
        await pilot.press("k")
        elapsed = time.monotonic() - t0
        assert not screen.playing
        assert 0.3 <= screen.cursor_s <= elapsed + 0.1  # recorded seconds per wall second: one
        held = screen.cursor_s
        await pilot.pause(0.2)
        assert screen.cursor_s == held  # paused

    run(study, body)


# -- blinding ----------------------------------------------------------------------------------------------------
def test_a_blinded_replay_keeps_the_adaptation_behind_the_engineering_panel(study, trials) -> None:
    a = add_synthetic_attempt(study, trials[0], SyntheticTrial(steps=90, end="step_cap", use_adaptation=True))
    asked: list[bool] = []
    answers = iter([False, True])

    def ask() -> bool:
        asked.append(True)
        return next(answers)

    async def body(app, pilot) -> None:
        screen = await opened(app, [a], blinded=True, open_engineering=ask)
        for t in ("home", "right", "n", "end"):
            await pilot.press(t)
            text = screen_text(screen).lower()
            assert not [w for w in TA_WORDS if w in text], text
            assert schedule_rows(study, "P01")[0].method not in text
        assert "engineering panel" in lanes(screen.query_one(TimelineView))["corr."]
        await pilot.press("e")  # refused by the callback: stays closed
        await wait_for_pilot(app, lambda: _said(app, "stays closed"), what="the refusal")
        assert asked == [True] and not screen.engineering
        await pilot.press("e")
        await wait_for_pilot(app, lambda: screen.engineering, what="the engineering panel")
        assert asked == [True, True]
        assert "ENGINEERING" in _text(screen.query_one("#status"))
        await pilot.press("home", "n", "n")
        corr = lanes(screen.query_one(TimelineView))["corr."]
        assert set(corr) & {"▬", "▒", "-"}  # the states drawn
        assert "fresh" in _text(screen.query_one(Readout)) or "held" in _text(screen.query_one(Readout))
        await pilot.press("e")  # closed again
        assert not screen.engineering and "trusted" not in screen_text(screen)

    run(study, body)


def test_without_a_way_to_open_it_the_panel_stays_closed_and_says_why(study, trials) -> None:
    a = add_synthetic_attempt(study, trials[0], SyntheticTrial(steps=40))

    async def body(app, pilot) -> None:
        screen = await opened(app, [a], blinded=True, open_engineering=None)
        await pilot.press("e")
        await wait_for_pilot(app, lambda: _said(app, "cannot be opened here"), what="the refusal")
        assert not screen.engineering

    run(study, body)


def test_an_unblinded_study_shows_the_adaptation_at_once_and_space_is_left_to_the_app(study, trials) -> None:
    a = add_synthetic_attempt(study, trials[0], SyntheticTrial(steps=40))
    assert not [b for b in ReplayScreen.BINDINGS if "space" in b.key.split(",")]

    async def body(app, pilot) -> None:
        screen = await opened(app, [a], blinded=False)
        assert (
            screen.engineering and "engineering panel" not in lanes(screen.query_one(TimelineView))["corr."]
        )

    run(study, body)


def test_of_several_attempts_one_without_a_recording_is_said_and_the_others_shown(study, trials) -> None:
    from studyapp.study.attempts import start_attempt

    shown = add_synthetic_attempt(study, trials[0], SyntheticTrial(steps=40, end="step_cap"))
    running = start_attempt(study, trials[1], backend="synthetic", actor="tester")  # nothing recorded yet

    async def body(app, pilot) -> None:
        screen = await opened(app, [running, shown])
        assert [r.info.attempt_id for r in screen.replays] == [shown]
        assert f"not shown: attempt {running} has no recording yet (it is running)" in _text(
            screen.query_one("#warnings")
        )

    run(study, body)
