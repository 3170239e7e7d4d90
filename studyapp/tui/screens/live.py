"""The live trial view: phase, dressing progress, force and momentum against their limits (plots), the stall
timer, whether the loop holds the protocol's rates, an event log, and the participant's motion cue. The runner
runs in a thread worker; its events arrive as messages at <= 2 Hz and only update the widgets. The stop is the
app's (F2, or space where no text field has focus): it reaches the runner in the cycle it arrives in, whatever is
open, and the stop bar on every screen says the trial is running.

What tells methods apart (the trajectory adaptation's correction, trusted or held, its rate, the chunk rate) is
behind the engineering panel (``e``), opened deliberately and recorded in the access log; it is never on the
participant-facing cue, and in a blinded study it asks first.

Drawing shares the control thread's process (and, on two cores, its CPU), so it is kept cheap: every widget of
the view has a fixed size, a widget is updated only when its text changed, updates ask for no layout pass, and
the view draws twice a second (issue #17's note: 5 Hz cost the loop ~17 % of its rate on two cores, 2 Hz ~8 %)."""

from __future__ import annotations

from typing import Any, ClassVar

from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Header, Log, ProgressBar, Sparkline, Static

from studyapp.live import EventThrottle, InOrder, LiveState, motion_cue
from studyapp.study.participants import ParticipantInfo
from studyapp.study.schedule import ScheduleRow
from studyapp.tui.guard import describe
from studyapp.tui.messages import RunnerEvents, TrialDone
from studyapp.tui.widgets import StopBar, StudyFooter

DRAW_INTERVAL_S = 0.5  # runner events reach the view in batches at this interval (any non-telemetry at once)

CORRECTION_WORDS = {
    "fresh": "[green]fresh, trusted[/green]",
    "held": "[yellow]held (not trusted)[/yellow]",
    "repeated": "repeated (computing)",
    "off": "off (no trajectory adaptation)",
    "stale": "[red]stale: holding target[/red]",
}


def _vs_limit(value: float | None, limit: float | None, unit: str) -> str:
    if value is None:
        return "–"
    if limit is None:
        return f"{value:6.1f} {unit}"
    share = value / limit if limit else 0.0
    colour = "red" if share >= 0.8 else ("yellow" if share >= 0.5 else "green")
    return f"[{colour}]{value:6.1f}[/{colour}] / {limit:g} {unit}"


def _hz(value: float | None) -> str:
    return "–" if value is None else f"{value:.1f}"


