"""`studyapp train --method NAME --demos PATH --out CKPT`: train a policy on a demonstration store (the operation:
studyapp.training_jobs.train_policy)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from studyapp.errors import UserError


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "train",
        help="train a policy on a demonstration store",
        description="Train one method on a demonstration store. The checkpoint holds the EMA weights, the "
        "normaliser, the configuration, every inference setting and the data hash; the loss curve is "
        "written beside it as CKPT.loss.csv and CKPT.loss.png.",
    )
    parser.add_argument(
        "--method",
        required=True,
        help="method key (ours, dp3, dp_image, diff_mpc, bc_lstm); diff_mpc trains on exploratory data",
    )
    parser.add_argument("--demos", required=True, type=Path, help="demonstration store folder")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint file to write")
    parser.add_argument("--epochs", type=int, default=None, help="epochs in total (default: the method's)")
    parser.add_argument("--seed", type=int, default=0, help="seed for weights, batches and noise (default 0)")
    parser.add_argument("--device", default="auto", help="cpu, cuda or auto (cuda when present; default)")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's, one per core); give 1 to each of several trainings run "
        "side by side, or their threads fight over the cores and all of them slow down several-fold",
    )
    parser.add_argument(
        "--profile", default="cpu", choices=("cpu", "field"), help="network sizes (default cpu)"
    )
    parser.add_argument(
        "--num-points", type=int, default=None, help="points per cloud (default: the method's)"
    )
    parser.add_argument("--batch-size", type=int, default=None, help="batch size (default: the method's)")
    parser.add_argument(
        "--prediction-type",
        choices=("epsilon", "sample"),
        default=None,
        help="diffusion target: epsilon (noise) or sample (x0); default: the method's. Recorded in the checkpoint.",
    )
    parser.add_argument("--resume", action="store_true", help="continue from --out to --epochs in total")
    parser.add_argument(
        "--init-from",
        type=Path,
        default=None,
        metavar="CKPT",
        help="fine-tune: start from this checkpoint's weights, configuration and normalisers (same method), "
        "with a fresh optimiser and schedule over --epochs; recorded in the new checkpoint",
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing --out")
    parser.add_argument(
        "--progress-json",
        action="store_true",
        help="instead of progress bars, one JSON object per line on stderr (events start, step, epoch, log, "
        "done) for a program that shows the progress (the terminal app's training panel)",
    )
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    _check_args(args)
    from studyapp.training_jobs import train_policy, training_config

    config = training_config(args.method, args.profile, args.prediction_type)
    emit = _json_lines(args) if args.progress_json else None
    result = train_policy(
        threads=args.threads,
        config=config,
        method=args.method,
        demos=args.demos,
        out=args.out,
        profile=args.profile,
        epochs=args.epochs,
        seed=args.seed,
        device=args.device,
        resume=args.resume,
        init_from=args.init_from,
        num_points=args.num_points,
        batch_size=args.batch_size,
        show_progress=emit is None,
        log=(lambda msg: print(msg, file=sys.stderr)) if emit is None else emit.log,
        on_step=emit.step if emit is not None else None,
        on_epoch=emit.epoch if emit is not None else None,
    )
    if emit is not None:
        emit.done(result)
    last = f"{result.epoch_losses[-1]:.5f}" if result.epoch_losses else "-"
    print(f"{result.method}: {result.epochs_done} epochs, {result.global_step} steps, last epoch loss {last}")
    print(f"  checkpoint  {result.out}")
    print(f"  loss curve  {result.curve_csv}  {result.curve_png}")
    print(f"  data hash   {result.data_hash}")
    print(f"  wall time   {result.wall_s:.1f} s")
    return 0


def _check_loads(path: Path) -> None:
    """A checkpoint to start from that does not load is one line, before anything is written, never a traceback."""
    from studyapp.checkpoints import check_readable

    try:
        check_readable(path)
    except UserError as exc:
        raise UserError(f"--init-from: {exc}") from None


def _check_args(args: argparse.Namespace) -> None:
    """Refuse what cannot be trained before torch is loaded, each by the flag that is wrong."""
    from studyapp.training_jobs import check_train_request

    check_train_request(args.method, args.demos, args.epochs)
    if args.init_from is not None:
        if args.resume:
            raise UserError(
                "--init-from and --resume exclude each other (a resumed fine-tune keeps its origin)"
            )
        if not args.init_from.is_file():
            raise UserError(f"--init-from: no checkpoint at {args.init_from}")
        _check_loads(args.init_from)
        if args.prediction_type is not None or args.num_points is not None:
            raise UserError(
                "--init-from: the configuration comes from that checkpoint; drop --prediction-type/--num-points"
            )
    if args.out.exists() and not (args.resume or args.force):
        raise UserError(f"--out: {args.out} exists; pass --resume to continue it or --force to overwrite")
    if args.resume and not args.out.is_file():
        raise UserError(f"--resume: no checkpoint at {args.out}")
    for flag, value in (("--num-points", args.num_points), ("--batch-size", args.batch_size)):
        if value is not None and value < 1:
            raise UserError(f"{flag}: expected >= 1, got {value}")
    if args.threads is not None and args.threads < 1:
        raise UserError(f"--threads: expected >= 1, got {args.threads}")
    if args.device not in ("auto", "cpu") and not args.device.startswith("cuda"):
        raise UserError(f"--device: expected cpu, cuda or auto, got {args.device!r}")


class _json_lines:
    """--progress-json: the run's progress as JSON lines on stderr (studyapp.training_jobs reads them). Steps
    at most ten a second (and the last one); every epoch; the result at the end."""

    def __init__(self, args: argparse.Namespace) -> None:
        import time

        self._clock = time.perf_counter
        self._t0 = self._clock()
        self._last_step_t = -1.0
        self.epochs = args.epochs
        self._write(
            event="start", method=args.method, demos=str(args.demos), out=str(args.out), epochs=args.epochs
        )

    def _write(self, **record: object) -> None:
        import json

        print(json.dumps(record), file=sys.stderr, flush=True)

    def log(self, message: str) -> None:
        self._write(event="log", message=message)

    def step(self, p) -> None:  # policies.train.StepProgress
        now = self._clock()
        self.epochs = p.epochs
        if now - self._last_step_t >= 0.1 or p.step == p.steps_total:
            self._last_step_t = now
            self._write(event="step", epoch=p.epoch, epochs=p.epochs, step=p.step, steps_total=p.steps_total,
                        loss=p.loss, elapsed_s=round(now - self._t0, 3))  # fmt: skip

    def epoch(self, epoch: int, loss: float) -> None:
        self._write(event="epoch", epoch=epoch, epochs=self.epochs, loss=loss,
                    elapsed_s=round(self._clock() - self._t0, 3))  # fmt: skip

    def done(self, result) -> None:  # policies.train.TrainResult
        self._write(event="done", method=result.method, out=str(result.out), epochs_done=result.epochs_done,
                    global_step=result.global_step,
                    last_loss=result.epoch_losses[-1] if result.epoch_losses else None,
                    data_hash=result.data_hash, wall_s=round(result.wall_s, 3), curve_png=str(result.curve_png))  # fmt: skip
