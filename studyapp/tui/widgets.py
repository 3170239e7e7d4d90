"""Widgets every screen shares. The stop bar: while anything can move the robot, each screen and dialog shows
that it is moving and which key stops it, so nothing the operator opens hides the stop state."""

from __future__ import annotations

from textual.widgets import Static


class StopBar(Static):
    """One line, docked at the bottom above the footer, shown while a trial runs or a demonstration is recorded.
    Its text is the app's ``stop_line`` (the live view keeps it current); hidden when nothing moves."""

    DEFAULT_CSS = """
    StopBar {
        dock: bottom;
        height: 1;
        width: 100%;
        background: $error;
        color: $text;
        text-style: bold;
        padding: 0 1;
        display: none;
    }
    StopBar.-moving {
        display: block;
    }
    """

    def on_mount(self) -> None:
        self.watch(self.app, "stop_line", self._show, init=True)

    def _show(self, line: str) -> None:
        self.set_class(bool(line), "-moving")
        self.update(line)
