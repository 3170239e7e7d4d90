"""BC-LSTM: the GMM head's likelihood and sampling, and the unrolled LSTM step."""

from __future__ import annotations

import torch

from policies.bc_lstm import BCLSTMModel, GMMHead
from policies.encoders import ObservationEncoder

torch.set_num_threads(1)


def _model(hidden: int = 12) -> BCLSTMModel:
    torch.manual_seed(0)
    enc = ObservationEncoder(
        encoder="pointnet", encoder_kwargs={"channels": (8,), "out_dim": 6}, n_obs_steps=1, pose_out=4
    )
    return BCLSTMModel(
        obs_encoder=enc, action_dim=3, hidden=hidden, num_layers=2, num_modes=4, min_std=1e-4, seq_length=5
    )


def test_gmm_log_prob_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    means = torch.randn(6, 4, 3, generator=g)
    scales = torch.rand(6, 4, 3, generator=g) + 0.1
    logits = torch.randn(6, 4, generator=g)
    x = torch.randn(6, 3, generator=g)
    ref = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=logits),
        torch.distributions.Independent(torch.distributions.Normal(means, scales), 1),
    ).log_prob(x)
    torch.testing.assert_close(GMMHead.log_prob(means, scales, logits, x), ref)


def test_low_noise_samples_pick_a_mode_by_its_weight() -> None:
    means = torch.tensor([[[0.5, -0.5], [-0.8, 0.2]]]).expand(4000, 2, 2)
    scales = torch.full_like(means, 1e-4)
    logits = torch.log(torch.tensor([[0.8, 0.2]])).expand(4000, 2)
    draws = GMMHead.sample(means, scales, logits, torch.Generator().manual_seed(1))
    first = (draws - torch.tensor([0.5, -0.5])).norm(dim=-1) < 1e-2
    second = (draws - torch.tensor([-0.8, 0.2])).norm(dim=-1) < 1e-2
    assert bool((first | second).all())
    assert 0.76 < first.float().mean().item() < 0.84


def test_unrolled_step_equals_the_fused_lstm() -> None:
    model = _model().eval()
    x = torch.randn(3, 7, model.lstm.input_size, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        full, (h_n, c_n) = model.lstm(x)
        state = None
        for t in range(7):
            top, state = model.lstm_step(x[:, t], state)
            torch.testing.assert_close(top, full[:, t], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(state[0], h_n, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(state[1], c_n, rtol=1e-5, atol=1e-6)


def test_loss_is_a_likelihood_over_the_sequence() -> None:
    model = _model()
    g = torch.Generator().manual_seed(3)
    obs = {"points": torch.randn(2, 5, 16, 3, generator=g), "pose": torch.randn(2, 5, 9, generator=g)}
    action = torch.rand(2, 5, 3, generator=g) * 2 - 1
    loss = model.compute_loss(obs, action)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in model.lstm.parameters())
    # an action far outside every mode (means are tanh-bounded) is less likely
    assert model.compute_loss(obs, action + 5.0).item() > loss.item()
