"""The study report: tables, figures, headline numbers and statistics from one trial table, in one folder.

``build_report(trials, provenance, out_dir=...)`` writes table_*.{csv,md,tex}, fig*.{png,pdf},
results.json, report.md and a self-contained report.html. It works on any tidy trial table (an export's
CSV in a notebook included) and on partial studies, which it says are partial.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from analysis import stats as st
from analysis.document import Document
from analysis.schema import (
    StudyLayout,
    read_tau_sweep_csv,
    read_trials_csv,
    study_layout,
    validate_tau_sweep,
    validate_trials,
)
from analysis.subsets import TrialSubsets, split_trials
from analysis.tables import CellTable, cell_table, to_latex, to_markdown, write_csv
from protocols.vocabulary import RATINGS

# Provenance keys shown first, in this order; any others follow alphabetically.
_PROVENANCE_ORDER = (
    "study",
    "protocol",
    "protocol_kind",
    "protocol_sha256",
    "seed",
    "software_version",
    "exported_at",
    "deidentified",
    "n_planned_trials",
)
_PROVENANCE_PER_METHOD = ("methods", "method_labels", "method_codes", "checkpoints")

STATISTICS_METHODS = (
    "Dressing ratio: a linear mixed model (statsmodels MixedLM, REML) with method as a fixed effect, "
    "treatment-coded against {ref}, and a random intercept per participant, because each participant "
    "contributes repeated trials of every method. Coefficients are differences in mean dressing ratio from "
    "{ref} with Wald 95% intervals; their p-values are Holm-corrected over the contrasts. As a check that "
    "does not assume normal residuals (dressing ratios pile up at 1.0), the Friedman/Wilcoxon procedure "
    "below is also run on the dressing ratio.",
    "Ratings (freedom of movement, comfort; six ordinal levels scored 1.0 to 0.0): each participant's mean "
    "score per method, then a Friedman test over participants with complete data (effect size Kendall's W), "
    "then planned Wilcoxon signed-rank contrasts of {ref} against each other method (zero differences "
    "dropped; p-values from the exact permutation distribution, which stays exact with tied ranks), "
    "Holm-corrected (multipletests method='holm', passed explicitly), with the matched-pairs rank-biserial "
    "correlation as effect size (positive: {ref} rated higher). Only ratings given by people enter these "
    "tests; ratings from the virtual-participant model are described apart.",
    "Insertion success: Wilson 95% intervals per method. When every trial belongs to a participant x "
    "condition block that each method ran once (the canonical protocol), trials of two methods form "
    "matched pairs and the test is McNemar's exact test (two-sided binomial on the discordant pairs); "
    "otherwise (independent randomised trials, e.g. the simulation benchmark) Fisher's exact test. Exact "
    "tests because a logistic model has no finite estimate when a method succeeds in every trial. Effect "
    "size: the difference in success rate ({ref} minus the other; paired for McNemar), odds ratio in "
    "results.json. Holm-corrected over the contrasts. McNemar treats the pairs as independent, although "
    "each participant contributes several; read its p-values as approximate for this clustering.",
)


@dataclass(frozen=True, kw_only=True)
class Report:
    """What ``build_report`` made: the folder, the files written, and the numbers behind them."""

    out_dir: Path
    files: tuple[Path, ...]
    layout: StudyLayout
    subsets: TrialSubsets
    tables: Mapping[str, CellTable]
    headline: Mapping[str, Any]
    statistics: Mapping[str, Any]
    partial: tuple[str, ...] = field(default=())  # empty when every planned trial has an outcome
    notes: tuple[str, ...] = field(default=())


# ------------------------------------------------------------------------------------------------ formatting


def _num(value: float | None, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—" if value is None or math.isnan(value) else ("inf" if value > 0 else "-inf")
    return f"{value:.{digits}f}"


def _p(value: float | None) -> str:
    if value is None:
        return "—"
    return "< 0.0001" if value < 1e-4 else f"{value:.4f}"


def _p_eq(value: float | None) -> str:
    text = _p(value)
    return f"p {text}" if text.startswith("<") else f"p = {text}"


def _mean_sd(d: Mapping[str, Any], digits: int = 3) -> str:
    if not d["n"]:
        return "—"
    sd = "—" if d["sd"] is None else f"{d['sd']:.{digits}f}"
    return f"{d['mean']:.{digits}f} ± {sd}"


def _rate(s: Mapping[str, Any]) -> str:
    if not s["n"]:
        return "—"
    return f"{100 * s['rate']:.1f}%"


def _wilson(s: Mapping[str, Any]) -> str:
    if not s["n"]:
        return "—"
    return f"{100 * s['wilson_low']:.1f}–{100 * s['wilson_high']:.1f}%"


def _pct_sd(value: float | None) -> str:
    return "—" if value is None else f"{100 * value:.1f}%"


# ------------------------------------------------------------------------------------------------ sections


def _provenance_section(doc: Document, provenance: Mapping[str, Any], layout: StudyLayout) -> None:
    doc.heading(1, "Provenance")
    if not provenance:
        doc.paragraph(
            "No provenance was given (a trial table read without its .meta.json): protocol hash, seed, "
            "software version and checkpoint hashes are unknown for these numbers."
        )
        return
    keys = [k for k in _PROVENANCE_ORDER if k in provenance]
    keys += sorted(k for k in provenance if k not in _PROVENANCE_ORDER and k not in _PROVENANCE_PER_METHOD)
    rows = []
    for k in keys:
        v = provenance[k]
        rows.append([k, v if isinstance(v, str) else json.dumps(v, sort_keys=True)])
    doc.table(["Field", "Value"], rows)
    codes = provenance.get("method_codes") or {}
    checkpoints = provenance.get("checkpoints") or {}
    doc.table(
        ["Method", "Key", "Blinded code", "Checkpoint sha256"],
        [
            [layout.label(m), m, str(codes.get(m) or "—"), str(checkpoints.get(m) or "none recorded")]
            for m in layout.methods
        ],
    )


def _count_by(rows: pd.DataFrame, methods) -> dict[str, int]:
    return {m: int((rows["method"] == m).sum()) for m in methods} if len(rows) else dict.fromkeys(methods, 0)


def _trials_section(
    doc: Document, subsets: TrialSubsets, layout: StudyLayout, tables, provenance
) -> list[str]:
    """Trial counts and the partial-study statement; returns the partial-study lines (for results.json)."""
    doc.heading(1, "Trials")
    planned = subsets.planned
    source_text = {
        "real": "Trials ran on the real rig (simulated = False).",
        "simulated": "ALL TRIALS RAN IN SIMULATION (simulated = True): these are dry-run or benchmark numbers, "
        "not outcomes of people.",
        "real (simulated trials set apart)": "The table mixes real and simulated trials: every table, figure "
        "and test uses the real trials only; the simulated ones are summarised apart at the end.",
    }[subsets.source]
    doc.paragraph(source_text)
    partial = _partial_lines(subsets, tables, provenance)
    if partial:
        doc.paragraph("THIS STUDY IS PARTIAL. Every number below rests only on the trials with outcomes.")
        doc.bullets(partial)
    else:
        doc.paragraph(f"The study is complete: all {len(planned)} planned trials have outcomes.")
    if "status" in planned.columns:
        status = planned["status"].fillna("(empty)").value_counts().sort_index()
        doc.table(["Status", "Trials"], [[s, str(int(n))] for s, n in status.items()])
    _trial_counts(doc, subsets, layout)
    notes = [*layout.notes, *subsets.notes]
    if notes:
        doc.paragraph("Notes on the data:")
        doc.bullets(notes)
    return partial


def _partial_lines(subsets: TrialSubsets, tables, provenance) -> list[str]:
    """What is missing from a partial study, one line each (none for a complete one): the trials without
    outcome, a plan that disagrees with the provenance, slots not enrolled, empty or short table cells, and
    the enrolled participants still waiting."""
    planned, outcomes = subsets.planned, subsets.outcomes
    n_planned = len(planned)
    n_counted = len(outcomes) + len(subsets.simulated_outcomes)
    declared = provenance.get("n_planned_trials")
    if not (n_counted < n_planned or (declared is not None and int(declared) != n_planned)):
        return []
    partial = [f"{n_counted} of {n_planned} planned trials have outcomes."]
    if declared is not None and int(declared) != n_planned:
        partial.append(f"The provenance plans {declared} trials but the table has {n_planned} rows.")
    if "participant" in planned.columns:
        not_enrolled = int(planned["participant"].isna().sum())
        if not_enrolled:
            partial.append(f"{not_enrolled} planned trials belong to participant slots not yet enrolled.")
    for name, table in tables.items():
        missing = [
            f"{table.row_labels[r]} x {table.col_labels[c]}"
            for r in table.rows
            for c in table.cols
            if table.n.loc[r, c] == 0 and table.planned.loc[r, c] > 0
        ]
        n_short = sum(
            1 for r in table.rows for c in table.cols if 0 < table.n.loc[r, c] < table.planned.loc[r, c]
        )
        if missing:
            partial.append(f"{name}: cells with no outcome yet (shown as —): {'; '.join(missing)}.")
        if n_short:
            partial.append(
                f"{name}: {n_short} cells have only some of their planned trials (counts under the table)."
            )
    if "participant" in planned.columns:
        counted_index = set(outcomes.index) | set(subsets.simulated_outcomes.index)
        waiting = planned.loc[~planned.index.isin(counted_index) & planned["participant"].notna()]
        if len(waiting):
            per = waiting.groupby("participant").size().sort_index()
            partial.append(
                "Enrolled participants with trials still without outcome: "
                + ", ".join(f"{p} ({n})" for p, n in per.items())
                + "."
            )
    return partial


def _trial_counts(doc: Document, subsets: TrialSubsets, layout: StudyLayout) -> None:
    """Per method: trials planned, with outcome, with a success flag and rated; then how they ended."""
    planned, outcomes = subsets.planned, subsets.outcomes
    rated = _count_by(subsets.human_ratings, layout.methods)
    sim_rated = _count_by(subsets.simulated_ratings, layout.methods)
    success_n = {
        m: int(outcomes.loc[outcomes["method"] == m, "insertion_success"].notna().sum())
        for m in layout.methods
    }
    doc.table(
        ["Method", "Planned", "With outcome", "With success flag", "Human ratings", "Simulated ratings"],
        [
            [
                layout.label(m),
                str(int((planned["method"] == m).sum())),
                str(int((outcomes["method"] == m).sum())),
                str(success_n[m]),
                str(rated[m]),
                str(sim_rated[m]),
            ]
            for m in layout.methods
        ],
    )
    if "termination_reason" in outcomes.columns and outcomes["termination_reason"].notna().any():
        reasons = sorted(outcomes["termination_reason"].dropna().unique())
        doc.paragraph("Termination reasons of the trials with outcomes:")
        doc.table(
            ["Method", *reasons],
            [
                [layout.label(m)]
                + [
                    str(int(((outcomes["method"] == m) & (outcomes["termination_reason"] == r)).sum()))
                    for r in reasons
                ]
                for m in layout.methods
            ],
        )


def _headline_section(doc: Document, headline: Mapping[str, Any], layout: StudyLayout, label: str) -> None:
    overall = headline["overall"]
    dr, succ = overall["dressing_ratio"], overall["success"]
    doc.paragraph(
        f"{label}: dressing ratio {_mean_sd(dr)} (mean ± sd over {dr['n']} trials); insertion success "
        f"{_rate(succ)} ({succ['successes']}/{succ['n']}; Wilson 95% CI {_wilson(succ)}; sd over "
        f"{succ['n_participants']} participants' success rates {_pct_sd(succ['sd_participants'])}; "
        f"trial-level sd {_pct_sd(succ['sd_trials'])})."
    )
    rows = []
    for m in layout.methods:
        d = headline["per_method"][m]
        s = d["success"]
        rows.append(
            [
                layout.label(m),
                str(d["dressing_ratio"]["n"]),
                _mean_sd(d["dressing_ratio"]),
                f"{s['successes']}/{s['n']}" if s["n"] else "—",
                _rate(s),
                _wilson(s),
                _pct_sd(s["sd_participants"]),
            ]
        )
    doc.table(
        [
            "Method",
            "n",
            "Dressing ratio mean ± sd",
            "Successes",
            "Success rate",
            "Wilson 95% CI",
            "Success sd over participants",
        ],
        rows,
    )


def _table_block(doc: Document, table: CellTable, title: str, stem: str) -> None:
    doc.heading(2, title)
    header = ["Method", *(table.col_labels[c] for c in table.cols)]
    rows, bold = [], set()
    for i, r in enumerate(table.rows):
        row = [table.row_labels[r]]
        for j, c in enumerate(table.cols, start=1):
            row.append(table.cell_text(r, c))
            if table.best.loc[r, c]:
                bold.add((i, j))
        rows.append(row)
    doc.table(header, rows, bold)
    doc.paragraph(
        f"Mean dressing ratio per cell, best of each column in bold (ties all bold), — where a cell has no "
        f"trials. Files: {stem}.csv, {stem}.md, {stem}.tex. Trials per cell (with outcome/planned):"
    )
    doc.table(
        header,
        [
            [table.row_labels[r]] + [f"{table.n.loc[r, c]}/{table.planned.loc[r, c]}" for c in table.cols]
            for r in table.rows
        ],
    )


def _result_rows(results) -> list[list[str]]:
    rows = []
    for r in results:
        if r.computed:
            rows.append(
                [
                    r.comparison,
                    str(r.n),
                    _num(r.statistic, 2),
                    _p(r.p_value),
                    _p(r.p_holm),
                    f"{r.effect_name} = {_num(r.effect_size)}",
                    "",
                ]
            )
        else:
            effect = (
                f"{r.effect_name} = {_num(r.effect_size)}"
                if r.effect_name and r.effect_size is not None
                else "—"
            )
            rows.append([r.comparison, str(r.n), "—", "—", "—", effect, f"not computed: {r.reason}"])
    return rows


_RESULT_HEADER = ["Comparison", "n", "Statistic", "p", "p (Holm)", "Effect size", "Note"]


def _repeated_block(doc: Document, title: str, result: Mapping[str, Any]) -> None:
    doc.heading(3, title)
    if result.get("reason"):
        doc.paragraph(f"Not computed: {result['reason']}.")
        return
    f = result["friedman"]
    if f.computed:
        doc.paragraph(
            f"Friedman over {f.n} participants with every method: chi2({f.detail['df']}) = {f.statistic:.2f}, "
            f"{_p_eq(f.p_value)}, Kendall's W = {f.effect_size:.3f}."
        )
    else:
        doc.paragraph(f"Friedman not computed: {f.reason}.")
    dropped = f.detail.get("participants_dropped_incomplete") or []
    if dropped:
        doc.paragraph(
            f"Participants left out of the Friedman test (a method without data): {', '.join(dropped)}."
        )
    if result["contrasts"]:
        doc.table(_RESULT_HEADER, _result_rows(result["contrasts"]))
    else:
        doc.paragraph("No contrasts: no other method with data.")


def _statistics_section(
    doc: Document, statistics: Mapping[str, Any], layout: StudyLayout, source: str
) -> None:
    ref = layout.label(layout.reference_method)
    doc.heading(1, "Statistics")
    if source == "simulated":
        doc.paragraph(
            "All trials ran in simulation: the tests below describe simulated outcomes, not people."
        )
    doc.heading(2, "Methods")
    for text in STATISTICS_METHODS:
        doc.paragraph(text.format(ref=ref))
    doc.heading(2, "Dressing ratio: linear mixed model")
    lmm = statistics["mixed_model"]
    if lmm["reason"]:
        doc.paragraph(f"Not computed: {lmm['reason']}.")
    else:
        v = lmm["variance"]
        doc.paragraph(
            f"{lmm['model']}; {lmm['n']} trials, {lmm['n_participants']} participants; intercept ({ref} mean) "
            f"{lmm['intercept']['estimate']:.3f} [{lmm['intercept']['ci_low']:.3f}, {lmm['intercept']['ci_high']:.3f}]; "
            f"participant variance {v['participant']:.4f}, residual variance {v['residual']:.4f}, ICC "
            f"{_num(v['icc'])}; converged: {'yes' if lmm['converged'] else 'NO'}."
        )
        rows = []
        for c in lmm["coefficients"]:
            rows.append(
                [
                    c.comparison,
                    str(c.n),
                    _num(c.effect_size),
                    f"[{_num(c.detail['ci_low'])}, {_num(c.detail['ci_high'])}]",
                    _num(c.detail["se"]),
                    _num(c.statistic, 2),
                    _p(c.p_value),
                    _p(c.p_holm),
                    "" if c.computed else f"not computed: {c.reason}",
                ]
            )
        doc.table(["Contrast", "n", "Difference", "95% CI", "SE", "z", "p", "p (Holm)", "Note"], rows)
        if lmm["warnings"]:
            doc.paragraph("Fitting warnings (read the estimates with care):")
            doc.bullets(lmm["warnings"])
    doc.heading(2, "Ratings and dressing ratio: Friedman and planned Wilcoxon contrasts")
    for column, label in RATINGS.items():
        doc_result = statistics["ratings"].get(column)
        if doc_result is None:
            doc.heading(3, f"{label} (human ratings)")
            doc.paragraph("Not computed: no human ratings of this kind in the table.")
        else:
            _repeated_block(doc, f"{label} (human ratings)", doc_result)
    _repeated_block(doc, "Dressing ratio (nonparametric check)", statistics["dressing_ratio_nonparametric"])
    doc.heading(2, "Insertion success: exact tests")
    success = statistics["success"]
    doc.paragraph(
        f"Design: {success['design']}. Per-method rates and Wilson 95% intervals are in the headline table."
    )
    if success["contrasts"]:
        doc.table(_RESULT_HEADER, _result_rows(success["contrasts"]))
    else:
        doc.paragraph("No contrasts: no other method with success data.")


def _speed_section(
    doc: Document, outcomes: pd.DataFrame, layout: StudyLayout, out: Path, files: list[Path]
) -> dict[str, Any]:
    """Fig. 5's table (ratio mean ± sd and insertion rate per method and speed) and its paired contrasts.

    A simulation benchmark runs every method of a speed on the same scenarios (one participant x block), so
    Ours - Ours w/o TA and Ours - DP3 are paired differences per scenario, with the paired t 95% CI.
    """
    summary = st.speed_summary(outcomes, layout.methods)
    speeds = sorted({r["speed_rad_s"] for r in summary})
    rows = pd.DataFrame(
        [
            {
                "method": r["method"],
                "method_label": layout.label(r["method"]),
                "speed_rad_s": r["speed_rad_s"],
                "n": r["dressing_ratio"]["n"],
                "ratio_mean": r["dressing_ratio"]["mean"],
                "ratio_sd": r["dressing_ratio"]["sd"],
                "insertion_rate": r["success"]["rate"],
                "insertion_wilson_low": r["success"]["wilson_low"],
                "insertion_wilson_high": r["success"]["wilson_high"],
                **{f"end_{k}": v for k, v in (r["ends"] or {}).items()},
            }
            for r in summary
        ]
    )
    rows.to_csv(out / "table_speeds.csv", index=False, float_format="%.4f", lineterminator="\n")
    files.append(out / "table_speeds.csv")
    by = {(r["method"], r["speed_rad_s"]): r for r in summary}
    _speed_table(doc, by, layout, speeds)
    if all(r["ends"] is not None for r in summary):
        _speed_ends(doc, by, layout, speeds)
    contrasts = _speed_contrasts(doc, outcomes, layout)
    return {"summary": summary, "contrasts": contrasts}


def _speed_table(doc: Document, by: dict, layout: StudyLayout, speeds: list[float]) -> None:
    """Fig. 5's table: per method, the ratio (mean ± sd) and insertion success at each speed."""
    table = [
        [layout.label(m)]
        + [
            f"{_mean_sd(by[(m, v)]['dressing_ratio'])} / {_rate(by[(m, v)]['success'])} "
            f"(n {by[(m, v)]['dressing_ratio']['n']})"
            for v in speeds
        ]
        for m in layout.methods
    ]
    header = ["Method", *(f"{v:g} rad/s: ratio / insertion" for v in speeds)]
    doc.heading(2, "Fig. 5 table: dressing ratio (mean ± sd) and insertion success per arm speed")
    doc.table(header, table)


