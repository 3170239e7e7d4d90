"""Outcome entry after a trial (covered arm length -> ratio, insertion, the two six-level ratings, notes), read back
before it is committed; and later corrections of one value with a reason, through the audit trail."""

from __future__ import annotations

from typing import Any, ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Button, DataTable, Input, Label, RadioButton, RadioSet, Select, Static

from studyapp.errors import UserError
from studyapp.overview import AttemptView, attempt_audit
from studyapp.study.outcomes import edit_outcome, editable_fields, enter_outcome
from studyapp.study.schedule import ScheduleRow
from studyapp.tui.guard import describe


def _radio(id_: str, labels: list[str], title: str) -> RadioSet:
    rs = RadioSet(*[RadioButton(f"{i} {label}") for i, label in enumerate(labels)], id=id_)
    rs.border_title = title
    return rs


class OutcomeScreen(ModalScreen[bool]):
    CSS_PATH = "outcome.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "cancel", "Cancel"),
        Binding("ctrl+s", "review", "Review"),
    ]

    def __init__(self, attempt: AttemptView, row: ScheduleRow, person: dict[str, Any]) -> None:
        super().__init__()
        self.attempt = attempt
        self.row = row
        self.person = person

    def compose(self) -> ComposeResult:
        spec = self.app.study.protocol.spec
        with VerticalScroll(classes="dialog"):
            yield Static(
                f"Outcome of trial {self.row.trial_id} (attempt {self.attempt.attempt_id}, method "
                f"{self.row.method_code}) · {self.person['pseudonym']}, arm {self.person['arm_length_cm']:g} cm"
                f" · ended {self.attempt.termination_reason or '?'}",
                classes="title",
            )
            with Horizontal(classes="row"):
                yield Label("Covered arm (cm)", classes="field-label")
                yield Input(id="covered", type="number", classes="short", placeholder="measured")
                yield Label("ratio –", id="ratio", classes="ratio")
            insertion = RadioSet(
                RadioButton("yes", id="ins-yes"), RadioButton("no", id="ins-no"), id="inserted"
            )
            insertion.border_title = "Hand through the opening?"
            yield insertion
            with Horizontal(id="ratings"):
                for r in spec.ratings:
                    yield _radio(r.key, list(r.levels), r.label)
            yield Input(id="notes", placeholder="notes (optional)")
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Cancel", id="cancel")
                yield Button("Review", id="review", variant="primary")

    def on_input_changed(self, event: Input.Changed) -> None:
        if event.input.id == "covered":
            self.query_one("#ratio", Label).update(self._ratio_text())

    def _ratio_text(self) -> str:
        try:
            covered = float(self.query_one("#covered", Input).value)
        except ValueError:
            return "ratio –"
        return f"ratio {covered / self.person['arm_length_cm']:.3f} of {self.person['arm_length_cm']:g} cm"

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "review":
            self.action_review()
        else:
            self.action_cancel()

    def _values(self) -> dict[str, Any]:
        text = self.query_one("#covered", Input).value.strip()
        try:
            covered = float(text)
        except ValueError:
            raise UserError(f"covered arm length must be a number in cm, got {text!r}") from None
        ins = self.query_one("#inserted", RadioSet).pressed_button
        if ins is None:
            raise UserError("say whether the hand went through the opening (yes or no)")
        ratings = {}
        for r in self.app.study.protocol.spec.ratings:
            idx = self.query_one(f"#{r.key}", RadioSet).pressed_index
            if idx < 0:
                raise UserError(f"choose a level of {r.label.lower()}")
            ratings[r.key] = idx
        return {
            "covered_arm_length_cm": covered,
            "insertion_success": ins.id == "ins-yes",
            "ratings": ratings,
            "notes": self.query_one("#notes", Input).value.strip(),
        }

    def action_review(self) -> None:
        try:
            values = self._values()
        except UserError as exc:
            self.query_one("#error", Label).update(str(exc))
            return
        self.app.push_screen(ReadBackScreen(self, values), self._reviewed)

    def _reviewed(self, committed: bool | None) -> None:
        if committed:
            self.dismiss(True)

    def commit(self, values: dict[str, Any]) -> float:
        """Called by the read-back: the one write (enter_outcome validates everything; nothing half-written)."""
        study, actor = self.app.study, self.app.operator
        return enter_outcome(study, self.attempt.attempt_id, covered_arm_length_cm=values["covered_arm_length_cm"],
                             insertion_success=values["insertion_success"], ratings=values["ratings"],
                             note=values["notes"], actor=actor)  # fmt: skip

    def action_cancel(self) -> None:
        self.dismiss(False)


