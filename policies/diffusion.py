"""The diffusion action head: noise schedule, noise-prediction loss, the one DDIM sampler every diffusion
method uses, and the conditional 1-D temporal U-Net (FiLM conditioning) that predicts the noise.
"""

from __future__ import annotations

import itertools
import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
PREDICTION_TYPES = ("epsilon", "sample")


def randn_like_on(x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Standard normal noise shaped like x, drawn on the generator's device (so a CPU generator seeds CUDA
    runs identically) and moved to x's device."""
    device = generator.device if generator is not None else x.device
    return torch.randn(x.shape, generator=generator, device=device, dtype=x.dtype).to(x.device)


# ---------------------------------------------------------------------------------------------- schedule


def make_betas(
    schedule: str, num_train_timesteps: int, beta_start: float = 1e-4, beta_end: float = 2e-2
) -> np.ndarray:
    """(K,) float64 variance schedule beta_1..beta_K (index 0 is diffusion step 1).

    ``squaredcos_cap_v2`` is Nichol & Dhariwal's cosine schedule as diffusers implements it
    (alpha_bar(t) = cos^2((t + 0.008) / 1.008 * pi / 2), beta capped at 0.999), the one diffusion_policy and
    DP3 train with; ``linear`` is DDPM's.
    """
    if num_train_timesteps < 1:
        raise ValueError(f"num_train_timesteps: expected >= 1, got {num_train_timesteps}")
    if schedule == "squaredcos_cap_v2":

        def alpha_bar(t: np.ndarray) -> np.ndarray:
            return np.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        t = np.arange(num_train_timesteps, dtype=np.float64)
        ratio = alpha_bar((t + 1) / num_train_timesteps) / alpha_bar(t / num_train_timesteps)
        return np.minimum(1.0 - ratio, 0.999)
    if schedule == "linear":
        return np.linspace(beta_start, beta_end, num_train_timesteps, dtype=np.float64)
    raise ValueError(f"schedule: expected one of {BETA_SCHEDULES}, got {schedule!r}")


@dataclass(frozen=True)
class NoiseSchedule:
    """alpha_bar_k = prod_{s<=k} (1 - beta_s); ``alphas_cumprod[k]`` belongs to training timestep k (0-based)."""

    betas: torch.Tensor  # (K,) float64
    alphas_cumprod: torch.Tensor  # (K,) float64

    @classmethod
    def create(cls, schedule: str, num_train_timesteps: int) -> NoiseSchedule:
        betas = torch.from_numpy(make_betas(schedule, num_train_timesteps))
        return cls(betas=betas, alphas_cumprod=torch.cumprod(1.0 - betas, dim=0))

    @property
    def num_train_timesteps(self) -> int:
        return int(self.betas.shape[0])

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """q(x_k | x_0): sqrt(ab_k) x0 + sqrt(1 - ab_k) eps, per batch element. x0 (B, ...), timesteps (B,)."""
        ab = self.alphas_cumprod.to(x0.device)[timesteps].to(x0.dtype)
        ab = ab.view(-1, *([1] * (x0.ndim - 1)))
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * noise


