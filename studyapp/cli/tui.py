"""`studyapp tui` (and `studyapp` alone): the experimenter's terminal app, a face over the same operations."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tui", help="open the terminal app (default: the embedded default study, simulated)")
    p.add_argument(
        "--study",
        type=Path,
        default=None,
        metavar="DIR",
        help="the study folder (default: the embedded default study in the user's data directory)",
    )
    p.add_argument(
        "--operator", default=None, metavar="NAME", help="who is operating (asked for if not given)"
    )
    p.add_argument(
        "--backend",
        choices=["sim", "real"],
        default="sim",
        help="sim (pybullet, virtual participants; default) or real (the rig of the lab settings)",
    )
    p.set_defaults(func=_tui)


def _tui(args: argparse.Namespace) -> int:
    from studyapp.tui.app import run_app

    return run_app(study_dir=args.study, operator=args.operator, backend=args.backend)
