"""The tidy trial table (what `studyapp export` writes): its columns, their checks, and reading it from CSV.

Every analysis entry point passes its input through :func:`validate_trials`, so a bad export fails here with
a message naming the column, not three modules later with a pandas traceback.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from protocols import vocabulary as V


class SchemaError(ValueError):
    """The trial (or tau-sweep) table does not have the documented columns or values."""


# Column name -> kind, in the export's order (/work/notes/export_format.md). Unknown columns are kept as read.
TRIAL_COLUMNS: dict[str, str] = {
    "study": "str",
    "protocol": "str",
    "protocol_kind": "str",
    "participant": "str",
    "participant_slot": "int",
    "sex": "str",
    "height_cm": "float",
    "arm_length_cm": "float",
    "block": "int",
    "order": "int",
    "trial_id": "int",
    "garment": "str",
    "motion": "str",
    "method": "str",
    "method_label": "str",
    "method_code": "str",
    "speed_rad_s": "float",
    "amplitude_cm": "float",
    "frequency_hz": "float",
    "body_model": "str",
    "motion_seed": "int",
    "status": "str",
    "attempt": "int",
    "n_attempts": "int",
    "termination_reason": "str",
    "covered_arm_length_cm": "float",
    "dressing_ratio": "float",
    "insertion_success": "bool",
    "freedom_of_movement": "float",
    "comfort": "float",
    "freedom_of_movement_level": "int",
    "comfort_level": "int",
    "simulated": "bool",
    "ratings_simulated": "bool",
    "backend": "str",
    "tier": "str",
    "started_at": "str",
    "ended_at": "str",
    "duration_s": "float",
    "timing_degraded": "bool",
    "stop_reason": "str",
    "stop_decision": "str",
}

# Without these no table, figure or test can be made.
REQUIRED_TRIAL_COLUMNS: tuple[str, ...] = ("method", "dressing_ratio", "insertion_success")

# The two subjective ratings (V.RATINGS: score column -> display label) have six levels each, level 0 the best.
N_RATING_LEVELS = len(V.RATING_SCORES)

TAU_COLUMNS: tuple[str, ...] = ("tau", "trial", "scalar_rmse", "registration_rmse")

# A table read without its provenance (a CSV in a notebook) is ordered and labelled by the vocabulary's own
# orders: protocols.vocabulary is pure data (stdlib only), the one module of protocols/ that analysis/ reads.
REFERENCE_METHOD = "ours"

_TRUE = {"true", "1", "yes", "t", "y"}
_FALSE = {"false", "0", "no", "f", "n"}


def _is_missing(value: Any) -> bool:
    if value is None or value is pd.NA or value is pd.NaT:
        return True
    if isinstance(value, float | np.floating):
        return math.isnan(float(value))
    return isinstance(value, str) and value.strip() == ""


def _rows_text(index: Iterable[Any], limit: int = 5) -> str:
    rows = list(index)
    shown = ", ".join(str(r) for r in rows[:limit])
    return shown + (f", ... ({len(rows)} in all)" if len(rows) > limit else "")


def _coerce_column(name: str, kind: str, series: pd.Series) -> pd.Series:
    missing = series.map(_is_missing).astype(bool)
    if kind == "str":
        values = [None if m else str(v).strip() for v, m in zip(series, missing, strict=True)]
        return pd.Series(values, index=series.index, dtype="str", name=name)
    if kind == "bool":
        out: list[bool | None] = []
        bad: list[Any] = []
        for idx, (value, is_missing) in enumerate(zip(series, missing, strict=True)):
            if is_missing:
                out.append(None)
            elif isinstance(value, bool | np.bool_ | int | float | np.integer | np.floating) and float(
                value
            ) in (0.0, 1.0):
                out.append(bool(value))
            elif isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
                out.append(value.strip().lower() in _TRUE)
            else:
                out.append(None)
                bad.append(series.index[idx])
        if bad:
            example = series.loc[bad[0]]
            raise SchemaError(
                f"column {name!r}: expected True/False (or empty for missing), got {example!r} "
                f"in row(s) {_rows_text(bad)}"
            )
        return pd.Series(out, index=series.index, dtype="boolean", name=name)
    # numeric kinds
    as_text = series.where(~missing, None)
    numeric = pd.to_numeric(as_text, errors="coerce")
    bad_mask = numeric.isna() & ~missing
    if bad_mask.any():
        bad_rows = series.index[bad_mask.to_numpy()]
        raise SchemaError(
            f"column {name!r}: expected a number, got {series.loc[bad_rows[0]]!r} in row(s) {_rows_text(bad_rows)}"
        )
    numeric = numeric.astype("float64")
    if kind == "float":
        return numeric.rename(name)
    finite = numeric.dropna()
    not_integral = finite[(finite != np.round(finite)) | ~np.isfinite(finite)]
    if len(not_integral):
        raise SchemaError(
            f"column {name!r}: expected whole numbers, got {not_integral.iloc[0]!r} "
            f"in row(s) {_rows_text(not_integral.index)}"
        )
    return numeric.astype("Int64").rename(name)


def _check_range(df: pd.DataFrame, name: str, low: float, high: float) -> None:
    if name not in df.columns:
        return
    values = df[name]
    bad = values.notna() & ((values < low) | (values > high))
    if bad.any():
        rows = df.index[bad.to_numpy(dtype=bool)]
        raise SchemaError(
            f"column {name!r}: values must lie in [{low:g}, {high:g}], got {values.loc[rows[0]]!r} "
            f"in row(s) {_rows_text(rows)}"
        )


def _check_ratings(df: pd.DataFrame) -> None:
    scores = np.asarray(V.RATING_SCORES)
    for score_col in V.RATINGS:
        level_col = f"{score_col}_level"
        if level_col in df.columns:
            _check_range(df, level_col, 0, N_RATING_LEVELS - 1)
        if score_col in df.columns:
            values = df[score_col].to_numpy(dtype=float)
            present = ~np.isnan(values)
            distance = np.abs(values[:, None] - scores[None, :]).min(axis=1)
            bad = present & (distance > 1e-6)
            if bad.any():
                rows = df.index[bad]
                raise SchemaError(
                    f"column {score_col!r}: a rating score must be one of "
                    f"{', '.join(f'{s:.1f}' for s in V.RATING_SCORES)}, got {df[score_col].loc[rows[0]]!r} "
                    f"in row(s) {_rows_text(rows)}"
                )
            # Snap float noise from a round trip (0.6000000001) onto the exact level score.
            snapped = np.where(present, np.round(values * 5) / 5, np.nan)
            df[score_col] = snapped
        if score_col in df.columns and level_col in df.columns:
            level = df[level_col].astype("float64").to_numpy()
            score = df[score_col].to_numpy(dtype=float)
            both = ~np.isnan(level) & ~np.isnan(score)
            expected = 1.0 - 0.2 * level
            bad = both & (np.abs(expected - score) > 1e-6)
            if bad.any():
                rows = df.index[bad]
                raise SchemaError(
                    f"columns {score_col!r} and {level_col!r} disagree (score must be 1.0 - 0.2 * level), "
                    f"in row(s) {_rows_text(rows)}"
                )
        elif level_col in df.columns:
            # Only levels exported: derive the scores the analysis works on.
            df[score_col] = 1.0 - 0.2 * df[level_col].astype("float64")


def validate_trials(trials: pd.DataFrame) -> pd.DataFrame:
    """Check the tidy trial table and return a normalised copy (one dtype per documented column).

    Strings become pandas ``str`` (missing = NaN), whole numbers ``Int64``, reals ``float64`` and flags
    ``boolean``; an empty cell is missing, never 0. Raises :class:`SchemaError` naming the column.
    """
    if not isinstance(trials, pd.DataFrame):
        raise SchemaError(f"expected a pandas DataFrame of trials, got {type(trials).__name__}")
    missing = [c for c in REQUIRED_TRIAL_COLUMNS if c not in trials.columns]
    if missing:
        raise SchemaError(
            f"missing column(s) {', '.join(repr(c) for c in missing)} in the trial table; "
            f"columns present: {', '.join(map(str, trials.columns)) or '(none)'}"
        )
    duplicated = trials.columns[trials.columns.duplicated()].tolist()
    if duplicated:
        raise SchemaError(f"column(s) {', '.join(map(repr, duplicated))} appear more than once")
    df = trials.reset_index(drop=True).copy()
    for name, kind in TRIAL_COLUMNS.items():
        if name in df.columns:
            df[name] = _coerce_column(name, kind, df[name])
    no_method = df["method"].isna()
    if no_method.any():
        raise SchemaError(f"column 'method': empty in row(s) {_rows_text(df.index[no_method.to_numpy()])}")
    _check_range(df, "dressing_ratio", 0.0, 1.0)
    for name in ("speed_rad_s", "amplitude_cm", "frequency_hz", "duration_s", "covered_arm_length_cm"):
        _check_range(df, name, 0.0, math.inf)
    _check_ratings(df)
    if "protocol_kind" in df.columns:
        kinds = set(df["protocol_kind"].dropna()) - {"human", "capability", "sim_benchmark"}
        if kinds:
            raise SchemaError(
                f"column 'protocol_kind': expected human, capability or sim_benchmark, got {sorted(kinds)}"
            )
    return df


def validate_tau_sweep(tau_sweep: pd.DataFrame) -> pd.DataFrame:
    """Check the diffusion-time sweep table (tau, trial, scalar_rmse, registration_rmse); return a copy."""
    if not isinstance(tau_sweep, pd.DataFrame):
        raise SchemaError(f"expected a pandas DataFrame for the tau sweep, got {type(tau_sweep).__name__}")
    missing = [c for c in TAU_COLUMNS if c not in tau_sweep.columns]
    if missing:
        raise SchemaError(
            f"tau sweep: missing column(s) {', '.join(map(repr, missing))}; "
            f"columns present: {', '.join(map(str, tau_sweep.columns)) or '(none)'}"
        )
    df = tau_sweep.reset_index(drop=True).copy()
    for name in TAU_COLUMNS:
        kind = "int" if name == "trial" else "float"
        try:
            df[name] = _coerce_column(name, kind, df[name])
        except SchemaError as exc:
            raise SchemaError(f"tau sweep: {exc}") from None
    if df["tau"].isna().any():
        raise SchemaError(f"tau sweep: column 'tau' empty in row(s) {_rows_text(df.index[df['tau'].isna()])}")
    for name in ("tau", "scalar_rmse", "registration_rmse"):
        try:
            _check_range(df, name, 0.0, math.inf)
        except SchemaError as exc:
            raise SchemaError(f"tau sweep: {exc}") from None
    return df


def meta_path_for(csv_path: Path) -> Path:
    """``FILE.csv`` -> ``FILE.meta.json`` (where the exporter writes the provenance)."""
    name = csv_path.name
    stem = name[: -len(".csv")] if name.lower().endswith(".csv") else name
    return csv_path.with_name(stem + ".meta.json")


def read_trials_csv(path: Path | str, meta_path: Path | str | None = None) -> tuple[pd.DataFrame, dict]:
    """Read an exported trial CSV (and its ``.meta.json`` beside it when present): (trials, provenance).

    Every cell is read as text and typed by :func:`validate_trials`, so the result does not depend on
    pandas' type guessing (a column of empty cells stays missing, "True" stays a flag).
    """
    path = Path(path)
    if not path.is_file():
        raise SchemaError(f"trial table {str(path)!r} does not exist")
    raw = pd.read_csv(path, dtype=str, keep_default_na=False)
    _check_export_file(raw, path)
    trials = validate_trials(raw)
    provenance: dict = {}
    meta = Path(meta_path) if meta_path is not None else meta_path_for(path)
    if meta_path is not None and not meta.is_file():
        raise SchemaError(f"metadata file {str(meta)!r} does not exist")
    if meta.is_file():
        try:
            content = json.loads(meta.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise SchemaError(f"metadata file {str(meta)!r} is not valid JSON: {exc}") from None
        if not isinstance(content, dict):
            raise SchemaError(f"metadata file {str(meta)!r}: expected a JSON object")
        provenance = dict(content.get("provenance", {}))
    return trials, provenance


def _check_export_file(raw: pd.DataFrame, path: Path) -> None:
    """A trial table read from a file is an export: only the documented columns (a misspelt or foreign one
    would be carried along unread), and one row per planned trial (a trial id twice would count its trial
    twice, with conflicting outcomes). A DataFrame handed to :func:`validate_trials` may carry more columns."""
    unknown = [c for c in raw.columns if c not in TRIAL_COLUMNS]
    if unknown:
        raise SchemaError(
            f"trial table {str(path)!r}: unknown column(s) {', '.join(map(repr, unknown))}; an export has only "
            "the documented columns (studyapp export writes them, listed in its .dictionary.md)"
        )
    if "trial_id" in raw.columns:
        ids = raw["trial_id"].str.strip()
        twice = (ids != "") & ids.duplicated(keep=False)
        if twice.any():
            lines = [i + 2 for i in raw.index[twice.to_numpy()]]  # the header is line 1
            raise SchemaError(
                f"trial table {str(path)!r}: trial id(s) {', '.join(sorted(set(ids[twice]), key=_id_order))} "
                f"appear in more than one row (lines {_rows_text(lines)}); an export has one row per trial"
            )


def _id_order(text: str) -> tuple[int, str]:
    return (int(text), "") if text.isdigit() else (1 << 62, text)


def read_tau_sweep_csv(path: Path | str) -> pd.DataFrame:
    """Read the adaptation study's tau sweep (columns tau, trial, scalar_rmse, registration_rmse)."""
    path = Path(path)
    if not path.is_file():
        raise SchemaError(f"tau sweep {str(path)!r} does not exist")
    return validate_tau_sweep(pd.read_csv(path, dtype=str, keep_default_na=False))


