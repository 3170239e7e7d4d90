"""analysis/schema.py: the trial table's checks name the bad column; a CSV round trip keeps every value."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import synth_trials as synth

from analysis.schema import (
    SchemaError,
    read_tau_sweep_csv,
    read_trials_csv,
    study_layout,
    validate_tau_sweep,
    validate_trials,
)


def small() -> pd.DataFrame:
    return pd.DataFrame(
        {
            "participant": ["P01", "P01", "P02"],
            "method": ["ours", "dp3", "ours"],
            "dressing_ratio": [0.5, None, 1.0],
            "insertion_success": [True, None, False],
            "freedom_of_movement": [0.8, None, 0.0],
            "freedom_of_movement_level": [1, None, 5],
        }
    )


@pytest.mark.parametrize("column", ["method", "dressing_ratio", "insertion_success"])
def test_missing_required_column_is_named(column: str) -> None:
    with pytest.raises(SchemaError, match=f"missing column.*'{column}'"):
        validate_trials(small().drop(columns=[column]))


@pytest.mark.parametrize(
    ("column", "value", "pattern"),
    [
        ("dressing_ratio", 1.3, r"'dressing_ratio'.*\[0, 1\].*1\.3"),
        ("dressing_ratio", "abc", r"'dressing_ratio'.*expected a number.*'abc'"),
        ("insertion_success", "maybe", r"'insertion_success'.*True/False.*'maybe'"),
        ("freedom_of_movement", 0.7, r"'freedom_of_movement'.*one of 1\.0, 0\.8"),
        ("freedom_of_movement_level", 6, r"'freedom_of_movement_level'.*\[0, 5\]"),
        ("freedom_of_movement_level", 1.5, r"'freedom_of_movement_level'.*whole numbers"),
    ],
)
def test_bad_values_name_the_column(column: str, value, pattern: str) -> None:
    df = small().astype(object)
    df.loc[2, column] = value
    with pytest.raises(SchemaError, match=pattern):
        validate_trials(df)


def test_score_and_level_must_agree_and_levels_alone_give_scores() -> None:
    df = small()
    df.loc[0, "freedom_of_movement"] = 0.6  # level 1 means 0.8
    with pytest.raises(SchemaError, match="disagree"):
        validate_trials(df)
    only_levels = small().drop(columns=["freedom_of_movement"])
    out = validate_trials(only_levels)
    assert out["freedom_of_movement"].tolist()[0] == pytest.approx(0.8)
    assert np.isnan(out["freedom_of_movement"].tolist()[1])
    assert out["freedom_of_movement"].tolist()[2] == pytest.approx(0.0)


def test_empty_method_is_rejected() -> None:
    df = small()
    df.loc[1, "method"] = ""
    with pytest.raises(SchemaError, match="'method': empty in row"):
        validate_trials(df)


def test_empty_cells_stay_missing_not_zero(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    small().to_csv(path, index=False)
    trials, provenance = read_trials_csv(path)
    assert provenance == {}
    assert trials["dressing_ratio"].isna().tolist() == [False, True, False]
    assert trials["insertion_success"].isna().tolist() == [False, True, False]
    assert trials["insertion_success"].dtype == "boolean"
    assert trials["freedom_of_movement_level"].dtype == "Int64"


def test_csv_round_trip_equals_the_in_memory_table(tmp_path: Path) -> None:
    df = synth.canonical_trials(seed=3, n_participants=2).astype(
        {"insertion_success": object, "comfort_level": object}
    )
    df.loc[5, ["dressing_ratio", "insertion_success", "comfort", "comfort_level"]] = None
    path = tmp_path / "study.csv"
    df.to_csv(path, index=False)
    meta = {"provenance": synth.provenance(), "columns": {}}
    (tmp_path / "study.meta.json").write_text(json.dumps(meta))
    trials, provenance = read_trials_csv(path)
    pd.testing.assert_frame_equal(trials, validate_trials(df))
    assert provenance["protocol_sha256"] == synth.provenance()["protocol_sha256"]


def test_explicit_meta_path_must_exist(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    small().to_csv(path, index=False)
    with pytest.raises(SchemaError, match="does not exist"):
        read_trials_csv(path, tmp_path / "nope.meta.json")


def test_layout_follows_provenance_order_and_labels() -> None:
    trials = validate_trials(synth.canonical_trials(seed=0, n_participants=1).sample(frac=1, random_state=1))
    prov = synth.provenance(method_labels={**synth.METHODS, "dp3": "DP3 (renamed)"})
    layout = study_layout(trials, prov)
    assert layout.methods == tuple(synth.METHODS)
    assert layout.label("dp3") == "DP3 (renamed)"
    assert layout.garments == synth.GARMENTS
    assert layout.reference_method == "ours"


def test_layout_without_provenance_uses_the_canonical_order() -> None:
    trials = validate_trials(
        pd.DataFrame(
            {
                "method": ["bc_lstm", "zzz_custom", "ours", "dp3"],
                "dressing_ratio": [0.1, 0.2, 0.3, 0.4],
                "insertion_success": [True] * 4,
                "garment": ["windbreaker", "vest", "vest", "shirt"],
            }
        )
    )
    layout = study_layout(trials, None)
    assert layout.methods == ("ours", "dp3", "bc_lstm", "zzz_custom")
    assert layout.label("zzz_custom") == "zzz_custom"
    assert layout.garments == ("vest", "shirt", "windbreaker")


def test_tau_sweep_checks(tmp_path: Path) -> None:
    good = synth.tau_sweep(trials=2)
    pd.testing.assert_frame_equal(validate_tau_sweep(good), validate_tau_sweep(good.astype(str)))
    with pytest.raises(SchemaError, match=r"tau sweep: missing column.*'registration_rmse'"):
        validate_tau_sweep(good.drop(columns=["registration_rmse"]))
    bad = good.copy()
    bad.loc[0, "scalar_rmse"] = -1.0
    with pytest.raises(SchemaError, match="'scalar_rmse'"):
        validate_tau_sweep(bad)
    path = tmp_path / "tau.csv"
    good.to_csv(path, index=False)
    assert len(read_tau_sweep_csv(path)) == len(good)
