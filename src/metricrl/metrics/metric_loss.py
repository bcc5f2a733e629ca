"""Metric loss (reference-facts §7.3-§7.5): pairs from one permutation, target, loss.

L_M = mean_i l( d_Psi(z_i, z2_pi(i)) , sg[c_R d_R(r_i, r_pi(i)) + c_T d_T(next_i, next_pi(i))] )

* z: online features with gradient; z2: z itself, or the EMA encoder's features (target trick).
* d_T: a closed form between the transition model's Gaussians (``next_std`` given, clamped to [0, C]),
  or ``"psi"``: d_Psi between next latents (MICo's EMA next latents, SimSR's sampled next latents,
  a deterministic model's means).
* loss: "mse", "huber", or RAP's "rap_huber": Huber((d_Psi - c_T d_T)^2, c_R d_R).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from metricrl.metrics.distances import get_distance, transition_distance

METRIC_LOSSES = ("mse", "huber", "rap_huber")


def sample_permutation(batch_size: int, device: torch.device | str = "cpu",
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """One random permutation of the batch, drawn on-device (global torch RNG unless a generator is given)."""
    return torch.randperm(batch_size, device=device, generator=generator)


@dataclass(frozen=True)
class MetricConfig:
    d_psi: str = "huber_mean"
    d_R: str = "huber"
    d_T: str = "L2_mean"
    loss: str = "mse"
    c_R: float = 1.0
    c_T: float = 0.99
    bound: float = float("inf")      # C: clamp of closed-form d_T
    beta: float = 0.1
    half_norm: bool = False

    def __post_init__(self):
        get_distance("psi", self.d_psi)
        get_distance("reward", self.d_R)
        if self.d_T != "psi":
            get_distance("transition", self.d_T)
        if self.loss not in METRIC_LOSSES:
            raise ValueError(f"unknown metric loss {self.loss!r}; valid: {METRIC_LOSSES}")


def metric_target(cfg: MetricConfig, reward: torch.Tensor, perm: torch.Tensor, *,
                  next_mean: torch.Tensor, next_std: torch.Tensor | None = None,
                  reward_var: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """-> (target per pair, d_R per pair, d_T per pair), all without gradient."""
    with torch.no_grad():
        var1 = var2 = None
        if reward_var is not None:
            var1, var2 = reward_var, reward_var[perm]
        d_r = get_distance("reward", cfg.d_R)(reward, reward[perm], var1=var1, var2=var2)
        if cfg.d_T == "psi":
            d_t = get_distance("psi", cfg.d_psi)(next_mean, next_mean[perm], beta=cfg.beta, half_norm=cfg.half_norm)
        else:
            s2 = None if next_std is None else next_std[perm]
            d_t = transition_distance(cfg.d_T, next_mean, next_mean[perm], next_std, s2, cfg.bound)
        if cfg.loss == "rap_huber":
            target = cfg.c_R * d_r
        else:
            target = cfg.c_R * d_r + cfg.c_T * d_t
    return target, d_r, d_t


def metric_loss(cfg: MetricConfig, z: torch.Tensor, z2: torch.Tensor, reward: torch.Tensor, perm: torch.Tensor, *,
                next_mean: torch.Tensor, next_std: torch.Tensor | None = None,
                reward_var: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Returns {"loss" (with grad), "d_psi", "target", "d_R", "d_T"} (the last four detached batch means)."""
    target, d_r, d_t = metric_target(cfg, reward, perm, next_mean=next_mean, next_std=next_std,
                                     reward_var=reward_var)
    d_psi = get_distance("psi", cfg.d_psi)(z, z2[perm], beta=cfg.beta, half_norm=cfg.half_norm)
    if d_psi.shape != target.shape:   # (B, 1) against (B,) would broadcast to a (B, B) loss without an error
        raise ValueError(f"d_psi={cfg.d_psi!r} returned shape {tuple(d_psi.shape)} for {len(z)} pairs; a psi distance "
                         "returns one value per row, shape (B,)")
    if cfg.loss == "mse":
        loss = (d_psi - target).pow(2).mean()
    elif cfg.loss == "huber":
        loss = F.smooth_l1_loss(d_psi, target)
    else:  # RAP (§7.5): Huber between (d_Psi - c_T d_T)^2 and c_R d_R
        loss = F.smooth_l1_loss((d_psi - cfg.c_T * d_t).pow(2), target)
    return {"loss": loss, "d_psi": d_psi.detach().mean(), "target": target.mean(), "d_R": d_r.mean(),
            "d_T": d_t.mean()}
