"""The demonstrations and training screen, driven through the pilot: a teleoperated recording on the simulated
robot whose keyboard is the app's own key events (an operator at the keys who steers as the scripted expert
would: a re-recorded, a dropped and a kept episode), training as the real CLI in a child process (progress,
bundle, cancel), and the form refusing bad values with the reason. The screen pinned at 80x24."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from textual import events

from protocols import vocabulary as V
from studyapp.tui.app import StudyApp
from studyapp.tui.screens.demos import DemosScreen

from .conftest import wait_for

_spec = importlib.util.spec_from_file_location(
    "synthetic_demos", Path(__file__).parents[2] / "policies" / "synthetic_demos.py"
)
synthetic = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("synthetic_demos", synthetic)
_spec.loader.exec_module(synthetic)  # type: ignore[union-attr]


def make_app(study) -> StudyApp:
    return StudyApp(study, operator="JS", simulated_backend=False)


def _text(screen, selector: str) -> str:
    return str(screen.query_one(selector).render())


class ExpertAtTheKeys:
    """A person at the keyboard who steers as the scripted expert would: after each simulator step (on the
    recording's thread, where the world may be read) it presses the motion keys toward the expert's next target,
    posted to the app as its terminal driver posts them. Episode 1 is re-recorded (e)
    at its 3rd step, episode 2 dropped (x) at its 3rd, episode 3 driven until the sleeve is on."""

    def __init__(self, screen: DemosScreen) -> None:
        from hardware.real.keyboard import AXIS_KEYS

        self.screen = screen
        self.key_of = {axis_sign: key for key, axis_sign in AXIS_KEYS.items()}
        self.expert, self.episode = None, 0
        self.seeds: list[int] = []
        self.twists: list[np.ndarray] = []
        self.modes: set[str] = set()

    def keys(self, world) -> list[str]:
        from hardware.sim.geometry import rotation_log

        state = world.robot.get_state()
        target = self.expert.act(state, world.participant.landmarks())
        d = target[:3, 3] - state.T_base_tcp[:3, 3]
        w = rotation_log(target[:3, :3] @ state.T_base_tcp[:3, :3].T)
        out = [self.key_of[(i, float(np.sign(d[i])))] for i in range(3) if abs(d[i]) > 0.004]
        out += [self.key_of[(i + 3, float(np.sign(w[i])))] for i in range(3) if abs(w[i]) > np.radians(2.0)]
        return out

    def after_step(self, world) -> None:
        from hardware.sim.expert import ScriptedExpert

        step = self.screen._step
        if step is None:
            return
        if step.episode != self.episode:
            self.episode, self.expert = step.episode, ScriptedExpert()
            self.seeds.append(step.seed)
        self.twists.append(np.asarray(step.twist))
        keys = self.keys(world)
        if self.episode == 1 and step.step == 3:
            keys = ["e"]
        elif self.episode == 2 and step.step == 3:
            keys = ["x"]
        for key in keys:  # as the terminal driver's input thread hands the app its keys
            self.screen.app.post_message(events.Key(key, key))
        self.modes.add(self.screen.app.current_mode)


def test_a_recording_re_records_drops_and_keeps_episodes_driven_by_the_app_keys(study, monkeypatch) -> None:
    asyncio.run(_recording(study, monkeypatch))


async def _recording(study, monkeypatch) -> None:
    from hardware.sim.world import PyBulletWorld
    from policies.dataset import DemoStore

    app = make_app(study)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("t")
        screen = app.screen
        assert isinstance(screen, DemosScreen)
        operator = ExpertAtTheKeys(screen)
        step = PyBulletWorld.step

        def stepping(world):
            fault = step(world)
            operator.after_step(world)
            return fault

        monkeypatch.setattr(PyBulletWorld, "step", stepping)
        screen.query_one("#episodes").value = "0"  # refused in the form, nothing starts
        await pilot.press("n")
        assert "--episodes must be >= 1, got 0" in _text(screen, "#rec-error") and not screen.recording
        screen.query_one("#episodes").value = "1"
        screen.realtime = False  # scripted keys: unpaced (a person records at the 15 Hz control rate)
        await pilot.press("n")
        assert screen.recording and app.demos_recording
        assert not app.check_action("go", ("dashboard",))  # the app's d/p/r wait for the recording
        app.action_session("P01")  # nor does the palette open a session, or quit, over a recording
        await app.action_quit()
        assert app.screen is screen and app.is_running
        await wait_for(pilot, lambda: not screen.recording, timeout_s=60, what="the recording to end")
        assert _text(screen, "#rec-error") == ""
        s = screen.summary
        assert (s.kept, s.discarded) == (1, 2), s
        assert s.reasons == {"operator_redo": 1, "operator_discard": 1, "dressing_complete": 1}
        assert "kept 1 · discarded 2" in _text(screen, "#rec-status")
        # the teleop panel is drawn by the screen's own 10 Hz timer: wait for it to show the last episode's step
        await wait_for(pilot, lambda: "episode 3" in _text(screen, "#teleop"), what="the last step drawn")
        assert "sleeve" in _text(screen, "#teleop")
    # re-recording repeats the scenario; dropping moves on to the next one
    assert operator.seeds[0] == operator.seeds[1] != operator.seeds[2]
    assert max(float(np.abs(t).max()) for t in operator.twists) == pytest.approx(0.6)  # the keyboard's level
    assert operator.modes == {"demos"}  # d and r went to the robot, not to the app's screens
    with DemoStore.open(study.path / "demos") as store:
        (episode,) = store.episodes
        assert episode["garment"] == V.GARMENTS[1] and episode["operator"] == "JS"
        assert episode["outcome"]["termination_reason"] == "dressing_complete"


def test_training_runs_the_cli_in_the_background_bundles_and_cancels(study) -> None:
    asyncio.run(_training(study))


async def _training(study) -> None:
    from studyapp.blinding import unblind

    # training names the methods it trains: in a study that blinds the experimenter it needs the study unblinded
    unblind(study, "pilot study: policies trained here", actor="JS")
    synthetic.make_store(study.path / "tiny", n_episodes=2, n_steps=12, num_points=128, images=False)
    app = make_app(study)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("t")
        screen = app.screen
        screen.query_one("#method").value = "bc_lstm"
        screen.query_one("#demos").value = "nowhere"
        await pilot.press("g")
        assert "not a demonstration store" in _text(screen, "#train-error") and screen.job is None
        screen.query_one("#demos").value = "tiny"
        screen.query_one("#epochs").value = "0"
        await pilot.press("g")
        assert "--epochs: expected >= 1, got 0" in _text(screen, "#train-error") and screen.job is None
        screen.query_one("#epochs").value = "1"
        await pilot.press("g")
        assert screen.job is not None and _text(screen, "#train-error") == ""
        seen: list[str] = []

        def progressed() -> bool:
            seen.append(_text(screen, "#job-status"))
            return screen.job is None

        await wait_for(pilot, progressed, timeout_s=90, what="the training to finish")
        assert any("epoch 1/1 · step" in line and "loss" in line for line in seen), seen[-3:]
        assert screen.trained is not None and "trained bc_lstm: 1 epochs" in _text(screen, "#job-status")
        ckpt = Path(screen.trained.out)
        assert ckpt == study.path / "training" / "bc_lstm.pt" and ckpt.is_file()
        await pilot.press("b")
        await wait_for(pilot, lambda: screen.job is None, timeout_s=60, what="the bundle")
        meta = json.loads((study.path / "checkpoints" / "bc_lstm.json").read_text())
        assert meta["training_command"].startswith("studyapp train --method bc_lstm --demos")
        assert (study.path / "checkpoints" / "bc_lstm.pt").is_file()
        # a long one, cancelled: the child stops, the panel says so, nothing is offered for bundling
        screen.query_one("#epochs").value = "500"
        await pilot.press("g")
        job = screen.job
        assert job is not None and job.argv[-1] == "--progress-json"
        await pilot.press("c")
        await wait_for(pilot, lambda: screen.job is None, timeout_s=30, what="the cancel")
        assert job.cancelled and not job.running and "cancelled" in _text(screen, "#job-status")
        assert screen.trained is None and not screen.check_action("bundle", ())


async def _demos(pilot) -> None:
    await pilot.press("t")
    await pilot.pause()


def test_screen_demos_80x24(snap_compare, study) -> None:
    assert snap_compare(make_app(study), terminal_size=(80, 24), run_before=_demos)


def test_a_spacemouse_that_is_not_there_is_a_notification_not_a_crash(study) -> None:
    asyncio.run(_no_spacemouse(study))


async def _no_spacemouse(study) -> None:
    app = make_app(study)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("t")
        screen = app.screen
        screen.query_one("#device").value = "spacemouse"
        await pilot.press("n")
        await wait_for(pilot, lambda: not screen.recording, timeout_s=30, what="the refusal")
        (note,) = [n for n in app._notifications if n.severity == "error"]
        assert note.title == "recording stopped" and "try --teleop keyboard" in note.message
        assert not app.demos_recording and not screen.query_one("#store").disabled
        await pilot.press("d")  # the app's keys are the app's again
        assert app.current_mode == "dashboard"
