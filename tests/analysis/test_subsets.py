"""analysis/subsets.py: what counts as an outcome, and simulated ratings never among the human ones."""

from __future__ import annotations

import pandas as pd
import synth_trials as synth

from analysis.schema import validate_trials
from analysis.subsets import split_trials


def test_only_completed_trials_with_a_ratio_count() -> None:
    trials = synth.canonical_trials(seed=1, n_participants=2)
    trials = synth.make_pending(trials, trials.index < 10)
    trials.loc[10, "status"] = "interrupted"  # carries a ratio but is not the accepted outcome
    s = split_trials(validate_trials(trials))
    assert len(s.planned) == 56
    assert len(s.outcomes) == 56 - 11
    assert (s.outcomes["status"] == "completed").all()
    assert any("interrupted" in n for n in s.notes)


def test_mixed_real_and_simulated_trials_are_set_apart() -> None:
    trials = synth.canonical_trials(seed=1, n_participants=2)
    sim = trials["participant"] == "P02"
    trials.loc[sim, "simulated"] = True
    trials.loc[sim, "ratings_simulated"] = True
    s = split_trials(validate_trials(trials))
    assert s.source.startswith("real")
    assert set(s.outcomes["participant"]) == {"P01"}
    assert set(s.simulated_outcomes["participant"]) == {"P02"}
    assert set(s.human_ratings["participant"]) == {"P01"}
    assert set(s.simulated_ratings["participant"]) == {"P02"}


def test_simulated_ratings_never_in_human_ratings() -> None:
    trials = synth.canonical_trials(seed=2, n_participants=3)
    # A dry run: every trial simulated; some rows lack the ratings flag, which then follows `simulated`.
    trials["simulated"] = True
    trials["ratings_simulated"] = [True, None] * (len(trials) // 2)
    s = split_trials(validate_trials(trials.astype({"ratings_simulated": object})))
    assert s.source == "simulated"
    assert len(s.human_ratings) == 0
    assert len(s.simulated_ratings) == len(trials)
    # A real trial whose ratings came from the model is still a simulated rating.
    real = synth.canonical_trials(seed=2, n_participants=1)
    real.loc[:3, "ratings_simulated"] = True
    s = split_trials(validate_trials(real))
    assert not set(s.human_ratings.index) & set(s.simulated_ratings.index)
    assert list(s.simulated_ratings.index) == [0, 1, 2, 3]


def test_without_status_column_every_ratio_counts() -> None:
    df = pd.DataFrame(
        {"method": ["ours", "dp3"], "dressing_ratio": [0.5, None], "insertion_success": [True, None]}
    )
    s = split_trials(validate_trials(df))
    assert len(s.outcomes) == 1
