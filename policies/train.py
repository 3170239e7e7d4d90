"""Training on a demonstration store: normaliser fit, cached network inputs, noise-prediction (or BC-RNN
likelihood) training with EMA, atomic resumable checkpoints, and a loss curve as CSV and PNG.
"""

from __future__ import annotations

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
    import torch

    t_start = time.perf_counter()
    log = log or (lambda _msg: None)
    config = config or method_config(method, profile)
    if num_points is not None:
        config = dataclasses.replace(config, num_points=int(num_points))
    if batch_size is not None:
        config = dataclasses.replace(
            config, train=dataclasses.replace(config.train, batch_size=int(batch_size))
        )
    if config.key != method:
        raise TrainingError(f"config is for {config.key!r}, not {method!r}")
    if not config.available:
        raise TrainingError(f"{method} cannot be trained yet: {config.unavailable_reason}")
    if not config.owns_weights:
        raise TrainingError(
            f"{method} has no weights of its own; train {config.weights_of!r} (it runs those)"
        )
    out = Path(out)
    dev = resolve_device(device)
    store = DemoStore.open(demos, mode="r")
    data_hash = store.data_hash()
    resume_payload = None
    init_payload = None
    init_record: dict[str, Any] | None = None
    saved_normalizers = None
    if resume and init_from is not None:
        raise TrainingError(
            "--resume and --init-from exclude each other (a resumed fine-tune keeps its origin)"
        )
    if init_from is not None:
        init_path = Path(init_from)
        if not init_path.is_file():
            raise TrainingError(f"--init-from: no checkpoint at {init_path}")
        if init_path.resolve() == out.resolve():
            raise TrainingError("--init-from: give a checkpoint other than --out")
        init_payload = load_checkpoint(init_path)
        if init_payload.get("method") != method:
            raise TrainingError(
                f"--init-from: {init_path} holds {init_payload.get('method')!r} weights, not {method!r}"
            )
        config = MethodConfig.from_dict(init_payload["method_config"])
        from policies.normalizer import normalizers_from_state

        saved_normalizers = normalizers_from_state(init_payload["normalizers"])
        if batch_size is not None:
            config = dataclasses.replace(
                config, train=dataclasses.replace(config.train, batch_size=int(batch_size))
            )
        init_record = {
            "path": str(init_path.resolve()),
            "sha256": _sha256_of(init_path),
            "data_hash": init_payload["data"]["hash"],
            "global_step": int(init_payload["train"]["global_step"]),
        }
    if resume:
        if not out.is_file():
            raise TrainingError(f"--resume: no checkpoint at {out}")
        resume_payload = load_checkpoint(out)
        if resume_payload["method"] != method or resume_payload["data"]["hash"] != data_hash:
            raise TrainingError(f"--resume: {out} was trained on other data or another method")
        config = MethodConfig.from_dict(resume_payload["method_config"])
        init_record = resume_payload.get("init_from")
        from policies.normalizer import normalizers_from_state

        saved_normalizers = normalizers_from_state(resume_payload["normalizers"])
        if epochs is None:
            epochs = int(resume_payload["train"]["epochs_target"])
    epochs_target = int(epochs if epochs is not None else config.train.epochs)
    if epochs_target < 1:
        raise TrainingError(f"epochs: expected >= 1, got {epochs_target}")

    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(e["n_steps"] for e in store.episodes), desc=f"{method}: preparing", unit="step")
    samples = build_samples(
        store, config, normalizers=saved_normalizers, progress=bar.update if bar is not None else None
    )
    if bar is not None:
        bar.close()

    torch.manual_seed(seed)
    model = build_model(config).to(dev)
    ema = EMA(model, config.train.ema_power, config.train.ema_max_decay)
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.train.lr, betas=(0.95, 0.999), weight_decay=config.train.weight_decay
    )
    batch_size = min(config.train.batch_size, len(samples))
    steps_per_epoch = math.ceil(len(samples) / batch_size)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lr_lambda(config.train.warmup_steps, steps_per_epoch * epochs_target)
    )
    gen = torch.Generator().manual_seed(seed)  # batches and diffusion noise: one stream, saved for resume
    epoch_rows: list[dict[str, float]] = []
    epoch, global_step, wall_before = 0, 0, 0.0
    if resume_payload is not None:
        model.load_state_dict(resume_payload["model_state_dict"])
        ema.averaged.load_state_dict(resume_payload["ema_state_dict"])
        ema.step = int(resume_payload["train"]["ema_step"])
        optimizer.load_state_dict(resume_payload["optimizer"])
        scheduler.load_state_dict(resume_payload["lr_scheduler"])
        gen.set_state(resume_payload["rng"]["generator"])
        epoch = int(resume_payload["train"]["epoch"])
        global_step = int(resume_payload["train"]["global_step"])
        epoch_rows = [dict(r) for r in resume_payload["train"]["epoch_rows"]]
        wall_before = float(resume_payload["train"]["wall_s"])
        log(f"resuming {method} at epoch {epoch}/{epochs_target}")
    elif init_payload is not None:
        # a bundled (stripped) checkpoint keeps only the EMA weights: the model starts from those then
        model.load_state_dict(init_payload.get("model_state_dict", init_payload["ema_state_dict"]))
        ema.averaged.load_state_dict(init_payload["ema_state_dict"])
        ema.step = int(init_payload["train"]["ema_step"])  # the average goes on at its reached decay
        log(f"fine-tuning {method} from {init_record['path']} (step {init_record['global_step']})")

    def payload() -> dict[str, Any]:
        return {
            "method": method,
            "method_config": config.to_dict(),
            "inference": config.inference_settings(),
            "preprocess": store.settings.preprocess.to_dict(),
            "store_settings": store.settings.to_dict(),
            "normalizers": normalizers_state(samples.normalizers),
            "ema_state_dict": {k: v.detach().cpu() for k, v in ema.averaged.state_dict().items()},
            "model_state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "lr_scheduler": scheduler.state_dict(),
            "rng": {"generator": gen.get_state()},
            "data": {
                "path": str(Path(demos).resolve()),
                "hash": data_hash,
                "num_episodes": len(store),
                "num_steps": int(samples.steps["pose"].shape[0]),
                "num_samples": len(samples),
            },
            "init_from": init_record,
            "train": {
                "epoch": epoch,
                "epochs_target": epochs_target,
                "global_step": global_step,
                "ema_step": ema.step,
                "seed": seed,
                "device": dev,
                "batch_size": batch_size,
                "epoch_rows": epoch_rows,
                "wall_s": wall_before + time.perf_counter() - t_start,
                "torch": str(torch.__version__),
                "machine": f"{platform.machine()} {platform.system()} cpus={os.cpu_count()} threads={torch.get_num_threads()}",
            },
        }

    total_bar = None
    if show_progress:
        from tqdm import tqdm

        total_bar = tqdm(
            total=steps_per_epoch * epochs_target,
            initial=global_step,
            desc=f"{method}: training",
            unit="batch",
        )
    model.train()
    try:
        while epoch < epochs_target:
            perm = torch.randperm(len(samples), generator=gen)
            losses = []
            for b in range(steps_per_epoch):
                ids = perm[b * batch_size : (b + 1) * batch_size]
                obs, action = samples.batch(ids, dev)
                loss = model.compute_loss(obs, action, generator=gen)
                if not torch.isfinite(loss):
                    raise TrainingError(f"loss became {float(loss)} at step {global_step}")
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if config.train.grad_clip_norm is not None:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), config.train.grad_clip_norm)
                optimizer.step()
                scheduler.step()
                ema.update(model)
                losses.append(float(loss.detach()))
                global_step += 1
                if total_bar is not None:
                    total_bar.update(1)
                    total_bar.set_postfix(loss=f"{losses[-1]:.4f}", epoch=epoch + 1)
                if on_step is not None:
                    on_step(StepProgress(epoch=epoch + 1, epochs=epochs_target, step=global_step,
                                         steps_total=steps_per_epoch * epochs_target, loss=losses[-1]))  # fmt: skip
            epoch += 1
            epoch_rows.append(
                {
                    "epoch": float(epoch),
                    "global_step": float(global_step),
                    "loss": float(np.mean(losses)),
                    "lr": float(scheduler.get_last_lr()[0]),
                    "elapsed_s": wall_before + time.perf_counter() - t_start,
                }
            )
            if epoch % config.train.checkpoint_every_epochs == 0 or epoch == epochs_target:
                save_checkpoint(out, payload())
                write_loss_curve(out, epoch_rows, title=f"{config.label} on {Path(demos).name}")
            if on_epoch is not None:
                on_epoch(epoch, epoch_rows[-1]["loss"])
    finally:
        if total_bar is not None:
            total_bar.close()
    curve_csv, curve_png = write_loss_curve(out, epoch_rows, title=f"{config.label} on {Path(demos).name}")
    return TrainResult(
        out=out,
        method=method,
        epochs_done=epoch,
        global_step=global_step,
        epoch_losses=[r["loss"] for r in epoch_rows],
        data_hash=data_hash,
        wall_s=wall_before + time.perf_counter() - t_start,
        curve_csv=curve_csv,
        curve_png=curve_png,
        model=ema.averaged,
        normalizers=samples.normalizers,
        config=config,
    )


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
