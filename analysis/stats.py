"""Statistics for a small repeated-measures study: mixed model, Friedman + Wilcoxon contrasts, exact tests.

Every test returns a :class:`StatResult`; one that cannot be computed (one participant, all values equal,
36/36 successes in both arms) carries a ``reason`` instead of a p-value, so a report never crashes on
degenerate data and always says why a number is absent.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats as sps

ALPHA = 0.05
NO_PARTICIPANTS = (
    "no participant IDs in these trials (e.g. a simulation benchmark of independent randomised trials): "
    "repeated-measures tests do not apply"
)
MIN_PAIRS = 2  # a signed-rank test on one participant would only ever say p = 1
_ZERO_TOL = 1e-9  # paired differences smaller than this are float noise of equal means, i.e. zero


@dataclass(frozen=True, kw_only=True)
class StatResult:
    """One test's result. ``reason`` is set (and the numbers are None) when the test was not computed."""

    test: str
    outcome: str
    comparison: str
    n: int | None = None
    statistic: float | None = None
    p_value: float | None = None
    p_holm: float | None = None
    effect_name: str | None = None
    effect_size: float | None = None
    detail: Mapping[str, Any] = field(default_factory=dict)
    reason: str | None = None

    @property
    def computed(self) -> bool:
        return self.reason is None

    def to_dict(self) -> dict[str, Any]:
        return _jsonable(asdict(self))


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


# ----------------------------------------------------------------------------------------------- summaries


def describe(values: Sequence[float] | pd.Series | np.ndarray) -> dict[str, float | int | None]:
    """n, mean, sd (n - 1 denominator; None below 2 values), median, min, max of the non-missing values."""
    x = np.asarray(pd.Series(values, dtype="float64").dropna(), dtype=float)
    if x.size == 0:
        return {"n": 0, "mean": None, "sd": None, "median": None, "min": None, "max": None}
    return {
        "n": int(x.size),
        "mean": float(x.mean()),
        "sd": float(x.std(ddof=1)) if x.size > 1 else None,
        "median": float(np.median(x)),
        "min": float(x.min()),
        "max": float(x.max()),
    }


def wilson_interval(successes: int, n: int, alpha: float = ALPHA) -> tuple[float, float]:
    """Wilson score interval for a proportion (statsmodels ``proportion_confint(method='wilson')``)."""
    from statsmodels.stats.proportion import proportion_confint

    if n <= 0:
        raise ValueError(f"n: expected > 0 trials, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes: expected 0..{n}, got {successes}")
    low, high = proportion_confint(successes, n, alpha=alpha, method="wilson")
    return float(low), float(high)


def success_summary(rows: pd.DataFrame) -> dict[str, Any]:
    """Insertion success of a set of trials: k/n, rate, Wilson 95% CI, Bernoulli sd and sd over participants."""
    flags = rows["insertion_success"].dropna().astype(bool)
    n, k = int(flags.size), int(flags.sum())
    if n == 0:
        return {
            "n": 0,
            "successes": 0,
            "rate": None,
            "wilson_low": None,
            "wilson_high": None,
            "sd_trials": None,
            "sd_participants": None,
            "n_participants": 0,
        }
    low, high = wilson_interval(k, n)
    rate = k / n
    per_participant = None
    n_participants = 0
    if "participant" in rows.columns:
        known = rows.loc[rows["insertion_success"].notna() & rows["participant"].notna()]
        if len(known):
            rates = known.groupby("participant")["insertion_success"].agg(lambda s: s.astype(float).mean())
            n_participants = int(rates.size)
            per_participant = float(rates.std(ddof=1)) if rates.size > 1 else None
    return {
        "n": n,
        "successes": k,
        "rate": rate,
        "wilson_low": low,
        "wilson_high": high,
        "sd_trials": float(math.sqrt(rate * (1 - rate) * n / (n - 1))) if n > 1 else None,
        "sd_participants": per_participant,
        "n_participants": n_participants,
    }


