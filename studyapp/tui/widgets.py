"""Widgets every screen shares. The stop bar: while anything can move the robot, each screen and dialog shows
that it is moving and which key stops it, so nothing the operator opens hides the stop state."""

from __future__ import annotations

from itertools import groupby
from typing import Any

from textual.app import ComposeResult
from textual.widgets import Footer, Static
from textual.widgets._footer import FooterKey, FooterLabel, KeyGroup


class StopBar(Static):
    """One line, docked at the bottom above the footer, shown while a trial runs or a demonstration is recorded.
    Its text is the app's ``stop_line`` (the live view keeps it current); hidden when nothing moves."""

    DEFAULT_CSS = """
    StopBar {
        dock: bottom;
        offset-y: -1;  /* above the footer, which is docked at the bottom too */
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


class StudyFooter(Footer):
    """The footer, with the stop first and the app's keys last, in compact style so that the keys that matter fit
    80 columns (Textual's own footer lists the app's keys after the screen's, where 80 columns cut them off)."""

    def __init__(self) -> None:
        super().__init__(compact=True, show_command_palette=False)

    def compose(self) -> ComposeResult:
        if not self._bindings_ready:
            return
        app = self.app
        shown = [a for a in self.screen.active_bindings.values() if a.binding.show]
        shown.sort(key=lambda a: (a.binding.action != "stop_robot", a.node is app))
        by_action: dict[str, Any] = {}
        for a in shown:
            by_action.setdefault(a.binding.action, a)
        for group, members in groupby(by_action.values(), lambda a: a.binding.group):
            members = list(members)
            if group is not None and len(members) > 1:
                with KeyGroup(classes="-compact"):
                    for a in members:
                        yield FooterKey(a.binding.key, app.get_key_display(a.binding), "", a.binding.action,
                                        disabled=not a.enabled, classes="-grouped").data_bind(compact=Footer.compact)  # fmt: skip
                yield FooterLabel(group.description)
                continue
            for a in members:
                yield FooterKey(a.binding.key, app.get_key_display(a.binding), a.binding.description,
                                a.binding.action, disabled=not a.enabled).data_bind(compact=Footer.compact)  # fmt: skip
