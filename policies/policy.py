"""The run-time policy: load a checkpoint, turn one observation into a timestamped action chunk.

:func:`prepare_step` is the single observation-to-network-input function; training builds its samples
with it too, so a cloud is cropped, sampled, normalised and neighboured identically in both.
"""

from __future__ import annotations

import collections
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from policies.methods import EdgeConvConfig, MethodConfig, build_model, method_config
from policies.normalizer import LinearNormalizer, normalizers_from_state
from policies.preprocess import (
    POSE_DIM,
    PreprocessConfig,
    knn_indices,
    matrix_to_rot6d,
    pose_to_vec9,
    preprocess_image,
    preprocess_points,
    rot6d_to_matrix,
    sample_points_base,
    vec9_to_pose,
)


@dataclass(frozen=True, kw_only=True)
class Observation:
    """What the policy sees at one instant. ``points_base``: raw cloud (M, 3) in the robot base frame,
    any M (cropped and sampled here); ``T_base_tcp``: measured end-effector pose (4, 4); ``t_s``: the
    observation's timestamp; ``image_rgb``: (H, W, 3) uint8, needed by image methods only."""

    points_base: np.ndarray | None
    T_base_tcp: np.ndarray
    t_s: float
    image_rgb: np.ndarray | None = None


def observations(points_base, T_base_tcp, image, history) -> tuple:
    """(Observation, earlier Observations or None) from a runner's arrays (history: (points, T, image) tuples)."""
    obs = Observation(points_base=points_base, T_base_tcp=T_base_tcp, t_s=0.0, image_rgb=image)
    if history is None:
        return obs, None
    return obs, [Observation(points_base=p, T_base_tcp=T, t_s=0.0, image_rgb=i) for p, T, i in history]


@dataclass(frozen=True)
class ActionChunk:
    """``actions`` (T_p, 9): end-effector targets [x, y, z, rot6d] in the base frame (the rotation part
    projected onto SO(3)); action i is to be
    commanded at ``times_s[i] = t_obs_s + i / control_hz``; the first ``n_action_steps`` are meant to run."""

    actions: np.ndarray
    t_obs_s: float
    times_s: np.ndarray
    n_action_steps: int

    @property
    def T_base_target(self) -> np.ndarray:
        """(T_p, 4, 4) target poses."""
        return vec9_to_pose(self.actions)


def prepare_pose(ee_pose9: np.ndarray, normalizers: dict[str, LinearNormalizer]) -> np.ndarray:
    """(9,) [x, y, z, rot6d] -> normalised float32 (9,)."""
    ee_pose9 = np.asarray(ee_pose9, dtype=np.float32)
    if ee_pose9.shape != (POSE_DIM,):
        raise ValueError(f"ee_pose9: expected ({POSE_DIM},), got {ee_pose9.shape}")
    return normalizers["ee_pose"].normalize(ee_pose9)


def prepare_points(
    points_base: np.ndarray, *, config: MethodConfig, preprocess: PreprocessConfig
) -> dict[str, np.ndarray]:
    """Raw or stored cloud (M, 3) -> ``points`` (N, 3) normalised and, for EdgeConv, ``knn`` (N, K).

    Two stages, identical at recording and run time: crop + FPS to the store's size (what a store keeps;
    a no-op on a stored cloud), then FPS to the method's ``num_points`` and normalise.
    """
    stored = sample_points_base(points_base, preprocess)
    points = preprocess_points(stored, preprocess.with_num_points(config.num_points))
    out = {"points": points}
    if isinstance(config.encoder, EdgeConvConfig):
        out["knn"] = knn_indices(points, config.encoder.k)
    return out


def prepare_step(
    *,
    config: MethodConfig,
    preprocess: PreprocessConfig,
    normalizers: dict[str, LinearNormalizer],
    points_base: np.ndarray | None,
    ee_pose9: np.ndarray,
    image: np.ndarray | None,
) -> dict[str, np.ndarray]:
    """One step's network inputs: ``pose`` (9,) normalised, and ``points`` (N, 3) + ``knn`` (N, K) for
    point methods or ``image`` (3, h, w) for image methods. ``preprocess`` is the store's configuration."""
    out = {"pose": prepare_pose(ee_pose9, normalizers)}
    if config.modality == "points":
        if points_base is None:
            raise ValueError(f"{config.key} needs a point cloud")
        out.update(prepare_points(points_base, config=config, preprocess=preprocess))
    else:
        if image is None:
            raise ValueError(f"{config.key} needs an RGB image")
        out["image"] = preprocess_image(image, preprocess)
    return out