def _ordered(seen: Iterable[str], preferred: Iterable[str]) -> tuple[str, ...]:
    seen_set = set(seen)
    head = [k for k in preferred if k in seen_set]
    return (*head, *sorted(seen_set - set(head)))


def _level_label(key: str) -> str:
    return key.replace("_", " ").capitalize()


@dataclass(frozen=True, kw_only=True)
class StudyLayout:
    """Which factor levels the analysis shows, in which order, under which labels."""

    methods: tuple[str, ...]
    method_labels: Mapping[str, str]
    garments: tuple[str, ...]
    motions: tuple[str, ...]
    reference_method: str
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if not self.methods:
            raise ValueError("methods: expected at least one method")
        if self.reference_method not in self.methods:
            raise ValueError(f"reference_method: {self.reference_method!r} is not one of {self.methods}")
        missing = [m for m in self.methods if m not in self.method_labels]
        if missing:
            raise ValueError(f"method_labels: no label for {missing}")

    def label(self, method: str) -> str:
        return self.method_labels[method]

    @staticmethod
    def garment_label(key: str) -> str:
        return _level_label(key)

    @staticmethod
    def motion_label(key: str) -> str:
        return _level_label(key)


def study_layout(trials: pd.DataFrame, provenance: Mapping[str, Any] | None = None) -> StudyLayout:
    """Order and label methods, garments and motions: the provenance's protocol order where it has one."""
    provenance = provenance or {}
    notes: list[str] = []
    seen_methods = list(dict.fromkeys(trials["method"].dropna()))
    if provenance.get("methods"):
        declared = [str(m) for m in provenance["methods"]]
        extra = [m for m in seen_methods if m not in declared]
        if extra:
            notes.append(f"methods not in the protocol's list, shown last: {', '.join(sorted(extra))}")
        methods = (*declared, *sorted(extra))
    else:
        methods = _ordered(seen_methods, V.METHODS)
        notes.append(
            "no provenance: methods ordered by the canonical protocol's order, others alphabetically"
        )
    labels: dict[str, str] = {}
    declared_labels = dict(provenance.get("method_labels") or {})
    column_labels: dict[str, str] = {}
    if "method_label" in trials.columns:
        pairs = trials[["method", "method_label"]].dropna().drop_duplicates("method")
        column_labels = dict(zip(pairs["method"], pairs["method_label"], strict=True))
    for m in methods:
        labels[m] = str(declared_labels.get(m) or column_labels.get(m) or V.METHODS.get(m) or m)

    def levels(column: str, key: str, known: Iterable[str]) -> tuple[str, ...]:
        seen = list(trials[column].dropna().unique()) if column in trials.columns else []
        if provenance.get(key):
            declared = [str(v) for v in provenance[key]]
            return (*declared, *sorted(set(seen) - set(declared)))
        return _ordered(seen, known)

    reference = REFERENCE_METHOD if REFERENCE_METHOD in methods else methods[0]
    if provenance.get("blinded"):  # methods are codes: the reference is the first code, and no name is said
        notes.append(
            f"blinded report: methods by their codes; contrasts are against the first code, {reference!r}"
        )
    elif reference != REFERENCE_METHOD:
        notes.append(f"no method {REFERENCE_METHOD!r}: contrasts are against {reference!r}")
    return StudyLayout(
        methods=tuple(methods),
        method_labels=labels,
        garments=levels("garment", "garments", V.GARMENTS),
        motions=levels("motion", "motions", V.MOTIONS),
        reference_method=reference,
        notes=tuple(notes),
    )
