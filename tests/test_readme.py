"""The README explains the whole tool: every command and sub-command of `studyapp` is named in it, and every
`studyapp ...` line of its shell blocks is a command line the CLI accepts as it stands (pasted, it parses)."""

from __future__ import annotations

import argparse
import re
import shlex
import shutil
from pathlib import Path

import pytest

from studyapp.cli import build_parser

README = Path(__file__).resolve().parents[1] / "README.md"


def _commands(parser: argparse.ArgumentParser, prefix: str = "") -> list[str]:
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out.append(prefix + name)
                out += _commands(sub, prefix + name + " ")
    return out


def _shell_lines() -> list[str]:
    text = README.read_text(encoding="utf-8")
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        joined = block.replace("\\\n", " ")
        for line in joined.splitlines():
            line = line.split("  #", 1)[0].strip()  # a comment after the command
            for part in re.split(r"\s(?:&&|\|\||;|\|)\s", line):  # each command of a shell list or pipe
                part = part.strip()
                if part.startswith("studyapp "):
                    lines.append(part)
                elif line.startswith("studyapp ") and part:  # a pipe's reader must be a program, not a word
                    lines.append(f"PROGRAM {part.split()[0]}")
    return lines


def test_every_command_is_in_the_readme() -> None:
    text = README.read_text(encoding="utf-8")
    missing = [c for c in _commands(build_parser()) if f"studyapp {c}" not in text]
    assert missing == [], f"README names no `studyapp {missing[0]}`" if missing else ""


@pytest.mark.parametrize("line", _shell_lines())
def test_each_readme_command_line_parses_as_it_stands(line: str) -> None:
    if line.startswith("PROGRAM "):
        program = line.split()[1]
        assert shutil.which(program) is not None, (
            f"README pipes a `studyapp` line into {program!r}, no program"
        )
        return
    parser = build_parser()
    try:
        parser.parse_args(shlex.split(line)[1:])
    except SystemExit as exc:  # argparse's refusal (a usage error exits 2; --help exits 0)
        assert exc.code == 0, f"README: `{line}` is not a command the CLI accepts"
