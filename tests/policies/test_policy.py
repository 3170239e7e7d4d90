"""The run-time Policy: checkpoint round trip to identical actions, variants, timestamps, one input path."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from policies.dataset import DemoStore, EpisodeInfo
from policies.policy import Observation, Policy, prepare_step
from policies.preprocess import pose_to_vec9
from policies.train import build_samples, train

sys.path.insert(
    0, str(Path(__file__).resolve().parent)
)  # the synthetic-demonstration helper (importlib mode)
from synthetic_demos import arm_cloud, arm_image, ee_pose, make_store, settings, tiny_config

torch.set_num_threads(1)
METHODS = ["ours", "dp3", "dp_image", "bc_lstm"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = tmp_path_factory.mktemp("policy")
    demos = make_store(root / "demos", n_episodes=3, n_steps=8)
    out = {"demos": demos}
    for method in METHODS:
        ckpt = root / f"{method}.pt"
        out[method] = (
            ckpt,
            train(method=method, demos=demos, out=ckpt, config=tiny_config(method), epochs=2, seed=0),
        )
    return out


def _observations(n: int = 3) -> list[Observation]:
    rng = np.random.default_rng(11)
    return [
        Observation(
            points_base=arm_cloud(0.2, rng),
            T_base_tcp=ee_pose(0.2, i / 5),
            t_s=2.0 + i / 15,
            image_rgb=arm_image(0.2 + 0.1 * i),
        )
        for i in range(n)
    ]


def _rollout(policy: Policy, observations: list[Observation]) -> np.ndarray:
    policy.reset()
    return np.stack([policy.predict_chunk(o).actions for o in observations])


@pytest.mark.parametrize("method", METHODS)
def test_checkpoint_round_trips_to_identical_actions(method: str, trained: dict[str, Any]) -> None:
    ckpt, result = trained[method]
    preprocess = DemoStore.open(trained["demos"]).settings.preprocess
    in_memory = Policy(
        config=result.config,
        model=result.model,
        normalizers=result.normalizers,
        preprocess=preprocess,
        seed=7,
    )
    loaded = Policy.load(ckpt, seed=7)
    obs = _observations()
    a = _rollout(in_memory, obs)
    np.testing.assert_array_equal(a, _rollout(loaded, obs))
    np.testing.assert_array_equal(a, _rollout(Policy.load(ckpt, seed=7), obs))  # and again: nothing drifts
    assert np.isfinite(a).all()
    assert not np.array_equal(a, _rollout(Policy.load(ckpt, seed=8), obs))  # the seed matters
    # the frozen TorchScript noise predictor is the eager one, to float tolerance
    np.testing.assert_allclose(_rollout(Policy.load(ckpt, seed=7, accelerate=False), obs), a, atol=2e-4)


def test_chunk_shape_timestamps_and_poses(trained: dict[str, Any]) -> None:
    policy = Policy.load(trained["ours"][0])
    obs = _observations(1)[0]
    chunk = policy.predict_chunk(obs)
    assert chunk.actions.shape == (8, 9) and chunk.n_action_steps == 4
    assert chunk.t_obs_s == obs.t_s
    np.testing.assert_allclose(chunk.times_s, obs.t_s + np.arange(8) / 15.0)
    T = chunk.T_base_target
    np.testing.assert_allclose(
        T[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2), np.broadcast_to(np.eye(3), (8, 3, 3)), atol=1e-9
    )
    a1, a2 = chunk.actions[:, 3:6], chunk.actions[:, 6:9]  # a valid 6-D rotation: two orthonormal columns
    np.testing.assert_allclose(np.linalg.norm(a1, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.sum(a1 * a2, axis=1), 0.0, atol=1e-9)
    bc = Policy.load(trained["bc_lstm"][0]).predict_chunk(obs)
    assert bc.actions.shape == (1, 9) and bc.n_action_steps == 1


def test_variants_load_their_owners_weights(trained: dict[str, Any]) -> None:
    ours_ckpt = trained["ours"][0]
    full, ablation = Policy.load(ours_ckpt, seed=3), Policy.load(ours_ckpt, method="ours_no_ta", seed=3)
    assert full.adaptation and not ablation.adaptation and ablation.config.label == "Ours w/o TA"
    obs = _observations()
    np.testing.assert_array_equal(_rollout(full, obs), _rollout(ablation, obs))
    assert Policy.load(trained["dp3"][0], method="dp3_ta").adaptation
    with pytest.raises(ValueError, match="runs 'ours'"):
        Policy.load(trained["dp3"][0], method="ours_no_ta")


def test_observation_history_and_reset(trained: dict[str, Any]) -> None:
    policy = Policy.load(trained["dp3"][0], seed=1)  # DP3 conditions on T_o = 2 observations
    a, b, _ = _observations()
    policy.reset()
    policy.predict_chunk(a)
    after_a = policy.predict_chunk(b).actions
    policy.reset()
    policy.predict_chunk(b)
    after_b = policy.predict_chunk(b).actions
    assert not np.allclose(after_a, after_b)  # the previous frame is part of the condition

    # Handed explicitly (the runner's frames one action apart), the earlier observation is the condition
    # instead of the one asked about before: same result as that history, another with another.
    a, b, c = _observations()
    policy.reset()
    policy.predict_chunk(c)  # asked about before; ignored when the history is given
    np.testing.assert_allclose(policy.predict_chunk(b, history=[a]).actions, after_a, rtol=0, atol=0)
    policy.reset()
    policy.predict_chunk(c)
    assert not np.allclose(policy.predict_chunk(b, history=[c]).actions, after_a)
    policy.reset()  # no earlier frame yet (a trial's first chunk): padded with the current one, as training pads
    policy.predict_chunk(a)
    np.testing.assert_allclose(policy.predict_chunk(b, history=[]).actions, after_b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="needs an RGB image"):
        Policy.load(trained["dp_image"][0]).predict_chunk(
            Observation(points_base=None, T_base_tcp=np.eye(4), t_s=0.0)
        )


def test_training_and_run_time_see_the_same_inputs(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    raw = [arm_cloud(-0.3, rng) for _ in range(4)]
    poses = [ee_pose(-0.3, t / 3) for t in range(4)]
    store = DemoStore.create(tmp_path / "d", settings(num_points=128))
    with store:
        writer = store.begin_episode(
            EpisodeInfo(garment="vest", body_model="male_slim", arm_config={}, source="sim", operator="t")
        )
        for t in range(4):
            writer.add_step(points_base=raw[t], T_base_tcp=poses[t], T_base_target=poses[t], t_s=t / 15)
        writer.end({})
    config = tiny_config("ours")
    samples = build_samples(DemoStore.open(tmp_path / "d"), config)
    for t in range(4):
        live = prepare_step(
            config=config,
            preprocess=store.settings.preprocess,
            normalizers=samples.normalizers,
            points_base=raw[t],
            ee_pose9=pose_to_vec9(poses[t]),
            image=None,
        )
        np.testing.assert_array_equal(samples.steps["points"][t].numpy(), live["points"])
        np.testing.assert_array_equal(samples.steps["knn"][t].numpy(), live["knn"])
        np.testing.assert_allclose(samples.steps["pose"][t].numpy(), live["pose"], atol=1e-6)


def test_a_stripped_bundle_acts_like_the_full_checkpoint(trained: dict[str, Any], tmp_path: Path) -> None:
    from policies.checkpoint import load_checkpoint, save_checkpoint, strip_for_inference

    ckpt = trained["ours"][0]
    bundle = tmp_path / "ours.pt"
    save_checkpoint(bundle, strip_for_inference(load_checkpoint(ckpt)))
    assert bundle.stat().st_size < ckpt.stat().st_size
    obs = _observations()
    np.testing.assert_array_equal(
        _rollout(Policy.load(ckpt, seed=2), obs), _rollout(Policy.load(bundle, seed=2), obs)
    )


BUNDLED = Path(__file__).resolve().parents[2] / "policies" / "checkpoints"


@pytest.mark.parametrize("method", ["ours", "dp3", "dp_image"])
def test_the_fast_denoiser_gives_the_bundled_checkpoints_actions(method: str, tmp_path, monkeypatch) -> None:
    # ONNX Runtime (or TorchScript where it is missing) runs the denoiser at run time; the actions must be
    # eager torch's to 1e-4 on fixed seeds, and a second load from the export cache the same again.
    monkeypatch.setenv("STUDYAPP_ONNX_CACHE", str(tmp_path))
    torch.set_num_threads(1)
    eager = Policy.load(BUNDLED / f"{method}.pt", accelerate=False)
    fast = Policy.load(BUNDLED / f"{method}.pt")
    cached = Policy.load(BUNDLED / f"{method}.pt")
    assert fast.accelerated and fast.model.inference_runtime in ("onnxruntime", "torchscript")
    lo, hi = np.asarray(eager.preprocess.crop_min_m), np.asarray(eager.preprocess.crop_max_m)
    rng = np.random.default_rng(11)
    for seed in range(3):
        points = rng.uniform(lo, hi, (2000, 3)).astype(np.float32)
        T = np.eye(4)
        T[:3, 3] = 0.5 * (lo + hi) + rng.uniform(-0.05, 0.05, 3)
        image = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
        obs = Observation(points_base=points, T_base_tcp=T, t_s=0.0, image_rgb=image)
        actions = {}
        for name, policy in (("eager", eager), ("fast", fast), ("cached", cached)):
            policy.reset(seed)
            actions[name] = policy.predict_chunk(obs).actions
        assert np.max(np.abs(actions["fast"] - actions["eager"])) <= 1e-4
        np.testing.assert_array_equal(actions["cached"], actions["fast"])
    assert fast.last_timings_ms.keys() == {"preprocess", "encode", "denoise", "postprocess"}
