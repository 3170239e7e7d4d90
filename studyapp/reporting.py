"""Making a study's report from its folder, as `studyapp report --study DIR` does: the trial table from the store,
the diffusion-time sweep when the study has one, everything written to reports/<UTC timestamp>/.

A blinded report (what the app makes while the experimenter is blinded) is the same analysis of a table whose
methods are their codes, labelled "method C", ordered by code, with whatever would name a method (labels,
checkpoints, the code key) left out; its folder carries a ``BLINDED`` marker, and the app lists only such reports
until the study is unblinded."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path
from typing import Any

TAU_SWEEP_NAME = "tau_sweep.csv"
BLINDED_MARKER = "BLINDED"


def report_dir_name(blinded: bool = False) -> str:
    return datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ") + ("-blinded" if blinded else "")


def blind_table(trials: Any, provenance: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """The trial table and provenance with methods replaced by their codes (a copy; the input is unchanged)."""
    codes: dict[str, str] = dict(provenance.get("method_codes") or {})
    if not codes:
        codes = dict(zip(trials["method"], trials["method_code"], strict=False))
    out = trials.copy()
    out["method"] = out["method"].map(codes)
    out["method_label"] = "method " + out["method"]
    out = out.drop(columns=[c for c in ("method_code",) if c in out.columns])
    ordered = sorted(set(codes.values()))
    blinded = {
        k: v for k, v in provenance.items() if k not in ("method_codes", "method_labels", "checkpoints")
    }
    blinded["methods"] = ordered
    blinded["method_labels"] = {c: f"method {c}" for c in ordered}
    blinded["blinded"] = True
    return out, blinded


def make_study_report(
    study_dir: Path,
    out: Path | None = None,
    *,
    blinded: bool = False,
    exclude_timing_degraded: bool = False,
    tau_sweep: Any = None,
) -> Any:  # -> Report
    """The study's report (the app's and `studyapp report --study`'s): ``tau_sweep`` a table read by the caller,
    or None for the study's own reports/tau_sweep.csv when it has one."""
    from analysis.report import build_report
    from analysis.schema import SchemaError, read_tau_sweep_csv
    from studyapp.errors import UserError
    from studyapp.export import load_trial_table

    study_dir = Path(study_dir)
    trials, provenance = load_trial_table(study_dir)
    if blinded:
        trials, provenance = blind_table(trials, provenance)
    out = out if out is not None else study_dir / "reports" / report_dir_name(blinded)
    tau_path = study_dir / "reports" / TAU_SWEEP_NAME
    try:
        tau = (
            tau_sweep
            if tau_sweep is not None
            else (read_tau_sweep_csv(tau_path) if tau_path.is_file() else None)
        )
        report = build_report(
            trials,
            provenance,
            out_dir=out,
            tau_sweep=tau,
            appendix=safety_replays(study_dir, blinded=blinded),
            exclude_timing_degraded=exclude_timing_degraded,
        )
    except SchemaError as exc:
        raise UserError(str(exc)) from None
    if blinded:
        (Path(report.out_dir) / BLINDED_MARKER).write_text(
            "Methods are shown by their blinded codes; the study was blinded when this report was made.\n",
            encoding="utf-8",
        )
    return report


def safety_replays(study_dir: Path, *, blinded: bool) -> Any:
    """The report's last section: each safety event of the study with a link to its trial's replay figure (the
    attempt with the event and any other attempt of its trial on one time axis), drawn by studyapp.replay. A
    blinded report's figures keep the adaptation's details out, as the app does."""

    def appendix(doc: Any, out: Path) -> list[Path]:
        from studyapp.overview import overview
        from studyapp.replay import open_trial
        from studyapp.replay.figure import write_png
        from studyapp.study.folders import open_study

        with open_study(study_dir) as study:
            events = overview(study).safety_events
            if not events:
                return []
            doc.heading(2, "Safety events and their replays")
            items, written = [], []
            for e in events:
                name = f"replays/a{e.attempt_id:06d}.png"
                limit = f" (limit {e.limit:g})" if e.limit is not None else ""
                value = f" {e.value:.1f}" if e.value is not None else ""
                line = f"{e.label}: {e.kind.replace('_', ' ')}{value}{limit} at {e.t_s:.2f} s"
                replays = open_trial(study, e.attempt_id)
                if not replays:
                    items.append(f"{line} (no recording to replay)")
                    continue
                (out / "replays").mkdir(exist_ok=True)
                if not (out / name).exists():
                    write_png(replays, out / name, engineering=not blinded)
                    written.append(out / name)
                items.append(f"{line}: replay {name}")
            doc.bullets(items)
            for path in written:
                doc.image(f"replays/{path.name}", f"replay of attempt {int(path.stem[1:])}")
            return written

    return appendix


def report_is_blinded(folder: Path) -> bool:
    return (Path(folder) / BLINDED_MARKER).is_file()


def list_reports(study_dir: Path) -> list[Path]:
    """The study's report folders, newest first (those with a report.md)."""
    reports = Path(study_dir) / "reports"
    if not reports.is_dir():
        return []
    return sorted((p for p in reports.iterdir() if (p / "report.md").is_file()), reverse=True)
