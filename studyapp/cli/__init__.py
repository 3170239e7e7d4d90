"""The `studyapp` command line: a thin face over the headless operations in studyapp/, protocols/ and analysis/.

Each sub-command lives in its own module exposing ``register(subparsers)``; the module sets ``func`` on
its parser. Errors a person can fix raise :class:`studyapp.errors.UserError` (exit 2) or
:class:`studyapp.errors.StateError` (exit 3) and are printed as one line, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from studyapp.errors import FieldError, StateError, UserError

# Order is the order of `studyapp --help`.
COMMAND_MODULES = [
    "studyapp.cli.tui",
    "studyapp.cli.init",
    "studyapp.cli.participant",
    "studyapp.cli.schedule",
    "studyapp.cli.outcome",
    "studyapp.cli.run",
    "studyapp.cli.dryrun",
    "studyapp.cli.status",
    "studyapp.cli.export",
    "studyapp.cli.verify",
    "studyapp.cli.replay",
    "studyapp.cli.report",
    "studyapp.cli.protocol",
    "studyapp.cli.walkthrough",
    "studyapp.cli.sim",
    "studyapp.cli.tau_sweep",
    "studyapp.cli.demos",
    "studyapp.cli.train",
    "studyapp.cli.checkpoint",
    "studyapp.cli.bench",
    "studyapp.cli.hardware",
    "studyapp.cli.calibrate",
]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own usage errors: exit 2, one line
        self.print_usage(sys.stderr)
        self.exit(2, f"studyapp: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="studyapp", description="Robot-assisted dressing study: run, record, analyse.")
    from studyapp import __version__

    parser.add_argument("--version", action="version", version=f"studyapp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name in COMMAND_MODULES:
        # Every listed command must import: a broken module is a bug to see at once, never a silently missing
        # command (an experimenter would only find out when the command they need "does not exist").
        module = importlib.import_module(name)
        module.register(sub)
    return parser


def translate_error(exc: BaseException) -> UserError | StateError | None:
    """The app's error for an expected failure of the OS, SQLite/SQLAlchemy, pandas or torch; None for a bug.

    The one place these become a one-line message and exit 2 (what was asked cannot be done: a path, a file)
    or 3 (the study's state). Anything not recognised here keeps its traceback: it is a defect to report.
    """
    import errno

    if "studyapp.store.db" in sys.modules:  # a database error of either backend (SQLite, PostgreSQL)
        from studyapp.store.db import classify_db_error

        known = classify_db_error(exc)
        if known is not None:
            return known
    if isinstance(exc, UnicodeDecodeError):
        return UserError(f"a file that should be text is not ({exc.reason} at byte {exc.start})")
    if isinstance(exc, OSError) and exc.errno is not None:
        where = f"{exc.filename}: " if exc.filename else ""
        what = exc.strerror or str(exc)
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return StateError(f"{where}{what}; free some space and try again")
        if exc.errno in (errno.EIO,):
            return StateError(f"{where}{what}; check the disk")
        if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            return UserError(f"{where}{what}: cannot write or read there; choose another path")
        if exc.errno in (errno.EISDIR, errno.ENOTDIR, errno.EEXIST, errno.ENOENT, errno.ENAMETOOLONG):
            return UserError(f"{where}{what}")
        return None
    if "pandas" in sys.modules:
        import pandas as pd

        if isinstance(exc, pd.errors.EmptyDataError):
            return UserError(f"the table is empty ({exc})")
        if isinstance(exc, pd.errors.ParserError):
            return UserError(f"the table cannot be read as CSV ({str(exc).splitlines()[0]})")
    if "protocols.schema" in sys.modules:
        from protocols.schema import ProtocolError

        if isinstance(exc, ProtocolError):
            return UserError(str(exc))
    if "policies.dataset" in sys.modules:  # a demonstration store another process is writing
        from studyapp.demos import demo_store_error

        return demo_store_error(exc)
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:  # `studyapp` alone opens the terminal app on the embedded default study
        argv = ["tui"]
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except (UserError, StateError) as exc:
        return _report(exc)
    except KeyboardInterrupt:
        print("studyapp: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `studyapp schedule | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:
        translated = translate_error(exc)
        if translated is None:
            raise
        return _report(translated)
    return int(result or 0)


# Where a field of an operation comes from a flag not named after it (otherwise: --FIELD-WITH-DASHES).
FIELD_FLAGS = {
    "consent_form_version": "--consent-form",
    "covered_arm_length_cm": "--covered-arm-cm",
    "freedom_of_movement": "--freedom",
}


def flag_of(field: str) -> str:
    return FIELD_FLAGS.get(field, "--" + field.replace("_", "-"))


def _report(exc: UserError | StateError) -> int:
    message = " ".join(str(exc).split())  # one line, whatever the message held
    if isinstance(exc, FieldError):  # the form's words, with the flag the value came from
        message = f"{flag_of(exc.field)}: {message}"
    print(f"studyapp: error: {message}", file=sys.stderr)
    return exc.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