def _speed_ends(doc: Document, by: dict, layout: StudyLayout, speeds: list[float]) -> None:
    """How the trials ended, per method and speed (analysis.stats.END_CLASSES)."""
    doc.paragraph(
        "How the trials ended, per method and speed: dressed; stop (the robot's protective stop at 120 N tool "
        "force or 20 kg m/s joint momentum: a failure, scored at the ratio it had reached); stall; step cap; "
        "contact (an invalid contact, where the protocol ends on one); dislodged (the garment off the arm); "
        "other (a fault, an operator stop)."
    )
    doc.table(
        ["Method", "Speed (rad/s)", *(k.replace("_", " ") for k in st.END_CLASSES)],
        [
            [layout.label(m), f"{v:g}", *(str(by[(m, v)]["ends"][k]) for k in st.END_CLASSES)]
            for m in layout.methods
            for v in speeds
        ],
    )


def _speed_contrasts(doc: Document, outcomes: pd.DataFrame, layout: StudyLayout) -> list[dict[str, Any]]:
    """The paired contrasts (Ours - Ours w/o TA, Ours - DP3) per speed over the scenarios both methods ran."""
    contrasts: list[dict[str, Any]] = []
    if {"participant", "block"} <= set(outcomes.columns):
        for a, b in st.SPEED_CONTRASTS:
            if a in layout.methods and b in layout.methods:
                try:
                    contrasts += st.paired_differences(outcomes, a, b)
                except ValueError as exc:  # a condition run twice by one method: no one-to-one pairing
                    doc.paragraph(f"{layout.label(a)} − {layout.label(b)} not paired: {exc}.")
    if not contrasts:
        doc.paragraph(
            "No paired contrasts: no scenario (participant x block) was run by both methods of a pair."
        )
    else:
        doc.paragraph(
            "Paired differences in dressing ratio per speed, over the scenarios both methods ran (paired t 95% "
            "CI; wins: scenarios where each method scored higher)."
        )
        doc.table(
            ["Comparison", "Speed (rad/s)", "n", "Mean difference", "95% CI", "Wins"],
            [
                [
                    f"{layout.label(c['a'])} − {layout.label(c['b'])}",
                    f"{c['speed_rad_s']:g}",
                    str(c["n"]),
                    f"{c['mean_diff']:+.3f}",
                    "—" if c["ci95"][0] is None else f"{c['ci95'][0]:+.3f} to {c['ci95'][1]:+.3f}",
                    f"{c['a_better']} / {c['b_better']}",
                ]
                for c in contrasts
            ],
        )
    return contrasts


