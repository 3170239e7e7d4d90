"""The experimenter's app: one window from the first participant of the morning to the last of the evening.

The app holds the open study, who is operating, and one trial session (the runner, created on first use in a
worker thread and kept warm between trials). Screens read the store through the headless study functions and
change it only through them, always with the operator as the actor.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

from textual.app import App
from textual.binding import Binding, BindingType

from studyapp.study.handle import StudyHandle
from studyapp.tui.commands import StudyCommands
from studyapp.tui.screens.dashboard import DashboardScreen
from studyapp.tui.screens.demos import DemosScreen
from studyapp.tui.screens.help import HelpScreen
from studyapp.tui.screens.operator import OperatorScreen
from studyapp.tui.screens.participants import ParticipantsScreen
from studyapp.tui.screens.reports import ReportsScreen

SessionFactory = Callable[..., Any]  # (study, *, operator, on_event) -> a TrialSession


def session_factory_for(backend_name: str = "sim", tier: str = "fast") -> SessionFactory:
    """The app's trials on this backend: sim (pybullet), real (the rig of the lab settings)."""

    def make(study: StudyHandle, *, operator: str, on_event: Callable[[Any], None]) -> Any:
        from studyapp.live import open_trial_session

        return open_trial_session(
            study, operator=operator, on_event=on_event, backend_name=backend_name, tier=tier
        )

    return make


default_session_factory = session_factory_for("sim")


class StudyApp(App):
    CSS_PATH = "app.tcss"
    TITLE = "studyapp"
    MODES: ClassVar[dict[str, Any]] = {
        "dashboard": DashboardScreen,
        "participants": ParticipantsScreen,
        "reports": ReportsScreen,
        "demos": DemosScreen,
    }
    COMMANDS = App.COMMANDS | {StudyCommands}
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("f1", "help", "Help"),
        Binding("d", "go('dashboard')", "Dashboard"),
        Binding("p", "go('participants')", "Participants"),
        Binding("r", "go('reports')", "Reports"),
        Binding("t", "go('demos')", "Demos/training"),
        Binding("ctrl+o", "change_operator", "Operator", show=False),
        Binding("ctrl+q", "quit", "Quit"),
    ]

    def __init__(
        self,
        study: StudyHandle,
        *,
        operator: str | None = None,
        session_factory: SessionFactory = default_session_factory,
        simulated_backend: bool = True,
        start_messages: list[str] | None = None,
    ) -> None:
        super().__init__()
        self.study = study
        self.operator = operator or ""
        self.session_factory = session_factory
        self.simulated_backend = simulated_backend
        self.start_messages = list(start_messages or [])
        self.trial_running = False
        self._session: Any = None
        self._session_lock = threading.Lock()
        self._sink: Callable[[Any], None] | None = None
        self._quit_after_trial = False
        self.active_stop: Any = None  # the running trial's StopRequest (set by the live view)
        self.demos_recording = False  # a teleoperated recording holds the keys (set by the demos screen)
        self.sub_title = study.path.name

    # -- start-up ---------------------------------------------------------------------------------------------
    def on_mount(self) -> None:
        self.switch_mode("dashboard")
        for text in self.start_messages:
            self.notify(text, timeout=6)
        if not self.operator:
            self.push_screen(OperatorScreen(), self._set_operator)
        else:
            self._set_operator(self.operator)

    def _set_operator(self, name: str | None) -> None:
        if name:
            self.operator = name
            self.sub_title = f"{self.study.path.name} · operator {name}"

    @property
    def busy(self) -> bool:
        """A trial runs or a demonstration is being recorded: that screen stays in front until it has ended."""
        return self.trial_running or self.demos_recording

    def action_change_operator(self) -> None:
        if not self.busy:
            self.push_screen(OperatorScreen(self.operator), self._set_operator)

    # -- navigation -------------------------------------------------------------------------------------------
    def action_go(self, mode: str) -> None:
        self.switch_mode(mode)

    def action_session(self, pseudonym: str) -> None:
        from studyapp.tui.screens.session import SessionScreen

        if self.busy:
            return
        self.switch_mode("participants")
        if isinstance(self.screen, SessionScreen) and self.screen.pseudonym == pseudonym:
            return
        while len(self.screen_stack) > 1:
            self.pop_screen()
        self.push_screen(SessionScreen(pseudonym))

    def action_enrol(self) -> None:
        if self.busy:
            return
        self.switch_mode("participants")
        while len(self.screen_stack) > 1:
            self.pop_screen()
        self.call_after_refresh(self.screen.run_action, "enrol")

    def action_make_report(self) -> None:
        if self.busy:
            return
        self.switch_mode("reports")
        self.call_after_refresh(self.screen.run_action, "make_report")

    def action_help(self) -> None:
        self.push_screen(HelpScreen(self.screen))

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        # greyed while busy: the live trial view (or a recording) stays in front until it has ended (the
        # session, enrol and report actions refuse by themselves, on every path that calls them)
        if action in ("go", "change_operator") and self.busy:
            return None
        if action == "go" and parameters and parameters[0] == self.current_mode:
            return None
        return True

    async def action_quit(self) -> None:
        if self.trial_running:
            self._quit_after_trial = True
            self.notify("stopping the running trial first; the app closes when it has stopped", timeout=6)
            self.stop_trial()
            return
        if self.demos_recording:
            self.notify("a demonstration is being recorded: stop it first (escape)", severity="warning")
            return
        self.exit(0)

    # -- the trial session (runner) ----------------------------------------------------------------------------
    def trial_session(self) -> Any:
        """The session, created on first use. Call from a worker thread: building it loads the simulator."""
        with self._session_lock:
            if self._session is None:
                self._session = self.session_factory(
                    self.study, operator=self.operator, on_event=self._runner_event
                )
            return self._session

    def open_session(self) -> Any | None:
        """The session if one is open (never builds one: safe on the UI thread)."""
        return self._session

    def _runner_event(self, event: Any) -> None:  # on the runner's thread: never block here
        sink = self._sink
        if sink is not None:
            sink(event)

    def set_event_sink(self, sink: Callable[[Any], None] | None) -> None:
        self._sink = sink

    def stop_trial(self) -> None:
        if self.active_stop is not None:
            self.active_stop.request()

    def on_unmount(self) -> None:
        # However the app ends, a robot still moving is stopped (the worker thread then returns and exits).
        self.stop_trial()

    def trial_ended(self) -> None:
        self.trial_running = False
        self.refresh_bindings()
        if self._quit_after_trial:
            self.exit(0)

    def close_session(self) -> None:
        with self._session_lock:
            session, self._session = self._session, None
        if session is not None:
            session.close()


