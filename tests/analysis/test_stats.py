"""analysis/stats.py against values computed independently here (scipy/statsmodels directly, brute force,
hand formulas), and on degenerate data that must give a reason instead of a crash."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps
from statsmodels.stats.multitest import multipletests

from analysis import stats as st
from analysis.schema import validate_trials

LABELS = {"ours": "Ours", "dp3": "DP3", "bc_lstm": "BC-LSTM", "dp_image": "DP-image"}


def brute_force_signed_rank_p(d: np.ndarray) -> float:
    """Two-sided exact p of T+ by enumerating every sign pattern over the midranks of the nonzero |d|."""
    nz = d[d != 0]
    ranks = sps.rankdata(np.abs(nz))
    observed = ranks[nz > 0].sum()
    centre = ranks.sum() / 2
    hits = 0
    for signs in itertools.product((0, 1), repeat=len(nz)):
        t = float(np.dot(signs, ranks))
        hits += abs(t - centre) >= abs(observed - centre) - 1e-12
    return hits / 2 ** len(nz)


def test_signed_rank_matches_scipy_exact_without_ties() -> None:
    d = np.array([0.3, -0.1, 0.5, 0.7, 0.2, -0.4, 0.9, 0.6, 0.8])
    res = st.signed_rank_test(d)
    ref = sps.wilcoxon(d, method="exact")
    assert res["p_value"] == pytest.approx(ref.pvalue, rel=1e-12)
    assert res["statistic"] == pytest.approx(ref.statistic)


def test_signed_rank_with_ties_and_zeros_is_the_exact_permutation_p() -> None:
    d = np.array([1, 1, 2, -1, 3, 0, 2, 2, -0.5, 0], dtype=float)
    res = st.signed_rank_test(d)
    assert res["n_zero"] == 2 and res["n_nonzero"] == 8
    assert res["p_value"] == pytest.approx(brute_force_signed_rank_p(d), rel=1e-12)
    nz = d[d != 0]
    ref = sps.wilcoxon(nz, method=sps.PermutationMethod(n_resamples=np.inf))
    assert res["p_value"] == pytest.approx(ref.pvalue, rel=1e-9)


def test_rank_biserial_hand_case_and_all_zero() -> None:
    # |d| ranks: 0.5 -> 1, 1 -> 2, 2 -> 3, 3 -> 4; T+ = 9, T- = 1; r = (9 - 1) / 10.
    res = st.signed_rank_test(np.array([1.0, 2.0, 3.0, -0.5]))
    assert (res["t_plus"], res["t_minus"]) == (9.0, 1.0)
    assert res["rank_biserial"] == pytest.approx(0.8)
    # Float noise from equal means computed in different orders counts as zero.
    assert st.signed_rank_test(np.array([0.0, 0.1 + 0.2 - 0.3, 0.0])) is None


def test_holm_is_holm_not_holm_sidak_and_skips_uncomputed() -> None:
    ps = [0.01, 0.04, 0.03, 0.005]
    results = [st.StatResult(test="t", outcome="y", comparison=str(i), p_value=p) for i, p in enumerate(ps)]
    results.insert(2, st.StatResult(test="t", outcome="y", comparison="skip", reason="not computable"))
    adjusted = st.holm_adjust(results)
    # By hand: sorted 0.005*4, 0.01*3, 0.03*2, 0.04*1 = 0.02, 0.03, 0.06, 0.04 -> running max 0.02, 0.03, 0.06, 0.06.
    got = [r.p_holm for r in adjusted if r.computed]
    assert got == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert adjusted[2].p_holm is None
    assert adjusted[0].detail["holm_family_size"] == 4
    sidak_first = 1 - (1 - 0.005) ** 4
    assert adjusted[-1].p_holm != pytest.approx(sidak_first, rel=1e-6)


def trials_from_participant_means(means: dict[str, dict[str, float]], reps: int = 2) -> pd.DataFrame:
    """Trials whose per-participant method means are exactly ``means`` (reps values symmetric around it)."""
    rows = []
    for p, by_method in means.items():
        for m, mu in by_method.items():
            offsets = np.linspace(-0.05, 0.05, reps) if reps > 1 else [0.0]
            for off in offsets:
                rows.append(
                    {"participant": p, "method": m, "dressing_ratio": mu + off, "insertion_success": True}
                )
    return validate_trials(pd.DataFrame(rows))


MEANS = {  # participants x methods, with ties inside P2 and P4
    "P1": {"ours": 0.9, "dp3": 0.6, "bc_lstm": 0.3},
    "P2": {"ours": 0.8, "dp3": 0.8, "bc_lstm": 0.2},
    "P3": {"ours": 0.7, "dp3": 0.75, "bc_lstm": 0.4},
    "P4": {"ours": 0.6, "dp3": 0.5, "bc_lstm": 0.5},
    "P5": {"ours": 0.95, "dp3": 0.4, "bc_lstm": 0.35},
}


def test_participant_means_and_friedman_by_hand() -> None:
    methods = ["ours", "dp3", "bc_lstm"]
    trials = trials_from_participant_means(MEANS)
    wide = st.participant_means(trials, "dressing_ratio", methods)
    expected = pd.DataFrame(MEANS).T[methods]
    np.testing.assert_allclose(wide.to_numpy(), expected.to_numpy(), atol=1e-12)
    res = st.friedman_test(wide, "dressing_ratio")
    x = expected.to_numpy()
    n, k = x.shape
    ranks = np.vstack([sps.rankdata(row) for row in x])
    r_sums = ranks.sum(axis=0)
    chi2 = 12 / (n * k * (k + 1)) * np.sum(r_sums**2) - 3 * n * (k + 1)
    ties = sum(
        ((counts**3) - counts).sum() for counts in (np.unique(row, return_counts=True)[1] for row in x)
    )
    chi2 /= 1 - ties / (n * (k**3 - k))
    assert res.statistic == pytest.approx(chi2, rel=1e-9)
    assert res.p_value == pytest.approx(sps.chi2.sf(chi2, k - 1), rel=1e-9)
    assert res.effect_size == pytest.approx(chi2 / (n * (k - 1)))


def test_wilcoxon_contrasts_use_participants_with_both_methods() -> None:
    means = {p: dict(v) for p, v in MEANS.items()}
    means["P6"] = {"ours": 0.5}  # only Ours: left out of both contrasts, and out of Friedman
    out = st.repeated_measures_tests(
        trials_from_participant_means(means),
        value="dressing_ratio",
        methods=["ours", "dp3", "bc_lstm"],
        reference="ours",
        labels=LABELS,
    )
    assert out["friedman"].n == 5
    assert out["friedman"].detail["participants_dropped_incomplete"] == ["P6"]
    by = {r.comparison: r for r in out["contrasts"]}
    diffs = np.array([MEANS[p]["ours"] - MEANS[p]["bc_lstm"] for p in MEANS])
    assert by["Ours vs BC-LSTM"].n == 5
    assert by["Ours vs BC-LSTM"].p_value == pytest.approx(sps.wilcoxon(diffs, method="exact").pvalue)
    assert by["Ours vs BC-LSTM"].effect_size == pytest.approx(1.0)  # Ours higher for everyone
    raw = [r.p_value for r in out["contrasts"]]
    assert [r.p_holm for r in out["contrasts"]] == pytest.approx(list(multipletests(raw, method="holm")[1]))


@pytest.mark.parametrize(
    ("means", "reason"),
    [
        ({"P1": MEANS["P1"]}, "at least 2 participants"),
        ({p: {"ours": 0.5, "dp3": 0.5, "bc_lstm": 0.5} for p in MEANS}, "same value for every method"),
        ({p: {"ours": v["ours"], "dp3": v["dp3"]} for p, v in MEANS.items()}, "at least 3 methods"),
    ],
)
def test_friedman_degenerate_cases_give_a_reason(means, reason: str) -> None:
    wide = st.participant_means(
        trials_from_participant_means(means), "dressing_ratio", ["ours", "dp3", "bc_lstm"]
    )
    res = st.friedman_test(wide, "dressing_ratio")
    assert not res.computed and reason in res.reason and res.p_value is None


def test_wilcoxon_degenerate_cases_give_a_reason() -> None:
    equal = trials_from_participant_means({p: {"ours": 0.5, "dp3": 0.5} for p in MEANS})
    one = trials_from_participant_means({"P1": {"ours": 0.9, "dp3": 0.1}})
    for trials, reason in ((equal, "every paired difference is zero"), (one, "at least 2 participants")):
        wide = st.participant_means(trials, "dressing_ratio", ["ours", "dp3"])
        (res,) = st.wilcoxon_contrasts(wide, reference="ours", others=["dp3"], outcome="y", labels=LABELS)
        assert not res.computed and reason in res.reason


def balanced_mixed_data(seed: int = 1, n_participants: int = 6, reps: int = 3) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    effects = {"ours": 0.85, "dp3": 0.6, "bc_lstm": 0.4}
    rows = []
    for p in range(n_participants):
        u = rng.normal(0, 0.08)
        for m, mu in effects.items():
            for _ in range(reps):
                rows.append(
                    {
                        "participant": f"P{p}",
                        "method": m,
                        "dressing_ratio": float(np.clip(mu + u + rng.normal(0, 0.05), 0, 1)),
                        "insertion_success": True,
                    }
                )
    return validate_trials(pd.DataFrame(rows))


def test_mixed_model_matches_the_balanced_design_anova() -> None:
    methods = ["ours", "dp3", "bc_lstm"]
    data = balanced_mixed_data()
    res = st.mixed_model(data, methods=methods, reference="ours", labels=LABELS)
    assert res["reason"] is None and res["converged"]
    means = data.groupby("method")["dressing_ratio"].mean()
    coefficients = {c.detail["method"]: c for c in res["coefficients"]}
    for m in ("dp3", "bc_lstm"):
        # Balanced and complete: the GLS method contrasts are the differences of the raw method means.
        assert coefficients[m].effect_size == pytest.approx(means[m] - means["ours"], abs=1e-6)
    assert res["intercept"]["estimate"] == pytest.approx(means["ours"], abs=1e-6)
    # Method-of-moments (ANOVA) variance components from the additive model; REML equals them here.
    y = data["dressing_ratio"].to_numpy()
    P, M, R = 6, 3, 3
    X = pd.get_dummies(data[["participant", "method"]], drop_first=True).astype(float)
    X.insert(0, "c", 1.0)
    beta, *_ = np.linalg.lstsq(X.to_numpy(), y, rcond=None)
    rss = float(np.sum((y - X.to_numpy() @ beta) ** 2))
    ms_resid = rss / (len(y) - X.shape[1])
    p_means = data.groupby("participant")["dressing_ratio"].mean()
    ms_participant = M * R * float(np.sum((p_means - y.mean()) ** 2)) / (P - 1)
    var_u = (ms_participant - ms_resid) / (M * R)
    assert var_u > 0  # the comparison only holds off the boundary
    assert res["variance"]["residual"] == pytest.approx(ms_resid, rel=1e-3)
    assert res["variance"]["participant"] == pytest.approx(var_u, rel=1e-3)
    assert coefficients["dp3"].detail["se"] == pytest.approx(math.sqrt(2 * ms_resid / (P * R)), rel=1e-3)
    p_holm = [c.p_holm for c in res["coefficients"]]
    assert all(h >= c.p_value for h, c in zip(p_holm, res["coefficients"], strict=True))


def test_mixed_model_degenerate_cases_give_a_reason() -> None:
    data = balanced_mixed_data()
    one = data[data["participant"] == "P0"]
    flat = data.assign(dressing_ratio=1.0)
    only_ours = data[data["method"] == "ours"]
    for frame, reason in (
        (one, "at least 2 participants"),
        (flat, "no variance"),
        (only_ours, "at least 2 methods"),
        (data.drop(columns=["participant"]), "no participant column"),
    ):
        res = st.mixed_model(frame, methods=["ours", "dp3", "bc_lstm"], reference="ours", labels=LABELS)
        assert res["reason"] is not None and reason in res["reason"]


def wilson_by_hand(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


@pytest.mark.parametrize(("k", "n"), [(0, 10), (36, 36), (32, 36), (1, 1)])
def test_wilson_interval_by_hand(k: int, n: int) -> None:
    assert st.wilson_interval(k, n) == pytest.approx(wilson_by_hand(k, n), abs=1e-12)


def matched_success(ours: list[bool], other: list[bool], participants: int = 9) -> pd.DataFrame:
    rows = []
    for i, (a, b) in enumerate(zip(ours, other, strict=True)):
        key = {"participant": f"P{i % participants}", "block": 1 + i // participants}
        rows.append({**key, "method": "ours", "dressing_ratio": 0.5, "insertion_success": a})
        rows.append({**key, "method": "dp3", "dressing_ratio": 0.5, "insertion_success": b})
    return validate_trials(pd.DataFrame(rows))


def test_mcnemar_exact_matches_statsmodels() -> None:
    from statsmodels.stats.contingency_tables import mcnemar

    rng = np.random.default_rng(4)
    ours = list(rng.random(36) < 0.9)
    other = list(rng.random(36) < 0.6)
    res = st.success_tests(
        matched_success(ours, other), methods=["ours", "dp3"], reference="ours", labels=LABELS
    )
    assert res["design"].startswith("matched")
    (c,) = res["contrasts"]
    a, b = np.array(ours), np.array(other)
    table = [[int((a & b).sum()), int((a & ~b).sum())], [int((~a & b).sum()), int((~a & ~b).sum())]]
    assert c.p_value == pytest.approx(mcnemar(table, exact=True).pvalue, rel=1e-12)
    assert c.effect_size == pytest.approx(a.mean() - b.mean())
    assert res["per_method"]["ours"]["successes"] == int(a.sum())


def test_all_successes_do_not_crash_and_say_why() -> None:
    res = st.success_tests(
        matched_success([True] * 36, [True] * 36), methods=["ours", "dp3"], reference="ours", labels=LABELS
    )
    (c,) = res["contrasts"]
    assert not c.computed and "no discordant pairs" in c.reason
    assert res["per_method"]["ours"]["rate"] == 1.0
    assert res["per_method"]["ours"]["wilson_high"] == pytest.approx(1.0)
    # 36/36 against 30/36, all six discordant pairs favour Ours: p = 2 * 0.5**6 by hand.
    res = st.success_tests(
        matched_success([True] * 36, [True] * 30 + [False] * 6),
        methods=["ours", "dp3"],
        reference="ours",
        labels=LABELS,
    )
    assert res["contrasts"][0].p_value == pytest.approx(2 * 0.5**6)


def test_fisher_exact_for_unmatched_trials_by_hand() -> None:
    k1, n1, k2, n2 = 9, 10, 4, 10
    rows = [{"method": "ours", "dressing_ratio": 0.5, "insertion_success": i < k1} for i in range(n1)]
    rows += [{"method": "dp3", "dressing_ratio": 0.5, "insertion_success": i < k2} for i in range(n2)]
    res = st.success_tests(
        validate_trials(pd.DataFrame(rows)), methods=["ours", "dp3"], reference="ours", labels=LABELS
    )
    assert res["design"].startswith("independent")
    total_success, total = k1 + k2, n1 + n2

    def prob(x: int) -> float:
        return math.comb(n1, x) * math.comb(n2, total_success - x) / math.comb(total, total_success)

    observed = prob(k1)
    support = range(max(0, total_success - n2), min(n1, total_success) + 1)
    p_hand = sum(prob(x) for x in support if prob(x) <= observed * (1 + 1e-7))
    assert res["contrasts"][0].p_value == pytest.approx(p_hand, rel=1e-9)
    assert res["contrasts"][0].effect_size == pytest.approx(k1 / n1 - k2 / n2)


def test_headline_numbers() -> None:
    data = balanced_mixed_data()
    data.loc[data.index[:5], "insertion_success"] = False
    h = st.headline(data, ["ours", "dp3", "bc_lstm", "dp_image"])
    y = data["dressing_ratio"].to_numpy()
    assert h["overall"]["dressing_ratio"]["mean"] == pytest.approx(y.mean())
    assert h["overall"]["dressing_ratio"]["sd"] == pytest.approx(y.std(ddof=1))
    s = h["overall"]["success"]
    assert (s["successes"], s["n"]) == (len(y) - 5, len(y))
    rates = data.groupby("participant")["insertion_success"].apply(lambda x: x.astype(float).mean())
    assert s["sd_participants"] == pytest.approx(rates.std(ddof=1))
    assert h["per_method"]["dp_image"]["dressing_ratio"]["n"] == 0
    assert h["per_method"]["dp_image"]["dressing_ratio"]["mean"] is None