def _simulated_ratings_section(
    doc: Document, rows: pd.DataFrame, layout: StudyLayout, figure: str | None
) -> dict:
    doc.heading(1, "Simulated ratings (virtual-participant model) — NOT HUMAN DATA")
    doc.paragraph(
        "These ratings came from the documented virtual-participant model of a dry run, not from people. They "
        "are described here only, never pooled with human ratings and never tested."
    )
    summary: dict[str, Any] = {}
    table_rows = []
    for m in layout.methods:
        sel = rows.loc[rows["method"] == m]
        summary[m] = {c: st.describe(sel[c]) for c in RATINGS if c in sel.columns}
        table_rows.append(
            [layout.label(m)] + [_mean_sd(summary[m][c]) if c in summary[m] else "—" for c in RATINGS]
        )
    doc.table(["Method", *(f"{label} mean ± sd" for label in RATINGS.values())], table_rows)
    if figure:
        doc.image(figure, "Fig. 10 (SIMULATED ratings): box plots and full rating distributions per method.")
    return summary


# ------------------------------------------------------------------------------------------------ entry points


def _stat_json(value: Any) -> Any:
    if isinstance(value, st.StatResult):
        return value.to_dict()
    if isinstance(value, pd.DataFrame):
        return {
            str(i): {str(c): (None if pd.isna(v) else float(v)) for c, v in row.items()}
            for i, row in value.iterrows()
        }
    if isinstance(value, Mapping):
        return {str(k): _stat_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_stat_json(v) for v in value]
    return st._jsonable(value)


