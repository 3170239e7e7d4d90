"""Helpers the preflight tests share: a study's own checkpoints damaged, and what a clear refusal of one is."""

from __future__ import annotations

import os
from pathlib import Path

WEIGHTS = ("ours", "dp3", "dp_image", "bc_lstm", "diff_mpc")  # every bundled weight a method runs


def damage_checkpoints(study_dir: Path, weights=WEIGHTS) -> None:
    """The study's own checkpoints, as a bad copy leaves them: random bytes where a torch file should be."""
    (study_dir / "checkpoints").mkdir(exist_ok=True)
    for w in weights:
        (study_dir / "checkpoints" / f"{w}.pt").write_bytes(os.urandom(5000))


def assert_one_clear_line(why: str, study_dir: Path) -> None:
    assert "\n" not in why and len(why) < 300, why
    assert "weights_only" not in why and "Traceback" not in why
    assert f"checkpoint {study_dir / 'checkpoints'}" in why and "does not load" in why
    assert "damaged, truncated or not a studyapp.policy/1 checkpoint" in why
    assert "remove it to run the bundled checkpoint" in why
