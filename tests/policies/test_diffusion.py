"""The noise schedule, the loss and the one DDIM sampler against closed forms; the U-Net's contract."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from policies.diffusion import (
    ConditionalUnet1D,
    NoiseSchedule,
    ddim_sample,
    ddim_timesteps,
    diffusion_loss,
    make_betas,
)

torch.set_num_threads(1)


def test_linear_schedule_by_hand() -> None:
    betas = make_betas("linear", 3, beta_start=0.1, beta_end=0.3)
    np.testing.assert_allclose(betas, [0.1, 0.2, 0.3])
    sched = NoiseSchedule.create("linear", 3)
    betas = make_betas("linear", 3)  # defaults 1e-4 .. 2e-2
    expected = [
        (1 - betas[0]),
        (1 - betas[0]) * (1 - betas[1]),
        (1 - betas[0]) * (1 - betas[1]) * (1 - betas[2]),
    ]
    np.testing.assert_allclose(sched.alphas_cumprod.numpy(), expected, rtol=1e-14)


def test_cosine_schedule_telescopes_to_alpha_bar() -> None:
    # prod (alpha_bar(t+1)/alpha_bar(t)) = alpha_bar((k+1)/K) / alpha_bar(0) wherever beta is not capped
    K = 100
    sched = NoiseSchedule.create("squaredcos_cap_v2", K)

    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    betas = sched.betas.numpy()
    uncapped = np.nonzero(betas < 0.999)[0]
    assert uncapped.size == K - 1 and betas[-1] == pytest.approx(0.999)  # only the last step hits the cap
    for k in (0, 10, 50, 98):
        assert sched.alphas_cumprod[k].item() == pytest.approx(
            alpha_bar((k + 1) / K) / alpha_bar(0.0), rel=1e-10
        )
    assert np.all(np.diff(sched.alphas_cumprod.numpy()) < 0)


def test_ddim_timesteps_are_diffusers_leading_spacing() -> None:
    np.testing.assert_array_equal(ddim_timesteps(100, 10), [90, 80, 70, 60, 50, 40, 30, 20, 10, 0])
    np.testing.assert_array_equal(ddim_timesteps(10, 3), [6, 3, 0])
    with pytest.raises(ValueError, match="num_inference_steps"):
        ddim_timesteps(10, 11)


def _point_mass_predictor(sched: NoiseSchedule, x0_star: torch.Tensor, prediction_type: str):
    """The exact denoiser when the data is the single point x0*: eps = (x_k - sqrt(ab) x0*) / sqrt(1 - ab)."""

    def model(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        ab = sched.alphas_cumprod[k].to(x.dtype).view(-1, *([1] * (x.ndim - 1)))
        if prediction_type == "sample":
            return x0_star.expand_as(x)
        return (x - ab.sqrt() * x0_star) / (1 - ab).sqrt()

    return model


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
@pytest.mark.parametrize("steps", [1, 4, 10])
def test_ddim_with_the_exact_denoiser_lands_on_the_data(prediction_type: str, steps: int) -> None:
    sched = NoiseSchedule.create("squaredcos_cap_v2", 100)
    gen = torch.Generator().manual_seed(0)
    x0_star = torch.rand(1, 8, 9, generator=gen, dtype=torch.float64) * 1.6 - 0.8
    x_T = torch.randn(3, 8, 9, generator=gen, dtype=torch.float64)
    model = _point_mass_predictor(sched, x0_star, prediction_type)
    out = ddim_sample(
        model, x_T, sched, num_inference_steps=steps, prediction_type=prediction_type, clip_sample=None
    )
    torch.testing.assert_close(out, x0_star.expand_as(out), rtol=0, atol=1e-9)


def test_ddim_eta0_intermediate_states_follow_the_closed_form() -> None:
    # With eta = 0 and the exact denoiser, the implied eps stays the initial one, so after the step to
    # timestep p the state is sqrt(ab_p) x0* + sqrt(1 - ab_p) eps_T: check it after a partial run.
    sched = NoiseSchedule.create("linear", 50)
    gen = torch.Generator().manual_seed(1)
    x0_star = torch.randn(1, 4, 2, generator=gen, dtype=torch.float64)
    x_T = torch.randn(1, 4, 2, generator=gen, dtype=torch.float64)
    seen = []
    base = _point_mass_predictor(sched, x0_star, "epsilon")

    def model(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        seen.append((int(k[0]), x.clone()))
        return base(x, k)

    ddim_sample(model, x_T, sched, num_inference_steps=5, clip_sample=None)
    ab_T = sched.alphas_cumprod[seen[0][0]]
    eps_T = (x_T - ab_T.sqrt() * x0_star) / (1 - ab_T).sqrt()
    for k, x in seen[1:]:
        ab = sched.alphas_cumprod[k]
        torch.testing.assert_close(x, ab.sqrt() * x0_star + (1 - ab).sqrt() * eps_T, rtol=0, atol=1e-10)


def test_stochastic_ddim_also_lands_on_a_point_mass() -> None:
    # The last step (to ab = 1) draws no noise, so this holds for any sigma: the steps are checked below.
    sched = NoiseSchedule.create("squaredcos_cap_v2", 100)
    x0_star = torch.full((1, 8, 3), 0.3, dtype=torch.float64)
    x_T = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    model = _point_mass_predictor(sched, x0_star, "epsilon")
    out = ddim_sample(
        model, x_T, sched, num_inference_steps=10, eta=1.0, generator=torch.Generator().manual_seed(3)
    )
    torch.testing.assert_close(out, x0_star.expand_as(out), rtol=0, atol=1e-9)


def _gaussian_data_predictor(sched: NoiseSchedule, mean: float, std: float):
    """The exact eps-denoiser when the data is N(mean, std^2) per element: E[eps | x_k], in closed form."""

    def model(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        ab = sched.alphas_cumprod[k].to(x.dtype).view(-1, *([1] * (x.ndim - 1)))
        return (1 - ab).sqrt() * (x - ab.sqrt() * mean) / (ab * std**2 + 1 - ab)

    return model


def _corr(a: torch.Tensor, b: torch.Tensor) -> float:
    return torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1].item()


@pytest.mark.parametrize("eta", [1.0, 0.5])
def test_stochastic_ddim_steps_have_the_forward_posteriors_variance(eta: float) -> None:
    # For the point mass x0*, the forward process's posterior q(x_s | x_t, x0*) (Bayes, skipping to s < t) is
    # N(mu_post, v_post) with mu_post = (sqrt(ab_s) (1 - a) x0* + sqrt(a) (1 - ab_s) x_t) / (1 - ab_t),
    # v_post = (1 - ab_s) (1 - a) / (1 - ab_t), a = ab_t / ab_s. DDIM's sigma is eta sqrt(v_post) (Song et
    # al., eq. 16): eta = 1 is that posterior exactly; any eta keeps the marginal q(x_s | x0*). Checked on
    # 4096 seeded samples per step (a 3 % tolerance on variances is > 6 standard errors).
    sched = NoiseSchedule.create("squaredcos_cap_v2", 100)
    gen = torch.Generator().manual_seed(6)
    x0_star = torch.rand(1, 8, 3, generator=gen, dtype=torch.float64) - 0.5
    x_T = torch.randn(4096, 8, 3, generator=gen, dtype=torch.float64)
    base = _point_mass_predictor(sched, x0_star, "epsilon")
    seen: list[tuple[int, torch.Tensor]] = []

    def model(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        seen.append((int(k[0]), x.clone()))
        return base(x, k)

    ddim_sample(model, x_T, sched, num_inference_steps=10, eta=eta, clip_sample=None, generator=gen)
    assert len(seen) == 10
    for (t, x_t), (s, x_s) in itertools.pairwise(seen):
        ab_t, ab_s = sched.alphas_cumprod[t].item(), sched.alphas_cumprod[s].item()
        a = ab_t / ab_s
        v_post = (1 - ab_s) * (1 - a) / (1 - ab_t)
        mu_post = (math.sqrt(ab_s) * (1 - a) * x0_star + math.sqrt(a) * (1 - ab_s) * x_t) / (1 - ab_t)
        eps_t = (x_t - math.sqrt(ab_t) * x0_star) / math.sqrt(1 - ab_t)
        # the marginal q(x_s | x0*) = N(sqrt(ab_s) x0*, 1 - ab_s) is kept, whatever eta
        marginal = (x_s - math.sqrt(ab_s) * x0_star).var().item()
        assert marginal == pytest.approx(1 - ab_s, rel=0.03), (t, s)
        # of which sigma^2 = eta^2 v_post is fresh noise, uncorrelated with where the step started
        fresh = x_s - math.sqrt(ab_s) * x0_star - math.sqrt(1 - ab_s - eta**2 * v_post) * eps_t
        assert fresh.var().item() == pytest.approx(eta**2 * v_post, rel=0.03), (t, s)
        assert abs(_corr(fresh, eps_t)) < 0.02, (t, s)
        if eta == 1.0:  # and the step is the forward posterior itself
            resid = x_s - mu_post
            assert resid.var().item() == pytest.approx(v_post, rel=0.03), (t, s)
            assert abs(_corr(resid, x_t)) < 0.02, (t, s)


def test_stochastic_ddim_is_seeded_by_its_generator_alone() -> None:
    # Gaussian data (not a point mass), so the injected noise reaches the output.
    sched = NoiseSchedule.create("squaredcos_cap_v2", 100)
    model = _gaussian_data_predictor(sched, mean=0.2, std=0.3)
    x_T = torch.randn(4, 8, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    global_seeds = itertools.count(1000)

    def sample(seed: int, eta: float = 1.0) -> torch.Tensor:
        torch.manual_seed(
            next(global_seeds)
        )  # the global RNG differs every call: only the generator may matter
        return ddim_sample(
            model,
            x_T,
            sched,
            num_inference_steps=10,
            eta=eta,
            clip_sample=None,
            generator=torch.Generator().manual_seed(seed),
        )

    first = sample(3)
    torch.testing.assert_close(sample(3), first, rtol=0, atol=0)  # same seed, same draw
    other = sample(4)
    assert (other - first).abs().max().item() > 0.05  # another seed, another draw
    deterministic = sample(3, eta=0.0)
    torch.testing.assert_close(sample(4, eta=0.0), deterministic, rtol=0, atol=0)  # eta = 0 draws nothing
    assert (first - deterministic).abs().max().item() > 0.05


def test_clipping_bounds_the_prediction() -> None:
    sched = NoiseSchedule.create("squaredcos_cap_v2", 100)
    far = torch.full((1, 8, 2), 5.0, dtype=torch.float64)
    out = ddim_sample(
        _point_mass_predictor(sched, far, "sample"),
        torch.zeros(1, 8, 2, dtype=torch.float64),
        sched,
        num_inference_steps=10,
        prediction_type="sample",
        clip_sample=1.0,
    )
    torch.testing.assert_close(out, torch.ones_like(out), rtol=0, atol=1e-12)


def test_loss_is_zero_for_the_exact_denoiser_and_not_otherwise() -> None:
    sched = NoiseSchedule.create("squaredcos_cap_v2", 100)
    x0 = torch.rand(16, 8, 9, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    for prediction_type in ("epsilon", "sample"):
        exact = diffusion_loss(
            _point_mass_predictor(sched, x0, prediction_type),
            x0,
            sched,
            prediction_type=prediction_type,
            generator=torch.Generator().manual_seed(5),
        )
        assert exact.item() < 1e-18
    wrong = diffusion_loss(
        lambda x, k: torch.zeros_like(x), x0, sched, generator=torch.Generator().manual_seed(5)
    )
    assert wrong.item() == pytest.approx(1.0, abs=0.15)  # E||eps||^2 per element = 1


def test_unet_shapes_conditioning_and_frozen_copy() -> None:
    torch.manual_seed(0)
    net = ConditionalUnet1D(
        action_dim=9, cond_dim=12, down_dims=(16, 32, 64), step_embed_dim=16, n_groups=4
    ).eval()
    x = torch.randn(2, 8, 9)
    k = torch.tensor([3, 50])
    c = torch.randn(2, 12)
    with torch.no_grad():
        y = net(x, k, c)
        assert y.shape == x.shape
        assert not torch.allclose(y, net(x, k, c + 1.0))  # FiLM conditioning reaches the output
        assert not torch.allclose(y, net(x, torch.tensor([4, 51]), c))  # and so does the diffusion step
    with pytest.raises(ValueError, match="multiple of 4"):
        net(torch.randn(2, 6, 9), k, c)
