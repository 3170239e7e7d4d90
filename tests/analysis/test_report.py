"""analysis/report.py end to end: every file made and non-empty, numbers equal to ones computed here, and
partial, simulated and degenerate studies reported as such without crashing."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import synth_trials as synth
from scipy import stats as sps

from analysis import build_report, validate_trials
from analysis import stats as st

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_figure(out: Path, stem: str) -> None:
    png, pdf = out / f"{stem}.png", out / f"{stem}.pdf"
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 5000, stem
    assert pdf.read_bytes()[:5] == b"%PDF-" and pdf.stat().st_size > 2000, stem


@pytest.fixture
def drawn(monkeypatch) -> dict:
    """The figures a report saves, by file stem: what was plotted, where a file's size says nothing of it."""
    from analysis import figures as fg

    saved, save = {}, fg.save_figure

    def keep(fig, stem):
        saved[Path(stem).name] = fig
        return save(fig, stem)

    monkeypatch.setattr(fg, "save_figure", keep)
    return saved


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    trials = synth.canonical_trials(seed=0)
    report = build_report(trials, synth.provenance(), out_dir=out, tau_sweep=synth.tau_sweep())
    return out, trials, report


def test_every_file_is_made_and_non_empty(full) -> None:
    out, _, report = full
    for stem in ("table_garments", "table_motions"):
        for ext in ("csv", "md", "tex"):
            assert (out / f"{stem}.{ext}").stat().st_size > 100
    for stem in ("fig9_outcomes", "fig10_ratings", "fig6_tau"):
        assert_figure(out, stem)
    for name in ("results.json", "report.md", "report.html"):
        assert (out / name).stat().st_size > 1000
    # No capability, simulation or simulated-rating data: those figures are not made.
    for stem in ("fig11_capability", "fig5_sim_speed", "fig10_ratings_simulated"):
        assert not (out / f"{stem}.png").exists()
    assert {p.name for p in report.files} == {p.name for p in out.iterdir()}


def test_tables_equal_cell_means_computed_here(full) -> None:
    out, trials, _ = full
    for stem, factor, levels in (
        ("table_garments", "garment", synth.GARMENTS),
        ("table_motions", "motion", synth.MOTIONS),
    ):
        expected = trials.pivot_table(index="method", columns=factor, values="dressing_ratio", aggfunc="mean")
        got = pd.read_csv(out / f"{stem}.csv").set_index("method")
        assert list(got.index) == list(synth.METHODS)
        for m in synth.METHODS:
            for level in levels:
                assert got.loc[m, level] == pytest.approx(round(expected.loc[m, level], 2), abs=1e-9)
        md = (out / f"{stem}.md").read_text()
        for level in levels:
            shown = expected[level].round(2)
            winners = [synth.METHODS[m] for m in synth.METHODS if shown[m] == shown.max()]
            for label in winners:
                assert re.search(rf"^\| {re.escape(label)} \|.*\*\*{shown.max():.2f}\*\*", md, re.M)


def test_report_shows_provenance_counts_and_headline(full) -> None:
    out, trials, _ = full
    md = (out / "report.md").read_text()
    prov = synth.provenance()
    for text in (
        prov["protocol_sha256"],
        "| seed | 7 |",
        prov["checkpoints"]["dp3"],
        "| software_version | 0.1.0 |",
    ):
        assert text in md
    assert "The study is complete: all 252 planned trials have outcomes." in md
    assert "| Ours | 12/12 | 12/12 | 12/12 |" in md
    y = trials["dressing_ratio"]
    assert f"dressing ratio {y.mean():.3f} ± {y.std():.3f} (mean ± sd over 252 trials)" in md
    ours = trials[trials["method"] == "ours"]
    k = int(ours["insertion_success"].sum())
    assert (
        f"| Ours | 36 | {ours['dressing_ratio'].mean():.3f} ± {ours['dressing_ratio'].std():.3f} | {k}/36 |"
        in md
    )
    assert "multipletests method='holm'" in md


def test_html_is_self_contained(full) -> None:
    out, _, _ = full
    html = (out / "report.html").read_text()
    images = re.findall(r'<img [^>]*src="([^"]+)"', html)
    assert len(images) == 3
    assert all(src.startswith("data:image/png;base64,") for src in images)
    decoded = {base64.b64decode(src.split(",", 1)[1]) for src in images}
    assert decoded == {
        (out / f"{s}.png").read_bytes() for s in ("fig9_outcomes", "fig10_ratings", "fig6_tau")
    }
    assert "<strong>" in html and "Provenance" in html