def compute_statistics(subsets: TrialSubsets, layout: StudyLayout) -> dict[str, Any]:
    """Every test of the report on the primary outcomes; ratings tests on human ratings only."""
    outcomes = subsets.outcomes
    common = {"methods": layout.methods, "reference": layout.reference_method, "labels": layout.method_labels}
    ratings = {}
    for column in RATINGS:
        if column in subsets.human_ratings.columns and subsets.human_ratings[column].notna().any():
            ratings[column] = st.repeated_measures_tests(subsets.human_ratings, value=column, **common)
    return {
        "source": subsets.source,
        "mixed_model": st.mixed_model(outcomes, **common),
        "ratings": ratings,
        "dressing_ratio_nonparametric": st.repeated_measures_tests(
            outcomes, value="dressing_ratio", **common
        ),
        "success": st.success_tests(outcomes, **common),
    }


def build_report(
    trials: pd.DataFrame,
    provenance: Mapping[str, Any] | None = None,
    *,
    out_dir: Path | str,
    tau_sweep: pd.DataFrame | None = None,
    appendix: Callable[[Document, Path], list[Path]] | None = None,
    exclude_timing_degraded: bool = False,
) -> Report:
    """Write the whole report for one trial table into ``out_dir`` (created); return what was made.

    ``appendix(doc, out_dir)``: a caller's own last section (the study app adds each safety event's replay
    figure), written into ``out_dir`` and added to the document before report.md and report.html are written;
    it returns the files it wrote. ``exclude_timing_degraded``: leave out the trials whose loop missed the
    protocol's rates (see :func:`analysis.subsets.split_trials`; the report's notes say how many)."""
    provenance = dict(provenance or {})
    trials = validate_trials(trials)
    if tau_sweep is not None:
        tau_sweep = validate_tau_sweep(tau_sweep)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    layout = study_layout(trials, provenance)
    subsets = split_trials(trials, exclude_timing_degraded=exclude_timing_degraded)
    made = _Made(out=out)
    tables = _write_tables(trials, subsets.outcomes, layout, made)
    headline = st.headline(subsets.outcomes, layout.methods)
    statistics = compute_statistics(subsets, layout)
    figures = _draw_figures(subsets, layout, tau_sweep, made)
    doc, sections = _document(provenance, subsets, layout, tables, headline, statistics, figures, made)
    results = {
        "provenance": provenance,
        "source": subsets.source,
        "partial": sections["partial"],
        "n_planned": len(trials),
        "n_outcomes": len(subsets.outcomes),
        "headline": headline,
        "tables": {name: _table_json(t) for name, t in tables.by_name.items()},
        "statistics": _stat_json(statistics),
        "speed": sections["speed"],
        "simulated_ratings": sections["simulated_ratings"],
        "simulated_trials_headline": sections["simulated_trials_headline"],
        "notes": made.notes,
        "exclude_timing_degraded": exclude_timing_degraded,
    }
    (out / "results.json").write_text(
        json.dumps(_stat_json(results), indent=2, sort_keys=True) + "\n", encoding="utf-8"
    )
    if appendix is not None:
        made.files += appendix(doc, out)
    (out / "report.md").write_text(doc.to_markdown(), encoding="utf-8")
    (out / "report.html").write_text(doc.to_html(out), encoding="utf-8")
    made.files += [out / "results.json", out / "report.md", out / "report.html"]
    return Report(
        out_dir=out,
        files=tuple(made.files),
        layout=layout,
        subsets=subsets,
        tables=tables.by_name,
        headline=headline,
        statistics=statistics,
        partial=tuple(sections["partial"]),
        notes=tuple(made.notes),
    )


