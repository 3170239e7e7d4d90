"""Diff-MPC: a garment-dynamics diffusion model in a compact learned point-cloud latent, planned through by
the cross-entropy method (:mod:`policies.mpc`). The paper's model-based baseline (Kotsovolis et al. 2025),
with its one-hot actions replaced by the end-effector action features every method uses.

The representation. Each cropped cloud (the same observation every method sees) is encoded by DP3's point
encoder into ``latent_dim`` numbers, layer-normalised (no affine) so the latent lives on a fixed-scale
sphere the diffusion model can be clipped to. The latent is made to *mean* the garment and the arm by three
training signals on the encoder: reconstructing the cloud (Chamfer distance of a decoded point set), the
simulator's dressing ratio now, and the ratio two seconds later under the data's policy (a value), plus the
probability of invalid garment-body contact within the next few steps. Why a learned latent and not the
points: a diffusion model over 512 x 3 coordinates per predicted step would not fit a 15 Hz planning budget
on two CPU cores; 32 numbers do, at tens of candidate sequences times a few steps times a few DDIM steps.

The dynamics. A residual MLP with FiLM conditioning predicts the noise of the next latent's change
(z_{t+1} - z_t, divided by a running scale) given z_t, the measured end-effector pose and the commanded
target, trained with the standard noise-prediction loss on *detached* latents (the encoder is shaped by
the reconstruction and signal heads only, so the dynamics loss cannot collapse the latent) and sampled with
the shared DDIM sampler. Rolling out: z_{k+1} = norm(z_k + scale * sample), and the next measured pose is
taken to be the commanded target (the arm tracks 1.5 cm steps within one period).

The cost (in :class:`policies.mpc.CEMPlanner`): predicted progress and value at the horizon against the
summed contact probability and the effort. The first planned target is executed; planning repeats every
control step (T_a = 1). The safety supervisor, stall detection and step cap are the runner's, as for every
method.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from policies.diffusion import NoiseSchedule, SinusoidalPosEmb, ddim_sample, diffusion_loss, randn_like_on
from policies.encoders import PointNetEncoder, PoseEncoder
from policies.mpc import Prediction
from policies.preprocess import pose_to_vec9

VALUE_HORIZON_STEPS = 30  # the value head predicts the dressing ratio this many control steps ahead (2 s)
CONTACT_HORIZON_STEPS = 5  # the contact head predicts invalid contact within this many steps
SIGNALS = ("progress", "value", "contact")


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric mean squared Chamfer distance between point sets a (B, N, 3) and b (B, M, 3)."""
    d = torch.cdist(a, b).square()
    return d.min(dim=2).values.mean() + d.min(dim=1).values.mean()


def signal_targets(
    progress: np.ndarray, invalid_contact: np.ndarray, *, final_ratio: float, ended_in_contact: bool
) -> dict[str, np.ndarray]:
    """Per-step training targets of one episode from its recorded signals (observed at each step) and
    its outcome (what followed the last step): ``progress`` now, ``value`` the ratio
    VALUE_HORIZON_STEPS later (the end's ratio past the end), ``contact`` 1 if invalid contact is seen
    within CONTACT_HORIZON_STEPS (the episode's end counts when it ended in contact)."""
    n = int(progress.shape[0])
    ratio = np.append(np.asarray(progress, dtype=np.float32), np.float32(final_ratio))  # (n + 1,)
    contact = np.append(np.asarray(invalid_contact, dtype=np.float32) > 0.5, bool(ended_in_contact))
    t = np.arange(n)
    value = ratio[np.minimum(t + VALUE_HORIZON_STEPS, n)]
    soon = np.array([contact[i + 1 : i + 1 + CONTACT_HORIZON_STEPS].any() for i in range(n)])
    return {
        "progress": ratio[:n],
        "value": value.astype(np.float32),
        "contact": soon.astype(np.float32),
    }


