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


def add_pacing(p: argparse.ArgumentParser, *, default: str) -> None:
    p.add_argument(
        "--pacing",
        choices=["realtime", "lockstep"],
        default=default,
        help=f"realtime: 60 Hz by the wall clock, the network and the adaptation in their own processes; "
        f"lockstep: the world waits for the computation, so results do not depend on the machine "
        f"(default {default})",
    )


def check_positive(name: str, value: int | None) -> None:
    from studyapp.errors import UserError

    if value is not None and value < 1:
        raise UserError(f"{name} must be at least 1, got {value}")


def print_summary(s) -> None:
    done = s.ran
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
    if s.rerun:
        print(f"  {len(s.rerun)} operator stop(s) sent the trial back to run again (the protocol's rule)")
    if s.skipped:
        reasons: dict[str, int] = {}
        for why in s.skipped.values():
            reasons[why] = reasons.get(why, 0) + 1
        print(f"  {len(s.skipped)} trial(s) skipped at preflight and left pending:")
        for why, n in sorted(reasons.items(), key=lambda kv: -kv[1]):
            print(f"    {n} x {why}")
    for trial, err in s.errors.items():
        print(f"  trial {trial} FAILED: {err}")
