"""`studyapp init`: create a study folder, its store and the frozen schedule of its protocol."""

from __future__ import annotations

import argparse
import secrets
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("init", help="create a study folder with its store and frozen schedule")
    p.add_argument("--study", required=True, type=Path, metavar="DIR", help="the new study folder")
    p.add_argument(
        "--protocol", required=True, metavar="NAME_OR_PATH", help="built-in protocol name or a .toml file"
    )
    p.add_argument(
        "--seed", type=int, default=None, help="schedule seed (default: drawn at random and recorded)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from studyapp.study import create_study

    seed = args.seed if args.seed is not None else secrets.randbelow(2**31)
    with create_study(args.study, args.protocol, seed) as study:
        spec = study.protocol.spec
        from studyapp.study import schedule_rows

        rows = schedule_rows(study)
        slots = len({r["participant_slot"] for r in rows})
        print(f"created study {study.path} ({spec.title})")
        print(f"  protocol {study.protocol.name}  sha256 {study.protocol.sha256[:16]}...  seed {seed}")
        print(f"  {slots} participant slots, {len(rows)} trials, {len(spec.methods)} methods")
        print(
            f"  next: studyapp participant add --study {study.path} --sex f|m|x --height-cm H --arm-length-cm A"
        )
    return 0
