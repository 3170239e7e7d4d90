"""Making a study's report from its folder, as `studyapp report --study DIR` does: the trial table from the store,
the diffusion-time sweep when the study has one, everything written to reports/<UTC timestamp>/."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path
from typing import Any

TAU_SWEEP_NAME = "tau_sweep.csv"


def report_dir_name() -> str:
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")


def make_study_report(study_dir: Path, out: Path | None = None) -> Any:  # -> analysis.report.Report
    from analysis.report import build_report
    from analysis.schema import SchemaError, read_tau_sweep_csv
    from studyapp.errors import UserError
    from studyapp.export import load_trial_table

    study_dir = Path(study_dir)
    trials, provenance = load_trial_table(study_dir)
    out = out if out is not None else study_dir / "reports" / report_dir_name()
    tau_path = study_dir / "reports" / TAU_SWEEP_NAME
    try:
        tau = read_tau_sweep_csv(tau_path) if tau_path.is_file() else None
        return build_report(trials, provenance, out_dir=out, tau_sweep=tau)
    except SchemaError as exc:
        raise UserError(str(exc)) from None


def list_reports(study_dir: Path) -> list[Path]:
    """The study's report folders, newest first (those with a report.md)."""
    reports = Path(study_dir) / "reports"
    if not reports.is_dir():
        return []
    return sorted((p for p in reports.iterdir() if (p / "report.md").is_file()), reverse=True)
