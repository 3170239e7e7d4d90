"""Outcome entry after a trial (covered arm length -> ratio, insertion, the protocol's ratings with their labelled
levels, a note), read back before it is committed with the note in one transaction; and later corrections of one
value with a reason, through the audit trail, each rating shown with its labels and its current level. Every
figure comes from the headless layer (the ratio from ``ratio_of``, the fields from ``editable_fields``)."""

from __future__ import annotations

from typing import Any, ClassVar

from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Button, DataTable, Input, Label, RadioButton, RadioSet, Select, Static

from studyapp.errors import FieldError
from studyapp.overview import AttemptView, attempt_audit
from studyapp.study.outcomes import edit_outcome, editable_fields, enter_outcome, level_text, ratio_of
from studyapp.study.participants import ParticipantInfo
from studyapp.study.schedule import ScheduleRow
from studyapp.tui.guard import describe
from studyapp.tui.widgets import StopBar


def _levels(id_: str, labels: list[str], title: str, current: int | None = None) -> Vertical:
    """A rating's six labelled levels (level 0 the best), the current one marked, under its name."""
    rs = RadioSet(
        *[RadioButton(f"{i} {label}", value=i == current) for i, label in enumerate(labels)], id=id_
    )
    return Vertical(Static(title, classes="question"), rs, classes="levels", id=f"{id_}-box")


def simulator_figures(study: Any, attempt_id: int) -> str | None:
    """What the simulator measured of a rehearsal's trial (its recording's summary), for comparison."""
    import json

    from studyapp.store.models import Attempt

    with study.read() as s:
        a = s.get(Attempt, attempt_id)
        if a is None or not a.simulated or a.recording_path is None:
            return None
        path = study.path / a.recording_path / "summary.json"
    try:
        summary = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    ratio = summary.get("dressing_ratio_gt")
    inserted = summary.get("inserted")
    if ratio is None:
        return None
    return f"the simulator measured ratio {ratio:.2f}, hand through {'yes' if inserted else 'no'}"


