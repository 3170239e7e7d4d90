"""Tidy trial tables in; the paper's tables, figures, statistics and a study report out.

Of the project's other packages it reads only the study's vocabulary (``protocols.vocabulary``: pure data, the
standard library only), so it runs in a notebook on an exported CSV::

    from analysis import read_trials_csv, build_report
    trials, provenance = read_trials_csv("study.csv")
    build_report(trials, provenance, out_dir="report")
"""

from analysis.report import Report, build_report, compute_statistics, report_from_csv
from analysis.schema import (
    SchemaError,
    StudyLayout,
    read_tau_sweep_csv,
    read_trials_csv,
    study_layout,
    validate_tau_sweep,
    validate_trials,
)
from analysis.subsets import TrialSubsets, split_trials
from analysis.tables import CellTable, cell_table

__all__ = [
    "CellTable",
    "Report",
    "SchemaError",
    "StudyLayout",
    "TrialSubsets",
    "build_report",
    "cell_table",
    "compute_statistics",
    "read_tau_sweep_csv",
    "read_trials_csv",
    "report_from_csv",
    "split_trials",
    "study_layout",
    "validate_tau_sweep",
    "validate_trials",
]