class Policy:
    """A loaded method. ``predict_chunk`` is stateless for the diffusion methods with T_o = 1; with
    T_o > 1 it keeps the last observations, and BC-LSTM keeps its recurrent state: call :meth:`reset`
    at the start of every trial."""

    def __init__(
        self,
        *,
        config: MethodConfig,
        model: Any,
        normalizers: dict[str, LinearNormalizer],
        preprocess: PreprocessConfig,
        device: str = "cpu",
        seed: int = 0,
        checkpoint_info: dict[str, Any] | None = None,
        accelerate: bool = True,
    ) -> None:
        import torch

        self.config, self.model, self.normalizers, self.preprocess = config, model, normalizers, preprocess
        self.device = torch.device(device)
        self.model.to(self.device).eval()
        # A frozen TorchScript copy of the noise predictor (checked against the eager one) where offered.
        freeze = getattr(self.model, "freeze_for_inference", None)
        self.accelerated = bool(accelerate and freeze is not None and freeze(1))
        self.checkpoint_info = checkpoint_info or {}
        # what the last predict_chunk spent (wall-clock ms): preprocess, encode, denoise, postprocess
        self.last_timings_ms: dict[str, float] = {}
        self._seed = seed
        self.reset(seed)

    @property
    def adaptation(self) -> bool:
        return self.config.adaptation

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        *,
        method: str | None = None,
        device: str = "cpu",
        seed: int = 0,
        accelerate: bool = True,
    ) -> Policy:
        """Load ``path``; ``method`` may name a variant that runs these weights (``ours_no_ta`` on an
        ``ours`` checkpoint). The configuration is the one saved in the checkpoint, with the variant's
        key, label and adaptation switch."""
        import dataclasses

        from policies.checkpoint import load_checkpoint

        payload = load_checkpoint(path)
        saved = MethodConfig.from_dict(payload["method_config"])
        config = saved
        if method is not None and method != saved.key:
            variant = method_config(method)
            if variant.weights_of != saved.key:
                raise ValueError(
                    f"{path} holds {saved.key!r} weights; {method!r} runs {variant.weights_of!r}'s"
                )
            config = dataclasses.replace(
                saved, key=variant.key, label=variant.label, adaptation=variant.adaptation
            )
        model = build_model(saved)
        model.load_state_dict(payload["ema_state_dict"])
        return cls(
            config=config,
            model=model,
            normalizers=normalizers_from_state(payload["normalizers"]),
            preprocess=PreprocessConfig.from_dict(payload["preprocess"]),
            device=device,
            seed=seed,
            checkpoint_info={k: payload.get(k) for k in ("data", "inference", "train", "method")},
            accelerate=accelerate,
        )

    @classmethod
    def untrained(
        cls,
        config: MethodConfig,
        *,
        preprocess: PreprocessConfig,
        device: str = "cpu",
        seed: int = 0,
    ) -> Policy:
        """The registered architecture with freshly initialised weights (seeded) and normalisers spanning
        [-1, 1]: for latency benchmarks, whose figures do not depend on what the weights learned. Never a
        stand-in for a trial; the runner only loads checkpoints."""
        import torch

        from policies.normalizer import LinearNormalizer

        torch.manual_seed(seed)
        model = build_model(config)
        rng = np.random.default_rng(seed)
        normalizers = {
            "ee_pose": LinearNormalizer.fit(rng.uniform(-1, 1, (256, POSE_DIM))),
            "action": LinearNormalizer.fit(rng.uniform(-1, 1, (256, POSE_DIM))),
        }
        return cls(
            config=config,
            model=model,
            normalizers=normalizers,
            preprocess=preprocess,
            device=device,
            seed=seed,
        )

    def reset(self, seed: int | None = None) -> None:
        """Forget observation history and recurrent state; reseed the sampler."""
        import torch

        self._generator = torch.Generator(device="cpu").manual_seed(self._seed if seed is None else seed)
        self._history: collections.deque[dict[str, np.ndarray]] = collections.deque(
            maxlen=self.config.n_obs_steps
        )
        self._rnn_state: Any = None
        self._rnn_steps = 0
        self._planner: Any = None
        if self.config.family == "diff_mpc":
            from policies.mpc import CEMPlanner

            assert self.config.mpc is not None
            self._planner = CEMPlanner(config=self.config.mpc)  # its world model is built per observation
            self._plan_rng = np.random.default_rng(self._seed if seed is None else seed)

    def _batch(self, steps: list[dict[str, np.ndarray]]) -> dict[str, Any]:
        import torch

        out = {}
        for key in steps[0]:
            stacked = np.stack([s[key] for s in steps])[None]  # (1, T_o, ...)
            out[key] = torch.from_numpy(stacked).to(self.device)
        return out

    def _step(self, obs: Observation) -> dict[str, np.ndarray]:
        return prepare_step(
            config=self.config,
            preprocess=self.preprocess,
            normalizers=self.normalizers,
            points_base=obs.points_base,
            ee_pose9=pose_to_vec9(np.asarray(obs.T_base_tcp)),
            image=obs.image_rgb,
        )

    def predict_chunk(self, obs: Observation, history: Sequence[Observation] | None = None) -> ActionChunk:
        """The chunk for ``obs``. A policy with T_o > 1 observation steps conditions on the T_o - 1 before it:
        ``history`` (oldest first, one action period apart, as the demonstrations' steps are) when the caller
        has them, as the runner does; without it, on the observations it was asked about before (padded with
        the first at the start, as training pads an episode's start), which is right only for a caller that
        asks at every action step."""
        import torch

        t0 = time.perf_counter_ns()
        step = self._step(obs)
        self.last_timings_ms = timings = {"preprocess": (time.perf_counter_ns() - t0) / 1e6}
        if self.config.family == "diff_mpc":
            return self._plan(step, obs)
        with torch.inference_mode():
            if self.config.family == "bc_rnn":
                if self._rnn_steps % self.config.bc.seq_length == 0:  # type: ignore[union-attr]
                    self._rnn_state = None  # robomimic resets every rnn_horizon steps
                action, self._rnn_state = self.model.step(
                    self._batch([step]), self._rnn_state, self._generator
                )
                self._rnn_steps += 1
                action = action[:, None]  # (1, 1, D_a)
            else:
                n_obs = self.config.n_obs_steps
                if history is not None and n_obs > 1:
                    earlier = [self._step(o) for o in list(history)[-(n_obs - 1) :]]
                    pad = earlier[0] if earlier else step  # fewer than T_o - 1 earlier: repeat the oldest
                    steps = [pad] * (n_obs - 1 - len(earlier)) + earlier + [step]
                else:
                    if not self._history:
                        self._history.extend([step] * n_obs)  # pad with the first frame
                    else:
                        self._history.append(step)
                    steps = list(self._history)
                action = self.model.sample(self._batch(steps), self._generator, timings)  # (1, T_p, D_a)
        t1 = time.perf_counter_ns()
        actions = self.normalizers["action"].unnormalize(action[0].float().cpu().numpy()).astype(np.float64)
        # The network's 6-D rotation is only near-orthonormal; hand out its projection onto SO(3).
        actions[:, 3:] = matrix_to_rot6d(rot6d_to_matrix(actions[:, 3:]))
        times = obs.t_s + np.arange(actions.shape[0]) / self.config.control_hz
        timings["postprocess"] = (time.perf_counter_ns() - t1) / 1e6
        return ActionChunk(
            actions=actions, t_obs_s=float(obs.t_s), times_s=times, n_action_steps=self.config.n_action_steps
        )

    def _plan(self, step: dict[str, np.ndarray], obs: Observation) -> ActionChunk:
        """Diff-MPC: encode the cloud once, then CEM through the learned dynamics from the measured pose."""
        import torch

        from policies.diff_mpc import LatentWorldModel

        with torch.inference_mode():
            z0 = self.model.encode(torch.from_numpy(step["points"])[None].to(self.device))
            world = LatentWorldModel(
                model=self.model,
                z0=z0,
                normalize_pose=self.normalizers["ee_pose"].normalize,
                normalize_action=self.normalizers["action"].normalize,
                generator=self._generator,
            )
            T = np.asarray(obs.T_base_tcp, dtype=np.float64)
            actions = self._planner.plan_vec9(T, self._plan_rng, world)
        times = obs.t_s + np.arange(actions.shape[0]) / self.config.control_hz
        return ActionChunk(
            actions=actions, t_obs_s=float(obs.t_s), times_s=times, n_action_steps=self.config.n_action_steps
        )
