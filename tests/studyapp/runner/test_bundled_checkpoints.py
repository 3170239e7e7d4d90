"""The bundled Ours checkpoint still dresses: three held-out still-arm trials of the static evaluation protocol,
dry-run through the real runner, simulator (fast tier), preprocessing and adaptation, must each reach the
completion line. A broken checkpoint, normaliser or preprocessing path fails here, where `dressing_ratio is not
None` passed random weights.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from studyapp.demos import SEED_STRIDE
from studyapp.recording import read_recording
from studyapp.runner.executor import COMPLETE_RATIO
from studyapp.runner.methods import BUNDLED_DIR
from studyapp.runner.session import dry_run
from studyapp.store.models import Attempt
from studyapp.study.folders import create_study
from studyapp.study.schedule import schedule_rows

STATIC_PROTOCOL = Path(__file__).resolve().parents[3] / "protocols" / "examples" / "sim_static_eval.toml"
# The bundle's demonstrations were recorded with seeds 1-5 (and Diff-MPC's rollouts with 7); episode seeds of
# recording seed s are s * SEED_STRIDE + k (policies/checkpoints/README.md).
DEMO_RECORDING_SEEDS = range(1, 8)


@pytest.mark.slow
def test_bundled_ours_dresses_held_out_still_arms(tmp_path: Path) -> None:
    # ~35 s a trial on a busy 2-core machine. Seed 1's first three Ours trials: male_slim in three postures
    # (shoulder 38-44 deg / elbow 22 deg, and shoulder 23 / elbow 41), all dressed (0.935-0.942 of the arm to the
    # shoulder joint when written, 1.0 to the shoulder line since).
    checkpoint = BUNDLED_DIR / "ours.pt"
    sha256 = hashlib.sha256(checkpoint.read_bytes()).hexdigest()  # no skip: a missing bundle fails
    study = create_study(tmp_path / "static", STATIC_PROTOCOL, seed=1, actor="t")
    try:
        summary = dry_run(study, workers=1, limit=3, tier="fast", methods=["ours"])
        assert not summary.errors and not summary.skipped, (summary.errors, summary.skipped)
        results = summary.completed + summary.awaiting_outcome
        assert len(results) == 3
        rows = {r.trial_id: r for r in schedule_rows(study)}
        for res in results:
            row = rows[res.trial_id]
            assert row.method == "ours" and row.params["speed_rad_s"] == 0.0  # a still arm
            # held out: postures are drawn per trial from the study's seed, and the world's seed is not one
            # the demonstrations were recorded with
            assert row.motion_seed // SEED_STRIDE not in DEMO_RECORDING_SEEDS
            with study.read() as s:
                rec = read_recording(study.path / s.get(Attempt, res.attempt_id).recording_path)
            meta = rec["meta"]
            assert meta["method"] == "ours" and meta["checkpoint_sha256"] == sha256  # the bundle ran
            assert len(rec["streams"]["adaptation"]["t_s"]) > 10  # with its trajectory adaptation
            # Dressed: the trial ended at the shoulder line, where the ratio is 1.
            assert res.termination_reason == "dressing_complete", (row.params, res.termination_reason)
            assert res.insertion_success
            assert res.dressing_ratio >= COMPLETE_RATIO, (row.params, res.dressing_ratio)
    finally:
        study.close()