class _FiLMBlock(nn.Module):
    def __init__(self, width: int, cond_dim: int, step_dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.fc1, self.fc2 = nn.Linear(width, width), nn.Linear(width, width)
        # FiLM from [condition, step]: split so the condition's part is computed once per transition
        self.film_cond = nn.Linear(cond_dim, 2 * width)
        self.film_step = nn.Linear(step_dim, 2 * width, bias=False)

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        scale, shift = film.chunk(2, dim=-1)
        h = self.fc1(F.silu(self.norm(x))) * (1.0 + scale) + shift
        return x + self.fc2(F.silu(h))


class LatentDenoiser(nn.Module):
    """eps_theta(x_k, k, c): residual MLP over the latent change, FiLM-conditioned on the step embedding and
    the condition c. :meth:`condition` precomputes c's share of every FiLM (once per sampled transition)."""

    def __init__(self, *, x_dim: int, cond_dim: int, width: int, depth: int, step_embed_dim: int) -> None:
        super().__init__()
        self.step = nn.Sequential(
            SinusoidalPosEmb(step_embed_dim), nn.Linear(step_embed_dim, 2 * step_embed_dim), nn.SiLU()
        )
        self.inp = nn.Linear(x_dim, width)
        self.blocks = nn.ModuleList([_FiLMBlock(width, cond_dim, 2 * step_embed_dim) for _ in range(depth)])
        self.out = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, x_dim))

    def condition(self, cond: torch.Tensor) -> list[torch.Tensor]:
        return [block.film_cond(cond) for block in self.blocks]

    def forward(
        self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor | list[torch.Tensor]
    ) -> torch.Tensor:
        films = self.condition(cond) if isinstance(cond, torch.Tensor) else cond
        s = self.step(k)
        h = self.inp(x)
        for block, film in zip(self.blocks, films, strict=True):
            h = block(h, film + block.film_step(s))
        return self.out(h)


