"""Demonstrations and training: record teleoperated demonstrations on the simulated robot (as `studyapp demos
record --backend sim --teleop keyboard|spacemouse`) and train a policy on them in the background (as `studyapp
train ...`, then `studyapp checkpoint bundle ...`). The recording runs in a thread worker over
studyapp.demos.record_teleop_demos; the keyboard teleop is fed this screen's key events (the terminal belongs to
the app); training is the real CLI in a child process (studyapp.training_jobs), its progress lines shown here."""

from __future__ import annotations

import time
from pathlib import Path
from typing import ClassVar

from textual import events, work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.message import Message
from textual.screen import Screen
from textual.widgets import Header, Input, Label, ProgressBar, Select, Static

from studyapp import training_jobs as tj
from studyapp.demos import (
    MOTION_KEYS,
    DemoSummary,
    KeyFeed,
    LiveView,
    TeleopControl,
    TeleopStep,
    check_teleop_request,
    key_fed_keyboard,
)
from studyapp.errors import UserError
from studyapp.tui.guard import describe
from studyapp.tui.widgets import StopBar, StudyFooter

DEVICES = [("keyboard (w/s a/d r/f move, u/o i/k j/l turn)", "keyboard"), ("SpaceMouse", "spacemouse")]
AXES = ("x", "y", "z", "rx", "ry", "rz")


class EpisodeEnded(Message):
    def __init__(self, summary: DemoSummary) -> None:
        super().__init__()
        self.summary = summary


class RecordingDone(Message):
    def __init__(self, summary: DemoSummary | None, error: str | None) -> None:
        super().__init__()
        self.summary, self.error = summary, error


class JobRecord(Message):
    def __init__(self, job: tj.Job, record: tj.JobRecord) -> None:
        super().__init__()
        self.job, self.record = job, record


def _row(*widgets) -> Horizontal:
    return Horizontal(*widgets, classes="row")


class RecordingStop:
    """The app's stop for a teleoperated recording: ends the session at once (the recorder halts the robot)."""

    def __init__(self, control: TeleopControl) -> None:
        self.control = control
        self._set = False

    def request(self, reason: str = "operator_stop") -> None:
        self._set = True
        self.control.request("stop")

    def is_set(self) -> bool:
        return self._set


