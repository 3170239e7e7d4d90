"""The enrolment and withdrawal forms. Values are checked by `enrol` / `withdraw` themselves (one set of rules
for the CLI and the app); a refused value is shown in the form with the reason and nothing is written."""

from __future__ import annotations

from datetime import date
from typing import ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Button, Checkbox, Input, Label, Select, Static

from studyapp.study.participants import HANDEDNESS, SEXES, ParticipantInfo, enrol, withdraw
from studyapp.tui.guard import describe

SEX_LABELS = {"f": "female", "m": "male", "x": "other / not stated"}


def _field(label: str, widget) -> Horizontal:
    return Horizontal(Label(label, classes="field-label"), widget, classes="row")


class EnrolScreen(ModalScreen[str | None]):
    CSS_PATH = "forms.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "cancel", "Cancel"),
        Binding("ctrl+s", "submit", "Enrol"),
    ]

    def compose(self) -> ComposeResult:
        consent = self.app.study.protocol.spec.consent
        with VerticalScroll(classes="dialog"):
            yield Static("Enrol the next participant", classes="title")
            yield _field("Sex", Select([(SEX_LABELS[s], s) for s in SEXES], id="sex", classes="field",
                                       prompt="choose"))  # fmt: skip
            yield _field(
                "Height (cm)", Input(id="height", type="number", classes="field", placeholder="50-250")
            )
            yield _field("Arm length (cm)", Input(id="arm", type="number", classes="field",
                                                  placeholder="hand to shoulder, 20-120"))  # fmt: skip
            yield _field("Handedness", Select([(h, h) for h in HANDEDNESS], id="hand", classes="field",
                                              prompt="not recorded"))  # fmt: skip
            yield _field("Consent form version", Input(consent.form_version if consent else "", id="form",
                                                       classes="field"))  # fmt: skip
            yield _field("Consent date", Input(date.today().isoformat(), id="date", classes="field"))
            yield _field("Consent obtained by", Input(self.app.operator, id="by", classes="field"))
            yield Checkbox("virtual participant (simulation only; no consent)", id="virtual")
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Cancel", id="cancel")
                yield Button("Enrol", id="submit", variant="primary")

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "submit":
            self.action_submit()
        else:
            self.action_cancel()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.action_submit()

    def _number(self, widget_id: str, name: str) -> float:
        from studyapp.errors import UserError

        text = self.query_one(f"#{widget_id}", Input).value.strip()
        try:
            return float(text)
        except ValueError:
            raise UserError(f"{name} must be a number in cm, got {text!r}") from None

    def action_submit(self) -> None:
        from studyapp.errors import UserError

        error = self.query_one("#error", Label)
        try:
            sex = self.query_one("#sex", Select).value
            if self.query_one("#sex", Select).is_blank():
                raise UserError("choose the participant's sex (f, m or x)")
            hand_select = self.query_one("#hand", Select)
            hand = None if hand_select.is_blank() else str(hand_select.value)
            info = enrol(
                self.app.study,
                sex=str(sex),
                height_cm=self._number("height", "height"),
                arm_length_cm=self._number("arm", "arm length"),
                handedness=hand,
                consent_form_version=self.query_one("#form", Input).value.strip() or None,
                consent_date=self.query_one("#date", Input).value.strip() or None,
                consent_obtained_by=self.query_one("#by", Input).value.strip() or None,
                simulated=self.query_one("#virtual", Checkbox).value,
                actor=self.app.operator,
            )
        except Exception as exc:
            error.update(f"not enrolled: {describe(exc)}")
            return
        self.dismiss(info.pseudonym)

    def action_cancel(self) -> None:
        self.dismiss(None)


class WithdrawScreen(ModalScreen[bool]):
    CSS_PATH = "forms.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "cancel", "Cancel")]

    def __init__(self, participant: ParticipantInfo) -> None:
        super().__init__()
        self.participant = participant

    def compose(self) -> ComposeResult:
        p = self.participant
        with Vertical(classes="dialog"):
            yield Static(f"Withdraw {p.pseudonym}", classes="title")
            yield Static(
                f"Withdrawal rule: the {p.trials_done} finished trial(s) are kept and stay in the analysis; "
                "no further attempt can be started; the slot is not refilled. A participant may withdraw at any "
                "time without giving a reason: record the operator's note of it.",
                classes="hint",
            )
            yield _field("Reason", Input(id="reason", classes="field", placeholder="required"))
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Cancel", id="cancel")
                yield Button("Withdraw", id="submit", variant="error")

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "submit":
            self._submit()
        else:
            self.action_cancel()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self._submit()

    def _submit(self) -> None:
        try:
            withdraw(self.app.study, self.participant.pseudonym, self.query_one("#reason", Input).value,
                     actor=self.app.operator)  # fmt: skip
        except Exception as exc:
            self.query_one("#error", Label).update(f"not withdrawn: {describe(exc)}")
            return
        self.app.notify(f"{self.participant.pseudonym} withdrawn; finished trials kept", timeout=5)
        self.dismiss(True)

    def action_cancel(self) -> None:
        self.dismiss(False)