def headline(outcomes: pd.DataFrame, methods: Sequence[str]) -> dict[str, Any]:
    """Mean +/- sd of dressing ratio and success, over all trials and per method (methods in order)."""
    per_method = {}
    for m in methods:
        rows = outcomes.loc[outcomes["method"] == m]
        per_method[m] = {"dressing_ratio": describe(rows["dressing_ratio"]), "success": success_summary(rows)}
    return {
        "overall": {
            "dressing_ratio": describe(outcomes["dressing_ratio"]),
            "success": success_summary(outcomes),
        },
        "per_method": per_method,
    }


# Fig. 5's paired contrasts: the full method against its ablation and its point-cloud baseline, and TA on DP3.
SPEED_CONTRASTS = (("ours", "ours_no_ta"), ("ours", "dp3"), ("dp3_ta", "dp3"))


# How Fig. 5's trials ended, in the table's order: the termination reasons grouped as the issue reads them. A
# stop is the robot's protective stop (the supervisor's 120 N tool force or 20 kg m/s joint momentum, or the
# controller's own at the same limits): a failure, scored at the ratio the sleeve had reached when it stopped.
END_CLASSES = ("dressed", "stop", "stall", "step_cap", "contact", "dislodged", "other")
_END_OF = {
    "dressing_complete": "dressed",
    "safety_force": "stop",
    "safety_momentum": "stop",
    "protective_stop": "stop",
    "stall": "stall",
    "step_cap": "step_cap",
    "invalid_contact": "contact",  # only where the protocol ends on one (the simulation benchmark does not)
    "garment_dislodged": "dislodged",
}


def end_class(reason: str | None) -> str:
    """The END_CLASSES entry of a termination reason (a fault, an operator stop, none: ``other``)."""
    return _END_OF.get(str(reason), "other")


def end_counts(reasons: Sequence[str | None]) -> dict[str, int]:
    """How many of ``reasons`` fall in each END_CLASSES entry (every entry, zeros included, in order)."""
    counts = dict.fromkeys(END_CLASSES, 0)
    for r in reasons:
        counts[end_class(r)] += 1
    return counts


def speed_summary(outcomes: pd.DataFrame, methods: Sequence[str]) -> list[dict[str, Any]]:
    """Fig. 5's numbers: per method (in order) and arm speed, the dressing ratio, the insertion success and how the
    trials ended (END_CLASSES)."""
    rows = outcomes.loc[outcomes["speed_rad_s"].notna()]
    speeds = sorted(rows["speed_rad_s"].unique())
    has_ends = "termination_reason" in rows.columns and bool(rows["termination_reason"].notna().any())
    out = []
    for m in methods:
        for speed in speeds:
            sel = rows.loc[(rows["method"] == m) & (rows["speed_rad_s"] == speed)]
            out.append(
                {
                    "method": m,
                    "speed_rad_s": float(speed),
                    "dressing_ratio": describe(sel["dressing_ratio"]),
                    "success": success_summary(sel),
                    # how the trials ended (None where the table has no termination reasons)
                    "ends": end_counts(list(sel["termination_reason"])) if has_ends else None,
                }
            )
    return out


def paired_differences(
    outcomes: pd.DataFrame,
    a: str,
    b: str,
    *,
    by: str = "speed_rad_s",
    keys: Sequence[str] = ("participant", "block"),
    value: str = "dressing_ratio",
) -> list[dict[str, Any]]:
    """Per level of ``by``: method ``a`` - ``b`` in ``value`` over the conditions (``keys``) both ran once.

    In the simulation benchmark a participant x block is one scenario (body, garment, pattern, posture,
    motion seed) that every method of a speed runs, so the trials are matched pairs. Returns, per level
    with a pair: n, the mean difference, the paired t 95% CI (scipy's ``ttest_rel``; the difference itself
    when it does not vary, None for one pair) and how many conditions each method won.
    """
    missing = [c for c in (*keys, by, value, "method") if c not in outcomes.columns]
    if missing:
        raise KeyError(f"columns {missing} not in the trial table")
    rows = outcomes.loc[outcomes[value].notna() & outcomes["method"].isin([a, b])]
    rows = rows.loc[rows[list(keys)].notna().all(axis=1)]  # a trial of no known condition pairs with none
    if rows.duplicated([*keys, by, "method"]).any():
        raise ValueError(f"{a!r} or {b!r} ran one condition ({', '.join(keys)}) more than once: no pairing")
    cols = [*keys, by, value]
    merged = rows.loc[rows["method"] == a, cols].merge(
        rows.loc[rows["method"] == b, cols], on=[*keys, by], suffixes=("_a", "_b")
    )
    out = []
    for level, grp in merged.groupby(by, sort=True):
        x = grp[f"{value}_a"].astype(float).to_numpy()
        y = grp[f"{value}_b"].astype(float).to_numpy()
        d = x - y
        mean = float(d.mean())
        if d.size < 2:
            lo = hi = None
        elif np.ptp(d) < 1e-12:  # no spread: the interval is the difference itself
            lo = hi = mean
        else:
            ci = sps.ttest_rel(x, y).confidence_interval(1 - ALPHA)
            lo, hi = float(ci.low), float(ci.high)
        out.append(
            {
                by: level.item() if isinstance(level, np.generic) else level,
                "a": a,
                "b": b,
                "n": int(d.size),
                "mean_diff": mean,
                "ci95": [lo, hi],
                "a_better": int((d > _ZERO_TOL).sum()),
                "b_better": int((d < -_ZERO_TOL).sum()),
            }
        )
    return out


