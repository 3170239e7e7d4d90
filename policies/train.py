"""Training on a demonstration store: normaliser fit, cached network inputs, noise-prediction (or BC-RNN
likelihood) training with EMA, atomic resumable checkpoints, and a loss curve as CSV and PNG.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import math
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from policies.checkpoint import load_checkpoint, save_checkpoint
from policies.dataset import DemoStore
from policies.methods import MethodConfig, build_model, method_config
from policies.normalizer import LinearNormalizer, normalizers_state
from policies.policy import prepare_points, prepare_pose
from policies.preprocess import preprocess_images


class TrainingError(RuntimeError):
    pass


# ---------------------------------------------------------------------------------------------- samples


@dataclass
class TrainingSamples:
    """Every step's network inputs, computed once (FPS, normalisation, kNN indices) and kept as tensors;
    a sample is a window of step indices: ``obs_index`` (S, T_o or L) and ``action_index`` (S, T_p or L)."""

    steps: dict[str, Any]  # name -> tensor (num_steps, ...); images stay raw uint8 (H, W, 3)
    obs_index: Any  # LongTensor (S, W_o)
    action_index: Any  # LongTensor (S, W_a)
    normalizers: dict[str, LinearNormalizer]
    image_config: Any = None  # PreprocessConfig for lazily preprocessed images

    def __len__(self) -> int:
        return int(self.obs_index.shape[0])

    def batch(self, sample_ids: Any, device: Any) -> tuple[dict[str, Any], Any]:
        import torch

        oi, ai = self.obs_index[sample_ids], self.action_index[sample_ids]  # (B, W)
        obs = {}
        for key, value in self.steps.items():
            if key == "action":
                continue
            if key == "image":
                raw = value[oi.reshape(-1)].numpy()
                img = torch.from_numpy(preprocess_images(raw, self.image_config))
                obs[key] = img.view(*oi.shape, *img.shape[1:]).to(device)
            elif key == "knn":
                obs[key] = value[oi].long().to(device)
            else:
                obs[key] = value[oi].to(device)
        return obs, self.steps["action"][ai].to(device)


def _windows(n_steps: int, before: int, after: int) -> np.ndarray:
    """(n_steps, before + after) step offsets t - before + 1 .. t + after, clamped into the episode
    (diffusion_policy's pad_before / pad_after by repeating the first and last step)."""
    t = np.arange(n_steps)[:, None]
    offsets = np.arange(-before + 1, after + 1)[None, :]
    return np.clip(t + offsets, 0, n_steps - 1)


def build_samples(
    store: DemoStore,
    config: MethodConfig,
    *,
    normalizers: dict[str, LinearNormalizer] | None = None,
    progress: Callable[[int], None] | None = None,
) -> TrainingSamples:
    """All steps of ``store`` through :func:`policies.policy.prepare_points` / ``prepare_pose`` (the run-time
    path), with the normalisers fitted here unless given (a resumed run brings its own)."""
    import torch

    episodes = list(store.iter_episodes())
    if not episodes:
        raise TrainingError(f"{store.path} holds no episodes")
    ee_pose = np.concatenate([e.ee_pose for e in episodes]).astype(np.float32)
    action = np.concatenate([e.action for e in episodes]).astype(np.float32)
    if normalizers is None:
        normalizers = {"ee_pose": LinearNormalizer.fit(ee_pose), "action": LinearNormalizer.fit(action)}
    steps: dict[str, Any] = {
        "pose": torch.from_numpy(np.stack([prepare_pose(p, normalizers) for p in ee_pose])),
        "action": torch.from_numpy(normalizers["action"].normalize(action)),
    }
    preprocess = store.settings.preprocess
    if config.modality == "points":
        points, knn = [], []
        for episode in episodes:
            for cloud in episode.cloud_base:
                prepared = prepare_points(cloud, config=config, preprocess=preprocess)
                points.append(prepared["points"])
                if "knn" in prepared:  # cached once per sample: neighbourhoods depend only on the cloud
                    knn.append(prepared["knn"].astype(np.int16 if config.num_points < 32768 else np.int32))
            if progress is not None:
                progress(episode.n_steps)
        steps["points"] = torch.from_numpy(np.stack(points))
        if knn:
            steps["knn"] = torch.from_numpy(np.stack(knn))
    else:
        if any(e.image is None for e in episodes):
            raise TrainingError(f"{config.key} needs images; {store.path} has episodes without them")
        steps["image"] = torch.from_numpy(np.concatenate([e.image for e in episodes]))  # type: ignore[misc]
    if config.family == "diff_mpc":
        steps.update(_dynamics_targets(store, episodes))
    # (before, after) windows: diffusion sees T_o steps up to t and predicts t .. t+T_p-1; BC-RNN
    # walks L steps from t with one action per step; the dynamics model sees t and t+1 and the action at t.
    if config.family == "diff_mpc":
        obs_w, act_w = (1, 1), (1, 0)
    elif config.family == "bc_rnn":
        length = config.bc.seq_length  # type: ignore[union-attr]
        obs_w, act_w = (1, length - 1), (1, length - 1)
    else:
        obs_w, act_w = (config.n_obs_steps, 0), (1, config.horizon - 1)
    obs_index, action_index, start = [], [], 0
    for episode in episodes:
        # a transition needs a next observation: the dynamics model skips each episode's last step
        n = episode.n_steps - 1 if config.family == "diff_mpc" else episode.n_steps
        obs_index.append(_windows(episode.n_steps, *obs_w)[:n] + start)
        action_index.append(_windows(episode.n_steps, *act_w)[:n] + start)
        start += episode.n_steps
    return TrainingSamples(
        steps=steps,
        obs_index=torch.from_numpy(np.concatenate(obs_index)),
        action_index=torch.from_numpy(np.concatenate(action_index)),
        normalizers=normalizers,
        image_config=preprocess,
    )


def _dynamics_targets(store: DemoStore, episodes: list[Any]) -> dict[str, Any]:
    """Diff-MPC's per-step signal targets (progress now, value later, contact soon) from each episode's
    recorded simulator signals and outcome; a store recorded without signals cannot train it."""
    import torch

    from policies.diff_mpc import signal_targets

    out: dict[str, list[np.ndarray]] = {"progress": [], "value": [], "contact": []}
    for episode in episodes:
        if "progress_ratio" not in episode.signals:
            raise TrainingError(
                f"{store.path}: episode {episode.id} has no simulator signals; Diff-MPC trains on "
                "'studyapp demos record --teleop exploratory' data"
            )
        targets = signal_targets(
            episode.signals["progress_ratio"],
            episode.signals.get("invalid_contact", np.zeros(episode.n_steps)),
            final_ratio=float(episode.outcome.get("dressing_ratio", episode.signals["progress_ratio"][-1])),
            ended_in_contact=episode.outcome.get("termination_reason") == "invalid_contact",
        )
        for key, value in targets.items():
            out[key].append(value)
    return {key: torch.from_numpy(np.concatenate(values)) for key, values in out.items()}


# ---------------------------------------------------------------------------------------------- EMA


class EMA:
    """diffusion_policy's EMAModel: decay = 1 - (1 + step)^-power, clamped to [0, max_decay]."""

    def __init__(self, model: Any, power: float, max_decay: float) -> None:
        self.averaged = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay, self.step = power, max_decay, 0

    def decay(self) -> float:
        return float(min(max(1.0 - (1.0 + self.step) ** -self.power, 0.0), self.max_decay))

    def update(self, model: Any) -> None:
        import torch

        d = self.decay()
        with torch.no_grad():
            for avg, new in zip(self.averaged.parameters(), model.parameters(), strict=True):
                avg.mul_(d).add_(new.detach(), alpha=1.0 - d)
            for avg, new in zip(self.averaged.buffers(), model.buffers(), strict=True):
                avg.copy_(new)
        self.step += 1


# ---------------------------------------------------------------------------------------------- training


@dataclass(frozen=True, kw_only=True)
class StepProgress:
    """Where a training run stands after one optimiser step (what ``train(on_step=...)`` is given)."""

    epoch: int  # the epoch this step belongs to, 1-based
    epochs: int  # the epochs the run goes to
    step: int  # global optimiser steps done
    steps_total: int
    loss: float  # this batch's loss


@dataclass
class TrainResult:
    out: Path
    method: str
    epochs_done: int
    global_step: int
    epoch_losses: list[float]
    data_hash: str
    wall_s: float
    curve_csv: Path
    curve_png: Path
    model: Any = None  # the EMA network, as saved
    normalizers: dict[str, LinearNormalizer] = field(default_factory=dict)
    config: MethodConfig | None = None


def resolve_device(device: str | None) -> str:
    import torch

    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise TrainingError("--device cuda asked for, but torch sees no CUDA device")
    return device


def lr_lambda(warmup_steps: int, total_steps: int) -> Callable[[int], float]:
    """Linear warm-up then cosine decay to zero (diffusers' get_cosine_schedule_with_warmup)."""

    def f(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / max(1, warmup_steps)
        progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
        return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))

    return f


