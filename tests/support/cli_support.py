"""Helpers the CLI tests share (on sys.path through pytest's ``pythonpath = ["tests/support"]``): run the CLI in this
process, and fingerprint a study folder so a refused command can be shown to have changed nothing."""

from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

from studyapp.cli import main


def cli(capsys, *argv: object) -> tuple[int, str, str]:
    """``studyapp ARGV`` in this process: (exit code, stdout, stderr); argparse's own refusals included."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def file_hashes(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` by its sha256 (folders as "dir"): equal iff nothing was written."""
    return {
        str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir")
        for p in sorted(folder.rglob("*"))
    }


def sqlite_dump(folder: Path) -> list[str]:
    """The SQLite store of a study folder as SQL text."""
    con = sqlite3.connect(folder / "study.db")
    try:
        return list(con.iterdump())
    finally:
        con.close()