class OutcomeScreen(ModalScreen[bool]):
    CSS_PATH = "outcome.tcss"
    AUTO_FOCUS = "#covered"
    HELP_NAME = "outcome entry"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "cancel", "Cancel"),
        Binding("ctrl+s", "review", "Review"),
    ]

    def __init__(self, attempt: AttemptView, row: ScheduleRow, person: ParticipantInfo) -> None:
        super().__init__()
        self.attempt = attempt
        self.row = row
        self.person = person

    def compose(self) -> ComposeResult:
        spec = self.app.study.protocol.spec
        a, p = self.attempt, self.person
        with VerticalScroll(classes="dialog compact"):
            yield Static(
                f"Outcome of {p.pseudonym}'s trial {self.row.number} (attempt {a.number}, method "
                f"{self.row.method_code}) · arm {p.arm_length_cm:g} cm · ended "
                f"{(a.termination_reason or '?').replace('_', ' ')}",
                classes="title",
            )
            if p.rehearsal:
                figures = simulator_figures(self.app.study, a.attempt_id)
                yield Static(f"Rehearsal: {figures or 'no simulator figures kept'}", classes="hint")
            with Horizontal(classes="row"):
                yield Label("Covered arm (cm)", classes="field-label")
                yield Input(id="covered", type="number", classes="short", placeholder="measured")
                yield Label("ratio –", id="ratio", classes="ratio")
            yield Label("", id="covered-error", classes="error")
            with Horizontal(classes="row"):
                yield Label("Hand through?", classes="field-label")
                yield RadioSet(
                    RadioButton("yes", id="ins-yes"), RadioButton("no", id="ins-no"), id="inserted"
                )
            yield Label("", id="inserted-error", classes="error")
            with Horizontal(id="ratings"):
                for r in spec.ratings:
                    yield _levels(r.key, list(r.levels), f"{r.label} (0 = best)")
            yield Label("", id="ratings-error", classes="error")
            yield Input(id="notes", placeholder="notes (optional, kept with the outcome)")
            with Horizontal(classes="buttons"):
                yield Button("Cancel", id="cancel")
                yield Button("Review (ctrl+s)", id="review", variant="primary")
        yield StopBar()

    def on_input_changed(self, event: Input.Changed) -> None:
        if event.input.id == "covered":
            self.query_one("#ratio", Label).update(self._ratio_text())

    def _ratio_text(self) -> str:
        arm = self.person.arm_length_cm
        try:
            return f"ratio {ratio_of(self.query_one('#covered', Input).value, arm):.3f} of {arm:g} cm"
        except FieldError as exc:
            return f"[red]{exc}[/red]" if self.query_one("#covered", Input).value.strip() else "ratio –"

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.action_review() if event.button.id == "review" else self.action_cancel()

    def _values(self) -> dict[str, Any]:
        spec = self.app.study.protocol.spec
        covered = ratio_of(self.query_one("#covered", Input).value, self.person.arm_length_cm)
        ins = self.query_one("#inserted", RadioSet).pressed_button
        if ins is None:
            raise FieldError("inserted", "say whether the hand went through the opening (yes or no)")
        ratings = {}
        for r in spec.ratings:
            idx = self.query_one(f"#{r.key}", RadioSet).pressed_index
            if idx < 0:
                raise FieldError("ratings", f"choose a level of {r.label.lower()}")
            ratings[r.key] = idx
        return {
            "covered_arm_length_cm": covered * self.person.arm_length_cm,
            "insertion_success": ins.id == "ins-yes",
            "ratings": ratings,
            "notes": self.query_one("#notes", Input).value.strip(),
        }

    def action_review(self) -> None:
        for label in self.query(".error"):
            label.update("")
        try:
            values = self._values()
        except FieldError as exc:
            target = {"covered_arm_length_cm": "covered", "inserted": "inserted"}.get(exc.field, "ratings")
            self.query_one(f"#{target}-error", Label).update(str(exc))
            return
        self.app.push_screen(ReadBackScreen(self, values), self._reviewed)

    def _reviewed(self, committed: bool | None) -> None:
        if committed:
            self.dismiss(True)

    def commit(self, values: dict[str, Any]) -> float:
        """Called by the read-back: the one write, outcome and note together (nothing half-written)."""
        return enter_outcome(self.app.study, self.attempt.attempt_id, covered_arm_length_cm=values["covered_arm_length_cm"],
                             insertion_success=values["insertion_success"], ratings=values["ratings"],
                             note=values["notes"], actor=self.app.operator)  # fmt: skip

    def action_cancel(self) -> None:
        self.dismiss(False)


class ReadBackScreen(ModalScreen[bool]):
    """Read the values back to the participant/operator before they go into the store."""

    CSS_PATH = "outcome.tcss"
    AUTO_FOCUS = "#commit"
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
        arm = self.form.person.arm_length_cm
        lines = [
            f"covered arm length  {v['covered_arm_length_cm']:g} cm of {arm:g} cm "
            f"(ratio {ratio_of(v['covered_arm_length_cm'], arm):.3f})",
            f"hand through        {'yes' if v['insertion_success'] else 'no'}",
        ]
        for r in spec.ratings:
            lines.append(f"{r.label:<20}{level_text(spec, r.key, v['ratings'][r.key])}")
        if v["notes"]:
            lines.append(f"notes               {v['notes']}")
        with Vertical(classes="dialog"):
            yield Static("Read back before committing", classes="title")
            yield Static("\n".join(lines), id="readback")
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Change", id="back")
                yield Button("Commit (ctrl+s)", id="commit", variant="primary")
        yield StopBar()

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.action_commit() if event.button.id == "commit" else self.action_back()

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


