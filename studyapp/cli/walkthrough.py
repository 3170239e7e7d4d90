"""`studyapp walkthrough`: the main job on a fresh machine — the embedded default study, in simulation.

It opens the same embedded default study the terminal app opens (studyapp.default_study: a canonical-protocol
study in the user's data directory, created once with a virtual participant) and walks the headless flow a
session follows: the schedule, the participant's next pending trial run in the pybullet simulation through the
real controller with the bundled checkpoint, progress, and the export. `./dev start` runs this when it has no
terminal for the app.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "walkthrough", help="open the embedded default study (simulation) and walk the session flow"
    )
    p.add_argument(
        "--study",
        type=Path,
        default=None,
        metavar="DIR",
        help="default: the embedded default study in the user's data directory ($STUDYAPP_DATA_DIR overrides it)",
    )
    p.add_argument("--trials", type=int, default=1, metavar="K", help="pending trials to run now (default 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from studyapp.app_lock import StudyLock
    from studyapp.default_study import open_default_study
    from studyapp.export import write_export
    from studyapp.study.schedule import schedule_rows

    opened = open_default_study(args.study, actor="walkthrough")
    for line in opened.messages():
        print(line)
    study = opened.study
    with (
        study,
        StudyLock(study.path, "walkthrough"),
    ):  # refused while the app has this study open (one writer)
        rows = schedule_rows(study)
        mine = [r for r in rows if r.participant_id == "P01"]
        print(
            f"\nschedule: {len(rows)} trials in {len({r.participant_slot for r in rows})} slots; P01 has {len(mine)}:"
        )
        for block in sorted({r.block for r in mine}):
            b = [r for r in mine if r.block == block]
            codes = " ".join(r.method_code for r in b)
            print(f"  block {block}: {b[0].garment:<11} x {b[0].motion:<16} methods (blinded) {codes}")
        if args.trials > 0:
            from studyapp.cli._common import print_runner_event
            from studyapp.runner.session import run_participant

            summary = run_participant(study, "P01", on_event=print_runner_event, limit=args.trials)
            for res in summary.completed:
                print(
                    f"  dressing ratio {res.dressing_ratio:.2f}, insertion {'yes' if res.insertion_success else 'no'}"
                    f" (simulated outcome and virtual-participant ratings, flagged as such)"
                )
            for trial, why in summary.skipped.items():
                print(f"  trial {trial} skipped at preflight: {why}")
            rows = schedule_rows(study)
        done = sum(r.status == "completed" for r in rows)
        print(f"\nprogress: {done}/{len(rows)} trials completed")
        out = study.reports_dir / "trials.csv"
        write_export(study, out)
        print(f"exported the tidy trial table to {out}")
    where = study.path
    print(
        f"\nnext: studyapp tui (the app, on this study) | studyapp schedule --study {where} |"
        f" studyapp export --study {where} --out trials.csv"
    )
    return 0
