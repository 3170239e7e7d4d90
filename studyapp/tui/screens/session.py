"""A participant's session: their trials (numbered in their schedule: block, garment, motion, blinded code, status,
attempts), the current trial's card, the preflight checklist that gates the start key (headless:
studyapp/preflight.py), and the doors to the live view, the stop's explanation, outcome entry, corrections and
replays. Only blinded method codes are shown: the participant may see this screen. The store is read in a worker
thread (a PostgreSQL study may be a network away); keys decide from what was read."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from textual import work
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal
from textual.message import Message
from textual.screen import Screen
from textual.widgets import DataTable, Header, Static

from studyapp.attempt import STOP_DECISIONS, STOP_REASONS
from studyapp.overview import AttemptView, current_trial, participant_record, trial_attempts
from studyapp.preflight import AUTOMATIC, CONFIRMED, LABELS, Checklist, run_checks
from studyapp.study.outcomes import level_text
from studyapp.study.participants import ParticipantInfo
from studyapp.study.schedule import ScheduleRow, schedule_rows
from studyapp.tui.guard import describe, guarded
from studyapp.tui.widgets import StopBar, StudyFooter


def pretty(name: str) -> str:
    return name.replace("_", " ")


def attempt_text(spec: Any, a: AttemptView) -> str:
    """One attempt as the card and the selected line say it: its number, how it ended, its outcome in words."""
    head = f"attempt {a.number}: {pretty(a.status)}"
    if a.termination_reason:
        head += f", ended {pretty(a.termination_reason)}"
    if a.stop_reason:
        head += f" ({STOP_REASONS.get(a.stop_reason, a.stop_reason)}"
        head += f"; {STOP_DECISIONS[a.stop_decision].split(' (')[0]})" if a.stop_decision else ")"
    if a.timing_degraded:
        head += " · [b]TIMING DEGRADED[/b]"
    if a.status != "completed":
        return head
    flag = " [b][SIMULATED][/b]" if a.simulated or a.ratings_simulated else ""
    ratings = ", ".join(
        f"{r.label.lower()} {level_text(spec, r.key, a.ratings.get(r.key))}" for r in spec.ratings
    )
    return (
        f"{head}{flag}: covered {a.covered_arm_length_cm:.1f} cm, ratio {a.dressing_ratio:.2f}, "
        f"inserted {'yes' if a.insertion_success else 'no'}; {ratings}"
    )


@dataclass
class SessionData:
    person: ParticipantInfo
    rows: list[ScheduleRow]
    attempts: dict[int, list[AttemptView]]  # trial -> its attempts (only trials that have any)


class SessionLoaded(Message):
    def __init__(self, data: SessionData | None, error: str | None = None) -> None:
        super().__init__()
        self.data, self.error = data, error


class ChecksDone(Message):
    def __init__(self, checklist: Checklist) -> None:
        super().__init__()
        self.checklist = checklist


class SessionScreen(Screen):
    CSS_PATH = "session.tcss"
    HELP_NAME = "the session"
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("s", "start", "Start"),
        Binding("g", "tick('garment')", "Garment on"),
        Binding("y", "tick('ready')", "Ready"),
        Binding("w", "explain_stop", "Why stopped"),
        Binding("o", "outcome", "Outcome"),
        Binding("e", "correct", "Correct"),
        Binding("v", "replay", "Replay"),
        Binding("c", "check", "Re-check", show=False),
        Binding("escape", "back", "Back", show=False),
    ]

    def __init__(self, pseudonym: str) -> None:
        super().__init__()
        self.pseudonym = pseudonym
        self.data: SessionData | None = None
        self.current: ScheduleRow | None = None
        self.checklist: Checklist | None = None
        self._then: str | None = (
            None  # what the live view asked for when it closed ("outcome"), once reloaded
        )

    def compose(self) -> ComposeResult:
        yield Header()
        yield Static(id="who")
        with Horizontal(id="top"):
            yield Static(id="card")
            yield Static(id="checklist")
        yield DataTable(id="schedule", cursor_type="row", zebra_stripes=True)
        yield Static(id="selected")
        yield StopBar()
        yield StudyFooter()

    def on_mount(self) -> None:
        self.query_one(DataTable).add_columns(
            " ", "trial", "blk", "garment", "motion", "code", "status", "att"
        )

    def on_screen_resume(self) -> None:
        self.reload()

    # -- reading the store (a worker thread) -------------------------------------------------------------------
    def reload(self) -> None:
        self._load()

    @work(thread=True, exclusive=True, group="session-load", exit_on_error=False)
    def _load(self) -> None:
        study = self.app.study
        try:
            rows = schedule_rows(study, self.pseudonym)
            data = SessionData(
                person=participant_record(study, self.pseudonym),
                rows=rows,
                attempts={r.trial_id: trial_attempts(study, r.trial_id) for r in rows if r.attempts},
            )
        except Exception as exc:
            self.post_message(SessionLoaded(None, describe(exc)))
            return
        self.post_message(SessionLoaded(data))

    def on_session_loaded(self, message: SessionLoaded) -> None:
        if message.data is None:
            self.notify(message.error or "the session could not be read", severity="error", timeout=8)
            return
        self.data = d = message.data
        p = d.person
        self.current = None if p.withdrawn else current_trial(d.rows, self.pseudonym)
        kind = {"real": f"consent v{p.consent_form_version}", "virtual": "virtual", "rehearsal": "rehearsal (virtual; "
                "outcomes by hand)"}[p.kind]  # fmt: skip
        done = sum(r.status in ("completed", "skipped") for r in d.rows)
        self.query_one("#who", Static).update(
            f"[b]{p.pseudonym}[/b] · sex {p.sex} · {p.height_cm:g} cm · arm {p.arm_length_cm:g} cm · {kind} · "
            f"{done}/{len(d.rows)} done"
            + (f" · [b]WITHDRAWN[/b]: {p.withdrawal_reason}" if p.withdrawn else "")
        )
        table = self.query_one(DataTable)
        keep = table.cursor_row
        table.clear()
        for r in d.rows:
            mark = "▶" if self.current is not None and r.trial_id == self.current.trial_id else ""
            table.add_row(mark, str(r.number), str(r.block), r.garment, pretty(r.motion), r.method_code,
                          pretty(r.status), str(r.attempts), key=str(r.trial_id))  # fmt: skip
        fresh = (
            self.checklist is None or self.current is None or self.checklist.trial_id != self.current.trial_id
        )
        if self.current is not None and self.current.status != "pending":
            self.checklist = None  # a stopped trial, or one waiting for its outcome: no preflight now
        elif self.current is not None and fresh:
            self._new_checklist()
        if self.current is not None and fresh:
            table.move_cursor(row=d.rows.index(self.current))
        elif d.rows:
            table.move_cursor(row=min(keep, len(d.rows) - 1))
        self._draw_card()
        self._draw_selected()
        self.refresh_bindings()
        then, self._then = self._then, None
        if then == "outcome":
            self.action_outcome()

    # -- the preflight checklist ------------------------------------------------------------------------------
    def _new_checklist(self) -> None:
        assert self.current is not None and self.data is not None
        self.checklist = Checklist(
            trial_id=self.current.trial_id,
            real_participant=self.data.person.kind == "real",
            simulated_backend=self.app.simulated_backend,
        )
        self._checks(self.checklist)

    @work(thread=True, exclusive=True, group="preflight", exit_on_error=False)
    def _checks(self, checklist: Checklist) -> None:
        try:
            run_checks(self.app.study, self.app.trial_session(), checklist, self.pseudonym)
        except Exception as exc:  # a session that cannot be built (no simulator): the backend's check fails
            checklist.checks["backend"].ok, checklist.checks["backend"].note = False, describe(exc)
        self.post_message(ChecksDone(checklist))

    def on_checks_done(self, message: ChecksDone) -> None:
        if message.checklist is self.checklist:
            self._draw_card()
            self.refresh_bindings()

    # -- drawing ----------------------------------------------------------------------------------------------
    def _draw_card(self) -> None:
        card, checklist = self.query_one("#card", Static), self.query_one("#checklist", Static)
        r, d = self.current, self.data
        if r is None or d is None:
            card.update(
                "[b]No trial to run[/b]\n" + ("withdrawn" if d and d.person.withdrawn else "all trials done")
            )
            checklist.update("")
            return
        block_size = len(self.app.study.protocol.spec.methods)
        attempts = d.attempts.get(r.trial_id, [])
        card.update(
            f"[b]Trial {r.number} of {len(d.rows)}[/b] (block {r.block}, method {r.order} of {block_size})\n"
            f"garment  {r.garment}\nmotion   {pretty(r.motion)}\nmethod   [b]{r.method_code}[/b] (blinded)\n"
            f"status   {pretty(r.status)}" + (f", {len(attempts)} attempt(s) so far" if attempts else "")
        )
        if r.status == "stopped":
            checklist.update("[b]Stopped by the operator[/b]\nsay why, and whether it counts: press [b]w[/b]")
            return
        if r.status == "awaiting_outcome":
            checklist.update("[b]Waiting for the outcome[/b]\nmeasure the covered arm length and ask for the "
                             "ratings, then press [b]o[/b]")  # fmt: skip
            return
        c = self.checklist
        if c is None:
            checklist.update("")
            return
        waiting = c.waiting_for()
        lines = ["[b]Preflight[/b] " + ("ready: press [b]s[/b]" if c.ready else "")]
        for name in (*AUTOMATIC, *CONFIRMED):
            state = c.checks[name]
            box = "[green]✓[/green]" if state.ok else ("[red]✗[/red]" if state.ok is False else "·")
            key = {"garment": " [g]", "ready": " [y]"}.get(name, "") if state.ok is None else ""
            note = self.app.blind(state.note) if state.note else ""
            if name == "machine" and self.app.blinded and state.note and "adaptation" in state.note:
                note = "too slow now (figures: engineering panel, e on the live view)" if not state.ok else ""
            lines.append(
                f"{box} {LABELS[name]}{key}" + (f": {note}" if note and state.ok is not True else "")
            )
        if waiting and not c.ready:
            lines.append(f"[dim]{self.app.blind(waiting)}[/dim]")
        checklist.update("\n".join(lines))

    def _selected_row(self) -> ScheduleRow | None:
        table = self.query_one(DataTable)
        rows = self.data.rows if self.data else []
        if not rows or table.cursor_row >= len(rows):
            return None
        return rows[table.cursor_row]

    def _selected_attempts(self) -> list[AttemptView]:
        r = self._selected_row()
        return [] if r is None or self.data is None else self.data.attempts.get(r.trial_id, [])

    def _shown_attempt(self) -> AttemptView | None:
        attempts = self._selected_attempts()
        accepted = [a for a in attempts if a.accepted]
        return accepted[-1] if accepted else (attempts[-1] if attempts else None)

    def _draw_selected(self) -> None:
        r = self._selected_row()
        if r is None:
            self.query_one("#selected", Static).update("")
            return
        spec = self.app.study.protocol.spec
        attempts = self._selected_attempts()
        text = f"trial {r.number}: " + (
            " · ".join(attempt_text(spec, a) for a in attempts) or "no attempt yet"
        )
        self.query_one("#selected", Static).update(text)

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        self._draw_selected()
        self.refresh_bindings()

    # -- keys -------------------------------------------------------------------------------------------------
    def refusal(self, action: str, parameters: tuple[object, ...]) -> str | None:
        r, c = self.current, self.checklist
        if self.data is None:
            return "the session is still being read"
        if action == "start":
            if self.app.busy:
                return "something is moving the robot already"
            if r is None:
                return "no trial to run: " + (
                    "the participant is withdrawn" if self.data.person.withdrawn else "all done"
                )
            if r.status != "pending":
                return f"trial {r.number} is {pretty(r.status)}: " + {
                    "stopped": "say why it was stopped first (w)",
                    "awaiting_outcome": "enter its outcome first (o)",
                }.get(r.status, "it does not run now")
            return None if c is not None and c.ready else (c.waiting_for() if c else "preflight has not run")
        if action == "tick":
            if r is None or r.status != "pending" or c is None:
                return "no trial waits for its preflight"
            return c.confirmable(str(parameters[0]))
        if action == "check":
            return None if r is not None and r.status == "pending" else "no trial waits for its preflight"
        if action == "explain_stop":
            return (
                None
                if self._stopped() is not None
                else "no trial of this participant waits for a stop's explanation"
            )
        if action == "outcome":
            return (
                None if self._awaiting() is not None else "no trial of this participant waits for its outcome"
            )
        if action == "correct":
            a = self._shown_attempt()
            return (
                None
                if a is not None and a.status == "completed"
                else "the selected trial has no committed outcome"
            )
        if action == "replay":
            return None if self._selected_attempts() else "the selected trial has no attempt to replay yet"
        return None

    # keys that belong to another state are hidden (the footer keeps its 80 columns for the ones that can act);
    # pressed anyway, they say why (the app's refusal notice); start and its ticks stay visible, greyed
    HIDDEN_WHEN_REFUSED = ("explain_stop", "outcome", "correct", "replay")

    def check_action(self, action: str, parameters: tuple[object, ...]) -> bool | None:
        why = self.refusal(action, parameters)
        if why is None:
            return True
        if action in self.HIDDEN_WHEN_REFUSED or (action == "tick" and self.checklist is not None
                                                   and "needs no tick" in (why or "")):  # fmt: skip
            return False
        return None

    def _waiting(self, status: str) -> AttemptView | None:
        if self.data is None:
            return None
        for r in [self._selected_row(), self.current]:
            if r is not None and r.status == status:
                found = [a for a in self.data.attempts.get(r.trial_id, []) if a.status == status]
                if found:
                    return found[-1]
        return None

    def _awaiting(self) -> AttemptView | None:
        return self._waiting("awaiting_outcome")

    def _stopped(self) -> AttemptView | None:
        return self._waiting("stopped")

    def _row_of(self, trial_id: int) -> ScheduleRow:
        assert self.data is not None
        return next(r for r in self.data.rows if r.trial_id == trial_id)

    def action_tick(self, name: str) -> None:
        if self.checklist is None:
            return
        try:
            self.checklist.toggle(name)
        except Exception as exc:
            self.notify(describe(exc), severity="warning")
        self._draw_card()
        self.refresh_bindings()

    def action_check(self) -> None:
        self.checklist = None
        self.reload()

    @guarded
    def action_start(self) -> None:
        if self.refusal("start", ()) is not None or self.current is None or self.data is None:
            return
        from studyapp.tui.screens.live import LiveTrialScreen

        self.app.push_screen(LiveTrialScreen(self.current, self.data.person), self._after_trial)

    def _after_trial(self, result: Any) -> None:
        self.checklist = None
        self._then = result
        self.reload()

    @guarded
    def action_explain_stop(self) -> None:
        a = self._stopped()
        if a is None:
            return
        from studyapp.tui.screens.stop import StopDialog

        row = self._row_of(a.trial_id)
        self.app.push_screen(
            StopDialog(a.attempt_id, f"{self.pseudonym}'s trial {row.number}"), lambda _: self.reload()
        )

    @guarded
    def action_outcome(self) -> None:
        a = self._awaiting()
        if a is None or self.data is None:
            return
        from studyapp.tui.screens.outcome import OutcomeScreen

        self.app.push_screen(OutcomeScreen(a, self._row_of(a.trial_id), self.data.person))

    @guarded
    def action_correct(self) -> None:
        a = self._shown_attempt()
        if a is None or a.status != "completed" or self.data is None:
            return
        from studyapp.tui.screens.outcome import CorrectionScreen

        self.app.push_screen(CorrectionScreen(a, self.data.person, self._row_of(a.trial_id)))

    def action_replay(self) -> None:
        self.app.action_replay([a.attempt_id for a in self._selected_attempts()])

    def action_back(self) -> None:
        self.app.pop_screen()
