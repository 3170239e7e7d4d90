"""The one check every number entering the study goes through (CLI flags, TUI fields, edits, the runner).

argparse's ``type=float`` accepts ``nan`` and ``inf``; SQLite then stores NaN as NULL and a CHECK constraint
passes, so a NaN outcome would be silently committed as "missing". Every entry path calls these instead.
"""

from __future__ import annotations

import math
from typing import Any

from studyapp.errors import FieldError, UserError


def _error(name: str, field: str | None, message: str) -> UserError:
    return FieldError(field, f"{name} {message}") if field else UserError(f"{name} {message}")


def number(
    name: str,
    value: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    unit: str = "",
    field: str | None = None,
) -> float:
    """`value` as a finite float within [lo, hi], or a UserError naming `name`, the range and what was given
    (a FieldError for ``field`` where the value belongs to one field of a form or command)."""
    if isinstance(value, str) and not value.strip():
        raise _error(name, field, "is required (a number)")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise _error(name, field, f"must be a number, got {value!r}") from None
    u = f" {unit}" if unit else ""
    if not math.isfinite(x):
        raise _error(name, field, f"must be a finite number{_range(lo, hi, u)}, got {value!r}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise _error(name, field, f"must be{_range(lo, hi, u)}, got {x:g}{u}")
    return x


def whole(
    name: str, value: Any, *, lo: int | None = None, hi: int | None = None, field: str | None = None
) -> int:
    """`value` as an int within [lo, hi] (a bool or a float with a fraction is refused)."""
    if isinstance(value, bool):
        raise _error(name, field, f"must be a whole number, got {value!r}")
    if isinstance(value, float):
        if not value.is_integer():
            raise _error(name, field, f"must be a whole number, got {value!r}")
        value = int(value)
    try:
        n = int(value)
    except (TypeError, ValueError, OverflowError):
        raise _error(name, field, f"must be a whole number, got {value!r}") from None
    if (lo is not None and n < lo) or (hi is not None and n > hi):
        raise _error(name, field, f"must be{_range(lo, hi, '')}, got {n}")
    return n


def _range(lo: float | None, hi: float | None, unit: str) -> str:
    if lo is not None and hi is not None:
        return f" between {lo:g} and {hi:g}{unit}"
    if lo is not None:
        return f" >= {lo:g}{unit}"
    if hi is not None:
        return f" <= {hi:g}{unit}"
    return ""
