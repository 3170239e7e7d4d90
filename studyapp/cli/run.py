"""`studyapp run`: a participant's pending trials in schedule order, real time by default; Ctrl-C is the operator
stop, after which the operator says why and (where the protocol asks) whether the trial counts or runs again."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from studyapp.cli._common import (
    add_pacing,
    add_study_arg,
    check_positive,
    open_from,
    print_runner_event,
    print_summary,
)
from studyapp.runner.executor import HANDOVERS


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
    add_pacing(p, default="realtime")
    p.add_argument(
        "--handover",
        choices=list(HANDOVERS),
        default="bridge",
        help="how a chunk hands over to the next in real time (default bridge; see README)",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from studyapp.runner.executor import LoopSettings, StopRequest
    from studyapp.runner.session import run_participant

    check_positive("--limit", args.limit)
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
            for res in s.stopped:
                _explain_stop(study, res.attempt_id)
    finally:
        signal.signal(signal.SIGINT, previous)
    print_summary(s)
    if not (s.completed or s.awaiting_outcome or s.stopped or s.skipped or s.errors):
        print(
            f"  {args.participant} has no pending trial (see `studyapp schedule --participant {args.participant}`)"
        )
    return 0 if not s.errors else 1


def _explain_stop(study, attempt_id: int) -> None:
    """After an operator stop: why, and (where the protocol asks) whether it counts or the trial runs again. Asked
    here at a terminal; otherwise the attempt waits, and `studyapp outcome stop` gives the same answer later."""
    from studyapp.attempt import STOP_DECISIONS, STOP_REASONS
    from studyapp.study.attempts import record_stop

    ask = study.protocol.spec.trials.operator_stop == "ask"
    later = (
        f"  attempt {attempt_id} waits for the operator's word: studyapp outcome stop --study {study.path} "
        f"--attempt {attempt_id} --why {'|'.join(STOP_REASONS)}"
        + (f" --decision {'|'.join(STOP_DECISIONS)}" if ask else "")
    )
    if not sys.stdin.isatty():
        print(later)
        return
    why = _choose("why was the robot stopped?", STOP_REASONS)
    decision = (
        _choose("does the stopped attempt count, or does the trial run again?", STOP_DECISIONS)
        if ask
        else None
    )
    if why is None or (ask and decision is None):
        print(later)
        return
    now = record_stop(study, attempt_id, why=why, decision=decision)
    print(f"  attempt {attempt_id}: {STOP_REASONS[why]}; the trial is {now.replace('_', ' ')}")


def _choose(question: str, options: dict[str, str]) -> str | None:
    keys = list(options)
    print(f"  {question}")
    for i, k in enumerate(keys, start=1):
        print(f"    {i}  {options[k]}")
    try:
        answer = input("  number (empty: decide later): ").strip()
    except EOFError:
        return None
    if answer.isdigit() and 1 <= int(answer) <= len(keys):
        return keys[int(answer) - 1]
    return None
