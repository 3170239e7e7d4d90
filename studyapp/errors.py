"""Errors the faces (CLI, TUI) turn into one clear message and a non-zero exit.

Two families: :class:`UserError` (the person asked for something wrong; exit 2) and :class:`StateError` (the
request is fine but the study forbids it; exit 3). The subclasses name what the store opener and the protocol
check found, so a face can offer the right remedy without parsing messages.
"""


class UserError(Exception):
    """Bad input from a person: a wrong flag, an unknown ID, an out-of-range value. Exit code 2."""

    exit_code = 2


class FieldError(UserError):
    """Bad input for one named field of an operation (``field``: the parameter, e.g. ``height_cm``). The message is
    in a person's words ("height must be between 50 and 250 cm, got 300 cm"): a form shows it next to that field,
    the CLI prefixes the flag it came from."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


class StateError(Exception):
    """The request is well formed but the study's state forbids it (e.g. no free slot). Exit code 3."""

    exit_code = 3


class NotAStudyError(UserError):
    """The path holds no study store of this app (missing, empty, or another application's database)."""


class DamagedStoreError(StateError):
    """The study store cannot be read (random bytes, truncated, corrupt pages); it is never written to."""


class NewerStoreError(StateError):
    """The study store carries a schema revision this version of the app does not know."""


class ReadOnlyStudyError(StateError):
    """A command that writes was given a study folder it cannot write (permissions, read-only mount)."""


class StoreLockedError(StateError):
    """Another process holds the study store's write lock for longer than we wait."""


class ProtocolChangedError(StateError):
    """The study's protocol.toml no longer matches the sha256 frozen into the store."""