class CorrectionScreen(ModalScreen[bool]):
    """Correct one recorded value of a finished attempt; the audit trail keeps who, when, old, new and why. A rating
    is corrected by choosing one of its labelled levels, its current one marked."""

    CSS_PATH = "outcome.tcss"
    AUTO_FOCUS = "#field"
    HELP_NAME = "corrections"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("escape", "cancel", "Close"),
        Binding("ctrl+s", "save", "Save"),
    ]

    def __init__(self, attempt: AttemptView, person: ParticipantInfo, row: ScheduleRow | None = None) -> None:
        super().__init__()
        self.attempt = attempt
        self.person = person
        self.row = row

    def compose(self) -> ComposeResult:
        a = self.attempt
        spec = self.app.study.protocol.spec
        flag = " [b][SIMULATED outcome][/b]" if a.simulated or a.ratings_simulated else ""
        trial = f"trial {self.row.number}" if self.row is not None else f"trial id {a.trial_id}"
        with VerticalScroll(classes="dialog compact"):
            yield Static(
                f"Correct {self.person.pseudonym}'s {trial}, attempt {a.number}{flag}", classes="title"
            )
            yield Select([(f.label, f.key) for f in editable_fields(spec)], id="field", prompt="which value")
            yield Static(id="current", classes="hint")
            yield Input(id="value", placeholder="new value")
            for r in spec.ratings:
                box = _levels(f"level-{r.key}", list(r.levels), f"{r.label} (0 = best)", a.ratings.get(r.key))
                box.display = False
                yield box
            yield Input(id="reason", placeholder="why it is changed (required)")
            yield Label("", id="error", classes="error")
            with Horizontal(classes="buttons"):
                yield Button("Close", id="cancel")
                yield Button("Save (ctrl+s)", id="save", variant="primary")
            yield Static("Changes of this attempt's outcome", classes="title")
            yield DataTable(id="audit", cursor_type="none")
        yield StopBar()

    def on_mount(self) -> None:
        self.query_one("#audit", DataTable).add_columns("who", "what", "old", "new", "why")
        self._load_audit()

    def _current(self, key: str) -> str:
        a, spec = self.attempt, self.app.study.protocol.spec
        if key == "covered_arm_length_cm":
            return f"{a.covered_arm_length_cm:g} cm" if a.covered_arm_length_cm is not None else "–"
        if key == "insertion_success":
            return "yes" if a.insertion_success else "no"
        if key == "termination_reason":
            return (a.termination_reason or "–").replace("_", " ")
        return level_text(spec, key, a.ratings.get(key))

    def on_select_changed(self, event: Select.Changed) -> None:
        key = None if event.select.is_blank() else str(event.value)
        fields = {f.key: f for f in editable_fields(self.app.study.protocol.spec)}
        rating = key is not None and key not in (
            "covered_arm_length_cm",
            "insertion_success",
            "termination_reason",
        )
        self.query_one("#value", Input).display = not rating
        for r in self.app.study.protocol.spec.ratings:
            self.query_one(f"#level-{r.key}-box").display = key == r.key
        self.query_one("#current", Static).update(
            ""
            if key is None
            else f"now: {self._current(key)}" + ("" if rating else f" · new value: {fields[key].hint}")
        )

    def _load_audit(self) -> None:
        table = self.query_one("#audit", DataTable)
        table.clear()
        for e in attempt_audit(self.app.study, self.attempt.attempt_id):
            table.add_row(e.actor, e.what, e.old_value, e.new_value, e.reason or "")

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.action_save() if event.button.id == "save" else self.action_cancel()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.action_save()

    def _new_value(self, key: str) -> str:
        for r in self.app.study.protocol.spec.ratings:
            if key == r.key:
                idx = self.query_one(f"#level-{r.key}", RadioSet).pressed_index
                if idx < 0:
                    raise FieldError("value", f"choose a level of {r.label.lower()}")
                return str(idx)
        return self.query_one("#value", Input).value.strip()

    def action_save(self) -> None:
        error = self.query_one("#error", Label)
        select = self.query_one("#field", Select)
        if select.is_blank():
            error.update("choose the value to correct")
            return
        key = str(select.value)
        try:
            old, new = edit_outcome(self.app.study, self.attempt.attempt_id, key, self._new_value(key),
                                    reason=self.query_one("#reason", Input).value, actor=self.app.operator)  # fmt: skip
        except Exception as exc:
            error.update(f"not changed: {describe(exc)}")
            return
        error.update("")
        label = next(f.label for f in editable_fields(self.app.study.protocol.spec) if f.key == key)
        self.app.notify(f"{label}: {old} -> {new} (audited)", timeout=6)
        self._load_audit()

    def action_cancel(self) -> None:
        self.dismiss(True)