def diffusion_loss(
    model: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    schedule: NoiseSchedule,
    *,
    prediction_type: str = "epsilon",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """E ||target - model(x_k, k)||^2 with k uniform, eps ~ N(0, I); the target is eps (noise prediction,
    the paper's loss) or x0 (``sample``, DP3's setting). ``model(x_k, k)`` closes over the condition."""
    if prediction_type not in PREDICTION_TYPES:
        raise ValueError(f"prediction_type: expected one of {PREDICTION_TYPES}, got {prediction_type!r}")
    noise = randn_like_on(x0, generator)
    device = generator.device if generator is not None else x0.device
    k = torch.randint(0, schedule.num_train_timesteps, (x0.shape[0],), generator=generator, device=device)
    k = k.to(x0.device)
    prediction = model(schedule.add_noise(x0, noise, k), k)
    target = noise if prediction_type == "epsilon" else x0
    return F.mse_loss(prediction, target)


def ddim_timesteps(num_train_timesteps: int, num_inference_steps: int) -> np.ndarray:
    """Descending training timesteps DDIM visits: (0, r, 2r, ...)[::-1] with r = K // S (diffusers' 'leading')."""
    if not 1 <= num_inference_steps <= num_train_timesteps:
        raise ValueError(f"num_inference_steps: expected 1..{num_train_timesteps}, got {num_inference_steps}")
    ratio = num_train_timesteps // num_inference_steps
    return (np.arange(num_inference_steps) * ratio)[::-1].astype(np.int64)


@torch.no_grad()
def ddim_sample(
    model: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x_T: torch.Tensor,
    schedule: NoiseSchedule,
    *,
    num_inference_steps: int,
    eta: float = 0.0,
    prediction_type: str = "epsilon",
    clip_sample: float | None = 1.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """The one DDIM sampler (Song et al. 2021), as diffusers' DDIMScheduler with set_alpha_to_one=True.

    Each step: x0_hat = (x_k - sqrt(1 - ab_k) eps) / sqrt(ab_k) (optionally clipped to +-clip_sample),
    x_prev = sqrt(ab_prev) x0_hat + sqrt(1 - ab_prev - sigma^2) eps + sigma z, with
    sigma = eta sqrt((1 - ab_prev) / (1 - ab_k)) sqrt(1 - ab_k / ab_prev); after the last step ab_prev = 1.
    With eta = 0 this is the paper's eq. (2). ``model(x, k)`` returns eps or x0 per ``prediction_type``.
    """
    if prediction_type not in PREDICTION_TYPES:
        raise ValueError(f"prediction_type: expected one of {PREDICTION_TYPES}, got {prediction_type!r}")
    if eta < 0:
        raise ValueError(f"eta: expected >= 0, got {eta}")
    ab_all = schedule.alphas_cumprod.tolist()
    steps = ddim_timesteps(schedule.num_train_timesteps, num_inference_steps)
    ratio = schedule.num_train_timesteps // num_inference_steps
    x = x_T
    batch = x.shape[0]
    for t in steps.tolist():
        ab = ab_all[t]
        ab_prev = ab_all[t - ratio] if t - ratio >= 0 else 1.0
        out = model(x, torch.full((batch,), t, dtype=torch.long, device=x.device))
        if prediction_type == "epsilon":
            eps = out
            x0 = (x - math.sqrt(1.0 - ab) * eps) / math.sqrt(ab)
        else:
            x0 = out
            eps = (x - math.sqrt(ab) * x0) / math.sqrt(1.0 - ab)
        if clip_sample is not None:
            x0 = x0.clamp(-clip_sample, clip_sample)
        sigma = eta * math.sqrt((1.0 - ab_prev) / (1.0 - ab) * (1.0 - ab / ab_prev))
        x = math.sqrt(ab_prev) * x0 + math.sqrt(max(1.0 - ab_prev - sigma**2, 0.0)) * eps
        if sigma > 0:
            x = x + sigma * randn_like_on(x, generator)
    return x


# ---------------------------------------------------------------------------------------------- U-Net


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=k.device) * -(math.log(10000.0) / (half - 1)))
        arg = k.float()[:, None] * freq[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d, GroupNorm, Mish."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; between them FiLM from the condition: out = scale(c) * h + bias(c) per channel."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(c_in, c_out, kernel_size, n_groups),
                Conv1dBlock(c_out, c_out, kernel_size, n_groups),
            ]
        )
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.blocks[0](x)  # (B, C_out, T)
        scale, bias = self.cond_encoder(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.blocks[1](scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """diffusion_policy's temporal U-Net over the action chunk: input (B, T_p, D_a), diffusion step (B,),
    global condition (B, D_c) -> predicted noise (B, T_p, D_a). The time axis halves at each level but the last.
    """

    def __init__(
        self,
        *,
        action_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...] = (64, 128, 256),
        step_embed_dim: int = 64,
        kernel_size: int = 5,
        n_groups: int = 8,
    ) -> None:
        super().__init__()
        if any(d % n_groups for d in down_dims):
            raise ValueError(f"down_dims {down_dims} must be multiples of n_groups={n_groups}")
        self.step_encoder = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        c = step_embed_dim + cond_dim
        dims = [action_dim, *down_dims]
        in_out = list(itertools.pairwise(dims))

        def block(i: int, o: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(i, o, c, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for level, (d_in, d_out) in enumerate(in_out):
            last = level == len(in_out) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        block(d_in, d_out),
                        block(d_out, d_out),
                        nn.Conv1d(d_out, d_out, 3, 2, 1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        # As diffusion_policy: every up level upsamples (the finest skip is never concatenated).
        for d_in, d_out in reversed(in_out[1:]):
            self.up.append(
                nn.ModuleList(
                    [block(2 * d_out, d_in), block(d_in, d_in), nn.ConvTranspose1d(d_in, d_in, 4, 2, 1)]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )
        self.num_levels = len(down_dims)

    def min_horizon_multiple(self) -> int:
        return 2 ** (self.num_levels - 1)

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3:
            raise ValueError(f"x: expected (B, T_p, D_a), got {tuple(x.shape)}")
        if x.shape[1] % self.min_horizon_multiple():
            raise ValueError(f"T_p={x.shape[1]} must be a multiple of {self.min_horizon_multiple()}")
        c = torch.cat([self.step_encoder(k.expand(x.shape[0])), cond], dim=-1)
        h = x.transpose(1, 2)  # (B, D_a, T_p)
        skips = []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, c), c)
            skips.append(h)
            h = downsample(h)
        for res in self.mid:
            h = res(h, c)
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = upsample(res2(res1(h, c), c))
        return self.final(h).transpose(1, 2)


# ---------------------------------------------------------------------------------------------- policy model

# The denoiser's runtimes, fastest first: freeze_for_inference takes the first that agrees with eager torch.
# $STUDYAPP_DENOISER names where to start (e.g. "torchscript" to rule ONNX Runtime out, "eager" for none).
DENOISER_RUNTIMES = ("onnxruntime", "torchscript", "eager")


def _denoiser_choice() -> str:
    choice = os.environ.get("STUDYAPP_DENOISER", "onnxruntime")
    if choice not in DENOISER_RUNTIMES:
        raise ValueError(f"STUDYAPP_DENOISER: expected one of {DENOISER_RUNTIMES}, got {choice!r}")
    return choice


class DiffusionPolicyModel(nn.Module):
    """Observation encoder + noise predictor: o_t conditions the U-Net that denoises a (T_p, D_a) chunk of
    normalised actions. Shared by Ours, DP3 and DP-image; they differ only in configuration."""

    def __init__(
        self,
        *,
        obs_encoder: nn.Module,
        action_dim: int,
        horizon: int,
        beta_schedule: str,
        num_train_timesteps: int,
        num_inference_steps: int,
        prediction_type: str,
        clip_sample: float | None,
        eta: float,
        down_dims: tuple[int, ...],
        step_embed_dim: int,
        kernel_size: int,
        n_groups: int,
    ) -> None:
        super().__init__()
        if prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type: expected one of {PREDICTION_TYPES}, got {prediction_type!r}")
        self.obs_encoder = obs_encoder
        self.unet = ConditionalUnet1D(
            action_dim=action_dim,
            cond_dim=obs_encoder.out_dim,
            down_dims=tuple(down_dims),
            step_embed_dim=step_embed_dim,
            kernel_size=kernel_size,
            n_groups=n_groups,
        )
        self.schedule = NoiseSchedule.create(beta_schedule, num_train_timesteps)
        ddim_timesteps(num_train_timesteps, num_inference_steps)  # validates the pair now
        self.action_dim, self.horizon = action_dim, horizon
        self.num_inference_steps, self.prediction_type = num_inference_steps, prediction_type
        self.clip_sample, self.eta = clip_sample, eta
        self._frozen_unet: Callable[..., torch.Tensor] | None = None
        self._frozen_batch = 0
        self.inference_runtime = "eager"  # what samples: "eager", "torchscript" or "onnxruntime"

    def train(self, mode: bool = True) -> DiffusionPolicyModel:
        if mode:
            self._frozen_unet = None  # weights will change: a frozen copy would go stale
            self.inference_runtime = "eager"
        return super().train(mode)

    def freeze_for_inference(self, batch: int = 1, atol: float = 1e-4) -> bool:
        """A faster U-Net for (batch, T_p, D_a) inputs, used only if it agrees with the eager one within
        ``atol`` on random inputs; returns whether one is in use (``inference_runtime`` says which). On the
        CPU, ONNX Runtime (:mod:`policies.onnx_denoiser`: ~2x a frozen TorchScript graph per DDIM step),
        else (or where it is missing) TorchScript, traced and frozen (conv/GroupNorm folding, no Python
        dispatch per layer: ~1.5x eager). Call after the weights are final."""
        device = next(self.parameters()).device
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(batch, self.horizon, self.action_dim, generator=gen).to(device)
        k = torch.full((batch,), self.schedule.num_train_timesteps // 2, dtype=torch.long, device=device)
        cond = torch.randn(batch, self.obs_encoder.out_dim, generator=gen)
        cond = cond.to(device)
        self.eval()
        self._frozen_unet, self._frozen_batch, self.inference_runtime = None, batch, "eager"
        allowed = DENOISER_RUNTIMES[DENOISER_RUNTIMES.index(_denoiser_choice()) :]
        with torch.inference_mode():
            expected = self.unet(x, k, cond)
            for runtime, make in (("onnxruntime", self._onnx_unet), ("torchscript", self._torchscript_unet)):
                if runtime not in allowed or (runtime == "onnxruntime" and device.type != "cpu"):
                    continue
                net = make(x, k, cond)
                if net is not None and bool(torch.allclose(net(x, k, cond), expected, atol=atol)):
                    self._frozen_unet, self.inference_runtime = net, runtime
                    return True
        return False

    def _onnx_unet(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> Callable | None:
        from policies.onnx_denoiser import onnx_denoiser

        return onnx_denoiser(self.unet, (x, k, cond))

    def _torchscript_unet(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> Callable | None:
        with warnings.catch_warnings():
            # torch 2.13 marks TorchScript deprecated; when it goes, this returns None and sampling stays
            # eager (same results, ~1.5x slower per step).
            warnings.simplefilter("ignore", DeprecationWarning)
            try:
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                traced = torch.jit.trace(self.unet, (x, k, cond), check_trace=False)
                return torch.jit.optimize_for_inference(torch.jit.freeze(traced))
            except (AttributeError, RuntimeError):
                return None

    def _noise_net(self, batch: int) -> Callable[..., torch.Tensor]:
        if self._frozen_unet is not None and batch == self._frozen_batch and not self.training:
            return self._frozen_unet
        return self.unet

    def compute_loss(
        self, obs: dict[str, torch.Tensor], action: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """obs: (B, T_o, ...) tensors; action: (B, T_p, D_a) normalised."""
        cond = self.obs_encoder(obs)  # (B, D_c)
        return diffusion_loss(
            lambda x, k: self.unet(x, k, cond),
            action,
            self.schedule,
            prediction_type=self.prediction_type,
            generator=generator,
        )

    @torch.no_grad()
    def sample(
        self,
        obs: dict[str, torch.Tensor],
        generator: torch.Generator | None = None,
        timings_ms: dict[str, float] | None = None,
    ) -> torch.Tensor:
        """(B, T_p, D_a) normalised actions; the encoder runs once, the U-Net once per DDIM step.
        ``timings_ms``, if a dict, receives "encode" and "denoise" (wall-clock ms)."""
        t0 = time.perf_counter_ns()
        cond = self.obs_encoder(obs)
        t1 = time.perf_counter_ns()
        x_T = randn_like_on(
            torch.empty(cond.shape[0], self.horizon, self.action_dim, device=cond.device), generator
        )
        net = self._noise_net(cond.shape[0])
        out = ddim_sample(
            lambda x, k: net(x, k, cond),
            x_T,
            self.schedule,
            num_inference_steps=self.num_inference_steps,
            eta=self.eta,
            prediction_type=self.prediction_type,
            clip_sample=self.clip_sample,
            generator=generator,
        )
        if timings_ms is not None:
            timings_ms["encode"] = (t1 - t0) / 1e6
            timings_ms["denoise"] = (time.perf_counter_ns() - t1) / 1e6
        return out
