"""`studyapp tau-sweep`: the diffusion-time study (Fig. 6) on synthetic arm frames, saved as a tidy CSV."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from studyapp.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    from studyapp.experiments.tau_sweep import DEFAULT_TAUS_M2

    parser = sub.add_parser(
        "tau-sweep",
        help="the diffusion-time study (Fig. 6): scalar and registration RMSE vs tau, as a CSV",
        description=(
            "Randomised synthetic frame pairs (arm, partly dressed sleeve, clutter, a rigid motion of up to "
            "5 cm and 10 degrees); for each diffusion time the scalar RMSE and the registration RMSE. "
            "Writes one row per tau and trial and prints the per-tau mean and standard deviation."
        ),
    )
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.csv", help="CSV file to write")
    parser.add_argument("--trials", type=int, default=50, help="randomised trials per tau (default 50)")
    parser.add_argument(
        "--taus",
        type=float,
        nargs="+",
        default=list(DEFAULT_TAUS_M2),
        metavar="TAU",
        help="diffusion times in m^2 (default " + " ".join(f"{t:g}" for t in DEFAULT_TAUS_M2) + ")",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the trials (default 0)")
    parser.add_argument(
        "--field",
        choices=("robust", "knn"),
        default="robust",
        help="robust: the paper's robust_laplacian construction (default); knn: the run-time variant",
    )
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    parser.set_defaults(func=_tau_sweep)


def _tau_sweep(args: argparse.Namespace) -> int:
    from studyapp.experiments.tau_sweep import summarise, timed_sweep

    if args.trials < 1:
        raise UserError(f"--trials must be at least 1, got {args.trials}")
    if any(t <= 0 for t in args.taus):
        raise UserError(f"--taus must be positive diffusion times in m^2, got {args.taus}")
    if args.workers < 1:
        raise UserError(f"--workers must be at least 1, got {args.workers}")
    out: Path = args.out
    if out.suffix.lower() != ".csv":
        raise UserError(f"--out must name a .csv file, got {out}")
    if not out.parent.exists():
        raise UserError(f"--out: folder {out.parent} does not exist")

    def progress(done: int, total: int) -> None:
        if not args.quiet:
            print(f"\rtrials {done}/{total}", end="", file=sys.stderr, flush=True)

    frame, seconds = timed_sweep(
        taus=args.taus,
        trials=args.trials,
        seed=args.seed,
        field_method=args.field,
        workers=args.workers,
        progress=progress,
    )
    if not args.quiet:
        print(file=sys.stderr)
    frame.to_csv(out, index=False)
    summary = summarise(frame)
    print(
        f"wrote {len(frame)} rows ({args.trials} trials x {len(args.taus)} taus) to {out} in {seconds:.0f} s"
    )
    print(summary.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    return 0
