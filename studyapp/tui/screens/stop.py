"""After an operator stop: why the robot was stopped, and (where the protocol asks) whether the stopped attempt counts
as the trial's result or the trial runs again (a new attempt; the stopped one is kept). One write through
``record_stop`` with the note; the audit trail keeps who, when and why. And a plain yes/no confirmation."""

from __future__ import annotations

from typing import ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Input, Label, RadioButton, RadioSet, Static

from studyapp.attempt import STOP_DECISIONS, STOP_REASONS
from studyapp.errors import FieldError
from studyapp.tui.guard import describe
from studyapp.tui.widgets import StopBar


class StopDialog(ModalScreen[str | None]):
    """Dismissed with the trial's status afterwards (completed, awaiting_outcome, pending), or None (later)."""

    CSS_PATH = "forms.tcss"
    AUTO_FOCUS = "#why"
    HELP_NAME = "the stop's explanation"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("ctrl+s", "save", "Save"),
        Binding("escape", "later", "Later"),
    ]

    def __init__(self, attempt_id: int, who: str) -> None:
        super().__init__()
        self.attempt_id = attempt_id
        self.who = who

    def compose(self) -> ComposeResult:
        rule = self.app.study.protocol.spec.trials.operator_stop
        self.ask = rule == "ask"
        with Vertical(classes="dialog compact"):
            yield Static(f"The robot was stopped: {self.who}", classes="title")
            yield Static("Why was it stopped?", classes="question")
            reasons = [RadioButton(text, id=f"why-{key}") for key, text in STOP_REASONS.items()]
            yield RadioSet(*reasons, id="why")
            yield Label("", id="why-error", classes="error")
            if self.ask:
                yield Static("The protocol asks: does it count?", classes="question")
                choices = [RadioButton(text, id=f"decision-{key}") for key, text in STOP_DECISIONS.items()]
                yield RadioSet(*choices, id="decision")
                yield Label("", id="decision-error", classes="error")
            else:
                yield Static(f"The protocol decides: {STOP_DECISIONS[rule]}.", classes="hint")
            yield Input(id="note", placeholder="note (optional), kept with the answer")
            with Horizontal(classes="buttons"):
                yield Button("Later (esc)", id="later")
                yield Button("Save (ctrl+s)", id="save", variant="primary")
        yield StopBar()

    def _chosen(self, set_id: str, prefix: str) -> str | None:
        pressed = self.query_one(f"#{set_id}", RadioSet).pressed_button
        return None if pressed is None or pressed.id is None else pressed.id.removeprefix(prefix)

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.action_save() if event.button.id == "save" else self.action_later()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.action_save()

    def action_save(self) -> None:
        from studyapp.study.attempts import record_stop

        for label in self.query(".error"):
            label.update("")
        why = self._chosen("why", "why-")
        decision = self._chosen("decision", "decision-") if self.ask else None
        try:
            if why is None:
                raise FieldError("why", "choose why the robot was stopped")
            if self.ask and decision is None:
                raise FieldError(
                    "decision", "choose whether the stopped attempt counts or the trial runs again"
                )
            now = record_stop(self.app.study, self.attempt_id, why=why, decision=decision,
                              note=self.query_one("#note", Input).value, actor=self.app.operator)  # fmt: skip
        except FieldError as exc:
            target = "#decision-error" if exc.field == "decision" else "#why-error"
            self.query_one(target, Label).update(str(exc))
            return
        except Exception as exc:
            self.query_one("#why-error", Label).update(f"not saved: {describe(exc)}")
            return
        self.app.notify(f"{self.who}: {STOP_REASONS[why]}; the trial is {now.replace('_', ' ')}", timeout=6)
        self.dismiss(now)

    def action_later(self) -> None:
        self.app.notify(
            f"{self.who} waits for the stop's explanation (the dashboard's next step; or `studyapp outcome stop`)",
            severity="warning",
            timeout=6,
        )
        self.dismiss(None)


class ConfirmScreen(ModalScreen[bool]):
    """A yes/no question with what answering yes does."""

    CSS_PATH = "forms.tcss"
    AUTO_FOCUS = "#no"
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "no", "No"), Binding("y", "yes", "Yes")]

    def __init__(self, title: str, text: str, yes: str) -> None:
        super().__init__()
        self.title_text, self.text, self.yes = title, text, yes

    def compose(self) -> ComposeResult:
        with Vertical(classes="dialog compact"):
            yield Static(self.title_text, classes="title")
            yield Static(self.text, classes="hint")
            with Horizontal(classes="buttons"):
                yield Button("No", id="no")
                yield Button(f"{self.yes} (y)", id="yes", variant="warning")
        yield StopBar()

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.dismiss(event.button.id == "yes")

    def action_yes(self) -> None:
        self.dismiss(True)

    def action_no(self) -> None:
        self.dismiss(False)
