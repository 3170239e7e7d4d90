"""Participants: the pseudonymous registry (list), enrolment (a validated form) and withdrawal (with reason)."""

from __future__ import annotations

from typing import ClassVar

from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.screen import Screen
from textual.widgets import DataTable, Header, Static

from studyapp.study.participants import list_participants
from studyapp.tui.guard import describe
from studyapp.tui.screens.enrol import EnrolScreen, WithdrawScreen
from studyapp.tui.widgets import StopBar, StudyFooter


class ParticipantsScreen(Screen):
    CSS_PATH = "participants.tcss"
    HELP_NAME = "participants"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("a", "enrol", "Enrol"),
        Binding("w", "withdraw", "Withdraw"),
        Binding("enter", "open", "Session"),
    ]

    def compose(self) -> ComposeResult:
        yield Header()
        yield Static("Participants (pseudonymous; consent is recorded with each)", classes="screen-title")
        yield DataTable(id="people", cursor_type="row", zebra_stripes=True)
        yield Static(id="detail")
        yield StopBar()
        yield StudyFooter()

    def on_mount(self) -> None:
        t = self.query_one(DataTable)
        t.add_columns("id", "slot", "sex", "height", "arm", "hand", "consent", "trials", "status")

    def on_screen_resume(self) -> None:
        self.refresh_list()

    def refresh_list(self, select: str | None = None) -> None:
        self._read(select or self._selected())

    @work(thread=True, exclusive=True, group="participants", exit_on_error=False)
    def _read(self, keep: str | None) -> None:
        # read off the UI thread (a PostgreSQL study may be a network away); drawn when it comes back
        try:
            people = list_participants(self.app.study)
        except Exception as exc:
            self.app.call_from_thread(self.notify, describe(exc), severity="error")
            return
        self.app.call_from_thread(self._draw, people, keep)

    def _draw(self, people: list, keep: str | None) -> None:
        t = self.query_one(DataTable)
        t.clear()
        self.people = {p.pseudonym: p for p in people}
        for p in self.people.values():
            status = f"withdrawn: {p.withdrawal_reason}" if p.withdrawn else p.kind
            t.add_row(p.pseudonym, str(p.slot), p.sex, f"{p.height_cm:g}", f"{p.arm_length_cm:g}",
                      p.handedness or "-", "-" if p.simulated else "yes", f"{p.trials_done}/{p.trials_total}",
                      status, key=p.pseudonym)  # fmt: skip
        if keep in self.people:
            t.move_cursor(row=t.get_row_index(keep))
        n = len(self.people)
        self.query_one("#detail", Static).update(
            "Nobody enrolled yet: press [b]a[/b] to enrol the first participant." if not n
            else f"{n} enrolled. [b]enter[/b] opens the selected participant's session."
        )  # fmt: skip
        self.refresh_bindings()

    def _selected(self) -> str | None:
        t = self.query_one(DataTable)
        if t.row_count == 0:
            return None
        return t.coordinate_to_cell_key(t.cursor_coordinate).row_key.value

    def refusal(self, action: str, parameters: tuple[object, ...]) -> str | None:
        if action in ("withdraw", "open"):
            p = getattr(self, "people", {}).get(self._selected())
            if p is None:
                return "nobody is enrolled yet: enrol the first participant (a)"
            if action == "withdraw" and p.withdrawn:
                return f"{p.pseudonym} is withdrawn already"
        return None

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        return None if self.refusal(action, parameters) else True

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        self.refresh_bindings()

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        self.action_open()

    def action_enrol(self) -> None:
        self.app.push_screen(EnrolScreen(), self._enrolled)

    def _enrolled(self, pseudonym: str | None) -> None:
        if pseudonym:
            self.notify(f"enrolled {pseudonym}", timeout=5)
            self.refresh_list(select=pseudonym)

    def action_withdraw(self) -> None:
        p = self.people.get(self._selected() or "")
        if p is not None and not p.withdrawn:
            self.app.push_screen(WithdrawScreen(p), lambda done: self.refresh_list())

    def action_open(self) -> None:
        pseudonym = self._selected()
        if pseudonym:
            self.app.action_session(pseudonym)
