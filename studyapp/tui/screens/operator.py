"""Who is operating: asked once at start (and on ctrl+o); recorded as the actor of every change."""

from __future__ import annotations

from typing import ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Vertical
from textual.screen import ModalScreen
from textual.widgets import Input, Label, Static


class OperatorScreen(ModalScreen[str]):
    CSS_PATH = "forms.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "cancel", "Keep current", show=False)]

    def __init__(self, current: str = "") -> None:
        super().__init__()
        self.current = current

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog"):
            yield Static("Who is operating?", classes="title")
            yield Label("Your name or initials; every change you make is recorded under it.")
            yield Input(value=self.current, placeholder="e.g. JS", id="operator", max_length=40)
            yield Label("", id="error", classes="error")

    def on_input_submitted(self, event: Input.Submitted) -> None:
        name = event.value.strip()
        if not name:
            self.query_one("#error", Label).update(
                "a name or initials, please (it goes into the audit trail)"
            )
            return
        self.dismiss(name)

    def action_cancel(self) -> None:
        if self.current:
            self.dismiss(self.current)