# ----------------------------------------------------------------------------------------------- multiplicity


def holm_adjust(results: Sequence[StatResult]) -> list[StatResult]:
    """Holm step-down adjustment over the computed results (``multipletests(method='holm')``, not the
    statsmodels default Holm-Sidak); results that were not computed stay unadjusted and out of the family."""
    from statsmodels.stats.multitest import multipletests

    computed = [i for i, r in enumerate(results) if r.computed and r.p_value is not None]
    out = list(results)
    if not computed:
        return out
    _, adjusted, _, _ = multipletests([results[i].p_value for i in computed], alpha=ALPHA, method="holm")
    for i, p in zip(computed, adjusted, strict=True):
        detail = {**results[i].detail, "holm_family_size": len(computed)}
        out[i] = replace(results[i], p_holm=float(p), detail=detail)
    return out


# ----------------------------------------------------------------------------------------------- signed rank


def signed_rank_test(differences: Sequence[float] | np.ndarray) -> dict[str, float | int] | None:
    """Wilcoxon signed-rank test of paired differences, two-sided, exact even with ties.

    Zero differences are dropped (Wilcoxon's convention), the absolute differences ranked with midranks,
    and the p-value taken from the exact permutation distribution of T+ under random signs, computed by
    convolution over the doubled ranks (integers, since midranks are multiples of 1/2). Returns None if
    every difference is zero. ``rank_biserial`` is the matched-pairs rank-biserial correlation
    (T+ - T-) / (T+ + T-), in [-1, 1], positive when the first member of each pair is larger.
    """
    d = np.asarray(differences, dtype=float)
    if d.ndim != 1:
        raise ValueError(f"differences: expected shape (N,), got {d.shape}")
    d = d[~np.isnan(d)]
    nz = d[np.abs(d) > _ZERO_TOL]
    if nz.size == 0:
        return None
    # Round before ranking so that equal means computed in different orders tie as they should.
    ranks = sps.rankdata(np.round(np.abs(nz), 9))
    t_plus = float(ranks[nz > 0].sum())
    t_minus = float(ranks[nz < 0].sum())
    doubled = np.rint(2 * ranks).astype(np.int64)
    total = int(doubled.sum())
    dist = np.zeros(total + 1, dtype=float)
    dist[0] = 1.0
    for r in doubled:
        shifted = np.zeros_like(dist)
        shifted[r:] = dist[: total + 1 - r]
        dist = 0.5 * (dist + shifted)
    centre = total / 2
    observed = abs(int(np.rint(2 * t_plus)) - centre)
    support = np.abs(np.arange(total + 1) - centre)
    p = float(min(1.0, dist[support >= observed - 1e-9].sum()))
    return {
        "n_nonzero": int(nz.size),
        "n_zero": int(d.size - nz.size),
        "t_plus": t_plus,
        "t_minus": t_minus,
        "statistic": min(t_plus, t_minus),
        "p_value": p,
        "rank_biserial": (t_plus - t_minus) / (t_plus + t_minus),
    }


