"""A participant's session: the 28 trials (block, garment, motion, blinded code, status), the current trial's card,
the preflight checklist that gates the start key, and the doors to the live view, outcome entry and corrections.
Only blinded method codes are shown: the participant may see this screen."""

from __future__ import annotations

from typing import Any, ClassVar

from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal
from textual.screen import Screen
from textual.widgets import DataTable, Footer, Header, Static

from studyapp.overview import AttemptView, current_trial, participant_record, trial_attempts
from studyapp.study.schedule import ScheduleRow, schedule_rows
from studyapp.tui.guard import describe, guarded
from studyapp.tui.messages import PreflightChecked

CHECKS = ("backend", "checkpoint", "garment", "participant")
CHECK_LABELS = {
    "backend": "backend connected",
    "checkpoint": "checkpoint loaded",
    "garment": "garment on gripper",
    "participant": "participant ready",
}


def pretty(name: str) -> str:
    return name.replace("_", " ")


def outcome_text(a: AttemptView | None) -> str:
    if a is None:
        return "no attempt yet"
    if a.status != "completed":
        return f"attempt {a.attempt_id}: {pretty(a.status)}" + (
            f" ({pretty(a.termination_reason)})" if a.termination_reason else ""
        )
    flag = " [b][SIMULATED][/b]" if a.simulated or a.ratings_simulated else ""
    ratings = ", ".join(f"{pretty(k)} {v}" for k, v in sorted(a.ratings.items()))
    return (
        f"attempt {a.attempt_id}{flag}: covered {a.covered_arm_length_cm:.1f} cm, ratio {a.dressing_ratio:.2f}, "
        f"inserted {'yes' if a.insertion_success else 'no'}, {ratings}; ended {pretty(a.termination_reason or '?')}"
    )