@dataclass
class _Made:
    """What a report has written so far (in order: the Report lists its files so) and the notes on what it
    could not make."""

    out: Path
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True, kw_only=True)
class _Tables:
    written: list[tuple[str, str, str, CellTable]]  # (name, file stem, caption, table) in the report's order

    @property
    def by_name(self) -> dict[str, CellTable]:
        return {name: table for name, _, _, table in self.written}


def _write_tables(trials: pd.DataFrame, outcomes: pd.DataFrame, layout: StudyLayout, made: _Made) -> _Tables:
    """Tables I (garments) and II (motions): each as CSV, Markdown and LaTeX, where the table has the factor."""
    specs = [
        ("Table I", "table_garments", "garment", layout.garments, layout.garment_label,
         "Dressing ratio across garments"),
        ("Table II", "table_motions", "motion", layout.motions, layout.motion_label,
         "Dressing ratio across motion patterns"),
    ]  # fmt: skip
    written = []
    out = made.out
    for name, stem, factor, levels, label_fn, caption in specs:
        if factor not in trials.columns or not levels:
            made.notes.append(f"{name} not made: the table has no {factor} levels")
            continue
        table = cell_table(
            outcomes,
            row="method",
            col=factor,
            rows=layout.methods,
            cols=levels,
            row_labels=layout.method_labels,
            col_labels=label_fn,
            planned=trials,
        )
        write_csv(table, out / f"{stem}.csv")
        (out / f"{stem}.md").write_text(to_markdown(table), encoding="utf-8")
        (out / f"{stem}.tex").write_text(
            to_latex(table, caption=caption, label=f"tab:{factor}s"), encoding="utf-8"
        )
        made.files += [out / f"{stem}.{ext}" for ext in ("csv", "md", "tex")]
        written.append((name, stem, caption, table))
    return _Tables(written=written)