def prepare_for_child_processes() -> None:
    """Start multiprocessing's resource tracker now: the real-time runner spawns its inference and adaptation
    processes, and spawning passes sys.stderr's descriptor, which under Textual is -1 ("bad value(s) in
    fds_to_keep"). Started before the app swaps stderr, the tracker is reused by every later spawn."""
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()


def preload_pybullet_quietly() -> None:
    """Load pybullet now, its one line on stderr ("pybullet build time: ...") sent to /dev/null. Loaded later by
    a worker (the simulator of a trial or a recording), that line lands over the app's screen: Textual draws on
    stderr, so the descriptor cannot be redirected while the app runs."""
    import sys

    if "pybullet" in sys.modules:
        return
    sys.stderr.flush()
    saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 2)
        import pybullet  # noqa: F401
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def run_app(study_dir: Path | None = None, operator: str | None = None, backend: str = "sim") -> int:
    """Open the study (the embedded default one when none is given), take its writer lock and run the app."""
    from studyapp.app_lock import StudyLock
    from studyapp.study.attempts import recover_interrupted
    from studyapp.study.folders import open_study
    from studyapp.study.handle import default_actor

    messages: list[str] = []
    if study_dir is None:
        from studyapp.default_study import open_default_study

        opened = open_default_study(actor=operator or default_actor())
        study = opened.study
        messages = opened.messages() if opened.created or opened.enrolled else []
    else:
        study = open_study(study_dir)
    try:
        with StudyLock(study.path, operator or "(being asked)"):
            # An attempt whose runner died (killed, power lost) is marked interrupted: the study resumes as it stands.
            recovered = recover_interrupted(study, actor=operator or "recovery")
            if recovered:
                messages.append(
                    f"{len(recovered)} attempt(s) interrupted by an earlier stop were marked interrupted; "
                    "their trials are pending again"
                )
            prepare_for_child_processes()
            preload_pybullet_quietly()
            # the policy and adaptation processes write to a log in the study folder, not over the screen
            from studyapp.runner.isolated import CHILD_LOG_ENV

            os.environ.setdefault(CHILD_LOG_ENV, str(study.path / "runner-children.log"))
            from studyapp.runner.registry import SIMULATED_BACKENDS

            app = StudyApp(
                study,
                operator=operator,
                start_messages=messages,
                session_factory=session_factory_for(backend),
                simulated_backend=backend in SIMULATED_BACKENDS,
            )
            try:
                app.run()
            finally:
                app.close_session()
    finally:
        study.close()
    return int(app.return_code or 0)
