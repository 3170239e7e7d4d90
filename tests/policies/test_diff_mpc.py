"""Diff-MPC: the garment-dynamics model learns on a tiny generated set and round-trips; the CEM planner picks
the obviously better action under hand-written world models; the training targets are what the docs say."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.diff_mpc import CONTACT_HORIZON_STEPS, VALUE_HORIZON_STEPS, signal_targets
from policies.methods import TrainConfig, build_model
from policies.mpc import CEMPlanner, MPCConfig, Prediction, increments_to_targets
from policies.policy import Observation, Policy
from policies.preprocess import vec9_to_pose
from policies.train import TrainingError, build_samples, evaluate_loss, train

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synthetic_demos import arm_cloud, ee_pose, make_store, tiny_config

torch.set_num_threads(1)


# ---------------------------------------------------------------------------------------------- targets


def test_signal_targets_look_ahead_and_flag_contact_before_it_happens() -> None:
    n = 40
    progress = np.linspace(0.0, 0.5, n).astype(np.float32)
    contact = np.zeros(n, dtype=np.float32)
    t = signal_targets(progress, contact, final_ratio=0.55, ended_in_contact=True)
    assert np.array_equal(t["progress"], progress)
    assert t["value"][0] == pytest.approx(progress[VALUE_HORIZON_STEPS])
    assert t["value"][-1] == pytest.approx(0.55)  # past the end: the end's ratio
    # the episode ended in contact right after its last step: the last few steps see it coming
    assert t["contact"][-CONTACT_HORIZON_STEPS:].all() and not t["contact"][:-CONTACT_HORIZON_STEPS].any()
    contact[10] = 1.0
    t = signal_targets(progress, contact, final_ratio=0.5, ended_in_contact=False)
    assert t["contact"][10 - CONTACT_HORIZON_STEPS : 10].all() and not t["contact"][10:].any()


# ---------------------------------------------------------------------------------------------- planner


class _TowardX:
    """Reward: progress is the last target's x; contact when a target's y goes above 1 cm."""

    def rollout(self, T_base_tcp: np.ndarray, targets: np.ndarray) -> Prediction:
        x = targets[:, -1, 0, 3]
        y = targets[:, :, 1, 3]
        return Prediction(progress=10.0 * x, value=np.zeros(len(x)), contact=(y > 0.01).astype(float))


class _ContactAhead:
    """Progress rewards +x, but any target beyond x = 1 cm is predicted to touch the body."""

    def rollout(self, T_base_tcp: np.ndarray, targets: np.ndarray) -> Prediction:
        x = targets[:, :, 0, 3]
        return Prediction(progress=x[:, -1], value=np.zeros(len(x)), contact=10.0 * (x > 0.01))


def test_cem_moves_toward_predicted_progress_and_away_from_predicted_contact() -> None:
    config = MPCConfig(horizon=3, samples=64, iterations=4, elites=8)
    planner = CEMPlanner(_TowardX(), config)
    plan = planner.plan(np.eye(4), np.random.default_rng(0))
    assert plan.shape == (3, 4, 4)
    first = plan[0, :3, 3]
    assert first[0] > 0.6 * config.max_step_m  # the obviously better action: straight along +x
    assert plan[-1, 0, 3] > plan[0, 0, 3] and np.all(plan[:, 1, 3] <= 0.01)
    assert np.allclose(plan[0, :3, :3] @ plan[0, :3, :3].T, np.eye(3), atol=1e-9)

    planner = CEMPlanner(_ContactAhead(), config)
    plan = planner.plan(np.eye(4), np.random.default_rng(0))
    assert np.all(plan[:, 0, 3] <= 0.0101)  # it stops short of the predicted contact


def test_cem_warm_starts_from_its_last_plan_and_reset_forgets_it() -> None:
    planner = CEMPlanner(_TowardX(), MPCConfig(horizon=3, samples=32, iterations=2, elites=4))
    planner.plan(np.eye(4), np.random.default_rng(1))
    assert planner._mean[0, 0] > 0  # the shifted plan carries on along +x
    planner.reset()
    assert not planner._mean.any()


def test_increments_compose_from_the_measured_pose() -> None:
    T0 = np.eye(4)
    T0[:3, 3] = (0.1, 0.2, 0.3)
    inc = np.zeros((1, 2, 6))
    inc[0, 0, :3] = (0.01, 0.0, 0.0)
    inc[0, 1, 3:] = (0.0, 0.0, np.pi / 2)
    out = increments_to_targets(T0, inc)[0]
    assert np.allclose(out[0, :3, 3], (0.11, 0.2, 0.3)) and np.allclose(out[1, :3, 3], (0.11, 0.2, 0.3))
    assert np.allclose(out[1, :3, 0], (0.0, 1.0, 0.0), atol=1e-12)  # rotated 90 degrees about base z


def test_planner_config_refuses_nonsense() -> None:
    with pytest.raises(ValueError, match="elites"):
        MPCConfig(samples=8, elites=9)
    with pytest.raises(ValueError, match="max_step_m"):
        MPCConfig(max_step_m=0.0)


# ---------------------------------------------------------------------------------------------- model


@pytest.fixture(scope="module")
def rollouts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_store(
        tmp_path_factory.mktemp("dmpc") / "rollouts", n_episodes=4, n_steps=12, images=False, signals=True
    )


def test_dynamics_model_learns_and_its_checkpoint_plans_reproducibly(rollouts: Path, tmp_path: Path) -> None:
    config = tiny_config(
        "diff_mpc",
        train=TrainConfig(batch_size=8, lr=3e-3, warmup_steps=2, epochs=25, checkpoint_every_epochs=1000),
    )
    from policies.dataset import DemoStore

    samples = build_samples(DemoStore.open(rollouts), config)
    assert len(samples) == 4 * 11  # one transition per step but each episode's last
    torch.manual_seed(5)
    before = evaluate_loss(build_model(config), samples)
    out = tmp_path / "diff_mpc.pt"
    result = train(method="diff_mpc", demos=rollouts, out=out, config=config, epochs=25, seed=5)
    torch.manual_seed(0)
    after = evaluate_loss(result.model, samples)
    assert after < 0.85 * before, (before, after)

    rng = np.random.default_rng(2)
    obs = Observation(points_base=arm_cloud(0.2, rng), T_base_tcp=ee_pose(0.2, 0.3), t_s=1.0)
    plans = []
    for _ in range(2):
        policy = Policy.load(out, seed=11)
        chunk = policy.predict_chunk(obs)
        plans.append(chunk.actions)
        assert chunk.actions.shape == (config.horizon, 9) and chunk.n_action_steps == 1
        step = np.linalg.norm(vec9_to_pose(chunk.actions[0])[:3, 3] - obs.T_base_tcp[:3, 3])
        assert step <= np.sqrt(3) * config.mpc.max_step_m + 1e-9  # within the planner's step limit
    assert np.array_equal(plans[0], plans[1])  # same checkpoint, same seed: the same plan


def test_training_refuses_a_store_without_simulator_signals(tmp_path: Path) -> None:
    demos = make_store(tmp_path / "demos", n_episodes=2, n_steps=6, images=False, signals=False)
    with pytest.raises(TrainingError, match=r"no simulator signals.*--teleop exploratory"):
        train(method="diff_mpc", demos=demos, out=tmp_path / "x.pt", config=tiny_config("diff_mpc"), epochs=1)
    assert not (tmp_path / "x.pt").exists()
