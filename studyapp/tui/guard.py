"""Errors become notifications, never a crashed app: a person's mistake (UserError), a state that forbids the
request (StateError) or anything else a study operation raises."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

from studyapp.errors import StateError, UserError

F = TypeVar("F", bound=Callable[..., Any])


def describe(exc: BaseException) -> str:
    if isinstance(exc, UserError | StateError):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


def guarded(fn: F) -> F:
    """Run a screen's action; an exception is shown to the operator as an error notification instead."""

    @functools.wraps(fn)
    def wrapper(self, *args: Any, **kwargs: Any) -> Any:
        try:
            return fn(self, *args, **kwargs)
        except Exception as exc:  # the app must outlive any failed operation
            self.app.notify(describe(exc), title="Not done", severity="error", timeout=8)
            return None

    return wrapper  # type: ignore[return-value]
