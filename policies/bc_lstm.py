"""BC-LSTM: robomimic's BC-RNN with a GMM head (Mandlekar et al. 2021) over this project's observations.

Training takes sequences of L steps and maximises the mixture's log-likelihood of every step's action;
run time steps the LSTM once per observation, carrying its state, and resets it every L steps as
robomimic's ``rnn_horizon`` does. One action per observation: T_p = T_a = 1.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

LSTMState = tuple[torch.Tensor, torch.Tensor]


class GMMHead(nn.Module):
    """Hidden state -> mixture of ``num_modes`` diagonal Gaussians over the (normalised) action.

    As robomimic: means through tanh, scales softplus + min_std, and at evaluation (``low_noise``) the
    scales collapse to 1e-4 so a sample is the chosen mode's mean up to negligible noise.
    """

    def __init__(self, hidden: int, action_dim: int, num_modes: int, min_std: float) -> None:
        super().__init__()
        self.action_dim, self.num_modes, self.min_std = action_dim, num_modes, min_std
        self.means = nn.Linear(hidden, num_modes * action_dim)
        self.scales = nn.Linear(hidden, num_modes * action_dim)
        self.logits = nn.Linear(hidden, num_modes)

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        shape = (*h.shape[:-1], self.num_modes, self.action_dim)
        means = torch.tanh(self.means(h)).view(shape)
        scales = (F.softplus(self.scales(h)) + self.min_std).view(shape)
        return means, scales, self.logits(h)

    @staticmethod
    def log_prob(
        means: torch.Tensor, scales: torch.Tensor, logits: torch.Tensor, x: torch.Tensor
    ) -> torch.Tensor:
        """log p(x) under the mixture. means/scales (..., M, D), logits (..., M), x (..., D) -> (...)."""
        comp = torch.distributions.Normal(means, scales).log_prob(x.unsqueeze(-2)).sum(-1)  # (..., M)
        return torch.logsumexp(comp + logits.log_softmax(-1), dim=-1)

    @staticmethod
    def sample(
        means: torch.Tensor, scales: torch.Tensor, logits: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        """One draw per leading index: a mode from the categorical, then its Gaussian. (..., D)."""
        device = generator.device if generator is not None else means.device
        flat_logits = logits.reshape(-1, logits.shape[-1])
        mode = torch.multinomial(flat_logits.softmax(-1).to(device), 1, generator=generator).to(means.device)
        m = means.reshape(-1, *means.shape[-2:])
        s = scales.reshape(-1, *scales.shape[-2:])
        idx = mode.view(-1, 1, 1).expand(-1, 1, m.shape[-1])
        mu, sd = m.gather(1, idx).squeeze(1), s.gather(1, idx).squeeze(1)
        z = torch.randn(mu.shape, generator=generator, device=device, dtype=mu.dtype).to(mu.device)
        return (mu + sd * z).view(*means.shape[:-2], means.shape[-1])


class BCLSTMModel(nn.Module):
    def __init__(
        self,
        *,
        obs_encoder: nn.Module,
        action_dim: int,
        hidden: int,
        num_layers: int,
        num_modes: int,
        min_std: float,
        seq_length: int,
        low_noise_eval: bool = True,
    ) -> None:
        super().__init__()
        if getattr(obs_encoder, "n_obs_steps", 1) != 1:
            raise ValueError("BC-LSTM encodes one observation per step: n_obs_steps must be 1")
        self.obs_encoder = obs_encoder
        self.lstm = nn.LSTM(obs_encoder.out_dim, hidden, num_layers=num_layers, batch_first=True)
        self.head = GMMHead(hidden, action_dim, num_modes, min_std)
        self.seq_length, self.low_noise_eval, self.action_dim = seq_length, low_noise_eval, action_dim

    def _encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """obs tensors (B, L, ...) -> (B, L, D_o): each step through the encoder as its own T_o = 1 window."""
        b, length = obs["pose"].shape[:2]
        flat = {k: v.reshape(b * length, 1, *v.shape[2:]) for k, v in obs.items()}
        return self.obs_encoder(flat).view(b, length, -1)

    def compute_loss(
        self, obs: dict[str, torch.Tensor], action: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """obs (B, L, ...), action (B, L, D_a) normalised -> mean negative log-likelihood."""
        del generator  # maximum likelihood draws nothing
        h, _ = self.lstm(self._encode(obs))
        means, scales, logits = self.head(h)
        return -GMMHead.log_prob(means, scales, logits, action).mean()

    def lstm_step(self, x: torch.Tensor, state: LSTMState | None) -> tuple[torch.Tensor, LSTMState]:
        """One time step of the stacked LSTM, written out (PyTorch's gate order i, f, g, o): for batch 1
        and one step the fused CPU kernel costs ~1 ms, this ~0.1 ms. x (B, D_o) -> top h (B, H), state."""
        b = x.shape[0]
        n, hidden = self.lstm.num_layers, self.lstm.hidden_size
        if state is None:
            zeros = x.new_zeros(n, b, hidden)
            state = (zeros, zeros)
        h_all, c_all = state
        hs, cs = [], []
        inp = x
        for layer in range(n):
            gates = F.linear(
                inp, getattr(self.lstm, f"weight_ih_l{layer}"), getattr(self.lstm, f"bias_ih_l{layer}")
            )
            gates = gates + F.linear(
                h_all[layer],
                getattr(self.lstm, f"weight_hh_l{layer}"),
                getattr(self.lstm, f"bias_hh_l{layer}"),
            )
            i, f, g, o = gates.chunk(4, dim=-1)
            c = torch.sigmoid(f) * c_all[layer] + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
            hs.append(h)
            cs.append(c)
            inp = h
        return inp, (torch.stack(hs), torch.stack(cs))

    @torch.no_grad()
    def step(
        self,
        obs: dict[str, torch.Tensor],
        state: LSTMState | None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, LSTMState]:
        """obs (B, 1, ...) -> one normalised action (B, D_a) and the new LSTM state."""
        h, state = self.lstm_step(self._encode(obs)[:, -1], state)
        means, scales, logits = self.head(h)
        if self.low_noise_eval:
            scales = torch.full_like(scales, 1e-4)
        return GMMHead.sample(means, scales, logits, generator), state
