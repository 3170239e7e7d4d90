"""F1: the keys of the screen it was opened from and the app's own keys, each with why it cannot act now where it
cannot, and how a session goes. Textual's own keys (scrolling, copying, focus) are not listed: they are the
widgets', not the study's."""

from __future__ import annotations

from typing import ClassVar

from rich.table import Table
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import VerticalScroll
from textual.screen import ModalScreen, Screen
from textual.widgets import Static

from studyapp.tui.widgets import StopBar

FLOW = (
    "A day's session: Participants (p) -> enrol (a) -> enter opens the session -> the preflight checklist "
    "(g garment on, y participant ready) -> s starts the trial -> F2 (or space outside a text field) stops it at "
    "any moment; then say why, and whether it counts -> o enters the outcome, read back before commit -> e "
    "corrects a value later (with a reason, audited) -> v replays a trial. The app's stop is a software stop "
    "beside the rig's hardware emergency stop, never instead of it: keep the hardware stop within reach. "
    "ctrl+p opens the command palette. Every action has a CLI equivalent (studyapp --help)."
)


def own_bindings(node: object) -> list[Binding]:
    """The bindings a class of this app declares itself (not Textual's, nor the widgets')."""
    out: list[Binding] = []
    for cls in type(node).__mro__:
        if cls.__module__.startswith("studyapp."):
            out += [b for b in cls.__dict__.get("BINDINGS", []) if isinstance(b, Binding)]
    return out


class HelpScreen(ModalScreen[None]):
    CSS_PATH = "forms.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape,f1,q", "close", "Close")]

    def __init__(self, under: Screen) -> None:
        super().__init__()
        self.under = under

    def compose(self) -> ComposeResult:
        name = getattr(self.under, "HELP_NAME", type(self.under).__name__.removesuffix("Screen"))
        with VerticalScroll(classes="dialog"):
            yield Static(f"Keys of {name}", classes="title")
            yield Static(id="keys")
            yield Static(FLOW, classes="hint")
        yield StopBar()

    def on_mount(self) -> None:
        # a Rich table: long reasons wrap inside their column instead of being cut
        table = Table(box=None, expand=True, show_edge=False, pad_edge=False)
        table.add_column("key", no_wrap=True, style="bold")
        table.add_column("does", ratio=2)
        table.add_column("now", ratio=3, style="yellow")
        seen: set[str] = set()
        for node in (self.under, self.app):
            for b in own_bindings(node):
                if b.action in seen or b.action == "stop_robot_space":
                    continue
                seen.add(b.action)
                why = self.app.refusal_of(node, b.action)  # type: ignore[attr-defined]
                keys = ", ".join(self.app.get_key_display(Binding(k.strip(), "")) for k in b.key.split(","))
                label = b.description or b.action.replace("_", " ")
                if b.action == "stop_robot":
                    keys, label = f"{keys}, space", "STOP the robot (space: where no text field has focus)"
                table.add_row(keys, label, self.app.blind(why) if why else "")
        table.add_row("ctrl+p", "command palette", "")
        self.query_one("#keys", Static).update(table)

    def action_close(self) -> None:
        self.dismiss(None)
