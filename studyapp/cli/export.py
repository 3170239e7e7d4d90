"""`studyapp export`: the tidy per-trial table plus its data dictionary, de-identified by default."""

from __future__ import annotations

import argparse
from pathlib import Path

from studyapp.cli._common import add_study_arg, open_from


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write the tidy per-trial CSV and its data dictionary")
    add_study_arg(p)
    p.add_argument("--out", required=True, type=Path, metavar="FILE.csv")
    p.add_argument(
        "--identified",
        action="store_true",
        help="include anthropometrics (height, arm length); off by default",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from studyapp.export import dictionary_paths, write_export

    with open_from(args) as study:
        df, _ = write_export(study, args.out, deidentified=not args.identified)
    meta, md = dictionary_paths(args.out)
    done = int((df["status"] == "completed").sum())
    print(f"wrote {args.out} ({len(df)} trials, {done} completed), {meta.name}, {md.name}")
    return 0