class SessionScreen(Screen):
    CSS_PATH = "session.tcss"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("s", "start", "Start trial"),
        Binding("g", "tick('garment')", "Garment on"),
        Binding("y", "tick('participant')", "Ready"),
        Binding("c", "check", "Re-check", show=False),
        Binding("o", "outcome", "Outcome"),
        Binding("e", "correct", "Correct"),
        Binding("escape", "back", "Back"),
    ]

    def __init__(self, pseudonym: str) -> None:
        super().__init__()
        self.pseudonym = pseudonym
        self.rows: list[ScheduleRow] = []
        self.current: ScheduleRow | None = None
        self.checks: dict[str, bool | None] = {}
        self.check_notes: dict[str, str] = {}
        self._checked_trial: int | None = None
        self.refused: str | None = None  # the session may not run this participant here (not a tick to undo)

    def compose(self) -> ComposeResult:
        yield Header()
        yield Static(id="who")
        with Horizontal(id="top"):
            yield Static(id="card")
            yield Static(id="checklist")
        yield DataTable(id="schedule", cursor_type="row", zebra_stripes=True)
        yield Static(id="selected")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one(DataTable).add_columns(
            " ", "trial", "blk", "garment", "motion", "code", "status", "att"
        )

    def on_screen_resume(self) -> None:
        self.reload()

    # -- reading the store ------------------------------------------------------------------------------------
    @guarded
    def reload(self) -> None:
        study = self.app.study
        self.person = participant_record(study, self.pseudonym)
        self.rows = schedule_rows(study, self.pseudonym)
        self.current = None if self.person["withdrawn"] else current_trial(self.rows, self.pseudonym)
        p = self.person
        kind = "virtual" if p["simulated"] else f"consent v{p['consent_form_version']}"
        done = sum(r.status in ("completed", "skipped") for r in self.rows)
        self.query_one("#who", Static).update(
            f"[b]{p['pseudonym']}[/b] · sex {p['sex']} · {p['height_cm']:g} cm · arm {p['arm_length_cm']:g} cm"
            f" · {kind} · {done}/{len(self.rows)} done"
            + (f" · [b]WITHDRAWN[/b]: {p['withdrawal_reason']}" if p["withdrawn"] else "")
        )
        table = self.query_one(DataTable)
        keep = table.cursor_row
        table.clear()
        for r in self.rows:
            mark = "▶" if self.current is not None and r.trial_id == self.current.trial_id else ""
            table.add_row(mark, str(r.trial_id), str(r.block), r.garment, pretty(r.motion),
                          r.method_code, pretty(r.status), str(r.attempts), key=str(r.trial_id))  # fmt: skip
        if self.current is not None and self._checked_trial != self.current.trial_id:
            table.move_cursor(row=self.rows.index(self.current))
            self._new_checklist()
        elif self.rows:
            table.move_cursor(row=min(keep, len(self.rows) - 1))
        self._draw_card()
        self._draw_selected()
        self.refresh_bindings()

    def _new_checklist(self) -> None:
        """A fresh checklist for the current trial; backend and checkpoint are checked in the background."""
        assert self.current is not None
        self._checked_trial = self.current.trial_id
        self.refused = None
        simulated = self.app.simulated_backend
        self.checks = {
            "backend": None,
            "checkpoint": None,
            "garment": bool(simulated),
            "participant": bool(self.person["simulated"]),
        }
        self.check_notes = {
            "garment": "(sim)" if simulated else "[g]",
            "participant": "(virtual)" if self.person["simulated"] else "[y]",
        }
        if self.current.status == "pending":
            self.check_notes["backend"] = self.check_notes["checkpoint"] = "checking…"
            self._preflight(self.current.trial_id)

    @work(thread=True, exclusive=True, group="preflight", exit_on_error=False)
    def _preflight(self, trial_id: int) -> None:
        from studyapp.live import session_preflight
        from studyapp.runner.session import check_can_run

        try:
            # a real participant on a simulated backend (or a changed protocol file) is refused before anything
            check_can_run(self.app.study, self.pseudonym, simulated_backend=self.app.simulated_backend)
        except Exception as exc:
            self.post_message(PreflightChecked(trial_id, describe(exc), which="participant"))
            return
        try:
            session_preflight(self.app.trial_session(), trial_id)
        except Exception as exc:
            text = describe(exc)
            which = "checkpoint" if "checkpoint" in text or "not available" in text else "backend"
            self.post_message(PreflightChecked(trial_id, text, which=which))
            return
        self.post_message(PreflightChecked(trial_id, None))

    def on_preflight_checked(self, message: PreflightChecked) -> None:
        if message.trial_id != self._checked_trial:
            return
        for name in ("backend", "checkpoint"):
            self.checks[name] = True if message.error is None else None
            self.check_notes[name] = ""
        if message.error is not None and message.which is not None:
            self.checks[message.which] = False
            self.check_notes[message.which] = message.error
            self.refused = message.error if message.which == "participant" else None
        self._draw_card()
        self.refresh_bindings()

    # -- drawing ----------------------------------------------------------------------------------------------
    def _draw_card(self) -> None:
        card = self.query_one("#card", Static)
        checklist = self.query_one("#checklist", Static)
        r = self.current
        if r is None:
            card.update(
                "[b]No trial to run[/b]\n" + ("withdrawn" if self.person["withdrawn"] else "all trials done")
            )
            checklist.update("")
            return
        card.update(
            f"[b]Current trial {r.trial_id}[/b] (block {r.block}, {r.order} of 7)\n"
            f"garment  {r.garment}\nmotion   {pretty(r.motion)}\nmethod   [b]{r.method_code}[/b] (blinded)\n"
            f"status   {pretty(r.status)}" + (f", {r.attempts} attempt(s) so far" if r.attempts else "")
        )
        if r.status == "awaiting_outcome":
            checklist.update("[b]Waiting for the outcome[/b]\nmeasure the covered arm length and ask for the\n"
                             "ratings, then press [b]o[/b]")  # fmt: skip
            return
        lines = ["[b]Preflight[/b]" + ("  ready: press [b]s[/b]" if self.ready else "")]
        for name in CHECKS:
            state = self.checks.get(name)
            box = "[green]✓[/green]" if state else ("[red]✗[/red]" if state is False else "·")
            note = self.check_notes.get(name, "")
            lines.append(f"{box} {CHECK_LABELS[name]} {note}".rstrip())
        checklist.update("\n".join(lines))

    def _selected_row(self) -> ScheduleRow | None:
        table = self.query_one(DataTable)
        if not self.rows or table.cursor_row >= len(self.rows):
            return None
        return self.rows[table.cursor_row]

    def _selected_attempt(self) -> AttemptView | None:
        r = self._selected_row()
        if r is None or not r.attempts:
            return None
        attempts = trial_attempts(self.app.study, r.trial_id)
        accepted = [a for a in attempts if a.accepted]
        return accepted[-1] if accepted else attempts[-1]

    def _draw_selected(self) -> None:
        r = self._selected_row()
        text = "" if r is None else f"trial {r.trial_id}: {outcome_text(self._selected_attempt())}"
        self.query_one("#selected", Static).update(text)

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        self._draw_selected()
        self.refresh_bindings()

    # -- actions ----------------------------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return (
            self.current is not None
            and self.current.status == "pending"
            and all(self.checks.get(c) for c in CHECKS)
            and not self.refused
            and not self.app.trial_running
        )

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        if action == "start":
            return True if self.ready else None
        if action == "tick" or action == "check":
            return True if self.current is not None and self.current.status == "pending" else None
        if action == "outcome":
            return True if self._awaiting() is not None else None
        if action == "correct":
            a = self._selected_attempt() if self.rows else None
            return True if a is not None and a.status == "completed" else None
        return True

    def _awaiting(self) -> AttemptView | None:
        for r in [self._selected_row(), self.current]:
            if r is not None and r.status == "awaiting_outcome":
                waiting = [
                    a for a in trial_attempts(self.app.study, r.trial_id) if a.status == "awaiting_outcome"
                ]
                if waiting:
                    return waiting[-1]
        return None

    def action_tick(self, name: str) -> None:
        if name == "participant" and self.refused:
            self.notify(self.refused, title="cannot run this participant here", severity="warning")
            return
        self.checks[name] = not self.checks.get(name)
        self._draw_card()
        self.refresh_bindings()

    def action_check(self) -> None:
        self._checked_trial = None
        self.reload()

    @guarded
    def action_start(self) -> None:
        if not self.ready or self.current is None:
            return
        from studyapp.tui.screens.live import LiveTrialScreen

        self.app.push_screen(LiveTrialScreen(self.current, self.person), self._after_trial)

    def _after_trial(self, result: Any) -> None:
        self._checked_trial = None
        self.reload()
        if result == "outcome":
            self.action_outcome()

    @guarded
    def action_outcome(self) -> None:
        a = self._awaiting()
        if a is None:
            return
        from studyapp.tui.screens.outcome import OutcomeScreen

        row = next(r for r in self.rows if r.trial_id == a.trial_id)
        self.app.push_screen(OutcomeScreen(a, row, self.person))

    @guarded
    def action_correct(self) -> None:
        a = self._selected_attempt()
        if a is None or a.status != "completed":
            return
        from studyapp.tui.screens.outcome import CorrectionScreen

        self.app.push_screen(CorrectionScreen(a, self.person))

    def action_back(self) -> None:
        self.app.pop_screen()
