"""The tau sweep: tidy rows, common trials across taus, the CLI writes what the analysis reads."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from studyapp.cli import main
from studyapp.experiments.tau_sweep import COLUMNS, run_tau_sweep, summarise


@pytest.fixture(scope="module")
def sweep():
    return run_tau_sweep(taus=(1e-3, 1e-2), trials=2, seed=3)


def test_rows_are_tidy_and_finite(sweep):
    assert list(sweep.columns) == list(COLUMNS)
    assert len(sweep) == 4
    assert sorted(sweep["tau"].unique()) == [1e-3, 1e-2]
    assert np.all(np.isfinite(sweep["scalar_rmse"])) and np.all(sweep["scalar_rmse"].between(0, 1))
    assert np.all(sweep["registration_rmse"].between(0, 0.05))
    assert np.all(sweep["roi_purity_current"].between(0, 1))
    assert np.all(sweep["motion_translation_mm"] <= 50.0 + 1e-9)
    assert np.all(sweep["motion_rotation_deg"] <= 10.0 + 1e-9)


def test_every_tau_sees_the_same_trials(sweep):
    per_trial = sweep.groupby("trial")[["motion_translation_mm", "noise_m", "body_model"]].nunique()
    assert (per_trial == 1).all().all()
    again = run_tau_sweep(taus=(1e-3,), trials=1, seed=3)
    first = sweep[(sweep["tau"] == 1e-3) & (sweep["trial"] == 0)].reset_index(drop=True)
    pd.testing.assert_frame_equal(again, first)


def test_summary_has_mean_and_std_per_tau(sweep):
    summary = summarise(sweep)
    assert list(summary["tau"]) == [1e-3, 1e-2]
    for col in ("scalar_rmse_mean", "scalar_rmse_std", "registration_rmse_mean", "registration_rmse_std"):
        assert col in summary
    row = sweep[sweep["tau"] == 1e-3]
    assert summary.loc[0, "registration_rmse_mean"] == pytest.approx(row["registration_rmse"].mean())


def test_cli_writes_the_csv(tmp_path, capsys):
    out = tmp_path / "tau.csv"
    assert main(["tau-sweep", "--out", str(out), "--trials", "1", "--taus", "1e-3", "--quiet"]) == 0
    frame = pd.read_csv(out)
    assert list(frame.columns) == list(COLUMNS) and len(frame) == 1
    assert "wrote 1 rows" in capsys.readouterr().out


def test_cli_rejects_bad_input(tmp_path, capsys):
    assert main(["tau-sweep", "--out", str(tmp_path / "tau.txt"), "--trials", "1"]) == 2
    assert ".csv" in capsys.readouterr().err
    assert main(["tau-sweep", "--out", str(tmp_path / "t.csv"), "--trials", "0"]) == 2
    with pytest.raises(ValueError, match="taus"):
        run_tau_sweep(taus=(-1.0,), trials=1)