def _table_json(t: CellTable) -> dict[str, Any]:
    return {
        "means": {
            r: {c: (None if np.isnan(t.shown.loc[r, c]) else float(t.shown.loc[r, c])) for c in t.cols}
            for r in t.rows
        },
        "n": {r: {c: int(t.n.loc[r, c]) for c in t.cols} for r in t.rows},
        "best": {c: [r for r in t.rows if t.best.loc[r, c]] for c in t.cols},
    }


def _suffix(subsets: TrialSubsets) -> str:
    """What every title and caption of an all-simulated study carries."""
    return " (SIMULATION)" if subsets.source == "simulated" else ""


@dataclass(frozen=True, kw_only=True)
class _Figures:
    shown: list[tuple[str, str]]  # (png name, caption) of the figures the document shows, in order
    simulated_ratings: str | None  # the simulated ratings' figure, shown in their own section
    has_speeds: bool  # Fig. 5 was drawn: the document gets its table too
    tau_summary: pd.DataFrame | None  # the tau sweep's mean, sd and count per tau, where one was given


def _draw_figures(
    subsets: TrialSubsets, layout: StudyLayout, tau_sweep: pd.DataFrame | None, made: _Made
) -> _Figures:
    """Figs. 9, 10 (human and simulated ratings apart), 11, 5 and 6, each where its data is; a note where
    Fig. 9 or the human Fig. 10 could not be made."""
    from analysis import figures as fg

    outcomes, labels, suffix = subsets.outcomes, layout.method_labels, _suffix(subsets)
    shown: list[tuple[str, str]] = []

    def save(fig, stem: str, caption: str | None) -> str:
        made.files.extend(fg.save_figure(fig, made.out / stem))
        if caption is not None:
            shown.append((f"{stem}.png", caption))
        return f"{stem}.png"

    if len(outcomes):
        save(
            fg.fig9_outcomes(
                outcomes, methods=layout.methods, labels=labels, title=f"Dressing outcomes{suffix}"
            ),
            "fig9_outcomes",
            f"Fig. 9{suffix}: dressing ratio (left) and sleeve insertion success rate (right) per method.",
        )
    else:
        made.notes.append("Fig. 9 not made: no trial has an outcome yet")
    simulated_ratings = _draw_rating_figures(subsets, layout, save, made)
    capability = outcomes.dropna(
        subset=[c for c in ("amplitude_cm", "frequency_hz") if c in outcomes.columns]
    )
    if {"amplitude_cm", "frequency_hz", "motion"} <= set(outcomes.columns) and len(capability):
        planes = [m for m in layout.motions if m in set(capability["motion"].dropna())]
        save(
            fg.fig11_capability(capability, planes=planes, title=f"Capability test{suffix}"),
            "fig11_capability",
            f"Fig. 11{suffix}: mean dressing ratio by arm-swing amplitude and frequency, per motion plane "
            "(grey: no trials).",
        )
    has_speeds = "speed_rad_s" in outcomes.columns and outcomes["speed_rad_s"].notna().any()
    if has_speeds:
        save(
            fg.fig5_sim_speed(
                outcomes, methods=layout.methods, labels=labels, title=f"Arm-motion speed{suffix}"
            ),
            "fig5_sim_speed",
            f"Fig. 5{suffix}: dressing ratio (top, mean ± sd) and insertion success rate "
            "(bottom, Wilson 95% CI) per method against arm-motion speed.",
        )
    tau_summary = None
    if tau_sweep is not None and len(tau_sweep):
        save(
            fg.fig6_tau(tau_sweep),
            "fig6_tau",
            "Fig. 6: scalar RMSE and registration RMSE against diffusion time tau (mean ± sd over trials).",
        )
        tau_summary = (
            tau_sweep.groupby("tau")[["scalar_rmse", "registration_rmse"]]
            .agg(["mean", "std", "count"])
            .round(6)
        )
    return _Figures(
        shown=shown, simulated_ratings=simulated_ratings, has_speeds=bool(has_speeds), tau_summary=tau_summary
    )


