"""Messages the workers post to the screens (attributes down, messages up)."""

from __future__ import annotations

from typing import Any

from textual.message import Message


class RunnerEvents(Message):
    """A batch of runner events (studyapp.runner.events), at most ~10 a second while a trial runs."""

    def __init__(self, events: list[Any]) -> None:
        super().__init__()
        self.events = events


class TrialDone(Message):
    """The trial worker returned: its AttemptResult, or the error that ended it (preflight or a failure)."""

    def __init__(self, result: Any = None, error: str | None = None, preflight: bool = False) -> None:
        super().__init__()
        self.result = result
        self.error = error
        self.preflight = preflight


class PreflightChecked(Message):
    """The background preflight (backend connected, checkpoint loaded) of one trial finished."""

    def __init__(self, trial_id: int, error: str | None, which: str | None = None) -> None:
        super().__init__()
        self.trial_id = trial_id
        self.error = error
        self.which = which  # the checklist item the error belongs to


class ReportMade(Message):
    def __init__(self, path: Any = None, error: str | None = None, partial: str | None = None) -> None:
        super().__init__()
        self.path = path
        self.error = error
        self.partial = partial
