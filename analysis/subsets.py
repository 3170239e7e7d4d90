"""Which trials each analysis rests on: completed outcomes, real vs simulated trials, human vs simulated ratings.

Kept in one place so the tables, figures and statistics cannot disagree about what counts, and so
simulated ratings can never slip into the human statistics.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from protocols.vocabulary import RATINGS


@dataclass(frozen=True, kw_only=True)
class TrialSubsets:
    """The trial table cut into the sets the report uses (every frame keeps the table's columns)."""

    planned: pd.DataFrame  # every row of the export: one per planned trial, pending ones included
    outcomes: pd.DataFrame  # completed trials with a dressing ratio, from the primary source
    source: str  # "real", "simulated" (every trial ran in simulation) or "real (simulated trials set apart)"
    simulated_outcomes: pd.DataFrame  # simulated trials of a mixed study, reported apart; else empty
    human_ratings: pd.DataFrame  # primary outcomes whose ratings came from people
    simulated_ratings: pd.DataFrame  # trials whose ratings came from the virtual-participant model
    notes: tuple[str, ...]


def _flag(trials: pd.DataFrame, column: str) -> pd.Series:
    if column not in trials.columns:
        return pd.Series(pd.NA, index=trials.index, dtype="boolean")
    return trials[column].astype("boolean")


def split_trials(trials: pd.DataFrame, *, exclude_timing_degraded: bool = False) -> TrialSubsets:
    """Cut a validated trial table (see :func:`analysis.schema.validate_trials`) into the analysis sets.

    A trial counts when its status is ``completed`` (when the table has a status column) and it has a
    dressing ratio; with ``exclude_timing_degraded``, not when its accepted attempt's loop missed the
    protocol's rates (``timing_degraded``), and either way a note says how many such trials there are. If real
    and simulated trials are mixed, the real ones are analysed and the simulated ones set apart. Ratings count
    as human only where ``ratings_simulated`` is False; where that flag is missing, a simulated trial's ratings
    are taken as simulated.
    """
    notes: list[str] = []
    counted = _counted(trials, notes)
    counted &= _timing(trials, counted, notes, exclude=exclude_timing_degraded)
    done = trials.loc[counted]
    source, outcomes, simulated_outcomes = _by_source(done, notes)
    human_ratings, simulated_ratings = _ratings(trials, outcomes, simulated_outcomes, notes)
    return TrialSubsets(
        planned=trials,
        outcomes=outcomes,
        source=source,
        simulated_outcomes=simulated_outcomes,
        human_ratings=human_ratings,
        simulated_ratings=simulated_ratings,
        notes=tuple(notes),
    )


def _counted(trials: pd.DataFrame, notes: list[str]) -> pd.Series:
    """Which trials count: completed with a dressing ratio (any with a ratio without a status column); a note
    for each kind left out."""
    has_ratio = trials["dressing_ratio"].notna()
    if "status" not in trials.columns:
        notes.append("no status column: every trial with a dressing ratio counts as completed")
        return has_ratio
    completed = trials["status"].eq("completed").fillna(False).astype(bool)
    stray = has_ratio & ~completed
    if stray.any():
        by_status = trials.loc[stray, "status"].fillna("(empty)").value_counts().sort_index()
        notes.append(
            "excluded "
            + ", ".join(f"{n} trial(s) with status {s!r}" for s, n in by_status.items())
            + " that carry a dressing ratio: only completed trials count"
        )
    no_ratio = completed & ~has_ratio
    if no_ratio.any():
        notes.append(f"{int(no_ratio.sum())} completed trial(s) have no dressing ratio and are left out")
    return completed & has_ratio


def _timing(trials: pd.DataFrame, counted: pd.Series, notes: list[str], *, exclude: bool) -> pd.Series:
    """Which counted trials the timing rule keeps (all, unless ``exclude``); a note for the degraded ones."""
    degraded = _flag(trials, "timing_degraded").fillna(False).astype(bool) & counted
    n = int(degraded.sum())
    if n and exclude:
        notes.append(
            f"excluded {n} trial(s) whose loop missed the protocol's rates (timing degraded): not valid trials "
            "of their method"
        )
        return ~degraded
    if n:
        notes.append(
            f"{n} counted trial(s) ran with the loop missing the protocol's rates (timing degraded); "
            "`studyapp report --exclude-timing-degraded` leaves them out"
        )
    return pd.Series(True, index=trials.index)


def _by_source(done: pd.DataFrame, notes: list[str]) -> tuple[str, pd.DataFrame, pd.DataFrame]:
    """(source, the trials analysed, the simulated ones set apart): a mixed table analyses its real trials."""
    simulated = _flag(done, "simulated").fillna(False).astype(bool)
    if simulated.any() and not simulated.all():
        notes.append(
            f"{int(simulated.sum())} simulated trial(s) are reported apart and never pooled with the "
            f"{int((~simulated).sum())} real ones"
        )
        return "real (simulated trials set apart)", done.loc[~simulated], done.loc[simulated]
    return ("simulated" if simulated.any() else "real"), done, done.iloc[0:0]


def _ratings(
    trials: pd.DataFrame, outcomes: pd.DataFrame, simulated_outcomes: pd.DataFrame, notes: list[str]
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(human ratings, simulated ratings): a rating is the model's where ``ratings_simulated`` says so or, where
    the flag is missing, its trial was simulated; the set-apart simulated trials' ratings count as the model's
    unless flagged human."""
    rating_columns = [c for c in RATINGS if c in trials.columns]
    if not rating_columns:
        notes.append("no rating columns in the table")
        return outcomes.iloc[0:0], outcomes.iloc[0:0]
    has_rating = outcomes[rating_columns].notna().any(axis=1)
    ratings_flag = _flag(outcomes, "ratings_simulated")
    trial_flag = _flag(outcomes, "simulated").fillna(False).astype(bool)
    rated_by_model = ratings_flag.fillna(trial_flag).astype(bool)
    human_ratings = outcomes.loc[has_rating & ~rated_by_model]
    simulated_ratings = outcomes.loc[has_rating & rated_by_model]
    if len(simulated_outcomes):
        sim_has = simulated_outcomes[rating_columns].notna().any(axis=1)
        sim_flag = _flag(simulated_outcomes, "ratings_simulated").fillna(True).astype(bool)
        extra_model = simulated_outcomes.loc[sim_has & sim_flag]
        simulated_ratings = pd.concat([simulated_ratings, extra_model])
    if len(simulated_ratings):
        notes.append(
            f"{len(simulated_ratings)} trial(s) carry simulated ratings (virtual-participant model): "
            "described apart, never in the human rating statistics"
        )
    return human_ratings, simulated_ratings
