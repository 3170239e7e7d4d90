"""Recording episodes in the simulator: clean scripted demonstrations (successes only) and exploratory
trajectories for Diff-MPC (every episode kept, with the simulator's signals at each observation)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from policies.dataset import DemoStore
from studyapp.cli import main
from studyapp.demos import record_sim_demos


def test_scripted_demonstrations_keep_only_successes_with_signals(tmp_path: Path) -> None:
    out = tmp_path / "demos"
    summary = record_sim_demos(out, 2, seed=5, store_images=False, num_points=128)
    assert summary.kept == 2 and summary.reasons.get("dressing_complete", 0) >= 2
    store = DemoStore.open(out)
    assert store.settings.preprocess.num_points == 128 and summary.data_hash == store.data_hash()
    for record in store.episodes:
        assert record["outcome"]["termination_reason"] == "dressing_complete"
        assert record["outcome"]["teleop"] == "scripted" and record["outcome"]["motion"] == "static"
        ep = store.read_episode(record["id"])
        assert ep.cloud_base.shape == (ep.n_steps, 128, 3) and ep.image is None
        assert set(ep.signals) == {"progress_ratio", "invalid_contact", "tool_force_n"}
        ratio = ep.signals["progress_ratio"]
        assert ratio.shape == (ep.n_steps,) and ratio[0] == 0.0 and ratio[-1] > 0.8  # observed, not after
    assert store.verify() == []


def test_dart_demonstrations_store_the_clean_labels_not_the_executed_noise(tmp_path: Path) -> None:
    out = tmp_path / "dart"
    summary = record_sim_demos(out, 1, seed=4, teleop="dart", store_images=False, num_points=64)
    assert summary.kept == 1
    store = DemoStore.open(out)
    (record,) = store.episodes
    assert (
        record["outcome"]["teleop"] == "dart"
        and record["outcome"]["termination_reason"] == "dressing_complete"
    )
    ep = store.read_episode(record["id"])
    # Executed targets are reached within a step (the simulated arm tracks its target), so the next measured
    # pose is ~ the executed target; with DART the stored label differs from it by the injected noise, where
    # the clean scripted recorder's labels are the next poses to within tracking error.
    gap = np.linalg.norm(ep.action[:-1, :3] - ep.ee_pose[1:, :3], axis=1)
    clean = DemoStore.open(_scripted(tmp_path))
    ep_clean = clean.read_episode(clean.episodes[0]["id"])
    gap_clean = np.linalg.norm(ep_clean.action[:-1, :3] - ep_clean.ee_pose[1:, :3], axis=1)
    assert np.median(gap) > 2.0 * np.median(gap_clean) and np.median(gap) > 0.003


def _scripted(tmp_path: Path) -> Path:
    out = tmp_path / "clean"
    record_sim_demos(out, 1, seed=4, store_images=False, num_points=64)
    return out


def test_exploratory_episodes_with_a_motion_move_the_arm_inserted_or_not(tmp_path: Path, monkeypatch) -> None:
    # Diff-MPC learns its dynamics from these: its "moving" episodes never moved while the motion was started only
    # on insertion (an exploratory episode may never insert). Seed 3's episodes 0 and 2 draw a motion.
    from hardware.sim.world import PyBulletWorld
    from studyapp.demos import EXPLORATORY_MOTION_ONSET_S

    seen: list[dict] = []
    reset, step = PyBulletWorld.reset, PyBulletWorld.step

    def spy_reset(self, seed, scenario=None):
        reset(self, seed, scenario)
        if scenario is not None:
            seen.append({"motion": scenario.motion.pattern, "onset": scenario.motion_onset_s, "q": []})

    def spy_step(self):
        out = step(self)
        if seen:
            seen[-1]["q"].append(self.participant.landmarks().joint_positions_rad.copy())
        return out

    monkeypatch.setattr(PyBulletWorld, "reset", spy_reset)
    monkeypatch.setattr(PyBulletWorld, "step", spy_step)
    record_sim_demos(tmp_path / "r", 3, seed=3, teleop="exploratory", max_steps=75, store_images=False,
                     num_points=64)  # fmt: skip
    moving = [e for e in seen if e["motion"] != "static"]
    assert len(moving) == 2 and all(e["onset"] is None for e in seen if e["motion"] == "static")
    for e in moving:
        assert EXPLORATORY_MOTION_ONSET_S[0] <= e["onset"] <= EXPLORATORY_MOTION_ONSET_S[1]
        q = np.array(e["q"])
        assert np.ptp(q, axis=0).max() > 0.05, e["motion"]  # the arm moved (radians) within 5 s


def test_exploratory_trajectories_are_all_kept_and_capped(tmp_path: Path) -> None:
    out = tmp_path / "rollouts"
    summary = record_sim_demos(
        out, 3, seed=2, teleop="exploratory", max_steps=25, store_images=False, num_points=64
    )
    assert summary.kept == 3 and summary.discarded == summary.faults  # nothing dropped but faults
    store = DemoStore.open(out)
    for record in store.episodes:
        assert record["n_steps"] <= 25 and record["outcome"]["teleop"] == "exploratory"
        ep = store.read_episode(record["id"])
        assert np.all(np.isfinite(ep.signals["tool_force_n"]))
        assert set(np.unique(ep.signals["invalid_contact"])) <= {0.0, 1.0}
    # appending to the same store continues it
    record_sim_demos(out, 1, seed=3, teleop="exploratory", max_steps=10, store_images=False)
    assert len(DemoStore.open(out)) == 4
    # appending with a seed already used continues its episode seeds instead of repeating them
    record_sim_demos(out, 1, seed=2, teleop="exploratory", max_steps=10, store_images=False)
    seeds = [e["outcome"]["seed"] for e in DemoStore.open(out).episodes]
    assert len(seeds) == 5 and len(set(seeds)) == 5


def test_cli_refuses_bad_input_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["demos", "record", "--backend", "sim", "--no-images"]
    assert main([*base, "--episodes", "0", "--out", str(tmp_path / "a")]) == 2
    assert main([*base, "--episodes", "1", "--max-steps", "900", "--out", str(tmp_path / "b")]) == 2
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "notes.txt").write_text("mine")
    assert main([*base, "--episodes", "1", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "--episodes" in err and "--max-steps" in err and "not a demonstration store" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["notes.txt"]


def test_postures_can_be_drawn_from_a_sub_range(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Targeted collection: where a policy is weak (a corner of the posture range), record more there.
    out = tmp_path / "corner"
    base = ["demos", "record", "--backend", "sim", "--no-images", "--num-points", "64", "--seed", "6"]
    assert (
        main(
            [*base, "--episodes", "2", "--out", str(out), "--shoulder-deg", "15,22.5", "--elbow-deg", "40,45"]
        )
        == 0
    )
    assert main([*base, "--episodes", "1", "--out", str(out), "--shoulder-deg=-22.5,-20"]) == 0  # appends
    first, second, third = DemoStore.open(out).episodes
    assert -22.5 <= np.degrees(third["arm_config"]["shoulder_rad"]) <= -20
    for e in (first, second):
        assert 15 <= np.degrees(e["arm_config"]["shoulder_rad"]) <= 22.5
        assert 40 <= np.degrees(e["arm_config"]["elbow_rad"]) <= 45
    # outside the joint's range, reversed or malformed: refused by name, nothing written
    for bad in (["--shoulder-deg", "10,30"], ["--elbow-deg", "30,20"]):
        assert main([*base, "--episodes", "1", "--out", str(tmp_path / "bad"), *bad]) == 2
    with pytest.raises(SystemExit) as exc:  # malformed: argparse's usage error
        main([*base, "--episodes", "1", "--out", str(tmp_path / "bad"), "--elbow-deg", "10"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--shoulder-deg" in err and "--elbow-deg" in err and "LO,HI" in err
    assert not (tmp_path / "bad").exists()