def test_statistics_equal_independent_computations(full) -> None:
    out, trials, _ = full
    results = json.loads((out / "results.json").read_text())["statistics"]
    wide = trials.pivot_table(index="participant", columns="method", values="comfort", aggfunc="mean")[
        list(synth.METHODS)
    ]
    # Equal means must tie; computed in different orders they can differ in the last bit, so round first.
    wide = wide.round(9)
    chi2, p = sps.friedmanchisquare(*wide.to_numpy().T)
    friedman = results["ratings"]["comfort"]["friedman"]
    assert friedman["statistic"] == pytest.approx(chi2, rel=1e-6)
    assert friedman["p_value"] == pytest.approx(p, rel=1e-6)
    diff = (wide["ours"] - wide["dp3"]).to_numpy()
    nz = diff[np.abs(diff) > 1e-9]
    ref = sps.wilcoxon(nz, method=sps.PermutationMethod(n_resamples=np.inf))
    contrast = next(c for c in results["ratings"]["comfort"]["contrasts"] if c["comparison"] == "Ours vs DP3")
    assert contrast["p_value"] == pytest.approx(ref.pvalue, rel=1e-9)
    assert contrast["effect_name"] == "rank-biserial r"
    assert -1 <= contrast["effect_size"] <= 1
    success = results["success"]
    assert success["design"].startswith("matched")
    assert len(success["contrasts"]) == 6
    assert all(c["p_holm"] is None or c["p_holm"] >= c["p_value"] for c in success["contrasts"])
    lmm = results["mixed_model"]
    assert lmm["reason"] is None and lmm["n"] == 252 and lmm["n_participants"] == 9
    means = trials.groupby("method")["dressing_ratio"].mean()
    dp3 = next(c for c in lmm["coefficients"] if c["detail"]["method"] == "dp3")
    assert dp3["effect_size"] == pytest.approx(means["dp3"] - means["ours"], abs=1e-6)  # balanced design


