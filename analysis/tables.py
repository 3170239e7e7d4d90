"""Tables I and II: mean of an outcome by method x factor level, best per column marked, as CSV/Markdown/LaTeX.

The best mark is decided on the two-decimal values a reader sees, so two cells that print the same are
both marked; a cell without trials prints as missing, never as 0.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

MISSING_TEXT = "—"  # Markdown/HTML/CSV-free text for an empty cell
MISSING_TEX = "---"  # LaTeX's em dash


@dataclass(frozen=True, kw_only=True)
class CellTable:
    """Means of ``value`` by ``row`` x ``col`` with counts and best marks, rows/cols in display order.

    ``means`` holds the unrounded means (NaN where a cell has no trials), ``shown`` the rounded values
    the text formats print, ``best[c]`` is True for every row whose shown value is the column's best.
    """

    value: str
    row_factor: str
    col_factor: str
    rows: tuple[str, ...]
    cols: tuple[str, ...]
    row_labels: Mapping[str, str]
    col_labels: Mapping[str, str]
    means: pd.DataFrame
    shown: pd.DataFrame
    n: pd.DataFrame  # trials with a value per cell
    planned: pd.DataFrame  # rows of the export per cell (planned trials, pending ones included)
    best: pd.DataFrame
    decimals: int
    higher_is_better: bool

    def cell_text(self, row: str, col: str) -> str:
        value = self.shown.loc[row, col]
        return MISSING_TEXT if np.isnan(value) else f"{value:.{self.decimals}f}"

    @property
    def missing_cells(self) -> list[tuple[str, str]]:
        return [(r, c) for r in self.rows for c in self.cols if self.n.loc[r, c] == 0]


def cell_table(
    outcomes: pd.DataFrame,
    *,
    row: str,
    col: str,
    rows: Sequence[str],
    cols: Sequence[str],
    value: str = "dressing_ratio",
    row_labels: Mapping[str, str] | None = None,
    col_labels: Mapping[str, str] | Callable[[str], str] | None = None,
    planned: pd.DataFrame | None = None,
    decimals: int = 2,
    higher_is_better: bool = True,
) -> CellTable:
    """Mean ``value`` per (row level, column level) over ``outcomes``; levels outside rows/cols are ignored.

    ``planned`` (the full export, pending trials included) gives the planned count per cell.
    """
    for name in (row, col, value):
        if name not in outcomes.columns:
            raise KeyError(f"column {name!r} not in the trial table")
    if decimals < 0:
        raise ValueError(f"decimals: expected >= 0, got {decimals}")
    rows, cols = tuple(rows), tuple(cols)
    data = outcomes.loc[outcomes[value].notna(), [row, col, value]]
    grouped = data.astype({value: "float64"}).groupby([row, col], observed=True)[value]
    means = grouped.mean().unstack().reindex(index=list(rows), columns=list(cols)).astype("float64")
    counts = grouped.size().unstack().reindex(index=list(rows), columns=list(cols)).fillna(0).astype(int)
    if planned is not None:
        planned_counts = (
            planned.groupby([row, col], observed=True)
            .size()
            .unstack()
            .reindex(index=list(rows), columns=list(cols))
            .fillna(0)
            .astype(int)
        )
    else:
        planned_counts = counts.copy()
    # Round through the printed text so marks agree with what is shown (half-to-even, like the format).
    shown = means.map(lambda v: np.nan if np.isnan(v) else float(f"{v:.{decimals}f}"))
    target = shown.max(axis=0) if higher_is_better else shown.min(axis=0)
    best = shown.eq(target, axis=1) & shown.notna()
    if callable(col_labels):
        col_label_map = {c: col_labels(c) for c in cols}
    else:
        col_label_map = {c: (col_labels or {}).get(c, c) for c in cols}
    row_label_map = {r: (row_labels or {}).get(r, r) for r in rows}
    means.index.name = row
    means.columns.name = col
    return CellTable(
        value=value,
        row_factor=row,
        col_factor=col,
        rows=rows,
        cols=cols,
        row_labels=row_label_map,
        col_labels=col_label_map,
        means=means,
        shown=shown,
        n=counts,
        planned=planned_counts,
        best=best,
        decimals=decimals,
        higher_is_better=higher_is_better,
    )


def to_csv_frame(table: CellTable) -> pd.DataFrame:
    """The machine-readable form: one row per method, the shown (rounded) means, then n per cell."""
    out = pd.DataFrame({table.row_factor: list(table.rows)})
    out[f"{table.row_factor}_label"] = [table.row_labels[r] for r in table.rows]
    for c in table.cols:
        out[c] = [table.shown.loc[r, c] for r in table.rows]
    for c in table.cols:
        out[f"n_{c}"] = [int(table.n.loc[r, c]) for r in table.rows]
    return out


def write_csv(table: CellTable, path) -> None:
    to_csv_frame(table).to_csv(path, index=False, float_format=f"%.{table.decimals}f", lineterminator="\n")


def _markdown_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


def to_markdown(table: CellTable, row_header: str = "Method") -> str:
    """A GitHub-style Markdown table; best cells in bold, empty cells as '—'."""
    lines = [
        _markdown_row([row_header, *(table.col_labels[c] for c in table.cols)]),
        "|" + "---|" + "---:|" * len(table.cols),
    ]
    for r in table.rows:
        cells = [table.row_labels[r]]
        for c in table.cols:
            text = table.cell_text(r, c)
            cells.append(f"**{text}**" if table.best.loc[r, c] else text)
        lines.append(_markdown_row(cells))
    return "\n".join(lines) + "\n"


_TEX_ESCAPES = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}


def tex_escape(text: str) -> str:
    return "".join(_TEX_ESCAPES.get(ch, ch) for ch in text)


def to_latex(table: CellTable, *, caption: str, label: str, row_header: str = "Method") -> str:
    """A booktabs table (needs ``\\usepackage{booktabs}``); best cells ``\\textbf``, empty cells '---'."""
    header = " & ".join(
        [
            rf"\textbf{{{tex_escape(row_header)}}}",
            *(rf"\textbf{{{tex_escape(table.col_labels[c])}}}" for c in table.cols),
        ]
    )
    lines = [
        r"\begin{table}[!t]",
        r"\centering",
        rf"\caption{{{tex_escape(caption)}}}",
        rf"\label{{{label}}}",
        r"\begin{tabular}{l" + "c" * len(table.cols) + "}",
        r"\toprule",
        header + r" \\",
        r"\midrule",
    ]
    for r in table.rows:
        cells = [tex_escape(table.row_labels[r])]
        for c in table.cols:
            if table.n.loc[r, c] == 0:
                cells.append(MISSING_TEX)
                continue
            text = table.cell_text(r, c)
            cells.append(rf"\textbf{{{text}}}" if table.best.loc[r, c] else text)
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"
