"""The live trial view: phase, dressing progress, force and momentum against their limits (plots), the stall
timer, the adaptation correction (trusted or held), achieved loop rates, an event log, and the participant's
motion cue. The runner runs in a thread worker; its events arrive as messages at <= 2 Hz and only update the
widgets. Space (or x, or escape) stops the robot in the cycle the request arrives, at every moment.

Drawing shares the control thread's process (and, on two cores, its CPU), so it is kept cheap: every widget of
the view has a fixed size, a widget is updated only when its text changed, and updates ask for no layout pass
(Textual's layout and full-screen render were most of the app's cost while a trial ran), and the view draws
twice a second: on two cores, drawing at 5 Hz cost the loop ~17 % of its rate and at 2 Hz ~8 % (issue #17's
note). The stop key does not wait for drawing."""

from __future__ import annotations

from typing import Any, ClassVar

from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Footer, Header, Log, ProgressBar, Sparkline, Static

from studyapp.live import EventThrottle, InOrder, LiveState, motion_cue
from studyapp.study.schedule import ScheduleRow
from studyapp.tui.guard import describe
from studyapp.tui.messages import RunnerEvents, TrialDone

DRAW_INTERVAL_S = 0.5  # runner events reach the view in batches at this interval (any non-telemetry at once)

CORRECTION_WORDS = {
    "fresh": "[green]fresh, trusted[/green]",
    "held": "[yellow]held (not trusted)[/yellow]",
    "repeated": "repeated (computing)",
    "off": "off (method without TA)",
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


class LiveTrialScreen(Screen[str]):
    CSS_PATH = "live.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("space", "stop", "STOP", priority=True),
        Binding("x", "stop", "Stop", show=False, priority=True),
        Binding("escape", "escape", "Stop/Back", show=False, priority=True),
        Binding("o", "outcome", "Enter outcome"),
        # On the rig the operator tells the runner what the paper's operator saw (the simulator knows itself)
        Binding("i", "confirm('insertion')", "Hand in sleeve"),
        Binding("k", "confirm('dressed')", "Dressed"),
        Binding("enter", "close", "Back"),
    ]

    def __init__(self, row: ScheduleRow, person: dict[str, Any]) -> None:
        super().__init__()
        from studyapp.runner.executor import StopRequest

        self.row = row
        self.person = person
        self.stop = StopRequest()
        self.state = LiveState(trial_id=row.trial_id, method_code=row.method_code)
        self.result: Any = None
        self.error: str | None = None
        self.done = False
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
        yield Log(id="log", max_lines=200)
        yield Footer()

    def on_mount(self) -> None:
        self._motion_delay_s = self.app.study.protocol.spec.phases.motion_delay_s or 0.0
        self.app.trial_running = True
        self.app.active_stop = self.stop
        self.app.refresh_bindings()
        self.in_order = InOrder()
        self.throttle = EventThrottle(
            lambda batch: self.post_message(RunnerEvents(batch)), interval_s=DRAW_INTERVAL_S
        )
        self.app.set_event_sink(self.throttle)
        self.query_one(Log).write_line(f"trial {self.row.trial_id}: preflight (loading the method)…")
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
            log.write_line(line)
        self._draw()

    def on_trial_done(self, message: TrialDone) -> None:
        self.done = True
        self.result = message.result
        self.error = message.error
        self.app.set_event_sink(None)
        self.app.active_stop = None
        self.state.phase = "ended"
        log = self.query_one(Log)
        if message.error:
            what = "preflight failed" if message.preflight else "trial failed"
            log.write_line(f"{what}: {message.error}")
            self.notify(message.error, title=what, severity="error", timeout=10)
        elif message.result is not None:
            r = message.result
            ratio = f", dressing ratio {r.dressing_ratio:.2f}" if r.dressing_ratio is not None else ""
            committed = "SIMULATED outcome committed" if r.committed else "measure it now: press o"
            log.write_line(f"result: {r.termination_reason}{ratio}; {committed}")
        self._draw()
        self._draw_cue()
        self.app.trial_ended()
        self.refresh_bindings()

    # -- drawing (only what the state says; called per batch, <= ~2 Hz) ----------------------------------------
    def _show(self, widget_id: str, text: str, *, layout: bool = False) -> None:
        """Show ``text`` in a Static: nothing is redrawn when it did not change, and no layout pass unless asked
        (the view's Statics have fixed sizes; the status line's length changes only when the trial ends)."""
        if self._shown.get(widget_id) != text:
            self._shown[widget_id] = text
            self.query_one(f"#{widget_id}", Static).update(text, layout=layout)

    def _draw(self) -> None:
        s = self.state
        if self.done:
            if self.error:
                head = f"[b red]NOT RUN[/b red] · {self.error}"
            elif self.result is not None:
                head = f"[b]ENDED[/b] · {self.result.termination_reason.replace('_', ' ')}"
                if self.result.committed:
                    head += " · outcome [b]SIMULATED[/b], committed"
                else:
                    head += " · [b]awaiting outcome[/b]: press o"
            else:
                head = "[b]ENDED[/b]"
        elif self.stop.is_set():
            head = "[b red]STOPPING[/b red] · the robot halts in this cycle"
        else:
            head = f"[b]{s.phase.replace('_', ' ').upper()}[/b] · t {s.t_s:5.1f} s"
        running = not (self.done or self.stop.is_set())
        self._show(
            "status",
            f"Trial {self.row.trial_id} · method [b]{self.row.method_code}[/b] · {head}",
            layout=not running,
        )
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
        corr = CORRECTION_WORDS.get(s.correction or "", s.correction or "–")
        if s.correction_mm is not None:
            corr += f" {s.correction_mm:.1f} mm {s.correction_deg or 0.0:.1f}°"
        late = s.late_ticks if s.late_ticks is not None else "–"
        rates = f"loop {_hz(s.tick_hz)} · TA {_hz(s.fresh_correction_hz)} · chunk {_hz(s.chunk_hz)} Hz · late {late}"
        self._show("figures", f"stall {stall}\ncorrection {corr}\n{rates}")

    def _draw_cue(self) -> None:
        s = self.state
        cue = motion_cue(self.row.motion, s.phase, s.t_s, s.t_motion_s, self._motion_delay_s)
        self._show("cue-headline", cue.headline)
        self._show("cue-beat", cue.beat)
        self._show("cue-detail", cue.detail)

    # -- keys -------------------------------------------------------------------------------------------------
    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        # Hidden rather than greyed: while the robot moves the footer shows the stop key first and alone.
        if action == "stop":
            return not self.done
        if action == "close":
            return self.done
        if action == "outcome":
            return self.done and self.result is not None and not self.result.committed
        if action == "confirm":  # rig only (hidden in simulation); greyed once the trial ended
            if self._operator_confirms() is None:
                return False
            return None if self.done else True
        return True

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

    def action_stop(self) -> None:
        if self.done or self.stop.is_set():
            return
        self.stop.request()
        self.query_one(Log).write_line("STOP requested by the operator")
        self._draw()

    def action_escape(self) -> None:
        if self.done:
            self.action_close()
        else:
            self.action_stop()

    def action_close(self) -> None:
        if self.done:
            self.dismiss("closed")

    def action_outcome(self) -> None:
        if self.done:
            self.dismiss("outcome")


def _hz(value: float | None) -> str:
    return "–" if value is None else f"{value:.1f}"
