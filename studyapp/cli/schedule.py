"""`studyapp schedule`: the frozen schedule with each trial's status."""

from __future__ import annotations

import argparse
import dataclasses
import json

from studyapp.cli._common import add_study_arg, open_from, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("schedule", help="show the schedule with trial status")
    add_study_arg(p)
    p.add_argument("--participant", default=None, metavar="ID", help="only this participant's trials")
    p.add_argument("--json", action="store_true", help="a JSON array, one object per trial")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from studyapp.study.schedule import schedule_rows

    with open_from(args) as study:
        rows = schedule_rows(study, args.participant)
    if args.json:
        print(json.dumps([dataclasses.asdict(r) for r in rows], indent=1))
        return 0
    body = [
        [
            str(r.trial_id),
            f"{r.participant_slot}",
            r.participant_id or "-",
            str(r.block),
            str(r.order),
            r.garment,
            r.motion,
            f"{r.method} ({r.method_code})",
            r.status + (f" x{r.attempts}" if r.attempts > 1 else ""),
        ]
        for r in rows
    ]
    print(
        table(
            body, ["trial", "slot", "participant", "block", "order", "garment", "motion", "method", "status"]
        )
    )
    done = sum(r.status == "completed" for r in rows)
    print(f"\n{done}/{len(rows)} trials completed")
    return 0