class LiveTrialScreen(Screen[str]):
    CSS_PATH = "live.tcss"
    HELP_NAME = "the live trial"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("e", "engineering", "Engineering"),
        # On the rig the operator tells the runner what the paper's operator saw (the simulator knows itself)
        Binding("i", "confirm('insertion')", "Hand in sleeve"),
        Binding("k", "confirm('dressed')", "Dressed"),
        Binding("w", "explain_stop", "Why stopped"),
        Binding("o", "outcome", "Outcome"),
        Binding("enter", "close", "Back"),
    ]

    def __init__(self, row: ScheduleRow, person: ParticipantInfo) -> None:
        super().__init__()
        from studyapp.runner.executor import StopRequest

        self.row = row
        self.person = person
        self.stop = StopRequest()
        self.state = LiveState(trial_id=row.trial_id, method_code=row.method_code)
        self.result: Any = None
        self.error: str | None = None
        self.done = False
        self.engineering = (
            False  # the panel with what tells methods apart is closed until the operator opens it
        )
        self._shown: dict[str, Any] = {}  # what each widget shows now (a widget is updated only on a change)
        self._motion_delay_s = 0.0  # the protocol's count-down before the participant moves (set on mount)

    def compose(self) -> ComposeResult:
        yield Header()
        yield Static(id="status")
        with Horizontal(id="body"):
            with Vertical(id="gauges"):
                yield Static("dressing progress", classes="label")
                yield ProgressBar(total=1.0, show_eta=False, id="progress")
                yield Static(id="force-label", classes="label")
                yield Sparkline([0.0], id="force")
                yield Static(id="momentum-label", classes="label")
                yield Sparkline([0.0], id="momentum")
                yield Static(id="figures")
            with Vertical(id="cue"):
                yield Static(id="cue-headline")
                yield Static(id="cue-beat")
                yield Static(id="cue-detail")
        yield Static(id="engineering-panel")
        yield Log(id="log", max_lines=200)
        yield StopBar()
        yield StudyFooter()

    @property
    def who(self) -> str:
        return f"{self.person.pseudonym}'s trial {self.row.number}"

    def on_mount(self) -> None:
        self._motion_delay_s = self.app.study.protocol.spec.phases.motion_delay_s or 0.0
        self.query_one("#engineering-panel").display = False
        self.app.trial_started(self.stop, self._stop_line())
        self.in_order = InOrder()
        self.throttle = EventThrottle(
            lambda batch: self.post_message(RunnerEvents(batch)), interval_s=DRAW_INTERVAL_S
        )
        self.app.set_event_sink(self.throttle)
        self.query_one(Log).write_line(f"{self.who}: preflight started (loading the method, warming up)")
        self._draw()
        self._cue_timer = self.set_interval(0.25, self._draw_cue)
        # the throttle's trailing samples (a runner that went quiet) are fetched at the same rate
        self._flush_timer = self.set_interval(DRAW_INTERVAL_S, self.throttle.flush)
        self._run(self.row.trial_id)

    @work(thread=True, exclusive=True, group="trial", exit_on_error=False)
    def _run(self, trial_id: int) -> None:
        from studyapp.runner.executor import PreflightError

        try:
            session = self.app.trial_session()
            result = session.run_trial(trial_id, self.stop)
        except PreflightError as exc:
            self.throttle.flush()
            self.post_message(TrialDone(error=str(exc), preflight=True))
            return
        except Exception as exc:  # a failed trial ends this view, never the app
            self.throttle.flush()
            self.post_message(TrialDone(error=describe(exc)))
            return
        self.throttle.flush()
        self.post_message(TrialDone(result=result))

    # -- runner messages --------------------------------------------------------------------------------------
    def on_runner_events(self, message: RunnerEvents) -> None:
        log = self.query_one(Log)
        before = len(self.state.log)
        for batch in self.in_order.accept(message.events):  # a later batch may overtake an earlier one
            for e in batch:
                self.state.apply(e)
        for line in self.state.log[before:]:
            log.write_line(self.app.blind(line))
        self._draw()

    def on_trial_done(self, message: TrialDone) -> None:
        self.done = True
        self.result = message.result
        self.error = message.error
        self.app.set_event_sink(None)
        self.state.phase = "ended"
        log = self.query_one(Log)
        if message.error:
            what = "not started" if message.preflight else "trial failed"
            log.write_line(self.app.blind(f"{what}: {message.error}"))
            self.notify(message.error, title=what, severity="error", timeout=10)
        elif message.result is not None:
            r = message.result
            ratio = f", dressing ratio {r.dressing_ratio:.2f}" if r.dressing_ratio is not None else ""
            log.write_line(f"result: {r.termination_reason.replace('_', ' ')}{ratio}; {self._next_words()}")
        self.app.trial_ended()
        self._draw()
        self._draw_cue()
        self.refresh_bindings()
        if self._awaiting("decision"):
            self.action_explain_stop()

    def _awaiting(self, what: str) -> bool:
        return self.done and self.result is not None and self.result.awaiting == what

    def _next_words(self) -> str:
        r = self.result
        if r.committed:
            return "the SIMULATED outcome is committed"
        if r.awaiting == "decision":
            return "say why it was stopped, and whether it counts (w)"
        if r.awaiting == "outcome":
            return "measure the outcome now: press o"
        return "the trial runs again (the protocol's rule for a stop)"

    # -- drawing (only what the state says; called per batch, <= ~2 Hz) ----------------------------------------
    def _show(self, widget_id: str, text: str, *, layout: bool = False) -> None:
        """Show ``text`` in a Static: nothing is redrawn when it did not change, and no layout pass unless asked
        (the view's Statics have fixed sizes; the status line's length changes only when the trial ends)."""
        if self._shown.get(widget_id) != text:
            self._shown[widget_id] = text
            self.query_one(f"#{widget_id}", Static).update(text, layout=layout)

    def _stop_line(self) -> str:
        if self.stop.is_set():
            return f"■ STOPPING {self.who}: the robot halts in this control cycle"
        return f"■ {self.who} RUNNING ({self.state.phase.replace('_', ' ')}, {self.state.t_s:.0f} s) · F2 or space: STOP"

    def _head(self) -> str:
        s = self.state
        if self.done:
            if self.error:
                return f"[b red]NOT RUN[/b red] · {self.app.blind(self.error)}"
            if self.result is not None:
                head = f"[b]ENDED[/b] · {self.result.termination_reason.replace('_', ' ')}"
                if self.result.committed:
                    return head + " · outcome [b]SIMULATED[/b], committed"
                return head + f" · [b]{self._next_words()}[/b]"
            return "[b]ENDED[/b]"
        if self.stop.is_set():
            return "[b red]STOPPING[/b red] · the robot halts in this cycle"
        return f"[b]{s.phase.replace('_', ' ').upper()}[/b] · t {s.t_s:5.1f} s"

    def _timing_words(self) -> str:
        problems = self.state.timing_problems
        if problems is None:
            return "timing: lockstep (not judged)" if self.state.pacing == "lockstep" else "timing: –"
        if not problems:
            return "timing: [green]holding the protocol's rates[/green]"
        detail = (
            "; ".join(problems) if not self.app.blinded or self.engineering else "details: engineering panel"
        )
        return f"timing [b red]DEGRADED[/b red]: may not count as a trial of its method ({detail})"

    def _draw(self) -> None:
        s = self.state
        running = not (self.done or self.stop.is_set())
        self._show(
            "status",
            f"{self.who} · method [b]{self.row.method_code}[/b] · {self._head()}",
            layout=not running,
        )
        if not self.done:
            self.app.stop_line = self._stop_line()
        progress = round(max(0.0, min(1.0, s.dressing_ratio or 0.0)), 3)
        if self._shown.get("progress") != progress:
            self._shown["progress"] = progress
            self.query_one("#progress", ProgressBar).update(progress=progress)
        self._show("force-label", f"tool force {_vs_limit(s.force_n, s.max_force_n, 'N')}")
        self._show(
            "momentum-label", f"joint momentum {_vs_limit(s.momentum_kgms, s.max_momentum_kgms, 'kg m/s')}"
        )
        if s.force_history and self._shown.get("history") != s.telemetry_samples:
            self._shown["history"] = s.telemetry_samples
            self.query_one("#force", Sparkline).data = list(s.force_history)
            self.query_one("#momentum", Sparkline).data = list(s.momentum_history)
        stall = _vs_limit(s.stall_s, s.stall_timeout_s, "s") if s.stall_s is not None else "–"
        late = s.late_ticks if s.late_ticks is not None else "–"
        self._show(
            "figures", f"stall {stall}\nloop {_hz(s.tick_hz)} Hz · late ticks {late}\n{self._timing_words()}"
        )
        if self.engineering:
            corr = CORRECTION_WORDS.get(s.correction or "", s.correction or "–")
            if s.correction_mm is not None:
                corr += f" {s.correction_mm:.1f} mm {s.correction_deg or 0.0:.1f}°"
            self._show(
                "engineering-panel",
                f"[b]engineering[/b] · correction {corr} · TA {_hz(s.fresh_correction_hz)} Hz · chunks "
                f"{_hz(s.chunk_hz)} Hz · stale {s.stale_commands if s.stale_commands is not None else '–'}",
            )

    def _draw_cue(self) -> None:
        s = self.state
        cue = motion_cue(self.row.motion, s.phase, s.t_s, s.t_motion_s, self._motion_delay_s)
        self._show("cue-headline", cue.headline)
        self._show("cue-beat", cue.beat)
        self._show("cue-detail", cue.detail)

    # -- keys -------------------------------------------------------------------------------------------------
    def refusal(self, action: str, parameters: tuple[object, ...]) -> str | None:
        if action == "close" and not self.done:
            return "the live view stays in front until the trial has ended (F2 stops it)"
        if action == "outcome" and not self._awaiting("outcome"):
            return "nothing waits for a measured outcome" + (
                "" if self.done else " yet: the trial is running"
            )
        if action == "explain_stop" and not self._awaiting("decision"):
            return "only an operator stop is explained, once the trial has ended"
        if action == "confirm":
            if self._operator_confirms() is None:
                return "the simulator sees insertion and dressing itself (the rig's operator confirms them)"
            if self.done:
                return "the trial has ended"
        if action == "engineering" and self.engineering:
            return "the engineering panel is open already"
        return None

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        if action == "confirm" and self._operator_confirms() is None:
            return False  # hidden in simulation: the footer keeps its room for the keys that act
        why = self.refusal(action, parameters)
        if why is not None and action in ("close", "outcome", "explain_stop"):
            return False  # keys of the ended trial stay hidden while it runs (pressed, they say why)
        return None if why else True

    def _operator_confirms(self):  # the backend of this session, where insertion and dressing are confirmed
        backend = getattr(self.app.open_session(), "backend", None)
        return backend if hasattr(backend, "confirm_insertion") else None

    def action_confirm(self, what: str) -> None:
        backend = self._operator_confirms()
        if backend is None or self.done:
            return
        if what == "insertion":
            backend.confirm_insertion()
            self.query_one(Log).write_line("operator: the hand is through the sleeve opening")
        else:
            backend.confirm_dressed()
            self.query_one(Log).write_line("operator: the sleeve is on up to the shoulder")

    def action_engineering(self) -> None:
        if self.engineering:
            return
        if self.app.blinded:
            from studyapp.tui.screens.stop import ConfirmScreen

            self.app.push_screen(
                ConfirmScreen(
                    "Open the engineering panel?",
                    "It shows what tells methods apart (the trajectory adaptation's correction and rates). "
                    "Opening it is recorded in the study's access log; keep it away from the participant.",
                    "Open (recorded)",
                ),
                self._engineering_answer,
            )
        else:
            self._engineering_answer(True)

    def _engineering_answer(self, yes: bool | None) -> None:
        if not yes:
            return
        attempt = self.state.attempt_id or (self.result.attempt_id if self.result is not None else None)
        self.app.open_engineering_panel(attempt)
        self.engineering = True
        self.query_one("#engineering-panel").display = True
        self._draw()
        self.refresh_bindings()

    def action_explain_stop(self) -> None:
        if not self._awaiting("decision"):
            return
        from studyapp.tui.screens.stop import StopDialog

        self.app.push_screen(StopDialog(self.result.attempt_id, self.who), self._explained)

    def _explained(self, now: str | None) -> None:
        if now is None:
            return
        self.result = _with(self.result, awaiting="outcome" if now == "awaiting_outcome" else None)
        self.query_one(Log).write_line(f"operator stop explained; the trial is {now.replace('_', ' ')}")
        self._draw()
        self.refresh_bindings()
        if now == "awaiting_outcome":
            self.action_outcome()

    def action_close(self) -> None:
        if self.done:
            self.dismiss("closed")

    def action_outcome(self) -> None:
        if self._awaiting("outcome"):
            self.dismiss("outcome")


def _with(result: Any, **changes: Any) -> Any:
    import dataclasses

    return dataclasses.replace(result, **changes)