def test_partial_study_says_which_cells_are_missing(tmp_path: Path) -> None:
    trials = synth.canonical_trials(seed=1, n_participants=3)
    mask = (trials["participant"] == "P03") | ((trials["method"] == "dp3") & (trials["garment"] == "vest"))
    partial = synth.make_pending(trials, mask)
    report = build_report(partial, synth.provenance(n_planned_trials=84), out_dir=tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "THIS STUDY IS PARTIAL" in md
    done = partial[partial["status"] == "completed"]
    assert f"{len(done)} of 84 planned trials have outcomes." in md
    assert "Table I: cells with no outcome yet (shown as —): DP3 x Vest." in md
    assert "P03 (28)" in md
    assert report.partial
    table = (tmp_path / "table_garments.md").read_text()
    assert re.search(r"^\| DP3 \| — \|", table, re.M)
    got = pd.read_csv(tmp_path / "table_garments.csv").set_index("method")
    assert np.isnan(got.loc["dp3", "vest"])
    expected = done[(done["method"] == "ours") & (done["garment"] == "shirt")]["dressing_ratio"].mean()
    assert got.loc["ours", "shirt"] == pytest.approx(round(expected, 2))
    assert_figure(tmp_path, "fig9_outcomes")


def test_dry_run_ratings_are_kept_out_of_human_statistics(tmp_path: Path) -> None:
    trials = synth.canonical_trials(seed=2, n_participants=3)
    trials["simulated"] = True
    trials["ratings_simulated"] = True
    build_report(trials, synth.provenance(), out_dir=tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "ALL TRIALS RAN IN SIMULATION" in md
    assert "Simulated ratings (virtual-participant model) — NOT HUMAN DATA" in md
    assert "Freedom of movement (human ratings)\n\nNot computed: no human ratings" in md
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["statistics"]["ratings"] == {}
    assert results["simulated_ratings"]["ours"]["comfort"]["n"] == 12
    assert not (tmp_path / "fig10_ratings.png").exists()
    assert_figure(tmp_path, "fig10_ratings_simulated")


def test_degenerate_single_participant_all_successes(tmp_path: Path) -> None:
    trials = synth.canonical_trials(seed=3, n_participants=1)
    trials["insertion_success"] = True
    trials["dressing_ratio"] = 1.0
    trials["comfort"], trials["comfort_level"] = 0.8, 1
    build_report(trials, synth.provenance(), out_dir=tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "Not computed: needs at least 2 participants for a random intercept, found 1." in md
    assert "Friedman not computed: needs at least 2 participants with every method, found 1." in md
    assert "not computed: no discordant pairs" in md
    assert "| Ours | 4 | 1.000 ± 0.000 | 4/4 | 100.0% |" in md
    assert_figure(tmp_path, "fig9_outcomes")
    assert_figure(tmp_path, "fig10_ratings")


def test_capability_and_simulation_benchmark_figures(tmp_path: Path, drawn: dict) -> None:
    capability = synth.capability_trials()
    build_report(capability, {}, out_dir=tmp_path / "cap")
    assert_figure(tmp_path / "cap", "fig11_capability")
    md = (tmp_path / "cap" / "report.md").read_text()
    assert "No provenance was given" in md
    assert "needs at least 2 methods with data, found 1" in md
    _assert_fig11_shows_the_cell_means(drawn["fig11_capability"], capability)
    sim = synth.sim_benchmark_trials()
    report = build_report(sim, {}, out_dir=tmp_path / "sim")
    assert_figure(tmp_path / "sim", "fig5_sim_speed")
    assert report.statistics["success"]["design"].startswith("independent")
    assert "ALL TRIALS RAN IN SIMULATION" in (tmp_path / "sim" / "report.md").read_text()
    _assert_fig5_shows_each_method_against_speed(drawn["fig5_sim_speed"], sim)


def _assert_fig11_shows_the_cell_means(fig, capability: pd.DataFrame) -> None:
    """One heatmap per swing plane, amplitude up the rows and frequency along the columns, each cell the mean
    dressing ratio of its trials (the synthetic table degrades at 80-100 cm and 0.8-1.0 Hz)."""
    heatmaps = [ax for ax in fig.axes if ax.images]
    assert [ax.get_title() for ax in heatmaps] == ["Swing horizontal", "Swing vertical"]
    for ax, plane in zip(heatmaps, ("swing_horizontal", "swing_vertical"), strict=True):
        means = capability[capability["motion"] == plane].pivot_table(
            index="amplitude_cm", columns="frequency_hz", values="dressing_ratio", aggfunc="mean"
        )
        shown = np.ma.filled(ax.images[0].get_array().astype(float), np.nan)  # a masked cell is drawn grey
        np.testing.assert_allclose(shown, means.to_numpy(), atol=1e-12)
        assert [t.get_text() for t in ax.get_yticklabels()] == ["20", "40", "60", "80", "100"]
        assert [t.get_text() for t in ax.get_xticklabels()] == ["0.2", "0.4", "0.6", "0.8", "1"]


def _assert_fig5_shows_each_method_against_speed(fig, sim: pd.DataFrame) -> None:
    """Top: each method's mean dressing ratio per speed with its sd as the error bar; bottom: its insertion
    success rate per speed with the Wilson 95% interval; the points dodged a little apart per method."""
    from analysis.stats import wilson_interval

    ax_ratio, ax_success = fig.axes[:2]
    for ax in (ax_ratio, ax_success):
        assert sorted(c.get_label() for c in ax.containers) == sorted(synth.METHODS.values())
    for method, label in synth.METHODS.items():
        rows = sim[sim["method"] == method].groupby("speed_rad_s")
        ratio = rows["dressing_ratio"].agg(["mean", "std"])
        (drawn_ratio,) = [c for c in ax_ratio.containers if c.get_label() == label]
        x, y = (np.asarray(v, dtype=float) for v in drawn_ratio.lines[0].get_data())
        np.testing.assert_allclose(x, ratio.index, atol=0.1)
        np.testing.assert_allclose(y, ratio["mean"], atol=1e-12)
        bars = np.array([seg[:, 1] for seg in drawn_ratio.lines[2][0].get_segments()])  # (speeds, [lo, hi])
        np.testing.assert_allclose(bars, np.c_[ratio["mean"] - ratio["std"], ratio["mean"] + ratio["std"]])
        (drawn_success,) = [c for c in ax_success.containers if c.get_label() == label]
        k, n = rows["insertion_success"].sum(), rows["insertion_success"].size()
        np.testing.assert_allclose(np.asarray(drawn_success.lines[0].get_ydata(), float), k / n, atol=1e-12)
        bars = np.array([seg[:, 1] for seg in drawn_success.lines[2][0].get_segments()])
        np.testing.assert_allclose(bars, [wilson_interval(int(a), int(b)) for a, b in zip(k, n, strict=True)])


def test_schema_errors_surface_before_any_file(tmp_path: Path) -> None:
    from analysis import SchemaError

    bad = synth.canonical_trials(seed=0, n_participants=1).drop(columns=["insertion_success"])
    with pytest.raises(SchemaError, match="insertion_success"):
        build_report(bad, {}, out_dir=tmp_path / "r")
    assert not (tmp_path / "r").exists()
    validate_trials(synth.canonical_trials(seed=0, n_participants=1))  # the intact table passes


def test_mixed_real_and_simulated_trials_are_reported_apart(tmp_path: Path) -> None:
    trials = synth.canonical_trials(seed=4, n_participants=3)
    sim = trials["participant"] == "P03"
    trials.loc[sim, "simulated"] = True
    trials.loc[sim, "ratings_simulated"] = True
    trials.loc[sim, "dressing_ratio"] = 0.0  # would drag every real mean down if pooled
    report = build_report(trials, synth.provenance(), out_dir=tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "mixes real and simulated trials" in md
    assert "# Simulated trials (set apart from the real ones)" in md
    real = trials[~sim]
    assert report.headline["overall"]["dressing_ratio"]["mean"] == pytest.approx(
        real["dressing_ratio"].mean()
    )
    assert report.statistics["mixed_model"]["n_participants"] == 2
    got = pd.read_csv(tmp_path / "table_garments.csv").set_index("method")
    expected = real.pivot_table(index="method", columns="garment", values="dressing_ratio", aggfunc="mean")
    for garment in expected.columns:
        assert got.loc["ours", garment] == pytest.approx(round(expected.loc["ours", garment], 2))


def test_simulation_benchmark_table_and_paired_contrasts_per_speed(tmp_path: Path) -> None:
    trials = synth.sim_benchmark_trials(seed=3, per_cell=8, paired=True)
    report = build_report(trials, {}, out_dir=tmp_path)
    table = pd.read_csv(tmp_path / "table_speeds.csv")
    assert len(table) == 7 * 3 and (table["n"] == 8).all()
    for (method, speed), grp in trials.groupby(["method", "speed_rad_s"]):
        row = table.loc[(table["method"] == method) & (table["speed_rad_s"] == speed)].iloc[0]
        assert row["ratio_mean"] == pytest.approx(grp["dressing_ratio"].mean(), abs=1e-4)
        assert row["insertion_rate"] == pytest.approx(grp["insertion_success"].mean(), abs=1e-4)
        # each method's ends per speed (issue 31): a stop is a failure, counted apart from the step cap
        ends = grp["termination_reason"].value_counts()
        assert row["end_dressed"] == ends.get("dressing_complete", 0)
        assert row["end_stop"] == ends.get("safety_force", 0) and row["end_step_cap"] == ends.get(
            "step_cap", 0
        )
        assert sum(row[f"end_{k}"] for k in st.END_CLASSES) == row["n"]
    results = json.loads((tmp_path / "results.json").read_text())
    contrasts = results["speed"]["contrasts"]
    assert {(c["a"], c["b"]) for c in contrasts} == {
        ("ours", "ours_no_ta"),
        ("ours", "dp3"),
        ("dp3_ta", "dp3"),
    }
    for c in contrasts:
        a = trials.loc[(trials["method"] == c["a"]) & (trials["speed_rad_s"] == c["speed_rad_s"])]
        b = trials.loc[(trials["method"] == c["b"]) & (trials["speed_rad_s"] == c["speed_rad_s"])]
        pair = a.merge(b, on=["participant", "block"], suffixes=("_a", "_b"))
        d = pair["dressing_ratio_a"] - pair["dressing_ratio_b"]
        assert c["n"] == 8 and c["mean_diff"] == pytest.approx(d.mean())
        if d.std() > 0:
            ci = sps.ttest_rel(pair["dressing_ratio_a"], pair["dressing_ratio_b"]).confidence_interval()
            assert c["ci95"] == pytest.approx([ci.low, ci.high])
        assert c["a_better"] == (d > 1e-9).sum() and c["b_better"] == (d < -1e-9).sum()
    md = (tmp_path / "report.md").read_text()
    assert "Fig. 5 table" in md and "Ours − Ours w/o TA" in md
    assert "How the trials ended, per method and speed" in md and "step cap" in md
    assert report.statistics["success"]["design"].startswith("matched")
    # Without scenario keys the table is made and nothing is paired.
    build_report(synth.sim_benchmark_trials(), {}, out_dir=tmp_path / "unpaired")
    assert json.loads((tmp_path / "unpaired" / "results.json").read_text())["speed"]["contrasts"] == []
    assert (tmp_path / "unpaired" / "table_speeds.csv").exists()
    # no termination reasons in the table: no ends columns (rather than every trial counted as "other")
    assert not any(
        c.startswith("end_") for c in pd.read_csv(tmp_path / "unpaired" / "table_speeds.csv").columns
    )
