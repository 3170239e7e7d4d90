"""F1: every key of the screen it was opened from (the app's keys included), and how a session goes."""

from __future__ import annotations

from typing import ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import VerticalScroll
from textual.screen import ModalScreen, Screen
from textual.widgets import DataTable, Static

FLOW = (
    "A day's session: Participants (p) -> enrol (a) -> enter opens the session -> the preflight checklist "
    "(g garment on, y participant ready) -> s starts the trial -> space stops it at any moment -> o enters "
    "the outcome, read back before commit -> e corrects a value later (with a reason, audited). "
    "Demonstrations and training (t): n records on the simulated robot (keyboard w/s a/d r/f move, u/o i/k j/l "
    "turn; space done, x drop, e re-record, esc stop), g trains in a background process, c cancels, b bundles. "
    "ctrl+p opens the command palette. Every action has a CLI equivalent (studyapp --help)."
)


class HelpScreen(ModalScreen[None]):
    CSS_PATH = "forms.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape,f1,q", "close", "Close")]

    def __init__(self, under: Screen) -> None:
        super().__init__()
        self.under = under

    def compose(self) -> ComposeResult:
        with VerticalScroll(classes="dialog"):
            yield Static(f"Keys of {type(self.under).__name__.removesuffix('Screen')}", classes="title")
            yield DataTable(id="keys", cursor_type="none", zebra_stripes=True)
            yield Static(FLOW, classes="hint")

    def on_mount(self) -> None:
        table = self.query_one(DataTable)
        table.add_columns("key", "does", "now")
        seen = set()
        # this screen's keys first, then the app's, then the widgets' own (scrolling, focus)
        order = {self.under: 0, self.app: 1}
        bindings = sorted(self.under.active_bindings.values(), key=lambda a: order.get(a.node, 2))
        for active in bindings:
            b = active.binding
            if b.action in seen:
                continue
            seen.add(b.action)
            label = b.description or b.action.replace("_", " ")
            table.add_row(self.app.get_key_display(b), label, "" if active.enabled else "(not now)")
        table.add_row("ctrl+p", "command palette", "")

    def action_close(self) -> None:
        self.dismiss(None)
