"""Latent transition models and reward decoders (reference-facts §5). PyTorch default initialisation."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from metricrl.nets.encoders import FastSequential, max_norm


class Prediction(NamedTuple):
    mean: torch.Tensor            # mean after MaxNorm (if any); (B, F) or (E, B, F) for ensembles
    raw_mean: torch.Tensor        # mean before MaxNorm
    std: torch.Tensor | None      # None for deterministic models


def _trunk(in_dim: int, hidden: int) -> nn.Sequential:
    return FastSequential(nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True))


class TransitionModel(nn.Module):
    """Linear(F+|A|, 512) -> LN -> ReLU -> mu (and sigma = s_min + (s_max - s_min) sigmoid(.) if probabilistic).

    sigma parameterises the std directly. ``sample`` is mu_raw + sigma * eps followed by MaxNorm (reparameterised).
    """

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int = 512, probabilistic: bool = True,
                 sigma_min: float = 1e-4, sigma_max: float = 10.0, max_norm_p: float = 1.0,
                 max_norm_radius: float | None = None):
        super().__init__()
        self.probabilistic = probabilistic
        self.trunk = _trunk(feature_dim + action_dim, hidden_dim)
        self.fc_mu = nn.Linear(hidden_dim, feature_dim)
        self.fc_sigma = nn.Linear(hidden_dim, feature_dim) if probabilistic else None
        self.sigma_min, self.sigma_max = float(sigma_min), float(sigma_max)
        self.p, self.radius = float(max_norm_p), max_norm_radius

    def _norm(self, mu: torch.Tensor) -> torch.Tensor:
        return mu if self.radius is None else max_norm(mu, self.p, self.radius)

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> Prediction:
        h = self.trunk(torch.cat([z, a], dim=-1))
        mu = self.fc_mu(h)
        std = None
        if self.fc_sigma is not None:
            std = self.sigma_min + (self.sigma_max - self.sigma_min) * torch.sigmoid(self.fc_sigma(h))
        return Prediction(self._norm(mu), mu, std)

    def sample(self, pred: Prediction, generator: torch.Generator | None = None) -> torch.Tensor:
        if pred.std is None:
            return pred.mean
        return self._norm(pred.raw_mean + pred.std * _randn(pred.raw_mean, generator))

    @staticmethod
    def nll(pred: Prediction, target: torch.Tensor) -> torch.Tensor:
        """ZP loss: mean over batch and dims of 0.5((mu - t)/sigma)^2 + log sigma (sigma = 1: 0.5 MSE)."""
        if pred.std is None:
            return 0.5 * (pred.mean - target).pow(2).mean()
        return (0.5 * ((pred.mean - target) / pred.std).pow(2) + pred.std.log()).mean()

    @staticmethod
    def gaussian(pred: Prediction) -> tuple[torch.Tensor, torch.Tensor | None]:
        return pred.mean, pred.std


def _randn(like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """randn_like(like), from ``generator`` when given (isolated agents' own stream), else the global RNG."""
    if generator is None:
        return torch.randn_like(like)
    return torch.randn(like.shape, generator=generator, dtype=like.dtype, device=like.device)


class EnsembleTransitionModel(nn.Module):
    """E probabilistic (or deterministic) members in an nn.ModuleList. Predictions are stacked (E, B, F).

    ZP averages the members' NLLs; ``sample`` uses one uniformly drawn member (drawn on-device); the
    closed-form d_T uses the members' average mean and std.
    """

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int = 512, probabilistic: bool = True,
                 size: int = 5, **kw):
        super().__init__()
        self.members = nn.ModuleList(
            TransitionModel(feature_dim, action_dim, hidden_dim, probabilistic, **kw) for _ in range(size))
        self.probabilistic = probabilistic

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> Prediction:
        preds = [m(z, a) for m in self.members]
        std = torch.stack([p.std for p in preds]) if self.probabilistic else None
        return Prediction(torch.stack([p.mean for p in preds]), torch.stack([p.raw_mean for p in preds]), std)

    def sample(self, pred: Prediction, generator: torch.Generator | None = None) -> torch.Tensor:
        k = torch.randint(len(self.members), (1,), device=pred.mean.device, generator=generator)
        if pred.std is None:
            return pred.mean.index_select(0, k)[0]
        raw, std = pred.raw_mean.index_select(0, k)[0], pred.std.index_select(0, k)[0]
        return self.members[0]._norm(raw + std * _randn(raw, generator))

    @staticmethod
    def nll(pred: Prediction, target: torch.Tensor) -> torch.Tensor:
        return TransitionModel.nll(pred, target.unsqueeze(0))

    @staticmethod
    def gaussian(pred: Prediction) -> tuple[torch.Tensor, torch.Tensor | None]:
        return pred.mean.mean(0), None if pred.std is None else pred.std.mean(0)


def make_transition_model(kind: str, feature_dim: int, action_dim: int, hidden_dim: int = 512,
                          ensemble_size: int = 5, **kw) -> nn.Module:
    if kind == "deterministic":
        return TransitionModel(feature_dim, action_dim, hidden_dim, probabilistic=False, **kw)
    if kind == "probabilistic":
        return TransitionModel(feature_dim, action_dim, hidden_dim, probabilistic=True, **kw)
    if kind == "ensemble":
        return EnsembleTransitionModel(feature_dim, action_dim, hidden_dim, True, ensemble_size, **kw)
    raise ValueError(f"unknown transition model {kind!r}; valid: deterministic, probabilistic, ensemble")


class RewardDecoder(nn.Module):
    """Linear(in, 512) -> LN -> ReLU -> Linear(512, 1); input z_hat' (DBC family) or cat(z, a) (DeepMDP)."""

    def __init__(self, in_dim: int, hidden_dim: int = 512):
        super().__init__()
        self.net = FastSequential(_trunk(in_dim, hidden_dim), nn.Linear(hidden_dim, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)


class StateRewardVarianceDecoder(nn.Module):
    """RAP (§5.3): Linear(F, 512) -> LN -> ReLU -> Linear(512, 2) -> (mu_R, sigma_R in (1e-4, 1))."""

    def __init__(self, feature_dim: int, hidden_dim: int = 512, sigma_min: float = 1e-4, sigma_max: float = 1.0):
        super().__init__()
        self.net = FastSequential(_trunk(feature_dim, hidden_dim), nn.Linear(hidden_dim, 2))
        self.sigma_min, self.sigma_max = sigma_min, sigma_max

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.net(z)
        sigma = self.sigma_min + (self.sigma_max - self.sigma_min) * torch.sigmoid(out[:, 1])
        return out[:, 0], sigma

    @staticmethod
    def loss(mu: torch.Tensor, sigma: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """L_SR = 0.5 * mean[0.5((mu - r)/sigma)^2 + log sigma] (the reference's form; weighted by lambda_SR)."""
        return 0.5 * (0.5 * ((mu - r) / sigma).pow(2) + sigma.log()).mean()