def _draw_rating_figures(subsets: TrialSubsets, layout: StudyLayout, save, made: _Made) -> str | None:
    """Fig. 10 of the human ratings (a note where there are none), and of the simulated ratings apart (their
    own section shows it: its png name is returned)."""
    from analysis import figures as fg

    labels, suffix = layout.method_labels, _suffix(subsets)
    if len(subsets.human_ratings):
        save(
            fg.fig10_ratings(
                subsets.human_ratings,
                methods=layout.methods,
                labels=labels,
                title=f"Subjective ratings (human){suffix}",
            ),
            "fig10_ratings",
            "Fig. 10: freedom of movement (top) and comfort (bottom): box plots (left) and full "
            "distributions of the six levels (right), human ratings only.",
        )
    else:
        made.notes.append("Fig. 10 (human ratings) not made: no human ratings in the table")
    simulated_ratings = None
    if len(subsets.simulated_ratings):
        simulated_ratings = save(
            fg.fig10_ratings(
                subsets.simulated_ratings,
                methods=layout.methods,
                labels=labels,
                title="SIMULATED ratings (virtual-participant model), not human data",
            ),
            "fig10_ratings_simulated",
            None,
        )
    return simulated_ratings


def _document(
    provenance: Mapping[str, Any],
    subsets: TrialSubsets,
    layout: StudyLayout,
    tables: _Tables,
    headline: Mapping[str, Any],
    statistics: Mapping[str, Any],
    figures: _Figures,
    made: _Made,
) -> tuple[Document, dict[str, Any]]:
    """The report's document, section by section, and what its sections computed for results.json."""
    title = f"Study report: {provenance.get('study') or 'trial table'}"
    if provenance.get("protocol"):
        title += f" ({provenance['protocol']})"
    doc = Document(title=title)
    _provenance_section(doc, provenance, layout)
    partial = _trials_section(doc, subsets, layout, tables.by_name, provenance)
    doc.heading(1, "Headline numbers")
    _headline_section(doc, headline, layout, "All methods" + _suffix(subsets))
    if tables.written:
        doc.heading(1, "Tables")
    for name, stem, caption, table in tables.written:
        _table_block(doc, table, f"{name}: {caption}", stem)
    speed = None
    if figures.has_speeds:
        if not tables.written:
            doc.heading(1, "Tables")
        speed = _speed_section(doc, subsets.outcomes, layout, made.out, made.files)
    doc.heading(1, "Figures")
    for png, caption in figures.shown:
        doc.image(png, caption)
    if figures.tau_summary is not None:
        _tau_table(doc, figures.tau_summary)
    if made.notes:
        doc.bullets(made.notes)
    _statistics_section(doc, statistics, layout, subsets.source)
    simulated_summary = None
    if len(subsets.simulated_ratings):
        simulated_summary = _simulated_ratings_section(
            doc, subsets.simulated_ratings, layout, figures.simulated_ratings
        )
    simulated_headline = None
    if len(subsets.simulated_outcomes):
        doc.heading(1, "Simulated trials (set apart from the real ones)")
        simulated_headline = st.headline(subsets.simulated_outcomes, layout.methods)
        _headline_section(doc, simulated_headline, layout, "Simulated trials")
    return doc, {
        "partial": partial,
        "speed": speed,
        "simulated_ratings": simulated_summary,
        "simulated_trials_headline": simulated_headline,
    }


def _tau_table(doc: Document, tau_summary: pd.DataFrame) -> None:
    doc.paragraph("Tau sweep (mean, sd, trials per tau):")
    doc.table(
        ["tau", "Scalar RMSE", "Registration RMSE", "Trials"],
        [
            [
                f"{tau:g}",
                f"{r[('scalar_rmse', 'mean')]:.4f} ± {_num(r[('scalar_rmse', 'std')], 4)}",
                f"{r[('registration_rmse', 'mean')]:.4f} ± {_num(r[('registration_rmse', 'std')], 4)}",
                str(int(r[("scalar_rmse", "count")])),
            ]
            for tau, r in tau_summary.iterrows()
        ],
    )


def report_from_csv(
    trials_csv: Path | str,
    *,
    out_dir: Path | str,
    meta: Path | str | None = None,
    tau_sweep_csv: Path | str | None = None,
) -> Report:
    """``build_report`` on an exported CSV (its .meta.json beside it gives the provenance)."""
    trials, provenance = read_trials_csv(trials_csv, meta)
    tau = read_tau_sweep_csv(tau_sweep_csv) if tau_sweep_csv is not None else None
    return build_report(trials, provenance, out_dir=out_dir, tau_sweep=tau)
