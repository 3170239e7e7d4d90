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

from studyapp.errors import StateError, UserError

# Order is the order of `studyapp --help`.
COMMAND_MODULES = [
    "studyapp.cli.tui",
    "studyapp.cli.init",
    "studyapp.cli.participant",
    "studyapp.cli.schedule",
    "studyapp.cli.outcome",
    "studyapp.cli.run",
    "studyapp.cli.status",
    "studyapp.cli.export",
    "studyapp.cli.report",
    "studyapp.cli.protocol",
    "studyapp.cli.demo",
    "studyapp.cli.sim",
    "studyapp.cli.adaptation",
    "studyapp.cli.demos",
    "studyapp.cli.train",
    "studyapp.cli.checkpoint",
    "studyapp.cli.bench",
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
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a face whose issue has not landed yet
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:  # `studyapp` alone opens the terminal app on the embedded default study
        argv = ["tui"]
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except (UserError, StateError) as exc:
        print(f"studyapp: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("studyapp: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `studyapp schedule | head`: the reader left; not an error of ours
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
