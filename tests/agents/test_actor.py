"""The actor's sampling paths agree: acting draws the same action as the update's reparameterised sample."""

import math

import torch

from metricrl.nets.encoders import StateEncoder
from metricrl.nets.sac import Actor


def test_sample_action_is_samples_pi_with_the_same_rng_draw():
    torch.manual_seed(0)
    actor = Actor(8, 3, 32, StateEncoder(5, 8).make_actor_head())
    feat = torch.randn(6, 8)
    torch.manual_seed(1)
    _, pi, log_pi = actor.sample(feat)
    torch.manual_seed(1)
    a = actor.sample_action(feat)
    assert torch.equal(a, pi) and (a.abs() < 1).all()
    # log_pi by hand: Gaussian log-density of u = mu + eps * std, minus the tanh correction
    torch.manual_seed(1)
    mu, log_std = actor.dist(feat)
    eps = torch.randn_like(mu)
    u = mu + eps * log_std.exp()
    gauss = (-0.5 * eps ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    ref = gauss - torch.log(1 - torch.tanh(u) ** 2 + 1e-6).sum(-1)
    torch.testing.assert_close(log_pi, ref, rtol=1e-5, atol=1e-5)