class DemosScreen(Screen):
    CSS_PATH = "demos.tcss"
    HELP_NAME = "demonstrations and training"
    AUTO_FOCUS = ""  # no field: the keys act at once; click or tab into a field to change it
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("n", "record", "Record"),
        # space is the app's stop while the robot moves (it ends the recording, the robot halted): done is enter
        Binding("enter", "episode('done')", "Done"),
        Binding("x", "episode('drop')", "Drop"),
        Binding("e", "episode('redo')", "Re-record"),
        Binding("escape", "episode('stop')", "End session"),
        Binding("g", "train", "Train"),
        Binding("c", "cancel_job", "Cancel"),
        Binding("b", "bundle", "Bundle"),
    ]

    def __init__(self) -> None:
        super().__init__()
        self.realtime = True  # the control rate (15 Hz): a person's pace; tests of scripted keys run unpaced
        self.seed = 0
        self.control: TeleopControl | None = None
        self.feed: KeyFeed | None = None
        self.device_kind = "keyboard"
        self.summary = DemoSummary()
        self._step: TeleopStep | None = None  # written by the recording thread, drawn by the timer
        self._drawn: TeleopStep | None = None
        self.job: tj.Job | None = None
        self.job_kind = ""  # "train" or "bundle"
        self.trained: tj.TrainDone | None = None
        self.request: tj.TrainRequest | None = None
        self._job_t0 = 0.0

    # -- layout ----------------------------------------------------------------------------------------------
    def compose(self) -> ComposeResult:
        from studyapp.training_jobs import trainable_methods

        yield Header()
        with Vertical(id="record", classes="box"):
            yield _row(Label("Store", classes="lbl"), Input("demos", id="store", compact=True),
                       Label("Episodes", classes="lbl"), Input("5", id="episodes", compact=True, type="integer"),
                       Label("Step cap", classes="lbl"), Input("500", id="steps", compact=True, type="integer"))  # fmt: skip
            yield _row(Label("Device", classes="lbl"),
                       Select(DEVICES, value="keyboard", id="device", compact=True, allow_blank=False))  # fmt: skip
            yield Static(id="rec-status")
            yield Static(id="teleop")
            yield Label("", id="rec-error", classes="error")
        with Vertical(id="train", classes="box"):
            methods = trainable_methods()
            yield _row(Label("Method", classes="lbl"),
                       Select([(m, m) for m in methods], value=methods[0], id="method", compact=True,
                              allow_blank=False),
                       Label("Demos", classes="lbl"), Input("demos", id="demos", compact=True),
                       Label("Epochs", classes="lbl"),
                       Input("", id="epochs", compact=True, type="integer", placeholder="default"))  # fmt: skip
            yield Static(id="job-status")
            yield ProgressBar(id="job-bar", show_eta=False)
            yield Label("", id="job-log")
            yield Label("", id="train-error", classes="error")
        yield StopBar()
        yield StudyFooter()

    def on_mount(self) -> None:
        if self.app.blinded:  # training names the methods it trains
            self.query_one("#train").display = False
        self.query_one("#record").border_title = "Demonstrations (simulated robot)"
        self.query_one("#train").border_title = "Training (background process)"
        self._draw_recording()
        self._draw_job_idle()
        self.set_interval(0.1, self._draw_step)

    # -- paths: relative ones are inside the study folder ----------------------------------------------------
    def _study_path(self, widget_id: str) -> Path:
        text = self.query_one(f"#{widget_id}", Input).value.strip()
        if not text:
            raise UserError(f"{widget_id}: give a folder (relative ones are inside the study folder)")
        path = Path(text).expanduser()
        return path if path.is_absolute() else self.app.study.path / path

    def _int(self, widget_id: str, flag: str) -> int | None:
        text = self.query_one(f"#{widget_id}", Input).value.strip()
        if not text:
            return None
        try:
            return int(text)
        except ValueError:
            raise UserError(f"{flag} must be a whole number, got {text!r}") from None

    # -- recording -------------------------------------------------------------------------------------------
    @property
    def recording(self) -> bool:
        return self.control is not None

    BLINDED = (
        "training names the methods it trains: not here while the study is blinded (use `studyapp train`)"
    )

    def refusal(self, action: str, parameters: tuple[object, ...]) -> str | None:
        if action == "record" and self.recording:
            return "a recording is running: end it first (escape)"
        if action == "record" and self.app.trial_running:
            return "a trial is running"
        if action == "episode" and not self.recording:
            return "no recording is running: n starts one"
        if action in ("train", "bundle", "cancel_job") and self.app.blinded:
            return self.BLINDED
        if action in ("train", "bundle") and self.job is not None:
            return f"a {self.job_kind} job is running"
        if action == "bundle" and self.trained is None:
            return "nothing trained in this visit to bundle yet (g trains)"
        if action == "cancel_job" and (self.job is None or self.job_kind != "train"):
            return "no training is running"
        return None

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        # False hides a key that belongs to another state (the footer has room for 80 columns); None greys it
        if action == "record" and self.recording:
            return False
        if action == "episode":
            return self.recording
        if action in ("train", "bundle", "cancel_job") and self.app.blinded:
            return False
        return None if self.refusal(action, parameters) else True

    def action_record(self) -> None:
        if self.recording:
            return
        error = self.query_one("#rec-error", Label)
        try:
            out = self._study_path("store")
            episodes, max_steps = check_teleop_request(
                out, self._int("episodes", "--episodes"), self._int("steps", "--max-steps")
            )
        except Exception as exc:
            error.update(f"not started: {describe(exc)}")
            return
        error.update("")
        self.device_kind = str(self.query_one("#device", Select).value)
        self.feed = KeyFeed() if self.device_kind == "keyboard" else None
        self.control = TeleopControl()
        self.summary = DemoSummary()
        self._step = self._drawn = None
        for widget in self.query("#record Input, #record Select"):
            widget.disabled = True
        self.set_focus(None)
        self.app.demos_recording = True
        self.app.active_stop = RecordingStop(self.control)
        self.app.stop_line = (
            "■ RECORDING a demonstration: the robot moves · F2 or space: STOP (ends the session)"
        )
        self.refresh_bindings()
        self._draw_recording("starting the simulator...")
        self._record(out, episodes, max_steps, self.control, self.feed)

    @work(thread=True, exclusive=True, group="demos", exit_on_error=False)
    def _record(
        self, out: Path, episodes: int, max_steps: int, control: TeleopControl, feed: KeyFeed | None
    ) -> None:
        from studyapp.demos import record_teleop_demos

        def on_step(step: TeleopStep) -> None:
            self._step = step  # one assignment: the UI's timer draws the latest at 10 Hz

        def progress(summary: DemoSummary) -> None:
            self.post_message(EpisodeEnded(DemoSummary(**vars(summary) | {"reasons": dict(summary.reasons)})))

        try:
            summary = record_teleop_demos(
                out, episodes, teleop=self.device_kind, device=key_fed_keyboard(feed) if feed else None,
                seed=self.seed, operator=self.app.operator or None, max_steps=max_steps, realtime=self.realtime,
                view=LiveView(out / "live_view.png", window=False) if self.realtime else None,
                progress=progress, control=control, on_step=on_step,
            )  # fmt: skip
        except Exception as exc:  # a device that will not connect, a store in use: told, never a crash
            self.post_message(RecordingDone(None, describe(exc)))
            return
        self.post_message(RecordingDone(summary, None))

    def on_key(self, event: events.Key) -> None:
        # while recording with the keyboard, the motion keys belong to the robot, not to the app's bindings
        if self.feed is not None and self.recording and event.character in MOTION_KEYS:
            self.feed.press(event.character)
            event.stop()
            event.prevent_default()

    def action_episode(self, what: str) -> None:
        if self.control is not None:
            self.control.request(what)

    def on_episode_ended(self, message: EpisodeEnded) -> None:
        self.summary = message.summary
        self._draw_recording()

    def on_recording_done(self, message: RecordingDone) -> None:
        self.control = self.feed = None
        self.app.demos_recording = False
        self.app.active_stop, self.app.stop_line = None, ""
        for widget in self.query("#record Input, #record Select"):
            widget.disabled = False
        self.refresh_bindings()
        if message.error:
            self._draw_recording("not recording")
            self.notify(message.error, title="recording stopped", severity="error", timeout=10)
            return
        self.summary = message.summary or self.summary
        s = self.summary
        self._draw_recording(
            f"session over: kept {s.kept}, discarded {s.discarded}; data hash {s.data_hash[:12]}"
        )
        self.notify(f"kept {s.kept} episodes ({s.steps} steps), discarded {s.discarded}", timeout=6)

    def _draw_recording(self, state: str | None = None) -> None:
        s = self.summary
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(s.reasons.items()))
        if state is None:
            state = (
                f"recording (last episode: {s.last_reason or '-'}): "
                "[b]enter[/b] done · [b]x[/b] drop · [b]e[/b] re-record · [b]esc[/b] end · [b]F2/space[/b] STOP"
                if self.recording else
                "[b]n[/b] records (relative paths: in the study folder); kept when the sleeve is on"
            )  # fmt: skip
        self.query_one("#rec-status", Static).update(
            f"{state}\nkept [b]{s.kept}[/b] · discarded [b]{s.discarded}[/b]" + (f" ({reasons})" if reasons else "")
        )  # fmt: skip
        self._draw_step(force=True)

    def _draw_step(self, force: bool = False) -> None:
        step = self._step
        if step is self._drawn and not force:
            return
        self._drawn = step
        if step is None:
            text = "episode -: no device state yet"
        else:
            twist = " ".join(f"{a} {v:+.2f}" for a, v in zip(AXES, step.twist, strict=True))
            buttons = " ".join("●" if b else "○" for b in step.buttons) or "-"
            text = (f"episode {step.episode}: {step.garment} on {step.body_model} · {step.step} steps · "
                    f"{step.duration_s:.1f} s · sleeve {step.dressing_ratio:.0%}\n"
                    f"{self.device_kind}: {twist} · buttons {buttons}")  # fmt: skip
        self.query_one("#teleop", Static).update(text)

    # -- training and bundling (child processes) -------------------------------------------------------------
    def action_train(self) -> None:
        if self.job is not None:
            return
        error = self.query_one("#train-error", Label)
        try:
            method = str(self.query_one("#method", Select).value)
            demos = self._study_path("demos")
            epochs = self._int("epochs", "--epochs")
            tj.check_train_request(method, demos, epochs)
            out = tj.free_checkpoint_path(self.app.study.path / "training", method)
            out.parent.mkdir(parents=True, exist_ok=True)
            request = tj.TrainRequest(method=method, demos=demos, out=out, epochs=epochs)
            self._start_job("train", request.argv())
        except Exception as exc:
            error.update(f"not started: {describe(exc)}")
            return
        error.update("")
        self.request, self.trained = request, None
        self.query_one("#job-status", Static).update(
            f"training {method} -> {out.name}: preparing the samples..."
        )

    def action_bundle(self) -> None:
        if self.job is not None or self.trained is None or self.request is None:
            return
        to = self.app.study.path / "checkpoints"
        try:
            self._start_job("bundle", tj.bundle_argv(Path(self.trained.out), to, self.request.command_line()))
        except Exception as exc:
            self.query_one("#train-error", Label).update(f"not bundled: {describe(exc)}")
            return
        self.query_one("#job-status", Static).update(f"bundling {self.trained.method} into {to}...")

    def _start_job(self, kind: str, argv: list[str]) -> None:
        job: tj.Job | None = None

        def on_record(record: tj.JobRecord) -> None:  # on the job's reader thread
            self.post_message(JobRecord(job, record))  # type: ignore[arg-type]

        job = tj.Job(argv, on_record)
        job.start()
        self.job, self.job_kind, self._job_t0 = job, kind, time.monotonic()
        self.query_one("#job-log", Label).update("")
        bar = self.query_one("#job-bar", ProgressBar)
        bar.update(total=None, progress=0)
        bar.display = True
        self.refresh_bindings()

    def action_cancel_job(self) -> None:
        if self.job is not None:
            self.job.cancel()
            self.query_one("#job-status", Static).update("cancelling...")

    def on_job_record(self, message: JobRecord) -> None:
        if message.job is not self.job:
            return  # a finished job's late line
        r, status, bar = (
            message.record,
            self.query_one("#job-status", Static),
            self.query_one("#job-bar", ProgressBar),
        )
        if isinstance(r, tj.TrainStep):
            bar.update(total=r.steps_total, progress=r.step)
            status.update(f"training {self.request.method if self.request else ''}: epoch {r.epoch}/{r.epochs} · "
                          f"step {r.step}/{r.steps_total} · loss {r.loss:.5f} · {r.elapsed_s:.0f} s")  # fmt: skip
        elif isinstance(r, tj.TrainEpoch):
            self.query_one("#job-log", Label).update(f"epoch {r.epoch} mean loss {r.loss:.5f}")
        elif isinstance(r, tj.TrainDone):
            self.trained = r
        elif isinstance(r, tj.JobLog):
            self.query_one("#job-log", Label).update(r.text[-200:])
        elif isinstance(r, tj.JobExit):
            self._job_finished(r)

    def _job_finished(self, r: tj.JobExit) -> None:
        kind, self.job = self.job_kind, None
        status = self.query_one("#job-status", Static)
        if r.cancelled or not r.ok:  # an unfinished job leaves no bar (an indeterminate one would pulse on)
            self.query_one("#job-bar", ProgressBar).display = False
        if r.cancelled:
            self.trained = None if kind == "train" else self.trained
            status.update(f"{kind} cancelled (a training keeps the checkpoint of its last finished epoch)")
            self.notify(f"{kind} cancelled", timeout=5)
        elif not r.ok:
            self.trained = None if kind == "train" else self.trained
            status.update(f"{kind} failed: {r.error}")
            self.notify(
                r.error or f"exit status {r.returncode}", title=f"{kind} failed", severity="error", timeout=10
            )
        elif kind == "train" and self.trained is not None:
            t = self.trained
            status.update(f"trained {t.method}: {t.epochs_done} epochs, {t.global_step} steps, last loss "
                          f"{t.last_loss:.5f} in {t.wall_s:.0f} s -> {Path(t.out).name}; [b]b[/b] bundles it")  # fmt: skip
            self.notify(f"training done: {t.out}", timeout=6)
        elif kind == "bundle":
            status.update(
                f"bundled into {self.app.study.path / 'checkpoints'} (the study's trials run it now)"
            )
            self.notify("checkpoint bundled", timeout=6)
        self.refresh_bindings()

    def _draw_job_idle(self) -> None:
        self.query_one("#job-bar", ProgressBar).display = False
        self.query_one("#job-status", Static).update("[b]g[/b] trains on the demos store (studyapp train)")

    def on_unmount(self) -> None:
        # the app is closing: the robot's loop stops, and no training outlives the app that shows it
        if self.control is not None:
            self.control.request("stop")
        if self.job is not None:
            self.job.cancel()