def evaluate_loss(
    model: Any, samples: TrainingSamples, *, num: int = 64, seed: int = 1234, device: str = "cpu"
) -> float:
    """The training loss on a fixed subset with fixed noise and timesteps: comparable across steps."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    ids = torch.randperm(len(samples), generator=gen)[:num]
    obs, action = samples.batch(ids, device)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        loss = float(model.compute_loss(obs, action, generator=torch.Generator().manual_seed(seed)))
    model.train(was_training)
    return loss


def _sha256_of(path: Path) -> str:
    import hashlib

    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def train(
    *,
    method: str,
    demos: str | os.PathLike[str],
    out: str | os.PathLike[str],
    epochs: int | None = None,
    seed: int = 0,
    device: str | None = None,
    resume: bool = False,
    init_from: str | os.PathLike[str] | None = None,
    profile: str = "cpu",
    config: MethodConfig | None = None,
    num_points: int | None = None,
    batch_size: int | None = None,
    show_progress: bool = False,
    log: Callable[[str], None] | None = None,
    on_epoch: Callable[[int, float], None] | None = None,
    on_step: Callable[[StepProgress], None] | None = None,
) -> TrainResult:
    """Train ``method`` on the store at ``demos``; write the checkpoint ``out`` (every
    ``checkpoint_every_epochs`` and at the end) with ``out``.loss.csv / .loss.png beside it.

    ``resume`` continues from ``out`` (same method and data hash) to ``epochs`` in total, restoring
    weights, EMA, optimiser, schedule and random state, so a resumed run equals an uninterrupted one.
    ``config`` overrides the registry entry (tests use tiny ones); ``num_points`` and ``batch_size``
    override the cloud size and batch (cheaper CPU configurations of the same networks; both are
    recorded in the checkpoint's configuration, and run time then samples that many points). ``on_epoch(epoch, mean_loss)`` runs
    after each epoch's checkpoint; an exception there (or Ctrl-C) stops with that checkpoint on disk.
    ``on_step(StepProgress)`` runs after every optimiser step (keep it cheap).
    """
    t_start = time.perf_counter()
    log = log or (lambda _msg: None)
    config = _training_config(method, profile, config, num_points=num_points, batch_size=batch_size)
    out = Path(out)
    dev = resolve_device(device)
    store = DemoStore.open(demos, mode="r")
    data_hash = store.data_hash()
    start = _starting_point(
        method,
        out,
        data_hash,
        config,
        resume=resume,
        init_from=init_from,
        batch_size=batch_size,
        epochs=epochs,
    )
    samples = _prepare_samples(store, start, method, show_progress=show_progress)
    run = _Run(
        start, samples, method=method, store=store, demos=demos, data_hash=data_hash, seed=seed, device=dev,
        t_start=t_start,
    )  # fmt: skip
    run.restore(start, log)
    title = f"{run.config.label} on {Path(demos).name}"
    run.to_target(out, title=title, show_progress=show_progress, on_step=on_step, on_epoch=on_epoch)
    curve_csv, curve_png = write_loss_curve(out, run.epoch_rows, title=title)
    return TrainResult(
        out=out,
        method=method,
        epochs_done=run.epoch,
        global_step=run.global_step,
        epoch_losses=[r["loss"] for r in run.epoch_rows],
        data_hash=data_hash,
        wall_s=run.wall_s(),
        curve_csv=curve_csv,
        curve_png=curve_png,
        model=run.ema.averaged,
        normalizers=samples.normalizers,
        config=run.config,
    )


def _training_config(
    method: str, profile: str, config: MethodConfig | None, *, num_points: int | None, batch_size: int | None
) -> MethodConfig:
    """The registry's configuration of ``method`` (or the one given) with the cloud size and batch asked for,
    refused when it is another method's, not trainable yet, or runs another method's weights."""
    config = config or method_config(method, profile)
    if num_points is not None:
        config = dataclasses.replace(config, num_points=int(num_points))
    if batch_size is not None:
        config = _with_batch_size(config, batch_size)
    if config.key != method:
        raise TrainingError(f"config is for {config.key!r}, not {method!r}")
    if not config.available:
        raise TrainingError(f"{method} cannot be trained yet: {config.unavailable_reason}")
    if not config.owns_weights:
        raise TrainingError(
            f"{method} has no weights of its own; train {config.weights_of!r} (it runs those)"
        )
    return config


def _with_batch_size(config: MethodConfig, batch_size: int) -> MethodConfig:
    return dataclasses.replace(config, train=dataclasses.replace(config.train, batch_size=int(batch_size)))


@dataclass(frozen=True, kw_only=True)
class _Start:
    """Where a run starts: afresh, from a checkpoint of the same run (``resume``), or from another's weights
    (``init``, a fine-tune); its configuration and normalisers are the checkpoint's then."""

    config: MethodConfig
    epochs_target: int
    normalizers: dict[str, LinearNormalizer] | None = None  # None: fitted on the data
    resume: dict[str, Any] | None = None  # the checkpoint resumed
    init: dict[str, Any] | None = None  # the checkpoint fine-tuned from
    init_record: dict[str, Any] | None = None  # what the checkpoint records of its origin


def _starting_point(
    method: str,
    out: Path,
    data_hash: str,
    config: MethodConfig,
    *,
    resume: bool,
    init_from: str | os.PathLike[str] | None,
    batch_size: int | None,
    epochs: int | None,
) -> _Start:
    """The run's start, its checkpoint checked (the method's, and for a resume the same data), and the epochs
    it goes to (a resume: the target it was started with, unless given)."""
    from policies.normalizer import normalizers_from_state

    if resume and init_from is not None:
        raise TrainingError(
            "--resume and --init-from exclude each other (a resumed fine-tune keeps its origin)"
        )
    start = _Start(config=config, epochs_target=0)
    if init_from is not None:
        init_path = Path(init_from)
        if not init_path.is_file():
            raise TrainingError(f"--init-from: no checkpoint at {init_path}")
        if init_path.resolve() == out.resolve():
            raise TrainingError("--init-from: give a checkpoint other than --out")
        payload = load_checkpoint(init_path)
        if payload.get("method") != method:
            raise TrainingError(
                f"--init-from: {init_path} holds {payload.get('method')!r} weights, not {method!r}"
            )
        config = MethodConfig.from_dict(payload["method_config"])
        normalizers = normalizers_from_state(payload["normalizers"])
        if batch_size is not None:
            config = _with_batch_size(config, batch_size)
        record = {
            "path": str(init_path.resolve()),
            "sha256": _sha256_of(init_path),
            "data_hash": payload["data"]["hash"],
            "global_step": int(payload["train"]["global_step"]),
        }
        start = _Start(
            config=config, epochs_target=0, normalizers=normalizers, init=payload, init_record=record
        )
    if resume:
        if not out.is_file():
            raise TrainingError(f"--resume: no checkpoint at {out}")
        payload = load_checkpoint(out)
        if payload["method"] != method or payload["data"]["hash"] != data_hash:
            raise TrainingError(f"--resume: {out} was trained on other data or another method")
        start = _Start(
            config=MethodConfig.from_dict(payload["method_config"]),
            epochs_target=0,
            normalizers=normalizers_from_state(payload["normalizers"]),
            resume=payload,
            init_record=payload.get("init_from"),
        )
        if epochs is None:
            epochs = int(payload["train"]["epochs_target"])
    epochs_target = int(epochs if epochs is not None else start.config.train.epochs)
    if epochs_target < 1:
        raise TrainingError(f"epochs: expected >= 1, got {epochs_target}")
    return dataclasses.replace(start, epochs_target=epochs_target)


def _prepare_samples(store: DemoStore, start: _Start, method: str, *, show_progress: bool) -> TrainingSamples:
    """The run's samples (its checkpoint's normalisers, where it starts from one), with a bar while they are made."""
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(e["n_steps"] for e in store.episodes), desc=f"{method}: preparing", unit="step")
    samples = build_samples(
        store, start.config, normalizers=start.normalizers, progress=bar.update if bar is not None else None
    )
    if bar is not None:
        bar.close()
    return samples


