"""The experimenter's app: one window from the first participant of the morning to the last of the evening.

The app holds the open study, who is operating, and one trial session (the runner, created on first use in a
worker thread and kept warm between trials). Screens read the store through the headless study functions and
change it only through them, always with the operator as the actor.

Three things hold on every screen, whatever is open on top of it:
- **The stop.** F2 stops the robot at every moment (an app-level priority binding: it fires under help, the
  palette, dialogs and forms, and no text field takes it); space does the same wherever no text field has focus.
  Either reaches the runner in the control cycle it arrives in (a threading.Event the loop checks every tick).
  While anything moves, a red bar on every screen says so and names the keys. The app's stop is a software stop
  beside the rig's hardware emergency stop, never instead of it.
- **No silent refusal.** A key that cannot act now is greyed in the footer, and pressing it says why (the
  screen's ``refusal``); F1 lists the screen's and the app's keys with that reason.
- **Blinding.** While the protocol blinds the experimenter and nobody has unblinded the study, every notification
  is passed through a redactor that turns any method name into its code.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

from textual import events
from textual.app import App
from textual.binding import Binding, BindingType
from textual.reactive import reactive

from studyapp.study.handle import StudyHandle
from studyapp.tui.commands import StudyCommands
from studyapp.tui.screens.dashboard import DashboardScreen
from studyapp.tui.screens.demos import DemosScreen
from studyapp.tui.screens.help import HelpScreen
from studyapp.tui.screens.operator import OperatorScreen
from studyapp.tui.screens.participants import ParticipantsScreen
from studyapp.tui.screens.reports import ReportsScreen

SessionFactory = Callable[..., Any]  # (study, *, operator, on_event) -> a TrialSession
STOP_KEY = "f2"  # not escape: Textual may take it, and terminals delay it over SSH
SCREENS = Binding.Group("screens")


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
        Binding(STOP_KEY, "stop_robot", "STOP", priority=True),
        Binding("space", "stop_robot_space", "stop", priority=True, show=False),
        Binding("f1", "help", "Help", priority=True),  # in dialogs too (F1 again closes it)
        Binding("d", "go('dashboard')", "dashboard", group=SCREENS),
        Binding("p", "go('participants')", "participants", group=SCREENS),
        Binding("r", "go('reports')", "reports", group=SCREENS),
        Binding("t", "go('demos')", "demos/training", group=SCREENS),
        Binding("ctrl+o", "change_operator", "Operator", show=False),
        Binding("ctrl+q", "quit", "Quit"),
    ]
    stop_line: reactive[str] = reactive("")  # what the stop bar on every screen says ("" while nothing moves)

    def __init__(
        self,
        study: StudyHandle,
        *,
        operator: str | None = None,
        session_factory: SessionFactory = default_session_factory,
        simulated_backend: bool = True,
        start_messages: list[str] | None = None,
        on_operator: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__()
        self.study = study
        self.operator = operator or ""
        self.session_factory = session_factory
        self.simulated_backend = simulated_backend
        self.start_messages = list(start_messages or [])
        self.on_operator = on_operator
        self.trial_running = False
        self._session: Any = None
        self._session_lock = threading.Lock()
        self._sink: Callable[[Any], None] | None = None
        self.active_stop: Any = (
            None  # what the stop key requests: the running trial's StopRequest, or a recording's
        )
        self.demos_recording = False  # a teleoperated recording moves the robot too (set by the demos screen)
        self.sub_title = study.path.name
        self._blinded: bool | None = None
        self._redactor: Any = None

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
            if self.on_operator is not None:
                self.on_operator(name)

    @property
    def busy(self) -> bool:
        """A trial runs or a demonstration is being recorded: something can move the robot."""
        return self.trial_running or self.demos_recording

    # -- the stop -----------------------------------------------------------------------------------------------
    def action_stop_robot(self) -> None:
        """The operator's stop: requested at once (the runner's loop acts in the cycle it arrives in); repeatable
        and harmless when nothing moves."""
        stop = self.active_stop
        if stop is None:
            self.notify("nothing is moving; the stop is ready (F2, or space outside a text field)", timeout=3)
            return
        first = not stop.is_set()
        stop.request()
        if first:
            self.notify("STOP: the robot halts in this control cycle", severity="warning", timeout=4)

    def action_stop_robot_space(self) -> None:
        self.action_stop_robot()

    # -- refusals: a key that cannot act says why ---------------------------------------------------------------
    def refusal(self, action: str, parameters: tuple[object, ...]) -> str | None:
        if action == "stop_robot_space" and not self.busy:
            return "space stops the robot while something moves (F2 works at every moment)"
        if action == "go" and self.demos_recording:
            return "a recording is running: its keys drive the robot (escape ends it)"
        if action == "go" and parameters and parameters[0] == self.current_mode:
            return "this is the screen you are on"
        if action == "change_operator" and self.busy:
            return "the operator is changed between trials, not while the robot moves"
        return None

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        if action == "stop_robot_space":  # a disabled priority binding lets space through to the widgets
            return self.busy
        return None if self.refusal(action, parameters) else True

    def on_key(self, event: events.Key) -> None:
        """A key that reached the app unhandled: if it is a binding of this screen or of the app that cannot act
        now (greyed, or hidden in this state), say why instead of doing nothing."""
        from textual.app import ScreenStackError

        from studyapp.tui.screens.help import own_bindings

        if self.demos_recording:  # a teleoperated recording's keys drive the robot: nothing to refuse aloud
            return
        try:
            screen = self.screen
        except ScreenStackError:  # closing: no screen left to speak for
            return
        for node in (screen, self):
            for b in own_bindings(node):
                if event.key not in [k.strip() for k in b.key.split(",")]:
                    continue
                why = self.refusal_of(node, b.action)
                if why is None and node.check_action(*_parse(b.action)) is not True:
                    why = f"{b.description or b.action} cannot be used now"
                if why is not None:
                    self.notify(why, severity="warning", timeout=4)
                    event.stop()
                    return

    def refusal_of(self, node: Any, action: str) -> str | None:
        """Why ``action`` (as bound) cannot act now on ``node`` (a screen or the app), for F1."""
        refusal = getattr(node, "refusal", None)
        name, params = _parse(action)
        return refusal(name, params) if refusal is not None else None

    # -- blinding -----------------------------------------------------------------------------------------------
    @property
    def blinded(self) -> bool:
        """Whether the experimenter's screens show codes only (the protocol blinds them; not unblinded)."""
        if self._blinded is None:
            from studyapp.blinding import experimenter_blinded

            self._blinded = experimenter_blinded(self.study)
        return self._blinded

    def blinding_changed(self) -> None:
        self._blinded = None

    def blind(self, text: str) -> str:
        """``text`` with every method name replaced by its code, while the experimenter is blinded."""
        if not self.blinded:
            return text
        if self._redactor is None:
            from studyapp.blinding import Redactor

            self._redactor = Redactor.of(self.study)
        return self._redactor(text)

    def notify(self, message: str, *, title: str = "", **kw: Any) -> None:  # type: ignore[override]
        super().notify(self.blind(message), title=self.blind(title), **kw)

    def open_engineering_panel(self, attempt_id: int | None) -> bool:
        """The engineering panel (what tells methods apart) opened deliberately: recorded in the access log."""
        from studyapp.blinding import engineering_panel_opened

        engineering_panel_opened(self.study, attempt_id, actor=self.operator or "operator")
        return True

    # -- navigation -------------------------------------------------------------------------------------------
    def action_go(self, mode: str) -> None:
        self.switch_mode(mode)

    def action_session(self, pseudonym: str) -> None:
        from studyapp.tui.screens.session import SessionScreen

        if self.demos_recording:
            self.notify(
                "a recording is running: its keys drive the robot (escape ends it)", severity="warning"
            )
            return
        if self.trial_running:
            self.switch_mode("participants")  # the live view is on top of the session it belongs to
            self.notify("a trial is running: its live view is in front until it ends", timeout=4)
            return
        self.switch_mode("participants")
        if isinstance(self.screen, SessionScreen) and self.screen.pseudonym == pseudonym:
            return
        while len(self.screen_stack) > 1:
            self.pop_screen()
        self.push_screen(SessionScreen(pseudonym))

    def action_enrol(self) -> None:
        from studyapp.tui.screens.enrol import EnrolScreen

        if self.demos_recording:
            self.notify(
                "a recording is running: its keys drive the robot (escape ends it)", severity="warning"
            )
            return
        self.push_screen(EnrolScreen())

    def action_make_report(self) -> None:
        self.switch_mode("reports")
        self.call_after_refresh(self.screen.run_action, "make_report")

    def action_help(self) -> None:
        if isinstance(self.screen, HelpScreen):
            self.screen.dismiss(None)
            return
        self.push_screen(HelpScreen(self.screen))

    def action_change_operator(self) -> None:
        if not self.busy:
            self.push_screen(OperatorScreen(self.operator), self._set_operator)

    def action_replay(self, attempt_ids: list[int]) -> None:
        from studyapp.tui.screens.replay import ReplayScreen

        if not attempt_ids:
            self.notify("no attempt to replay yet", severity="warning")
            return
        self.push_screen(
            ReplayScreen(
                self.study,
                list(attempt_ids),
                blinded=self.blinded,
                open_engineering=lambda: self.open_engineering_panel(attempt_ids[-1]),
            )
        )

    async def action_quit(self) -> None:
        if self.busy:
            what = "a trial is running" if self.trial_running else "a demonstration is being recorded"
            self.notify(f"{what}: stop it first (F2), then quit", severity="warning", timeout=6)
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

    def trial_started(self, stop: Any, line: str) -> None:
        self.trial_running, self.active_stop, self.stop_line = True, stop, line
        self.refresh_bindings()

    def trial_ended(self) -> None:
        self.trial_running, self.active_stop, self.stop_line = False, None, ""
        self.refresh_bindings()

    def close_session(self) -> None:
        with self._session_lock:
            session, self._session = self._session, None
        if session is not None:
            session.close()


def _parse(action: str) -> tuple[str, tuple[object, ...]]:
    """An action string as a check_action sees it: go('reports') -> ("go", ("reports",))."""
    import ast

    name, _, rest = action.partition("(")
    if not rest:
        return name, ()
    args = ast.literal_eval(f"({rest.rstrip(')')},)")
    return name, tuple(args)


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
    import sys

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
        with StudyLock(study.path, operator or "(being asked)") as lock:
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
            from studyapp.runner.registry import SIMULATED_BACKENDS

            os.environ.setdefault(CHILD_LOG_ENV, str(study.path / "runner-children.log"))
            app = StudyApp(
                study,
                operator=operator,
                start_messages=messages,
                session_factory=session_factory_for(backend),
                simulated_backend=backend in SIMULATED_BACKENDS,
                on_operator=lock.name_holder,
            )
            try:
                app.run()
            finally:
                if app.open_session() is not None:  # the terminal is back: say what the wait is
                    print("studyapp: closing the trial session (the simulator and the runner's processes)…",
                          file=sys.stderr, flush=True)  # fmt: skip
                app.close_session()
    finally:
        study.close()
    return int(app.return_code or 0)
