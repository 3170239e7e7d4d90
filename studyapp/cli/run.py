"""`studyapp run` (a participant's pending trials) and `studyapp dryrun` (a whole protocol in simulation)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from policies.controller import HANDOVERS
from studyapp.cli._common import add_study_arg, open_from, print_runner_event


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run a participant's pending trials in schedule order")
    add_study_arg(p)
    p.add_argument("--participant", required=True, metavar="ID")
    p.add_argument(
        "--backend",
        default="sim",
        choices=["sim", "real", "replay"],
        help="sim (pybullet, virtual participants only), real (the UR10e, D435i and SpaceMouse of the lab "
        "settings: see `studyapp hardware check`), replay (the camera side of a trial from --recording)",
    )
    p.add_argument(
        "--recording",
        type=Path,
        default=None,
        metavar="FILE",
        help="with --backend replay: a camera recording",
    )
    p.add_argument("--tier", choices=["fast", "cloth"], default="fast", help="simulation fidelity")
    p.add_argument("--limit", type=int, default=None, metavar="K", help="at most K trials")
    _add_pacing(p, default="realtime")
    p.add_argument(
        "--handover",
        choices=list(HANDOVERS),
        default="bridge",
        help="how a chunk hands over to the next in real time (default bridge; see README)",
    )
    p.set_defaults(func=_run)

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
    _add_pacing(d, default="lockstep")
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


def _add_pacing(p: argparse.ArgumentParser, *, default: str) -> None:
    p.add_argument(
        "--pacing",
        choices=["realtime", "lockstep"],
        default=default,
        help=f"realtime: 60 Hz by the wall clock, the network and the adaptation in their own processes; "
        f"lockstep: the world waits for the computation, so results do not depend on the machine "
        f"(default {default})",
    )


def _check_positive(name: str, value: int | None) -> None:
    from studyapp.errors import UserError

    if value is not None and value < 1:
        raise UserError(f"{name} must be at least 1, got {value}")


def _run(args: argparse.Namespace) -> int:
    from studyapp.runner.executor import LoopSettings, StopRequest
    from studyapp.runner.session import run_participant

    _check_positive("--limit", args.limit)
    stop = StopRequest()

    def operator_stop(*_: object) -> None:  # Ctrl-C is the operator stop: the robot halts in that cycle
        if not stop.is_set():
            print("\n  operator stop (Ctrl-C): stopping the robot", file=sys.stderr, flush=True)
        stop.request()

    previous = signal.signal(signal.SIGINT, operator_stop)
    try:
        with open_from(args) as study:
            s = run_participant(
                study,
                args.participant,
                backend_name=args.backend,
                tier=args.tier,
                settings=LoopSettings(pacing=args.pacing, handover=args.handover),
                recording=args.recording,
                on_event=print_runner_event,
                stop=stop,
                limit=args.limit,
            )
    finally:
        signal.signal(signal.SIGINT, previous)
    _print_summary(s)
    if not (s.completed or s.awaiting_outcome or s.skipped or s.errors):
        print(
            f"  {args.participant} has no pending trial (see `studyapp schedule --participant {args.participant}`)"
        )
    return 0 if not s.errors else 1


def _dryrun(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from studyapp.runner.session import dry_run

    _check_positive("--workers", args.workers)
    _check_positive("--limit", args.limit)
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
    _print_summary(s)
    return 0 if not s.errors else 1


def _print_summary(s) -> None:
    done = len(s.completed) + len(s.awaiting_outcome)
    print(
        f"\n{done} trials run in {s.wall_s:.1f} s" + (f" ({s.wall_s / done:.2f} s per trial)" if done else "")
    )
    if s.interrupted:
        print(
            f"  {len(s.interrupted)} attempt(s) lost with their worker were marked interrupted, kept, and run again"
        )
    if s.recovered:
        print(
            f"  {len(s.recovered)} interrupted attempt(s) from an earlier run were marked interrupted and kept"
        )
    if s.reasons():
        print("  ends: " + ", ".join(f"{k} {v}" for k, v in sorted(s.reasons().items())))
    if s.completed:
        ratios = [r.dressing_ratio for r in s.completed if r.dressing_ratio is not None]
        if ratios:
            print(
                f"  mean dressing ratio {sum(ratios) / len(ratios):.3f} over {len(ratios)} committed trials"
            )
    if s.awaiting_outcome:
        print(f"  {len(s.awaiting_outcome)} trial(s) await the measured outcome: studyapp outcome enter ...")
    if s.skipped:
        reasons: dict[str, int] = {}
        for why in s.skipped.values():
            reasons[why] = reasons.get(why, 0) + 1
        print(f"  {len(s.skipped)} trial(s) skipped at preflight and left pending:")
        for why, n in sorted(reasons.items(), key=lambda kv: -kv[1]):
            print(f"    {n} x {why}")
    for trial, err in s.errors.items():
        print(f"  trial {trial} FAILED: {err}")
