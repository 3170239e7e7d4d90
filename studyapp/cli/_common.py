"""Small pieces every sub-command shares: the --study argument and opening the study it names."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_study_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--study", required=True, type=Path, metavar="DIR", help="the study folder")


def open_from(args: argparse.Namespace):  # -> StudyHandle
    from studyapp.study.folders import open_study

    return open_study(args.study)


def table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    lines = ["  ".join(str(h).ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def print_runner_event(e) -> None:
    """How the command line shows a trial as it runs (the TUI renders the same events its own way)."""
    if e.kind == "trial_started":
        # the blinded code only: a participant may see the screen (exports and reports reveal the method)
        print(
            f"\ntrial {e.trial_id}: method {e.method_code or '?'} (attempt id {e.attempt_id}) ...", flush=True
        )
    elif e.kind == "phase":
        print(f"  {e.t_s:5.2f} s  sleeve inserted; the motion phase begins (on the cue's count)", flush=True)
    elif e.kind == "safety":
        print(f"  {e.t_s:5.2f} s  SAFETY {e.reason}: {e.message}", flush=True)
    elif e.kind == "trial_finished":
        print(f"  {e.t_s:5.2f} s  ended: {e.reason}", flush=True)