@contextlib.contextmanager
def _progress_bar(run: _Run, show: bool):
    """The run's batches as a bar from where it starts (None without ``show``), closed on every way out."""
    if not show:
        yield None
        return
    from tqdm import tqdm

    bar = tqdm(
        total=run.steps_per_epoch * run.epochs_target,
        initial=run.global_step,
        desc=f"{run.method}: training",
        unit="batch",
    )
    try:
        yield bar
    finally:
        bar.close()


class _Run:
    """One training run: the network, its EMA, the optimiser and its schedule, the one random stream of
    batches and diffusion noise, and how far it got (``epoch``, ``global_step``, ``epoch_rows``); all of it is
    what a checkpoint saves (``payload``) and a resume restores."""

    def __init__(
        self,
        start: _Start,
        samples: TrainingSamples,
        *,
        method: str,
        store: DemoStore,
        demos: str | os.PathLike[str],
        data_hash: str,
        seed: int,
        device: str,
        t_start: float,
    ) -> None:
        import torch

        config = self.config = start.config
        self.samples, self.method, self.store, self.demos, self.data_hash = (
            samples,
            method,
            store,
            demos,
            data_hash,
        )
        self.seed, self.device, self.t_start = seed, device, t_start
        self.init_record = start.init_record
        self.epochs_target = start.epochs_target
        torch.manual_seed(seed)
        self.model = build_model(config).to(device)
        self.ema = EMA(self.model, config.train.ema_power, config.train.ema_max_decay)
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(),
            lr=config.train.lr,
            betas=(0.95, 0.999),
            weight_decay=config.train.weight_decay,
        )
        self.batch_size = min(config.train.batch_size, len(samples))
        self.steps_per_epoch = math.ceil(len(samples) / self.batch_size)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lr_lambda(config.train.warmup_steps, self.steps_per_epoch * self.epochs_target)
        )
        self.gen = torch.Generator().manual_seed(
            seed
        )  # batches and diffusion noise: one stream, saved for resume
        self.epoch_rows: list[dict[str, float]] = []
        self.epoch, self.global_step, self.wall_before = 0, 0, 0.0

    def restore(self, start: _Start, log: Callable[[str], None]) -> None:
        """Continue a resumed run where it stopped, or start a fine-tune from its checkpoint's weights."""
        if start.resume is not None:
            payload = start.resume
            self.model.load_state_dict(payload["model_state_dict"])
            self.ema.averaged.load_state_dict(payload["ema_state_dict"])
            self.ema.step = int(payload["train"]["ema_step"])
            self.optimizer.load_state_dict(payload["optimizer"])
            self.scheduler.load_state_dict(payload["lr_scheduler"])
            self.gen.set_state(payload["rng"]["generator"])
            self.epoch = int(payload["train"]["epoch"])
            self.global_step = int(payload["train"]["global_step"])
            self.epoch_rows = [dict(r) for r in payload["train"]["epoch_rows"]]
            self.wall_before = float(payload["train"]["wall_s"])
            log(f"resuming {self.method} at epoch {self.epoch}/{self.epochs_target}")
        elif start.init is not None:
            payload = start.init
            # a bundled (stripped) checkpoint keeps only the EMA weights: the model starts from those then
            self.model.load_state_dict(payload.get("model_state_dict", payload["ema_state_dict"]))
            self.ema.averaged.load_state_dict(payload["ema_state_dict"])
            self.ema.step = int(payload["train"]["ema_step"])  # the average goes on at its reached decay
            log(
                f"fine-tuning {self.method} from {self.init_record['path']} "
                f"(step {self.init_record['global_step']})"
            )

    def to_target(
        self,
        out: Path,
        *,
        title: str,
        show_progress: bool,
        on_step: Callable[[StepProgress], None] | None,
        on_epoch: Callable[[int, float], None] | None,
    ) -> None:
        """Epochs until the target, a checkpoint (and the loss curve) every ``checkpoint_every_epochs`` and at
        the end, ``on_epoch`` after each epoch's checkpoint and ``on_step`` after every step."""
        with _progress_bar(self, show_progress) as bar:

            def stepped(progress: StepProgress) -> None:
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{progress.loss:.4f}", epoch=progress.epoch)
                if on_step is not None:
                    on_step(progress)

            self.model.train()
            while self.epoch < self.epochs_target:
                self.train_epoch(stepped)
                if (
                    self.epoch % self.config.train.checkpoint_every_epochs == 0
                    or self.epoch == self.epochs_target
                ):
                    save_checkpoint(out, self.payload())
                    write_loss_curve(out, self.epoch_rows, title=title)
                if on_epoch is not None:
                    on_epoch(self.epoch, self.epoch_rows[-1]["loss"])

    def wall_s(self) -> float:
        """Training time so far, across resumes."""
        return self.wall_before + time.perf_counter() - self.t_start

    def train_epoch(self, stepped: Callable[[StepProgress], None]) -> None:
        """One pass over the samples in a fresh random order, ``stepped`` told after every optimiser step."""
        import torch

        perm = torch.randperm(len(self.samples), generator=self.gen)
        losses = []
        for b in range(self.steps_per_epoch):
            ids = perm[b * self.batch_size : (b + 1) * self.batch_size]
            losses.append(self._step(ids))
            stepped(StepProgress(epoch=self.epoch + 1, epochs=self.epochs_target, step=self.global_step,
                                 steps_total=self.steps_per_epoch * self.epochs_target, loss=losses[-1]))  # fmt: skip
        self.epoch += 1
        self.epoch_rows.append(
            {
                "epoch": float(self.epoch),
                "global_step": float(self.global_step),
                "loss": float(np.mean(losses)),
                "lr": float(self.scheduler.get_last_lr()[0]),
                "elapsed_s": self.wall_s(),
            }
        )

    def _step(self, ids: Any) -> float:
        """One optimiser step on the samples ``ids``: the loss, its gradient (clipped), the schedule and EMA."""
        import torch

        obs, action = self.samples.batch(ids, self.device)
        loss = self.model.compute_loss(obs, action, generator=self.gen)
        if not torch.isfinite(loss):
            raise TrainingError(f"loss became {float(loss)} at step {self.global_step}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.train.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.config.train.grad_clip_norm)
        self.optimizer.step()
        self.scheduler.step()
        self.ema.update(self.model)
        self.global_step += 1
        return float(loss.detach())

    def payload(self) -> dict[str, Any]:
        """The checkpoint: weights (raw and EMA), optimiser, schedule and random state, and what run time needs
        (configuration, inference settings, preprocessing, normalisers) with the data's provenance."""
        import torch

        config, store, samples = self.config, self.store, self.samples
        return {
            "method": self.method,
            "method_config": config.to_dict(),
            "inference": config.inference_settings(),
            "preprocess": store.settings.preprocess.to_dict(),
            "store_settings": store.settings.to_dict(),
            "normalizers": normalizers_state(samples.normalizers),
            "ema_state_dict": {k: v.detach().cpu() for k, v in self.ema.averaged.state_dict().items()},
            "model_state_dict": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "lr_scheduler": self.scheduler.state_dict(),
            "rng": {"generator": self.gen.get_state()},
            "data": {
                "path": str(Path(self.demos).resolve()),
                "hash": self.data_hash,
                "num_episodes": len(store),
                "num_steps": int(samples.steps["pose"].shape[0]),
                "num_samples": len(samples),
            },
            "init_from": self.init_record,
            "train": {
                "epoch": self.epoch,
                "epochs_target": self.epochs_target,
                "global_step": self.global_step,
                "ema_step": self.ema.step,
                "seed": self.seed,
                "device": self.device,
                "batch_size": self.batch_size,
                "epoch_rows": self.epoch_rows,
                "wall_s": self.wall_s(),
                "torch": str(torch.__version__),
                "machine": f"{platform.machine()} {platform.system()} cpus={os.cpu_count()} threads={torch.get_num_threads()}",
            },
        }


def write_loss_curve(out: Path, rows: list[dict[str, float]], *, title: str) -> tuple[Path, Path]:
    """``out``.loss.csv (epoch, global_step, loss, lr, elapsed_s) and ``out``.loss.png."""
    csv_path = out.with_name(out.name + ".loss.csv")
    png_path = out.with_name(out.name + ".loss.png")
    with open(csv_path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=["epoch", "global_step", "loss", "lr", "elapsed_s"])
        writer.writeheader()
        for row in rows:
            writer.writerow({**row, "epoch": int(row["epoch"]), "global_step": int(row["global_step"])})
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    if rows:
        ax.plot([r["epoch"] for r in rows], [r["loss"] for r in rows], marker="o" if len(rows) < 30 else None)
        if all(r["loss"] > 0 for r in rows):
            ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss (epoch mean)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)
    return csv_path, png_path