# ----------------------------------------------------------------------------------------------- repeated measures


def participant_means(rows: pd.DataFrame, value: str, methods: Sequence[str]) -> pd.DataFrame:
    """Per-participant mean of ``value`` per method: index participant, columns methods (NaN if none)."""
    if "participant" not in rows.columns:
        return pd.DataFrame(columns=list(methods), dtype=float)
    data = rows.loc[rows[value].notna() & rows["participant"].notna(), ["participant", "method", value]]
    wide = data.astype({value: "float64"}).groupby(["participant", "method"])[value].mean().unstack()
    wide = wide.reindex(columns=list(methods)).astype("float64")
    wide.index = wide.index.astype(object)
    return wide.sort_index()


def friedman_test(wide: pd.DataFrame, outcome: str) -> StatResult:
    """Friedman test over complete participants (rows) x methods (columns), with Kendall's W."""
    name = "Friedman"
    methods = [c for c in wide.columns if wide[c].notna().any()]
    complete = wide[methods].dropna()
    dropped = sorted(set(wide.index) - set(complete.index))
    detail: dict[str, Any] = {
        "methods": methods,
        "participants_dropped_incomplete": [str(p) for p in dropped],
    }
    n, k = len(complete), len(methods)
    if k < 3:
        return StatResult(
            test=name,
            outcome=outcome,
            comparison="all methods",
            n=n,
            detail=detail,
            reason=f"needs at least 3 methods with data, found {k}",
        )
    if n < 2:
        return StatResult(
            test=name,
            outcome=outcome,
            comparison="all methods",
            n=n,
            detail=detail,
            reason=f"needs at least 2 participants with every method, found {n}",
        )
    values = complete.to_numpy(dtype=float)
    if np.all(np.ptp(np.round(values, 9), axis=1) == 0):
        return StatResult(
            test=name,
            outcome=outcome,
            comparison="all methods",
            n=n,
            detail=detail,
            reason="every participant has the same value for every method",
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        stat, p = sps.friedmanchisquare(*np.round(values, 9).T)
    w = float(stat) / (n * (k - 1))
    return StatResult(
        test=name,
        outcome=outcome,
        comparison="all methods",
        n=n,
        statistic=float(stat),
        p_value=float(p),
        effect_name="Kendall's W",
        effect_size=w,
        detail={**detail, "df": k - 1, "k": k},
    )


def wilcoxon_contrasts(
    wide: pd.DataFrame, *, reference: str, others: Sequence[str], outcome: str, labels: Mapping[str, str]
) -> list[StatResult]:
    """Planned Wilcoxon signed-rank contrasts reference vs each other method over participants, Holm-adjusted.

    Each contrast uses the participants who have both methods; the effect size is the matched-pairs
    rank-biserial correlation, positive when the reference is higher.
    """
    results: list[StatResult] = []
    for other in others:
        comparison = f"{labels.get(reference, reference)} vs {labels.get(other, other)}"
        base = StatResult(test="Wilcoxon signed-rank (exact)", outcome=outcome, comparison=comparison)
        if reference not in wide.columns or other not in wide.columns:
            results.append(replace(base, n=0, reason="no participant has both methods"))
            continue
        pairs = wide[[reference, other]].dropna()
        if len(pairs) < MIN_PAIRS:
            results.append(
                replace(
                    base,
                    n=len(pairs),
                    reason=f"needs at least {MIN_PAIRS} participants with both methods, found {len(pairs)}",
                )
            )
            continue
        diff = (pairs[reference] - pairs[other]).to_numpy()
        test = signed_rank_test(diff)
        detail = {"median_difference": float(np.median(diff)), "n_pairs": len(pairs)}
        if test is None:
            results.append(
                replace(base, n=len(pairs), detail=detail, reason="every paired difference is zero")
            )
            continue
        results.append(
            replace(
                base,
                n=len(pairs),
                statistic=test["statistic"],
                p_value=test["p_value"],
                effect_name="rank-biserial r",
                effect_size=test["rank_biserial"],
                detail={**detail, **{k: test[k] for k in ("n_nonzero", "n_zero", "t_plus", "t_minus")}},
            )
        )
    return holm_adjust(results)


def repeated_measures_tests(
    rows: pd.DataFrame, *, value: str, methods: Sequence[str], reference: str, labels: Mapping[str, str]
) -> dict[str, Any]:
    """Friedman over participants' method means, then Holm-corrected Wilcoxon contrasts of the reference."""
    wide = participant_means(rows, value, methods)
    if "participant" not in rows.columns or rows["participant"].notna().sum() == 0:
        reason = NO_PARTICIPANTS
        friedman = StatResult(test="Friedman", outcome=value, comparison="all methods", n=0, reason=reason)
        return {"participant_means": wide, "friedman": friedman, "contrasts": [], "reason": reason}
    friedman = friedman_test(wide, value)
    others = [m for m in methods if m != reference and m in wide.columns and wide[m].notna().any()]
    contrasts = wilcoxon_contrasts(wide, reference=reference, others=others, outcome=value, labels=labels)
    return {"participant_means": wide, "friedman": friedman, "contrasts": contrasts, "reason": None}


# ----------------------------------------------------------------------------------------------- mixed model


def mixed_model(
    outcomes: pd.DataFrame,
    *,
    methods: Sequence[str],
    reference: str,
    labels: Mapping[str, str],
    value: str = "dressing_ratio",
) -> dict[str, Any]:
    """Linear mixed model ``value ~ method`` (treatment-coded against ``reference``) with a random
    intercept per participant, fitted by REML (statsmodels MixedLM).

    Returns {"coefficients": [StatResult per other method], "variance": {...}, "reason": str|None, ...}.
    """
    out: dict[str, Any] = {
        "model": f"{value} ~ method + (1 | participant), REML",
        "coefficients": [],
        "reason": None,
        "warnings": [],
    }
    if "participant" not in outcomes.columns:
        out["reason"] = "no participant column"
        return out
    if outcomes["participant"].notna().sum() == 0:
        out["reason"] = NO_PARTICIPANTS
        return out
    data = outcomes.loc[
        outcomes[value].notna() & outcomes["participant"].notna(), ["participant", "method", value]
    ]
    present = [m for m in methods if (data["method"] == m).any()]
    n_groups = int(data["participant"].nunique())
    out.update(n=len(data), n_participants=n_groups, methods=present)
    out["reason"] = _unmodellable(data[value], present, n_groups, reference=reference, labels=labels)
    if out["reason"] is not None:
        return out
    others = [m for m in present if m != reference]
    try:
        fit, caught = _fit_mixed_model(data, value, others)
    except (np.linalg.LinAlgError, ValueError) as exc:
        out["reason"] = f"the mixed model could not be fitted: {exc}"
        return out
    out["warnings"] = caught
    out["converged"] = bool(getattr(fit, "converged", False))
    _mixed_model_estimates(out, fit, data, value=value, others=others, reference=reference, labels=labels)
    return out


def _unmodellable(
    y: pd.Series, present: Sequence[str], n_groups: int, *, reference: str, labels: Mapping[str, str]
) -> str | None:
    """Why there is no model to fit on these values (None: there is): the reference method missing, fewer than
    two methods or participants, or no variance at all."""
    if reference not in present:
        return f"no trials of the reference method {labels.get(reference, reference)!r}"
    if len(present) < 2:
        return f"needs at least 2 methods with data, found {len(present)}"
    if n_groups < 2:
        return f"needs at least 2 participants for a random intercept, found {n_groups}"
    values = y.to_numpy(dtype=float)
    if np.ptp(values) == 0:
        return f"every {y.name} is {values[0]:g}: no variance to model"
    return None


def _fit_mixed_model(data: pd.DataFrame, value: str, others: Sequence[str]) -> tuple[Any, list[str]]:
    """The REML fit (the intercept is the reference method; one indicator per other method) and the first
    line of each convergence, runtime or user warning it gave."""
    import statsmodels.api as sm
    from statsmodels.tools.sm_exceptions import ConvergenceWarning

    y = data[value].to_numpy(dtype=float)
    exog = pd.DataFrame(
        np.column_stack([np.ones(len(data))] + [(data["method"] == m).to_numpy(float) for m in others]),
        columns=["Intercept", *others],
    )
    groups = data["participant"].astype(str).to_numpy()
    with warnings.catch_warnings(record=True) as records:
        warnings.simplefilter("always")
        model = sm.MixedLM(y, exog, groups=groups)
        # statsmodels' default optimiser order (BFGS first): L-BFGS alone was seen to stop at a
        # degenerate point (random-intercept variance 0, intercept SE ~1e6) on ordinary study data.
        fit = model.fit(reml=True)
        if not fit.converged:
            fit = model.fit(reml=True, method="powell")
    caught = sorted(
        {
            str(r.message).splitlines()[0]
            for r in records
            if issubclass(r.category, ConvergenceWarning | RuntimeWarning | UserWarning)
        }
    )
    return fit, caught


def _mixed_model_estimates(
    out: dict[str, Any],
    fit: Any,
    data: pd.DataFrame,
    *,
    value: str,
    others: Sequence[str],
    reference: str,
    labels: Mapping[str, str],
) -> None:
    """Into ``out``: the intercept, the variance components and one Holm-corrected Wald test per other method,
    or the reason a numerically degenerate fit gives none."""
    n_params = 1 + len(others)
    y = data[value].to_numpy(dtype=float)
    fe = np.asarray(fit.fe_params, dtype=float)
    bse = np.asarray(fit.bse_fe, dtype=float)
    ci = np.asarray(fit.conf_int(alpha=ALPHA), dtype=float)[:n_params]
    pvals = np.asarray(fit.pvalues, dtype=float)[:n_params]
    var_participant = float(np.asarray(fit.cov_re)[0, 0])
    var_residual = float(fit.scale)
    # No standard error of a mean of values in [min, max] can honestly exceed a few times the range;
    # one that does (or is not finite) is a numerically degenerate fit, not an uncertain estimate.
    degenerate = ~np.isfinite(bse) | (bse > 10 * np.ptp(y))
    if degenerate[0]:
        out["reason"] = f"the mixed model fit is degenerate (intercept standard error {bse[0]:.3g})"
        return
    if var_participant <= 1e-8 * max(var_residual, 1e-12):
        out["warnings"].append(
            "participant variance estimated at 0 (boundary): the fixed effects equal ordinary least squares"
        )
    out["intercept"] = {
        "estimate": float(fe[0]),
        "se": float(bse[0]),
        "ci_low": float(ci[0, 0]),
        "ci_high": float(ci[0, 1]),
    }
    out["variance"] = {
        "participant": var_participant,
        "residual": var_residual,
        "icc": var_participant / (var_participant + var_residual)
        if var_participant + var_residual > 0
        else None,
    }
    coefficients = []
    for i, m in enumerate(others, start=1):
        estimable = math.isfinite(pvals[i]) and not degenerate[i]
        coefficients.append(
            StatResult(
                test="LMM Wald z",
                outcome=value,
                comparison=f"{labels.get(m, m)} - {labels.get(reference, reference)}",
                n=int((data["method"] == m).sum()),
                statistic=float(fe[i] / bse[i]) if bse[i] > 0 and not degenerate[i] else None,
                p_value=float(pvals[i]) if estimable else None,
                effect_name="difference in mean",
                effect_size=float(fe[i]),
                detail={
                    "method": m,
                    "se": float(bse[i]),
                    "ci_low": float(ci[i, 0]),
                    "ci_high": float(ci[i, 1]),
                },
                reason=None if estimable else "standard error not estimable (singular fit)",
            )
        )
    out["coefficients"] = holm_adjust(coefficients)


# ----------------------------------------------------------------------------------------------- success


def _matched_keys(outcomes: pd.DataFrame) -> list[str] | None:
    """The columns that identify one condition run with every method (participant x block), if usable."""
    keys = ["participant", "block"]
    if not all(k in outcomes.columns for k in keys):
        return None
    rows = outcomes.loc[outcomes["insertion_success"].notna()]
    if len(rows) == 0 or rows[keys].isna().any(axis=None):
        return None
    if rows.duplicated([*keys, "method"]).any():
        return None  # several trials of one method in one condition: no one-to-one pairing
    return keys


def success_tests(
    outcomes: pd.DataFrame, *, methods: Sequence[str], reference: str, labels: Mapping[str, str]
) -> dict[str, Any]:
    """Insertion success per method (Wilson 95% CI) and exact tests of the reference vs each other method.

    When every trial belongs to one participant x block condition that each method ran once (the
    canonical protocol), trials are matched pairs and the test is McNemar's exact (binomial on the
    discordant pairs). Otherwise (e.g. a simulation benchmark of independent randomised trials) it is
    Fisher's exact test on the 2 x 2 table. Effect size: the difference in success rate (paired, for
    McNemar), with the odds ratio beside it. Holm-corrected over the contrasts.
    """
    rows = outcomes.loc[outcomes["insertion_success"].notna()]
    per_method = {m: success_summary(rows.loc[rows["method"] == m]) for m in methods}
    keys = _matched_keys(rows)
    design = "matched (McNemar exact)" if keys else "independent (Fisher exact)"
    results: list[StatResult] = []
    ref_rows = rows.loc[rows["method"] == reference]
    for other in methods:
        if other == reference or per_method[other]["n"] == 0:
            continue
        comparison = f"{labels.get(reference, reference)} vs {labels.get(other, other)}"
        other_rows = rows.loc[rows["method"] == other]
        if len(ref_rows) == 0:
            results.append(
                StatResult(
                    test="exact",
                    outcome="insertion_success",
                    comparison=comparison,
                    n=0,
                    reason="no trials of the reference method",
                )
            )
        elif keys:
            results.append(_mcnemar_exact(ref_rows, other_rows, keys, comparison))
        else:
            results.append(_fisher_exact(ref_rows, other_rows, comparison))
    return {"design": design, "per_method": per_method, "contrasts": holm_adjust(results)}


def _mcnemar_exact(
    ref_rows: pd.DataFrame, other_rows: pd.DataFrame, keys: list[str], comparison: str
) -> StatResult:
    """McNemar's exact test of the conditions both methods ran (matched on ``keys``): a binomial test on the
    discordant pairs, the paired rate difference as its effect size."""
    paired = ref_rows[[*keys, "insertion_success"]].merge(
        other_rows[[*keys, "insertion_success"]], on=keys, suffixes=("_ref", "_other")
    )
    a = paired["insertion_success_ref"].astype(bool).to_numpy()
    o = paired["insertion_success_other"].astype(bool).to_numpy()
    b, c = int((a & ~o).sum()), int((~a & o).sum())
    n_pairs = len(paired)
    detail = {
        "n_pairs": n_pairs,
        "ref_only": b,
        "other_only": c,
        "both": int((a & o).sum()),
        "neither": int((~a & ~o).sum()),
        "odds_ratio": (b / c) if c else (math.inf if b else None),
    }
    base = StatResult(
        test="McNemar exact", outcome="insertion_success", comparison=comparison, n=n_pairs, detail=detail
    )
    if n_pairs == 0:
        return replace(base, reason="no condition completed with both methods")
    effect = (b - c) / n_pairs
    if b + c == 0:
        return replace(
            base,
            effect_name="paired rate difference",
            effect_size=effect,
            reason="no discordant pairs: both methods had the same outcome in every matched condition",
        )
    p = float(sps.binomtest(b, b + c, 0.5).pvalue)
    return replace(
        base, statistic=float(min(b, c)), p_value=p, effect_name="paired rate difference", effect_size=effect
    )


def _fisher_exact(ref_rows: pd.DataFrame, other_rows: pd.DataFrame, comparison: str) -> StatResult:
    """Fisher's exact test on the 2 x 2 table of independent trials, the rate difference as its effect size."""
    k1, n1 = int(ref_rows["insertion_success"].astype(bool).sum()), len(ref_rows)
    k2, n2 = int(other_rows["insertion_success"].astype(bool).sum()), len(other_rows)
    table = [[k1, n1 - k1], [k2, n2 - k2]]
    odds_ratio, p = sps.fisher_exact(table)
    return StatResult(
        test="Fisher exact",
        outcome="insertion_success",
        comparison=comparison,
        n=n1 + n2,
        statistic=None,
        p_value=float(p),
        effect_name="rate difference",
        effect_size=k1 / n1 - k2 / n2,
        detail={"table": table, "odds_ratio": float(odds_ratio)},
    )
