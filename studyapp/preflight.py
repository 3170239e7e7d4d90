"""The preflight checklist that gates a trial's start, headless so that every face runs the same checks.

Automatic checks, in order: the participant may run here (not withdrawn; a real participant never on a simulated
backend; the protocol file unchanged), the backend is connected, the method's checkpoint is loaded, and this
machine holds the protocol's rates now (the warm-up: studyapp/runner/warmup.py). The operator confirms two things
that nothing else can see: the garment is on the gripper, and the participant is ready (in simulation and for a
virtual participant those are given). An error is classified by what raised it, never by its words.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from studyapp.errors import StateError, UserError
from studyapp.runner.executor import BackendProblem, CheckpointProblem, PreflightError

AUTOMATIC = ("participant", "backend", "checkpoint", "machine")
CONFIRMED = ("garment", "ready")
LABELS = {
    "participant": "participant may run here",
    "backend": "backend connected",
    "checkpoint": "method loaded",
    "machine": "machine holds the rates",
    "garment": "garment on the gripper",
    "ready": "participant ready",
}


@dataclass
class Check:
    ok: bool | None = None  # None: not checked yet (or, for an operator's check, not confirmed)
    note: str = ""


@dataclass
class Checklist:
    """One trial's checklist. ``refusal`` is set when the trial cannot run here at all (no tick undoes it)."""

    trial_id: int
    real_participant: bool
    simulated_backend: bool
    checks: dict[str, Check] = field(default_factory=dict)
    refusal: str | None = None

    def __post_init__(self) -> None:
        for name in AUTOMATIC:
            self.checks.setdefault(name, Check(note="checking…"))
        given = self.simulated_backend or not self.real_participant
        self.checks.setdefault(
            "garment", Check(ok=True, note="(simulation)") if self.simulated_backend else Check()
        )
        self.checks.setdefault(
            "ready", Check(ok=True, note="(virtual)") if given and not self.real_participant else Check()
        )

    @property
    def ready(self) -> bool:
        return self.refusal is None and all(c.ok for c in self.checks.values())

    def confirmable(self, name: str) -> str | None:
        """Why the operator cannot tick ``name`` now (None: they can)."""
        if name not in CONFIRMED:
            return f"{LABELS.get(name, name)} is checked by the app, not ticked"
        if self.refusal is not None:
            return self.refusal
        c = self.checks[name]
        if c.note in ("(simulation)", "(virtual)"):
            return f"{LABELS[name]} needs no tick here {c.note}"
        return None

    def toggle(self, name: str) -> bool:
        why = self.confirmable(name)
        if why is not None:
            raise StateError(why)
        c = self.checks[name]
        c.ok = not c.ok
        return bool(c.ok)

    def waiting_for(self) -> str | None:
        """What the start waits for, in words (None: ready)."""
        if self.refusal is not None:
            return self.refusal
        pending = [LABELS[n] for n, c in self.checks.items() if c.ok is None and n in AUTOMATIC]
        if pending:
            return "still checking: " + ", ".join(pending)
        failed = [f"{LABELS[n]}: {c.note}" for n, c in self.checks.items() if c.ok is False]
        if failed:
            return failed[0]
        unticked = [LABELS[n] for n in CONFIRMED if not self.checks[n].ok]
        if unticked:
            return "confirm " + " and ".join(unticked)
        return None


def run_checks(study: Any, session: Any, checklist: Checklist, participant: str) -> Checklist:
    """Fill in the automatic checks (slow: loads the method and warms it up; call from a worker thread)."""
    from studyapp.runner.session import check_can_run

    c = checklist.checks
    try:
        check_can_run(study, participant, simulated_backend=checklist.simulated_backend)
        c["participant"] = Check(ok=True)
    except (UserError, StateError) as exc:
        c["participant"] = Check(ok=False, note=str(exc))
        checklist.refusal = str(exc)
        for name in ("backend", "checkpoint", "machine"):
            c[name] = Check(ok=None, note="not checked")
        return checklist
    try:
        loaded = session.preflight(checklist.trial_id)
        c["backend"], c["checkpoint"] = Check(ok=True), Check(ok=True)
    except BackendProblem as exc:
        c["backend"], c["checkpoint"], c["machine"] = (
            Check(False, str(exc)),
            Check(None, "not checked"),
            Check(None, "not checked"),
        )
        return checklist
    except (CheckpointProblem, PreflightError) as exc:
        c["backend"], c["checkpoint"], c["machine"] = (
            Check(True),
            Check(False, str(exc)),
            Check(None, "not checked"),
        )
        return checklist
    warm = session.warm_up(checklist.trial_id, loaded)
    if warm.ok:
        c["machine"] = Check(ok=True, note=warm.summary())
    elif checklist.real_participant:
        c["machine"] = Check(ok=False, note="; ".join(warm.problems))
    else:  # a virtual participant's trial may run; its timing is judged, and flagged on the attempt if it misses
        c["machine"] = Check(
            ok=True, note="too slow now (a virtual participant may run): " + "; ".join(warm.problems)
        )
    return checklist
