"""Errors the faces (CLI, TUI) turn into one clear message and a non-zero exit."""


class UserError(Exception):
    """Bad input from a person: a wrong flag, an unknown ID, an out-of-range value. Exit code 2."""

    exit_code = 2


class StateError(Exception):
    """The request is well formed but the study's state forbids it (e.g. no free slot). Exit code 3."""

    exit_code = 3