class ReadBackScreen(ModalScreen[bool]):
    """Read the values back to the participant/operator before they go into the store."""

    CSS_PATH = "outcome.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "back", "Change"),
        Binding("ctrl+s", "commit", "Commit"),
    ]

    def __init__(self, form: OutcomeScreen, values: dict[str, Any]) -> None:
        super().__init__()
        self.form = form
        self.values = values

    def compose(self) -> ComposeResult:
        v = self.values
        spec = self.app.study.protocol.spec
        arm = self.form.person["arm_length_cm"]
        lines = [
            f"covered arm length  {v['covered_arm_length_cm']:g} cm of {arm:g} cm "
            f"(ratio {v['covered_arm_length_cm'] / arm:.3f})",
            f"hand through        {'yes' if v['insertion_success'] else 'no'}",
        ]
        for r in spec.ratings:
            level = v["ratings"][r.key]
            lines.append(f"{r.label:<20}{level} = {r.levels[level]}")
        if v["notes"]:
            lines.append(f"notes               {v['notes']}")
        with Vertical(classes="dialog"):
            yield Static("Read back before committing", classes="title")
            yield Static("\n".join(lines), id="readback")
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Change", id="back")
                yield Button("Commit", id="commit", variant="primary")

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "commit":
            self.action_commit()
        else:
            self.action_back()

    def action_commit(self) -> None:
        try:
            ratio = self.form.commit(self.values)
        except Exception as exc:
            self.query_one("#error", Label).update(f"not committed: {describe(exc)}")
            return
        self.app.notify(f"outcome committed: dressing ratio {ratio:.3f}", timeout=5)
        self.dismiss(True)

    def action_back(self) -> None:
        self.dismiss(False)


FIELD_LABELS = {
    "covered_arm_length_cm": "covered arm length (cm)",
    "insertion_success": "insertion (yes/no)",
    "freedom_of_movement": "freedom of movement (level 0-5)",
    "comfort": "comfort (level 0-5)",
    "termination_reason": "termination reason",
}


class CorrectionScreen(ModalScreen[bool]):
    """Correct one recorded value of a finished attempt; the audit trail keeps who, when, old, new and why."""

    CSS_PATH = "outcome.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "cancel", "Close"),
        Binding("ctrl+s", "save", "Save"),
    ]

    def __init__(self, attempt: AttemptView, person: dict[str, Any]) -> None:
        super().__init__()
        self.attempt = attempt
        self.person = person

    def compose(self) -> ComposeResult:
        a = self.attempt
        flag = " [b][SIMULATED outcome][/b]" if a.simulated or a.ratings_simulated else ""
        with VerticalScroll(classes="dialog"):
            yield Static(f"Correct attempt {a.attempt_id} (trial {a.trial_id}){flag}", classes="title")
            yield Select([(f.label, f.key) for f in editable_fields(self.app.study.protocol.spec)], id="field",
                         prompt="which value")  # fmt: skip
            yield Input(id="value", placeholder="new value")
            yield Input(id="reason", placeholder="why it is changed (required)")
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Close", id="cancel")
                yield Button("Save", id="save", variant="primary")
            yield Static("Audit trail of this attempt", classes="title")
            yield DataTable(id="audit", cursor_type="none")

    def on_mount(self) -> None:
        self.query_one("#audit", DataTable).add_columns("who", "what", "old", "new", "why")
        self._load_audit()

    def _load_audit(self) -> None:
        table = self.query_one("#audit", DataTable)
        table.clear()
        for e in attempt_audit(self.app.study, self.attempt.attempt_id):
            if e.action == "update":
                table.add_row(e.actor, f"{e.table_name}.{e.field}", e.old_value or "", e.new_value or "",
                              e.reason or "")  # fmt: skip

    def on_button_pressed(self, event: Button.Pressed) -> None:
        if event.button.id == "save":
            self.action_save()
        else:
            self.action_cancel()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.action_save()

    def action_save(self) -> None:
        error = self.query_one("#error", Label)
        field = self.query_one("#field", Select).value
        if self.query_one("#field", Select).is_blank():
            error.update("choose the value to correct")
            return
        try:
            old, new = edit_outcome(self.app.study, self.attempt.attempt_id, str(field),
                                    self.query_one("#value", Input).value.strip(),
                                    reason=self.query_one("#reason", Input).value, actor=self.app.operator)  # fmt: skip
        except Exception as exc:
            error.update(f"not changed: {describe(exc)}")
            return
        error.update("")
        self.app.notify(f"attempt {self.attempt.attempt_id}: {field} {old} -> {new} (audited)", timeout=6)
        self._load_audit()

    def action_cancel(self) -> None:
        self.dismiss(True)
