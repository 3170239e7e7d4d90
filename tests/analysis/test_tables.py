"""analysis/tables.py: known cell means, best marks with ties, and empty cells shown as missing (never 0)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from analysis.schema import validate_trials
from analysis.tables import cell_table, tex_escape, to_csv_frame, to_latex, to_markdown, write_csv

ROWS = ("ours", "dp3", "bc_lstm")
LABELS = {"ours": "Ours", "dp3": "DP3", "bc_lstm": "BC-LSTM"}
COLS = ("vest", "shirt", "windbreaker", "poncho")
# (method, garment) -> dressing ratios of its trials. Designed cases:
#   vest: Ours 0.95 and DP3 0.95 tie exactly; shirt: 0.834 and 0.826 both print 0.83, so both are best;
#   windbreaker: Ours has a planned trial without outcome (missing), DP3 a real 0.0, BC-LSTM nothing planned;
#   poncho: nobody.
CELLS = {
    ("ours", "vest"): [0.9, 1.0],
    ("dp3", "vest"): [0.95],
    ("bc_lstm", "vest"): [0.2],
    ("ours", "shirt"): [0.834],
    ("dp3", "shirt"): [0.826],
    ("bc_lstm", "shirt"): [0.9, 0.5, 0.7],
    ("dp3", "windbreaker"): [0.0],
}


def planned_trials() -> pd.DataFrame:
    rows = [
        {"method": m, "garment": g, "dressing_ratio": v, "insertion_success": True}
        for (m, g), values in CELLS.items()
        for v in values
    ]
    rows.append(
        {"method": "ours", "garment": "windbreaker", "dressing_ratio": None, "insertion_success": None}
    )
    # Shuffle so that the table's order cannot come from the data's order.
    return validate_trials(pd.DataFrame(rows).sample(frac=1.0, random_state=3))


def make_table(higher_is_better: bool = True):
    planned = planned_trials()
    outcomes = planned[planned["dressing_ratio"].notna()]
    return cell_table(
        outcomes,
        row="method",
        col="garment",
        rows=ROWS,
        cols=COLS,
        row_labels=LABELS,
        col_labels=str.capitalize,
        planned=planned,
        higher_is_better=higher_is_better,
    )


def test_cell_means_counts_and_planned() -> None:
    t = make_table()
    for (m, g), values in CELLS.items():
        assert t.means.loc[m, g] == pytest.approx(np.mean(values))
        assert t.n.loc[m, g] == len(values)
    assert np.isnan(t.means.loc["ours", "windbreaker"])
    assert t.n.loc["ours", "windbreaker"] == 0
    assert t.planned.loc["ours", "windbreaker"] == 1
    assert t.planned.loc["bc_lstm", "windbreaker"] == 0
    assert t.means.loc["dp3", "windbreaker"] == 0.0
    assert list(t.means.index) == list(ROWS)
    assert set(t.missing_cells) == {
        ("ours", "windbreaker"),
        ("bc_lstm", "windbreaker"),
        ("ours", "poncho"),
        ("dp3", "poncho"),
        ("bc_lstm", "poncho"),
    }


def test_best_marks_include_exact_and_printed_ties() -> None:
    t = make_table()
    best = {c: [r for r in ROWS if t.best.loc[r, c]] for c in COLS}
    assert best == {"vest": ["ours", "dp3"], "shirt": ["ours", "dp3"], "windbreaker": ["dp3"], "poncho": []}


def test_lower_is_better_marks_the_minimum() -> None:
    t = make_table(higher_is_better=False)
    best = {c: [r for r in ROWS if t.best.loc[r, c]] for c in COLS}
    assert best == {"vest": ["bc_lstm"], "shirt": ["bc_lstm"], "windbreaker": ["dp3"], "poncho": []}


def test_markdown_cells() -> None:
    lines = to_markdown(make_table()).splitlines()
    assert lines[0] == "| Method | Vest | Shirt | Windbreaker | Poncho |"
    assert lines[2] == "| Ours | **0.95** | **0.83** | — | — |"
    assert lines[3] == "| DP3 | **0.95** | **0.83** | **0.00** | — |"
    assert lines[4] == "| BC-LSTM | 0.20 | 0.70 | — | — |"


def test_latex_is_booktabs_with_bold_best_and_dashes_for_missing() -> None:
    tex = to_latex(make_table(), caption="Dressing ratio across garments", label="tab:garments")
    for token in (
        r"\toprule",
        r"\midrule",
        r"\bottomrule",
        r"\begin{tabular}{lcccc}",
        r"\label{tab:garments}",
    ):
        assert token in tex
    assert r"Ours & \textbf{0.95} & \textbf{0.83} & --- & --- \\" in tex
    assert r"DP3 & \textbf{0.95} & \textbf{0.83} & \textbf{0.00} & --- \\" in tex
    assert r"BC-LSTM & 0.20 & 0.70 & --- & --- \\" in tex


def test_csv_keeps_missing_empty_and_zero_as_zero(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    write_csv(make_table(), path)
    back = pd.read_csv(path).set_index("method")
    assert list(back.index) == list(ROWS)
    assert np.isnan(back.loc["ours", "windbreaker"])
    assert back.loc["dp3", "windbreaker"] == 0.0
    assert back.loc["ours", "shirt"] == pytest.approx(0.83)
    assert back.loc["bc_lstm", "n_shirt"] == 3
    assert back.loc["ours", "n_windbreaker"] == 0
    assert "0.83" in path.read_text().splitlines()[1]
    assert list(to_csv_frame(make_table())["method_label"]) == ["Ours", "DP3", "BC-LSTM"]


def test_tex_escape() -> None:
    assert tex_escape("A&B_1 50%") == r"A\&B\_1 50\%"
