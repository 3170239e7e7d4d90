"""The dashboard: the protocol (name, seed, hash), progress per participant and per blinded method code, safety
events, interrupted attempts, and the next thing to do. Read from the store each time it is shown."""

from __future__ import annotations

from typing import ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.screen import Screen
from textual.widgets import DataTable, Footer, Header, Static

from studyapp.overview import overview
from studyapp.tui.guard import guarded


class DashboardScreen(Screen):
    CSS_PATH = "dashboard.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("n", "next", "Do next"),
        Binding("f5", "refresh", "Refresh", show=False),
    ]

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
                with Vertical(id="events"):
                    yield Static(id="safety", classes="box")
                    yield Static(id="interrupted", classes="box")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#people", DataTable).add_columns("id", "done", "status")

    def on_screen_resume(self) -> None:
        self.action_refresh()

    @guarded
    def action_refresh(self) -> None:
        o = overview(self.app.study)
        self._next_participant = None
        self.query_one("#protocol", Static).update(
            f"[b]{o.study}[/b] · protocol [b]{o.protocol}[/b] · seed {o.seed} · {o.done}/{o.planned} trials done\n"
            f"sha256 {o.protocol_sha256}"
        )
        self.query_one("#next", Static).update(f"Next: {o.next_step}")
        people = self.query_one("#people", DataTable)
        people.clear()
        for p in o.participants:
            status = p.note or ("awaiting outcome" if p.awaiting_outcome else "")
            people.add_row(p.label, f"{p.done}/{p.planned}", status, key=p.label)
        if not o.participants:
            people.add_row("-", "-", "nobody enrolled yet")
        codes = self.query_one("#codes", DataTable)
        codes.clear(columns=True)
        codes.add_columns("code", *(m.label for m in o.methods))
        codes.add_row("done", *(f"{m.done}/{m.planned}" for m in o.methods))
        safety = [f"[b]Safety events: {len(o.safety_events)}[/b]"]
        for e in o.safety_events[-5:]:
            limit = f" (limit {e['limit']:g})" if e["limit"] is not None else ""
            safety.append(
                f"  {e['participant']} trial {e['trial_id']}: {e['kind']} at {e['t_s']:.1f} s{limit}"
            )
        self.query_one("#safety", Static).update("\n".join(safety))
        lines = [f"[b]Interrupted attempts: {len(o.interrupted)}[/b]"]
        for a in o.interrupted[-4:]:
            lines.append(f"attempt {a['attempt_id']}: {a['participant']} t{a['trial_id']} (runs again)")
        self.query_one("#interrupted", Static).update("\n".join(lines))

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        if event.data_table.id == "people" and event.row_key.value:
            self.app.action_session(str(event.row_key.value))

    @guarded
    def action_next(self) -> None:
        o = overview(self.app.study)
        if o.awaiting_outcome:
            self.app.action_session(o.awaiting_outcome[0]["participant"])
            return
        active = [p for p in o.participants if p.note != "withdrawn" and p.done < p.planned]
        if active:
            self.app.action_session(active[0].label)
        elif any(True for _ in o.participants) and o.done == o.planned:
            self.app.action_go("reports")
        else:
            self.app.action_enrol()