class GarmentDynamicsModel(nn.Module):
    """Encoder + decoder + signal heads + latent dynamics denoiser (see the module docstring).

    Training inputs, from :func:`policies.train.build_samples`: ``obs`` with (B, 2, ...) tensors for steps t
    and t+1 (``points``, ``pose`` and the signals ``progress``, ``value``, ``contact``) and ``action``
    (B, 1, 9), the normalised target commanded at t.
    """

    def __init__(
        self,
        *,
        encoder_kwargs: dict[str, Any],
        pose_dim: int,
        action_dim: int,
        latent_dim: int,
        width: int,
        depth: int,
        decoder_points: int,
        step_embed_dim: int,
        beta_schedule: str,
        num_train_timesteps: int,
        num_inference_steps: int,
        prediction_type: str,
        clip_sample: float | None,
        w_reconstruction: float = 1.0,
        w_signals: float = 1.0,
        w_dynamics: float = 1.0,
    ) -> None:
        super().__init__()
        self.latent_dim, self.decoder_points = latent_dim, decoder_points
        self.encoder = PointNetEncoder(**{**encoder_kwargs, "out_dim": latent_dim})
        self.decoder = nn.Sequential(
            nn.Linear(latent_dim, 256),
            nn.SiLU(),
            nn.Linear(256, 512),
            nn.SiLU(),
            nn.Linear(512, decoder_points * 3),
        )
        self.pose = PoseEncoder(pose_dim=pose_dim, out_dim=64)
        self.heads = nn.Sequential(nn.Linear(latent_dim + 64, 128), nn.SiLU(), nn.Linear(128, len(SIGNALS)))
        self.denoiser = LatentDenoiser(
            x_dim=latent_dim,
            cond_dim=latent_dim + pose_dim + action_dim,
            width=width,
            depth=depth,
            step_embed_dim=step_embed_dim,
        )
        self.schedule = NoiseSchedule.create(beta_schedule, num_train_timesteps)
        self.num_inference_steps, self.prediction_type, self.clip_sample = (
            num_inference_steps,
            prediction_type,
            clip_sample,
        )
        self.weights = (w_reconstruction, w_signals, w_dynamics)
        # Running std of the latent change, per dimension (a BatchNorm-style statistic; frozen in eval).
        self.register_buffer("delta_scale", torch.ones(latent_dim))
        self.register_buffer("delta_scale_ready", torch.zeros((), dtype=torch.bool))

    # ---- pieces
    def encode(self, points: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) normalised cloud -> (B, latent_dim) latent on the unit-variance sphere."""
        return F.layer_norm(self.encoder({"points": points}), (self.latent_dim,))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z).view(z.shape[0], self.decoder_points, 3)

    def signal_heads(self, z: torch.Tensor, pose: torch.Tensor) -> dict[str, torch.Tensor]:
        """Raw head outputs: progress and value as ratios (sigmoid), contact as a logit."""
        out = self.heads(torch.cat([z, self.pose(pose)], dim=-1))
        return {
            "progress": torch.sigmoid(out[..., 0]),
            "value": torch.sigmoid(out[..., 1]),
            "contact": out[..., 2],
        }

    def _cond(self, z: torch.Tensor, pose: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.cat([z, pose, action], dim=-1)

    # ---- training
    def compute_loss(
        self, obs: dict[str, torch.Tensor], action: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        points, pose = obs["points"], obs["pose"]  # (B, 2, N, 3), (B, 2, 9)
        b = points.shape[0]
        z = self.encode(points.reshape(b * 2, *points.shape[2:])).view(b, 2, -1)
        # both observations (t and t+1) teach the signal heads; reconstruction of t suffices (Chamfer's
        # dense distance matrix is most of a batch's cost)
        flat_z, flat_pose = z.reshape(b * 2, -1), pose.reshape(b * 2, -1)
        recon = chamfer(self.decode(z[:, 0]), points[:, 0])
        heads = self.signal_heads(flat_z, flat_pose)
        signals = (
            F.mse_loss(heads["progress"], obs["progress"].reshape(-1))
            + F.mse_loss(heads["value"], obs["value"].reshape(-1))
            + F.binary_cross_entropy_with_logits(heads["contact"], obs["contact"].reshape(-1))
        )
        z_t, z_next = z[:, 0].detach(), z[:, 1].detach()
        delta = z_next - z_t
        if self.training:
            with torch.no_grad():
                std = delta.std(dim=0).clamp_min(1e-3)
                if not bool(self.delta_scale_ready):
                    self.delta_scale.copy_(std)
                    self.delta_scale_ready.fill_(True)
                else:
                    self.delta_scale.mul_(0.99).add_(std, alpha=0.01)
        cond = self._cond(z_t, pose[:, 0], action[:, 0])
        dynamics = diffusion_loss(
            lambda x, k: self.denoiser(x, k, cond),
            delta / self.delta_scale,
            self.schedule,
            prediction_type=self.prediction_type,
            generator=generator,
        )
        w_r, w_s, w_d = self.weights
        return w_r * recon + w_s * signals + w_d * dynamics

    # ---- prediction
    @torch.no_grad()
    def step(
        self,
        z: torch.Tensor,
        pose: torch.Tensor,
        action: torch.Tensor,
        generator: torch.Generator | None,
        x_T: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """One sampled transition: latent (K, D), normalised pose (K, 9) and action (K, 9) -> next latent.
        ``x_T`` (K or 1, D): the initial noise (drawn here if not given)."""
        films = self.denoiser.condition(self._cond(z, pose, action))
        x_T = randn_like_on(z, generator) if x_T is None else x_T.expand_as(z)
        delta = ddim_sample(
            lambda x, k: self.denoiser(x, k, films),
            x_T,
            self.schedule,
            num_inference_steps=self.num_inference_steps,
            prediction_type=self.prediction_type,
            clip_sample=self.clip_sample,
            generator=generator,
        )
        return F.layer_norm(z + delta * self.delta_scale, (self.latent_dim,))


@dataclass
class LatentWorldModel:
    """:class:`policies.mpc.WorldModel` over one observation: rolls K candidate target sequences through
    :meth:`GarmentDynamicsModel.step`, reading progress, value and contact off the heads."""

    model: GarmentDynamicsModel
    z0: torch.Tensor  # (1, D)
    normalize_pose: Any  # (..., 9) physical -> normalised, ee-pose normaliser
    normalize_action: Any  # (..., 9) physical -> normalised, action normaliser
    generator: torch.Generator | None = None

    @torch.no_grad()
    def rollout(self, T_base_tcp: np.ndarray, targets: np.ndarray) -> Prediction:
        k, h = targets.shape[:2]
        vec = pose_to_vec9(targets).astype(np.float32)  # (K, H, 9)
        actions = torch.from_numpy(self.normalize_action(vec))
        poses_next = torch.from_numpy(self.normalize_pose(vec))  # the arm reaches each target in one step
        pose = torch.from_numpy(self.normalize_pose(pose_to_vec9(T_base_tcp).astype(np.float32)))
        pose = pose.expand(k, -1)
        z = self.z0.expand(k, -1)
        contact = []
        for i in range(h):
            # common random numbers: every candidate's transition starts from the same noise, so their
            # costs differ by their actions, not by their draws
            x_T = randn_like_on(self.z0, self.generator)
            z = self.model.step(z, pose, actions[:, i], self.generator, x_T=x_T)
            pose = poses_next[:, i]
            heads = self.model.signal_heads(z, pose)  # the last step's heads also score the horizon
            contact.append(torch.sigmoid(heads["contact"]))
        return Prediction(
            progress=heads["progress"].numpy().astype(np.float64),
            value=heads["value"].numpy().astype(np.float64),
            contact=torch.stack(contact, dim=1).numpy().astype(np.float64),
        )


__all__ = [
    "CONTACT_HORIZON_STEPS",
    "VALUE_HORIZON_STEPS",
    "GarmentDynamicsModel",
    "LatentDenoiser",
    "LatentWorldModel",
    "chamfer",
    "signal_targets",
]
