"""The dashboard: the protocol (name, seed, hash), progress per participant and per blinded method code, what needs
attention (operator stops waiting for their explanation, outcomes to enter, safety events, interrupted attempts,
trials whose loop missed the protocol's rates), and the next thing to do, decided once (studyapp.overview's
``next_step``: the text shown and the ``n`` key follow it). Read from the store in a worker thread."""

from __future__ import annotations

from typing import Any, ClassVar

from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.message import Message
from textual.screen import Screen
from textual.widgets import DataTable, Header, Static

from studyapp.overview import Overview, overview
from studyapp.tui.guard import describe
from studyapp.tui.widgets import StopBar, StudyFooter


class OverviewRead(Message):
    def __init__(self, o: Overview | None, error: str | None = None) -> None:
        super().__init__()
        self.overview, self.error = o, error


class DashboardScreen(Screen):
    CSS_PATH = "dashboard.tcss"
    HELP_NAME = "the dashboard"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("n", "next", "Do next"),
        Binding("v", "replay", "Replay"),
        Binding("f5", "refresh", "Refresh", show=False),
    ]

    def __init__(self) -> None:
        super().__init__()
        self.o: Overview | None = None
        self.attention: list[tuple[str, Any]] = []  # (kind, attempt ref) per row of the attention table

    def compose(self) -> ComposeResult:
        yield Header()
        with VerticalScroll():
            yield Static(id="protocol")
            yield Static(id="next", classes="next")
            with Vertical(classes="box"):
                yield Static("Trials done / planned by blinded method code", classes="box-title")
                yield DataTable(id="codes", cursor_type="none", show_cursor=False)
            with Horizontal(id="tables"):
                with Vertical(classes="box"):
                    yield Static("Participants (enter: session)", classes="box-title")
                    yield DataTable(id="people", cursor_type="row", zebra_stripes=True)
                with Vertical(classes="box", id="events"):
                    yield Static(id="attention-title", classes="box-title")
                    yield DataTable(id="attention", cursor_type="row", zebra_stripes=True)
        yield StopBar()
        yield StudyFooter()

    def on_mount(self) -> None:
        self.query_one("#people", DataTable).add_columns("id", "done", "status")
        self.query_one("#attention", DataTable).add_columns("what", "trial", "detail")

    def on_screen_resume(self) -> None:
        self.action_refresh()

    def action_refresh(self) -> None:
        self._read()

    @work(thread=True, exclusive=True, group="overview", exit_on_error=False)
    def _read(self) -> None:
        try:
            self.post_message(OverviewRead(overview(self.app.study)))
        except Exception as exc:
            self.post_message(OverviewRead(None, describe(exc)))

    def on_overview_read(self, message: OverviewRead) -> None:
        if message.overview is None:
            self.notify(message.error or "the study could not be read", severity="error", timeout=8)
            return
        self.o = o = message.overview
        self.query_one("#protocol", Static).update(
            f"[b]{o.study}[/b] · protocol [b]{o.protocol}[/b] · seed {o.seed} · {o.done}/{o.planned} trials done"
            + (" · [b]blinded[/b]" if self.app.blinded else "")
            + f"\nsha256 {o.protocol_sha256}"
        )
        self.query_one("#next", Static).update(f"Next (n): {o.next_step.text}")
        people = self.query_one("#people", DataTable)
        people.clear()
        for p in o.participants:
            status = p.note or ""
            if p.awaiting_outcome:
                status = (status + ", " if status else "") + "waiting for you"
            people.add_row(p.label, f"{p.done}/{p.planned}", status, key=p.label)
        if not o.participants:
            people.add_row("-", "-", "nobody enrolled yet")
        codes = self.query_one("#codes", DataTable)
        codes.clear(columns=True)
        codes.add_columns("code", *(m.label for m in o.methods))
        codes.add_row("done", *(f"{m.done}/{m.planned}" for m in o.methods))
        self._draw_attention(o)
        self.refresh_bindings()

    def _draw_attention(self, o: Overview) -> None:
        rows: list[tuple[str, Any, str]] = []
        rows += [("stopped", a, "say why; counts or again (w)") for a in o.stopped]
        rows += [("outcome", a, "enter the measured outcome") for a in o.awaiting_outcome]
        for e in o.safety_events:
            limit = f" (limit {e.limit:g})" if e.limit is not None else ""
            value = f" {e.value:.1f}" if e.value is not None else ""
            rows.append(("safety", e, f"{e.kind.replace('_', ' ')}{value}{limit} at {e.t_s:.1f} s"))
        for a in o.interrupted:
            rows.append(
                (
                    "interrupted",
                    a,
                    "runs again"
                    if a.trial_status == "pending"
                    else f"trial {a.trial_status.replace('_', ' ')}",
                )
            )
        rows += [("timing", a, "loop missed the protocol's rates") for a in o.timing_degraded]
        table = self.query_one("#attention", DataTable)
        table.clear()
        self.attention = [(kind, ref) for kind, ref, _ in rows]
        for kind, ref, detail in rows:
            table.add_row(kind, f"{ref.participant} {ref.trial_number}.{ref.attempt_number}", detail)
        self.query_one("#attention-title", Static).update(
            f"Needs attention: {len(rows)}" + (" (v replays the selected one)" if rows else "")
        )

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        if event.data_table.id == "people" and event.row_key.value and event.row_key.value != "-":
            self.app.action_session(str(event.row_key.value))
        elif event.data_table.id == "attention":
            self.action_replay()

    def refusal(self, action: str, parameters: tuple[object, ...]) -> str | None:
        if self.o is None:
            return "the study is still being read"
        if action == "replay":
            return None if self.attention else "nothing to replay: no event needs attention"
        if (
            action == "next"
            and self.o.next_step.kind in ("run", "enter_outcome", "decide_stop")
            and self.app.trial_running
        ):
            return "a trial is running: its live view is under Participants (p)"
        return None

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        why = self.refusal(action, parameters)
        if why is not None and action == "replay":
            return False  # hidden while nothing needs attention; pressed anyway, it says why
        return None if why else True

    def action_next(self) -> None:
        if self.o is None:
            return
        step = self.o.next_step
        if step.kind in ("run", "enter_outcome", "decide_stop") and step.participant:
            self.app.action_session(step.participant)
        elif step.kind == "enrol":
            self.app.action_enrol()
        else:
            self.app.action_go("reports")

    def action_replay(self) -> None:
        table = self.query_one("#attention", DataTable)
        if not self.attention or table.cursor_row >= len(self.attention):
            return
        _, ref = self.attention[table.cursor_row]
        from studyapp.replay import attempt_info

        try:
            ids = list(attempt_info(self.app.study, ref.attempt_id).trial_attempt_ids)
        except Exception as exc:
            self.notify(describe(exc), severity="error")
            return
        self.app.action_replay(ids)
