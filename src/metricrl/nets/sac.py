"""SAC actor (tanh-squashed Gaussian) and twin Q critic computed in one batched pass (reference-facts §3.1)."""

from __future__ import annotations

import math

import torch
from torch import nn

from metricrl.nets.encoders import FastSequential, weight_init


class Actor(nn.Module):
    """Actor trunk Linear(feat, H) -> ReLU -> Linear(H, H) -> ReLU -> Linear(H, 2|A|).

    log_std = lo + 0.5 (hi - lo)(tanh(raw) + 1). ``head`` is the actor's own encoder head (see encoders.py).
    """

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int, head: nn.Module,
                 log_std_min: float = -10.0, log_std_max: float = 2.0):
        super().__init__()
        self.head = head
        self.mlp = FastSequential(
            nn.Linear(feature_dim, hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, hidden_dim), nn.ReLU(inplace=True),
            nn.Linear(hidden_dim, 2 * action_dim),
        )
        self.mlp.apply(weight_init)
        self.action_dim = action_dim
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)

    def dist(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, raw = self.mlp(feat).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(raw) + 1.0)
        return mu, log_std

    def sample(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (tanh(mu), squashed sample pi, log_pi (B,))."""
        mu, pi, log_pi = self._sample(feat)
        return torch.tanh(mu), pi, log_pi

    def sample_pi(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (pi, log_pi): :meth:`sample` without the unused tanh(mu) (same values, same RNG draw)."""
        return self._sample(feat)[1:]

    def sample_action(self, feat: torch.Tensor) -> torch.Tensor:
        """-> pi only (acting): the same RNG draw and values as :meth:`sample`'s pi, without log_pi."""
        mu, log_std = self.dist(feat)
        return torch.tanh(mu + torch.randn_like(mu) * log_std.exp())

    def _sample(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mu, log_std = self.dist(feat)
        eps = torch.randn_like(mu)
        pi = mu + eps * log_std.exp()
        log_pi = (-0.5 * eps.pow(2) - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * self.action_dim
        pi = torch.tanh(pi)
        log_pi = log_pi - torch.log(torch.relu(1.0 - pi.pow(2)) + 1e-6).sum(-1)
        return mu, pi, log_pi


class TwinQ(nn.Module):
    """n Q-functions Linear(feat+|A|, H) -> ReLU -> Linear(H, H) -> ReLU -> Linear(H, 1), as stacked weights.

    ``forward(z, a)`` returns (n, B): all members in one pass (three batched matmuls).
    Each member is initialised like an nn.Linear stack with orthogonal weights and zero biases.
    """

    def __init__(self, in_dim: int, hidden_dim: int, n: int = 2):
        super().__init__()
        self.n, self.hidden_dim = n, hidden_dim
        self.w1 = nn.Parameter(torch.empty(n, in_dim, hidden_dim))
        self.b1 = nn.Parameter(torch.zeros(n, 1, hidden_dim))
        self.w2 = nn.Parameter(torch.empty(n, hidden_dim, hidden_dim))
        self.b2 = nn.Parameter(torch.zeros(n, 1, hidden_dim))
        self.w3 = nn.Parameter(torch.empty(n, hidden_dim, 1))
        self.b3 = nn.Parameter(torch.zeros(n, 1, 1))
        with torch.no_grad():
            for i in range(n):
                for w, shape in ((self.w1[i], (hidden_dim, in_dim)), (self.w2[i], (hidden_dim, hidden_dim)),
                                 (self.w3[i], (1, hidden_dim))):
                    tmp = torch.empty(shape)
                    nn.init.orthogonal_(tmp)
                    w.copy_(tmp.t())

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.cat([z, a], dim=-1)
        # in-place ReLUs: baddbmm backward needs its inputs, not its outputs (same values). The first layer as
        # a batched matmul on the expanded input gives (n, B, H) directly: no transposed copies either way
        h = torch.relu_(torch.baddbmm(self.b1, x.expand(self.n, *x.shape), self.w1))   # (n, B, H)
        h = torch.relu_(torch.baddbmm(self.b2, h, self.w2))
        return torch.baddbmm(self.b3, h, self.w3).squeeze(-1)               # (n, B)
