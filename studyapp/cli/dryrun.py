"""`studyapp dryrun`: every pending trial of a study's virtual participants in simulation, on a local process pool
or a Ray cluster (the driver alone writes the store)."""

from __future__ import annotations

import argparse
import sys

from studyapp.cli._common import add_pacing, add_study_arg, check_positive, open_from, print_summary


def register(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser(
        "dryrun", help="run every pending trial of the study in simulation (virtual participants)"
    )
    add_study_arg(d)
    d.add_argument("--workers", type=int, default=1, metavar="N", help="local worker processes (default 1)")
    d.add_argument("--limit", type=int, default=None, metavar="K", help="at most K trials this run")
    d.add_argument("--tier", choices=["fast", "cloth"], default="fast")
    d.add_argument(
        "--method",
        action="append",
        default=None,
        metavar="KEY",
        help="only this method's pending trials (repeatable), e.g. after replacing its checkpoint",
    )
    add_pacing(d, default="lockstep")
    d.add_argument(
        "--engine",
        choices=["local", "ray"],
        default="local",
        help="where the trials run: local worker processes (default) or Ray tasks (--address, or a local Ray "
        "instance of --workers CPUs); the driver alone writes the store",
    )
    d.add_argument(
        "--address", default=None, metavar="ADDR", help="a Ray cluster's address (with --engine ray)"
    )
    d.set_defaults(func=_dryrun)


def _dryrun(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from studyapp.runner.session import dry_run

    check_positive("--workers", args.workers)
    check_positive("--limit", args.limit)
    bar = None

    def progress(n: int, total: int, trial: int, what: str) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, unit="trial", file=sys.stderr, dynamic_ncols=True)
        bar.set_postfix_str(f"trial {trial}: {what}")
        bar.update(1)

    with open_from(args) as study:
        s = dry_run(
            study,
            workers=args.workers,
            limit=args.limit,
            tier=args.tier,
            methods=args.method,
            progress=progress,
            pacing=args.pacing,
            engine=args.engine,
            address=args.address,
        )
    if bar is not None:
        bar.close()
    print_summary(s)
    if s.elsewhere:
        print(f"  {len(s.elsewhere)} trial(s) were taken by another runner meanwhile (not run here):")
        for trial, what in sorted(s.elsewhere.items()):
            print(f"    trial {trial}: {what}")
    return 0 if not s.errors else 1
