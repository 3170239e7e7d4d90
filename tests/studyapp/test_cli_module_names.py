"""Each command module of studyapp/cli/ is named after the one command it registers (``tau_sweep`` for
``tau-sweep``), and every one is listed in COMMAND_MODULES: a newcomer finds `studyapp X` in cli/X.py."""

from __future__ import annotations

import importlib
from pathlib import Path

import pytest

import studyapp.cli
from studyapp.cli import COMMAND_MODULES, _Parser

CLI = Path(studyapp.cli.__file__).parent
ON_DISK = sorted(f"studyapp.cli.{p.stem}" for p in CLI.glob("*.py") if not p.stem.startswith("_"))


def test_every_command_module_is_listed() -> None:
    assert sorted(COMMAND_MODULES) == ON_DISK


@pytest.mark.parametrize("module", COMMAND_MODULES)
def test_a_command_module_registers_the_command_of_its_name(module: str) -> None:
    sub = _Parser(prog="studyapp").add_subparsers()
    importlib.import_module(module).register(sub)
    assert list(sub.choices) == [module.rsplit(".", 1)[1].replace("_", "-")]
