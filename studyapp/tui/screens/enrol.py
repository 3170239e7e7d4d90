"""The enrolment and withdrawal forms. Values are checked by `enrol` / `withdraw` themselves (one set of rules
for the CLI and the app); a refused value is shown next to its field, in the form's words, and nothing is
written. The forms fit 80x24: one line a field, each with its error line under it."""

from __future__ import annotations

from datetime import date
from typing import ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Input, Label, RadioButton, RadioSet, Select, Static

from studyapp.errors import FieldError
from studyapp.study.participants import HANDEDNESS, SEXES, ParticipantInfo, enrol, withdraw
from studyapp.tui.guard import describe
from studyapp.tui.widgets import StopBar

SEX_LABELS = {"f": "female", "m": "male", "x": "other / not stated"}
KINDS = {
    "real": "a person (consent recorded)",
    "virtual": "virtual (simulation)",
    "rehearsal": "rehearsal (virtual, outcomes by hand)",
}
# the field of the operation -> the widget whose error line shows it
FIELDS = {
    "sex": "sex",
    "height_cm": "height",
    "arm_length_cm": "arm",
    "handedness": "hand",
    "consent_form_version": "form",
    "consent_date": "date",
    "consent_obtained_by": "by",
}


def _field(label: str, widget, error_id: str) -> Vertical:
    return Vertical(
        Horizontal(Label(label, classes="field-label"), widget, classes="row"),
        Label("", id=f"{error_id}-error", classes="error field-error"),
        classes="field-block",
    )


class EnrolScreen(ModalScreen[str | None]):
    CSS_PATH = "forms.tcss"
    AUTO_FOCUS = "#sex"
    HELP_NAME = "enrolment"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "cancel", "Cancel"),
        Binding("ctrl+s", "submit", "Enrol"),
    ]

    def compose(self) -> ComposeResult:
        consent = self.app.study.protocol.spec.consent
        with Vertical(classes="dialog compact"):
            yield Static("Enrol the next participant", classes="title")
            kind = RadioSet(
                *[RadioButton(text, id=f"kind-{k}", value=k == "real") for k, text in KINDS.items()],
                id="kind",
            )
            yield kind
            yield _field("Sex", Select([(SEX_LABELS[s], s) for s in SEXES], id="sex", classes="field",
                                       prompt="choose", compact=True), "sex")  # fmt: skip
            yield _field(
                "Height (cm)",
                Input(id="height", type="number", classes="field", placeholder="50-250"),
                "height",
            )
            yield _field("Arm length (cm)", Input(id="arm", type="number", classes="field",
                                                  placeholder="hand to shoulder, 20-120"), "arm")  # fmt: skip
            yield _field("Handedness", Select([(h, h) for h in HANDEDNESS], id="hand", classes="field",
                                              prompt="not recorded", compact=True), "hand")  # fmt: skip
            yield _field(
                "Consent form",
                Input(consent.form_version if consent else "", id="form", classes="field"),
                "form",
            )
            yield _field("Consent date", Input(date.today().isoformat(), id="date", classes="field"), "date")
            yield _field("Consent by", Input(self.app.operator, id="by", classes="field"), "by")
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Cancel", id="cancel")
                yield Button("Enrol (ctrl+s)", id="submit", variant="primary")
        yield StopBar()

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.action_submit() if event.button.id == "submit" else self.action_cancel()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.action_submit()

    def _kind(self) -> str:
        pressed = self.query_one("#kind", RadioSet).pressed_button
        return "real" if pressed is None or pressed.id is None else pressed.id.removeprefix("kind-")

    def action_submit(self) -> None:
        for label in self.query(".error"):
            label.update("")
        kind = self._kind()
        try:
            sex = self.query_one("#sex", Select)
            if sex.is_blank():
                raise FieldError("sex", "choose the participant's sex")
            hand_select = self.query_one("#hand", Select)
            info = enrol(
                self.app.study,
                sex=str(sex.value),
                height_cm=self.query_one("#height", Input).value,
                arm_length_cm=self.query_one("#arm", Input).value,
                handedness=None if hand_select.is_blank() else str(hand_select.value),
                consent_form_version=self.query_one("#form", Input).value.strip() or None,
                consent_date=self.query_one("#date", Input).value.strip() or None,
                consent_obtained_by=self.query_one("#by", Input).value.strip() or None,
                simulated=kind == "virtual",
                rehearsal=kind == "rehearsal",
                actor=self.app.operator,
            )
        except FieldError as exc:
            widget = FIELDS.get(exc.field)
            if widget is None:
                self.query_one("#error", Label).update(f"not enrolled: {exc}")
            else:
                self.query_one(f"#{widget}-error", Label).update(str(exc))
                self.query_one(f"#{widget}").focus()
            return
        except Exception as exc:
            self.query_one("#error", Label).update(f"not enrolled: {describe(exc)}")
            return
        self.dismiss(info.pseudonym)

    def action_cancel(self) -> None:
        self.dismiss(None)


class WithdrawScreen(ModalScreen[bool]):
    CSS_PATH = "forms.tcss"
    AUTO_FOCUS = "#reason"
    BINDINGS: ClassVar[list[BindingType]] = [Binding("escape", "cancel", "Cancel")]

    def __init__(self, participant: ParticipantInfo) -> None:
        super().__init__()
        self.participant = participant

    def compose(self) -> ComposeResult:
        p = self.participant
        with Vertical(classes="dialog compact"):
            yield Static(f"Withdraw {p.pseudonym}", classes="title")
            yield Static(
                f"Withdrawal rule: the {p.trials_done} finished trial(s) are kept and stay in the analysis; "
                "no further attempt can be started; the slot is not refilled. A participant may withdraw at any "
                "time without giving a reason: record the operator's note of it.",
                classes="hint",
            )
            yield _field("Reason", Input(id="reason", classes="field", placeholder="required"), "reason")
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Cancel", id="cancel")
                yield Button("Withdraw", id="submit", variant="error")
        yield StopBar()

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self._submit() if event.button.id == "submit" else self.action_cancel()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self._submit()

    def _submit(self) -> None:
        try:
            withdraw(self.app.study, self.participant.pseudonym, self.query_one("#reason", Input).value,
                     actor=self.app.operator)  # fmt: skip
        except FieldError as exc:
            self.query_one("#reason-error", Label).update(str(exc))
            return
        except Exception as exc:
            self.query_one("#error", Label).update(f"not withdrawn: {describe(exc)}")
            return
        self.app.notify(f"{self.participant.pseudonym} withdrawn; finished trials kept", timeout=5)
        self.dismiss(True)

    def action_cancel(self) -> None:
        self.dismiss(False)
