"""The paper's figures (5, 6, 9, 10, 11) drawn from tidy frames, saved as PNG and PDF.

Figures are built on ``matplotlib.figure.Figure`` with the Agg canvas, never through pyplot, so they
render headless and leave a notebook's backend alone; each function returns the Figure it saved.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from analysis.schema import N_RATING_LEVELS
from analysis.stats import wilson_interval
from protocols.vocabulary import RATING_SCORES, RATINGS

PNG_DPI = 150
# Fixed metadata so the same data gives the same files (no creation date in the PDF).
_PDF_METADATA = {"CreationDate": None, "Creator": "studyapp analysis", "Producer": None}
_PNG_METADATA = {"Software": "studyapp analysis"}


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def method_colours(methods: Sequence[str]) -> dict[str, tuple]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {m: cmap(i % 10) for i, m in enumerate(methods)}


def save_figure(fig: Figure, stem: Path) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf``; return both paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    png, pdf = stem.with_suffix(".png"), stem.with_suffix(".pdf")
    fig.savefig(png, dpi=PNG_DPI, metadata=_PNG_METADATA)
    # The layout is solved by the first save; solving it again for the PDF only costs time (it is the
    # larger part of drawing) and gives the same positions.
    engine = fig.get_layout_engine()
    fig.set_layout_engine("none")
    fig.savefig(pdf, metadata=_PDF_METADATA)
    fig.set_layout_engine(engine)
    return [png, pdf]


def _method_axis(ax, methods: Sequence[str], labels: Mapping[str, str]) -> None:
    ax.set_xticks(range(len(methods)))
    ax.set_xticklabels([labels[m] for m in methods], rotation=30, ha="right")
    ax.set_xlim(-0.6, len(methods) - 0.4)


def _no_data(ax, x: float, y: float = 0.5) -> None:
    ax.text(x, y, "no data", ha="center", va="center", fontsize=7, color="0.4", rotation=90)


def fig9_outcomes(
    outcomes: pd.DataFrame, *, methods: Sequence[str], labels: Mapping[str, str], title: str = ""
) -> Figure:
    """Fig. 9: dressing ratio (box plot, trials as points) and insertion success rate (Wilson 95% CI)."""
    fig = _new_figure(9.0, 3.8)
    ax_ratio, ax_success = fig.subplots(1, 2)
    colours = method_colours(methods)
    rng = np.random.default_rng(0)  # jitter only; fixed so the figure is reproducible
    for i, m in enumerate(methods):
        values = outcomes.loc[outcomes["method"] == m, "dressing_ratio"].dropna().to_numpy(dtype=float)
        if values.size == 0:
            _no_data(ax_ratio, i)
            continue
        box = ax_ratio.boxplot(values, positions=[i], widths=0.55, patch_artist=True, showfliers=False)
        box["boxes"][0].set(facecolor=colours[m], alpha=0.35)
        ax_ratio.scatter(i + rng.uniform(-0.15, 0.15, values.size), values, s=6, color=colours[m], zorder=3)
        ax_ratio.plot(i, values.mean(), marker="D", color="black", markersize=4, zorder=4)
    ax_ratio.set_ylabel("Dressing ratio")
    ax_ratio.set_ylim(-0.03, 1.03)
    _method_axis(ax_ratio, methods, labels)
    ax_ratio.set_title("Dressing ratio (diamond: mean)")
    for i, m in enumerate(methods):
        flags = outcomes.loc[outcomes["method"] == m, "insertion_success"].dropna().astype(bool)
        if flags.size == 0:
            _no_data(ax_success, i)
            continue
        k, n = int(flags.sum()), int(flags.size)
        low, high = wilson_interval(k, n)
        rate = k / n
        ax_success.bar(i, rate, color=colours[m], alpha=0.8, width=0.6)
        # Wilson bounds can sit a rounding error inside the rate at 0/n and n/n: clip, matplotlib rejects < 0.
        yerr = [[max(0.0, rate - low)], [max(0.0, high - rate)]]
        ax_success.errorbar(i, rate, yerr=yerr, color="black", capsize=3, lw=1)
        ax_success.text(i, min(high + 0.02, 1.08), f"{k}/{n}", ha="center", va="bottom", fontsize=7)
    ax_success.set_ylabel("Insertion success rate")
    ax_success.set_ylim(0, 1.15)
    _method_axis(ax_success, methods, labels)
    ax_success.set_title("Sleeve insertion success (Wilson 95% CI)")
    if title:
        fig.suptitle(title)
    return fig


def fig10_ratings(
    rated: pd.DataFrame, *, methods: Sequence[str], labels: Mapping[str, str], title: str = ""
) -> Figure:
    """Fig. 10: per rating, box plots of the scores and the full distribution of the six levels."""
    from matplotlib import colormaps

    fig = _new_figure(10.0, 7.0)
    axes = fig.subplots(2, 2, gridspec_kw={"width_ratios": [1, 1.2]})
    level_colours = colormaps["RdYlGn"](np.linspace(1.0, 0.0, N_RATING_LEVELS))
    colours = method_colours(methods)
    for row, (column, rating_label) in enumerate(RATINGS.items()):
        ax_box, ax_dist = axes[row]
        data = rated[["method", column]].dropna() if column in rated.columns else rated.iloc[0:0]
        for i, m in enumerate(methods):
            values = data.loc[data["method"] == m, column].to_numpy(dtype=float)
            if values.size == 0:
                _no_data(ax_box, i)
                continue
            box = ax_box.boxplot(values, positions=[i], widths=0.55, patch_artist=True, showfliers=True)
            box["boxes"][0].set(facecolor=colours[m], alpha=0.4)
            ax_box.plot(i, values.mean(), marker="D", color="black", markersize=4, zorder=4)
        ax_box.set_ylim(-0.05, 1.05)
        ax_box.set_ylabel(f"{rating_label} score")
        _method_axis(ax_box, methods, labels)
        ax_box.set_title(f"{rating_label}: box plots (diamond: mean)")
        # Full distribution: share of trials at each level, best level (score 1.0) on the left.
        y = np.arange(len(methods))
        left = np.zeros(len(methods))
        for level, score in enumerate(RATING_SCORES):
            share = np.zeros(len(methods))
            for i, m in enumerate(methods):
                values = data.loc[data["method"] == m, column].to_numpy(dtype=float)
                if values.size:
                    share[i] = np.mean(np.isclose(values, score))
            ax_dist.barh(
                y,
                share,
                left=left,
                color=level_colours[level],
                edgecolor="white",
                lw=0.5,
                label=f"{score:.1f}",
            )
            left += share
        ax_dist.set_yticks(y)
        ax_dist.set_yticklabels([labels[m] for m in methods])
        ax_dist.invert_yaxis()
        ax_dist.set_xlim(0, 1)
        ax_dist.set_xlabel("Share of ratings")
        ax_dist.set_title(f"{rating_label}: distribution of levels")
        ax_dist.legend(
            title="score",
            fontsize=7,
            title_fontsize=7,
            ncol=6,
            loc="lower center",
            bbox_to_anchor=(0.5, -0.42),
            frameon=False,
        )
        for i, m in enumerate(methods):
            n = int((data["method"] == m).sum())
            ax_dist.text(1.01, i, f"n={n}", va="center", fontsize=7, transform=ax_dist.get_yaxis_transform())
    if title:
        fig.suptitle(title)
    return fig


def fig11_capability(
    capability: pd.DataFrame, *, planes: Sequence[str] | None = None, title: str = ""
) -> Figure:
    """Fig. 11: mean dressing ratio per amplitude x frequency, one heatmap per motion plane; empty cells grey."""
    from matplotlib import colormaps

    data = capability.dropna(subset=["amplitude_cm", "frequency_hz", "dressing_ratio", "motion"])
    planes = list(planes) if planes else sorted(data["motion"].unique())
    amplitudes = np.sort(data["amplitude_cm"].unique())
    frequencies = np.sort(data["frequency_hz"].unique())
    fig = _new_figure(4.6 * max(1, len(planes)) + 0.8, 4.2)
    axes = np.atleast_1d(fig.subplots(1, max(1, len(planes))))
    cmap = colormaps["viridis"].with_extremes(bad="0.85")
    image = None
    for ax, plane in zip(axes, planes, strict=False):
        rows = data.loc[data["motion"] == plane]
        grid = rows.groupby(["amplitude_cm", "frequency_hz"])["dressing_ratio"].agg(["mean", "size"])
        means = grid["mean"].unstack().reindex(index=amplitudes, columns=frequencies)
        counts = grid["size"].unstack().reindex(index=amplitudes, columns=frequencies)
        values = np.ma.masked_invalid(means.to_numpy(dtype=float))
        image = ax.imshow(values, cmap=cmap, vmin=0, vmax=1, origin="lower", aspect="auto")
        for i in range(len(amplitudes)):
            for j in range(len(frequencies)):
                if np.ma.is_masked(values[i, j]):
                    ax.text(j, i, "—", ha="center", va="center", fontsize=8, color="0.3")
                else:
                    v = float(values[i, j])
                    ax.text(
                        j,
                        i,
                        f"{v:.2f}\nn={int(counts.iloc[i, j])}",
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="white" if v < 0.6 else "black",
                    )
        ax.set_xticks(range(len(frequencies)))
        ax.set_xticklabels([f"{f:g}" for f in frequencies])
        ax.set_yticks(range(len(amplitudes)))
        ax.set_yticklabels([f"{a:g}" for a in amplitudes])
        ax.set_xlabel("Frequency (Hz)")
        ax.set_ylabel("Amplitude (cm)")
        ax.set_title(plane.replace("_", " ").capitalize())
    if image is not None:
        fig.colorbar(image, ax=list(axes), label="Mean dressing ratio", shrink=0.9)
    if title:
        fig.suptitle(title)
    return fig


def fig5_sim_speed(
    sim: pd.DataFrame, *, methods: Sequence[str], labels: Mapping[str, str], title: str = ""
) -> Figure:
    """Fig. 5: dressing ratio (mean +/- sd, top) and insertion success rate (Wilson 95% CI, bottom) vs speed."""
    data = sim.dropna(subset=["speed_rad_s"])
    speeds = np.sort(data["speed_rad_s"].unique())
    fig = _new_figure(7.5, 6.5)
    ax_ratio, ax_success = fig.subplots(2, 1, sharex=True)
    colours = method_colours(methods)
    spread = 0.04 * (speeds.max() - speeds.min() if len(speeds) > 1 else 1.0)
    for i, m in enumerate(methods):
        rows = data.loc[data["method"] == m]
        if len(rows) == 0:
            continue
        offset = (i - (len(methods) - 1) / 2) * spread / max(1, len(methods) - 1) * 2
        ratio = rows.groupby("speed_rad_s")["dressing_ratio"].agg(["mean", "std"]).reindex(speeds)
        ax_ratio.errorbar(
            speeds + offset,
            ratio["mean"],
            yerr=ratio["std"].fillna(0),
            marker="o",
            ms=4,
            capsize=2,
            color=colours[m],
            label=labels[m],
        )
        rates, lows, highs = [], [], []
        for s in speeds:
            flags = rows.loc[rows["speed_rad_s"] == s, "insertion_success"].dropna().astype(bool)
            if flags.size == 0:
                rates.append(np.nan)
                lows.append(np.nan)
                highs.append(np.nan)
                continue
            k, n = int(flags.sum()), int(flags.size)
            low, high = wilson_interval(k, n)
            rates.append(k / n)
            lows.append(max(0.0, k / n - low))
            highs.append(max(0.0, high - k / n))
        ax_success.errorbar(
            speeds + offset,
            rates,
            yerr=[lows, highs],
            marker="s",
            ms=4,
            capsize=2,
            color=colours[m],
            label=labels[m],
        )
    ax_ratio.set_ylabel("Dressing ratio")
    ax_ratio.set_ylim(-0.03, 1.05)
    ax_ratio.set_title("Simulation: dressing ratio (mean +/- sd)")
    fig.legend(*ax_ratio.get_legend_handles_labels(), loc="outside lower center", ncol=4, fontsize=7)
    ax_success.set_ylabel("Insertion success rate")
    ax_success.set_ylim(-0.03, 1.05)
    ax_success.set_xlabel("Arm joint speed (rad/s)")
    ax_success.set_xticks(speeds)
    ax_success.set_title("Simulation: sleeve insertion success (Wilson 95% CI)")
    if title:
        fig.suptitle(title)
    return fig


def fig6_tau(tau_sweep: pd.DataFrame, *, title: str = "") -> Figure:
    """Fig. 6: scalar RMSE and registration RMSE vs diffusion time tau, mean with sd error bars."""
    summary = tau_sweep.groupby("tau")[["scalar_rmse", "registration_rmse"]].agg(["mean", "std", "count"])
    taus = summary.index.to_numpy(dtype=float)
    fig = _new_figure(8.5, 3.5)
    axes = fig.subplots(1, 2)
    log_x = taus.min() > 0 and taus.max() / taus.min() >= 10
    for ax, column, name in zip(
        axes, ("scalar_rmse", "registration_rmse"), ("Scalar RMSE", "Registration RMSE"), strict=True
    ):
        mean = summary[(column, "mean")].to_numpy(dtype=float)
        sd = summary[(column, "std")].fillna(0).to_numpy(dtype=float)
        ax.errorbar(taus, mean, yerr=sd, marker="o", ms=4, capsize=3, color="tab:blue")
        if log_x:
            ax.set_xscale("log")
        ax.set_xlabel("Diffusion time tau")
        ax.set_ylabel(name)
        n = summary[(column, "count")]
        ax.set_title(f"{name} (mean +/- sd, n={int(n.min())}-{int(n.max())} per tau)")
    if title:
        fig.suptitle(title)
    return fig
