"""`studyapp report`: the paper's tables, figures and statistics for a study folder or an exported CSV.

Two spellings, one result: ``--study DIR`` is the app's own report (studyapp.reporting.make_study_report: the
store read through the exporter, each safety event's replay in an appendix); ``--trials FILE.csv`` reads an export
(with FILE.meta.json beside it for the provenance).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from studyapp.errors import UserError
from studyapp.reporting import TAU_SWEEP_NAME  # looked for in DIR/reports/ when --tau-sweep is not given


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="write the tables, figures, statistics and report.md/.html of a study",
        description="Write table_garments/table_motions (.csv/.md/.tex), the figures (PNG+PDF), "
        "results.json, report.md and a self-contained report.html.",
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--study", type=Path, metavar="DIR", help="the study folder")
    source.add_argument("--trials", type=Path, metavar="FILE.csv", help="an exported trial table")
    p.add_argument(
        "--meta",
        type=Path,
        metavar="FILE.meta.json",
        help="provenance of --trials (default: FILE.meta.json beside the CSV, when present)",
    )
    p.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="report folder (required with --trials; default with --study: DIR/reports/<UTC timestamp>)",
    )
    p.add_argument(
        "--tau-sweep",
        type=Path,
        metavar="FILE.csv",
        help=f"diffusion-time sweep for Fig. 6 (tau, trial, scalar_rmse, registration_rmse); "
        f"default with --study: DIR/reports/{TAU_SWEEP_NAME} when present",
    )
    p.add_argument(
        "--exclude-timing-degraded",
        action="store_true",
        help="leave out trials whose loop missed the protocol's rates (flagged `timing_degraded`); the report "
        "says how many either way",
    )
    p.set_defaults(func=run)


def _read_table(reader, path: Path, *args, what: str):
    """Read a CSV the way `reader` does, turning an empty, binary or malformed file into one message naming it."""
    import codecs

    import pandas as pd

    if path.is_dir():
        raise UserError(f"{what} {path} is a folder, not a CSV file")
    if path.is_file():
        with open(path, "rb") as f:
            head = f.read(1 << 16)
        try:
            codecs.getincrementaldecoder("utf-8")().decode(head, final=False)  # a cut last character is fine
        except UnicodeDecodeError:
            head = b"\x00"
        if b"\x00" in head:
            raise UserError(f"{what} {path} is not a text CSV file (it holds binary data)")
    try:
        return reader(path, *args)
    except pd.errors.EmptyDataError:
        raise UserError(f"{what} {path} is empty (no header, no rows)") from None
    except UnicodeDecodeError:
        raise UserError(f"{what} {path} is not a text CSV file (it holds binary data)") from None
    except pd.errors.ParserError as exc:
        first = (str(exc).splitlines() or [""])[0]
        raise UserError(f"{what} {path} cannot be read as CSV ({first})") from None


def _check_out(out: Path | None) -> None:
    if out is not None and out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")


def run(args: argparse.Namespace) -> int:
    from analysis.report import build_report
    from analysis.schema import SchemaError, read_tau_sweep_csv, read_trials_csv
    from studyapp.reporting import make_study_report, report_dir_name

    if args.meta is not None and args.trials is None:
        raise UserError("--meta goes with --trials (a study folder carries its own provenance)")
    tau_path: Path | None = args.tau_sweep
    try:
        if args.study is not None:
            study_dir = Path(args.study)
            if not study_dir.is_dir():
                raise UserError(f"--study {study_dir}: no such folder")
            if tau_path is None and (study_dir / "reports" / TAU_SWEEP_NAME).is_file():
                tau_path = study_dir / "reports" / TAU_SWEEP_NAME
            tau = (
                _read_table(read_tau_sweep_csv, tau_path, what="tau sweep") if tau_path is not None else None
            )
            _check_out(args.out)
            report = make_study_report(
                study_dir,
                args.out if args.out is not None else study_dir / "reports" / report_dir_name(),
                tau_sweep=tau,
                exclude_timing_degraded=args.exclude_timing_degraded,
            )
        else:
            if args.out is None:
                raise UserError("--out DIR is required with --trials")
            trials, provenance = _read_table(read_trials_csv, args.trials, args.meta, what="trial table")
            if len(trials) == 0:
                raise UserError(f"--trials {args.trials}: the table has a header but no trial rows")
            tau = (
                _read_table(read_tau_sweep_csv, tau_path, what="tau sweep") if tau_path is not None else None
            )
            _check_out(args.out)
            report = build_report(
                trials,
                provenance,
                out_dir=args.out,
                tau_sweep=tau,
                exclude_timing_degraded=args.exclude_timing_degraded,
            )
    except SchemaError as exc:
        raise UserError(str(exc)) from None
    n_figures = sum(1 for f in report.files if f.suffix == ".png")
    print(f"wrote the report to {report.out_dir} ({len(report.files)} files, {n_figures} figures)")
    print(
        f"  PARTIAL study: {report.partial[0]}"
        if report.partial
        else "  study complete: every planned trial has an outcome"
    )
    print(f"  open {report.out_dir / 'report.html'}")
    return 0
