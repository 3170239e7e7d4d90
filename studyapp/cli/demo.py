"""`studyapp demo`: the main job on a fresh machine — the embedded default study, in simulation.

It creates (once) a canonical-protocol study under ./studies/demo, enrols a virtual participant and walks the
headless flow a session follows: the schedule, the participant's next pending trial run in the pybullet
simulation through the real controller with the bundled checkpoint, progress, and the export. The TUI is the
face a later issue puts over this same study.
"""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_STUDY = Path("studies") / "demo"
DEMO_SEED = 20261212


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="open the embedded default study (simulation) and walk the session flow")
    p.add_argument(
        "--study", type=Path, default=DEFAULT_STUDY, metavar="DIR", help=f"default: {DEFAULT_STUDY}"
    )
    p.add_argument("--trials", type=int, default=1, metavar="K", help="pending trials to run now (default 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from studyapp.export import write_export
    from studyapp.study import create_study, enrol, list_participants, open_study, schedule_rows

    if (args.study / "study.db").exists():
        study = open_study(args.study)
        print(f"opened the demo study {args.study}")
    else:
        study = create_study(args.study, "canonical_motion", DEMO_SEED, actor="demo")
        print(f"created the demo study {args.study} (canonical motion protocol, seed {DEMO_SEED})")
    with study:
        if not list_participants(study):
            info = enrol(study, sex="x", height_cm=172, arm_length_cm=74, simulated=True, actor="demo")
            print(
                f"enrolled virtual participant {info.pseudonym} (simulated: ratings will be flagged as such)"
            )
        rows = schedule_rows(study)
        mine = [r for r in rows if r["participant_id"] == "P01"]
        print(
            f"\nschedule: {len(rows)} trials in {len({r['participant_slot'] for r in rows})} slots; P01 has {len(mine)}:"
        )
        for block in sorted({r["block"] for r in mine}):
            b = [r for r in mine if r["block"] == block]
            codes = " ".join(r["method_code"] for r in b)
            print(f"  block {block}: {b[0]['garment']:<11} x {b[0]['motion']:<16} methods (blinded) {codes}")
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
        done = sum(r["status"] == "completed" for r in rows)
        print(f"\nprogress: {done}/{len(rows)} trials completed")
        out = study.reports_dir / "trials.csv"
        write_export(study, out)
        print(f"exported the tidy trial table to {out}")
    print(
        "\nnext: studyapp schedule --study studies/demo | studyapp participant add --study studies/demo ... |"
        " studyapp export --study studies/demo --out trials.csv"
    )
    return 0
