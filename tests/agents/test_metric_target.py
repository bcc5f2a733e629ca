"""Metric targets on a 4-sample batch with a fixed permutation, against hand computations."""

import math

import pytest
import torch

from metricrl.agents import Batch, get_preset, make_agent
from metricrl.metrics import MetricConfig, metric_loss, metric_target

PERM = torch.tensor([2, 0, 3, 1])
R = torch.tensor([0.0, 1.0, 2.5, 0.5])


def h(d):
    return 0.5 * d * d if abs(d) < 1 else abs(d) - 0.5


def test_dbc_target_by_hand():
    mu = torch.tensor([[0.0, 1.0], [2.0, 0.0], [1.0, 1.0], [0.0, -3.0]])
    sd = torch.tensor([[1.0, 1.0], [0.5, 1.0], [1.0, 2.0], [1.0, 1.0]])
    cfg = MetricConfig(d_psi="huber_mean", d_R="huber", d_T="L2_mean", loss="mse", bound=200.0)
    tgt, _, _ = metric_target(cfg, R, PERM, next_mean=mu, next_std=sd)
    want = []
    for i in range(4):
        j = int(PERM[i])
        dt = sum(math.sqrt((mu[i, d] - mu[j, d]) ** 2 + (sd[i, d] - sd[j, d]) ** 2) for d in range(2)) / 2
        want.append(h(float(R[i] - R[j])) + 0.99 * float(dt))
    torch.testing.assert_close(tgt, torch.tensor(want))
    # DBC-normed: Huber-mean d_T with the clamp at C
    cfg2 = MetricConfig(d_psi="huber_mean", d_R="huber", d_T="huber_mean", loss="mse", bound=0.6)
    tgt2, _, dT = metric_target(cfg2, R, PERM, next_mean=mu, next_std=sd)
    want2 = []
    for i in range(4):
        j = int(PERM[i])
        dt = sum(h(float(mu[i, d] - mu[j, d])) + h(float(sd[i, d] - sd[j, d])) for d in range(2)) / 2
        want2.append(h(float(R[i] - R[j])) + 0.99 * min(dt, 0.6))
    torch.testing.assert_close(tgt2, torch.tensor(want2))
    assert dT.max() <= 0.6


def test_mico_simsr_rap_targets_by_hand():
    nxt = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [-1.0, 0.5]])
    mico = MetricConfig(d_psi="mico", d_R="abs", d_T="psi", loss="huber", beta=0.1)
    tgt, _, _ = metric_target(mico, R, PERM, next_mean=nxt)
    simsr = MetricConfig(d_psi="simsr", d_R="abs", d_T="psi", loss="huber")
    tgt_s, _, _ = metric_target(simsr, R, PERM, next_mean=nxt)
    want, want_s = [], []
    for i in range(4):
        j = int(PERM[i])
        x, y = nxt[i].tolist(), nxt[j].tolist()
        nx, ny = math.hypot(*x), math.hypot(*y)
        c = (x[0] * y[0] + x[1] * y[1]) / (nx * ny)
        want.append(abs(float(R[i] - R[j])) + 0.99 * (nx ** 2 + ny ** 2 + 0.1 * math.acos(max(-1, min(1, c)))))
        want_s.append(abs(float(R[i] - R[j])) + 0.99 * (1 - c))
    torch.testing.assert_close(tgt, torch.tensor(want), atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(tgt_s, torch.tensor(want_s))
    # RAP: target c_R * ((r1 - r2)^2 - v1 - v2); loss Huber((d_psi - c_T d_T)^2, target)
    var = torch.tensor([0.1, 0.0, 0.2, 0.05])
    mu = nxt
    sd = torch.ones_like(mu)
    rap = MetricConfig(d_psi="mico", d_R="rap", d_T="L2_mean", loss="rap_huber", beta=1e-6, bound=400.0)
    tgt_r, _, dT = metric_target(rap, R, PERM, next_mean=mu, next_std=sd, reward_var=var)
    want_r = [float((R[i] - R[PERM[i]]) ** 2 - var[i] - var[PERM[i]]) for i in range(4)]
    torch.testing.assert_close(tgt_r, torch.tensor(want_r))
    z = torch.tensor([[0.5, 0.5], [1.0, 0.0], [0.0, 0.2], [0.3, -0.1]])
    out = metric_loss(rap, z, z, R, PERM, next_mean=mu, next_std=sd, reward_var=var)
    dpsi = [float(z[i].pow(2).sum() + z[PERM[i]].pow(2).sum()) for i in range(4)]   # beta ~ 0
    want_loss = sum(h((dpsi[i] - 0.99 * float(dT[i])) ** 2 - want_r[i]) for i in range(4)) / 4
    assert out["loss"].item() == pytest.approx(want_loss, rel=1e-4)


def _agent_target(name, obs_dim=5, A=2):
    torch.manual_seed(0)
    # critic_lr = 0: the latent losses see phi after the critic step (reference order), so a zero-lr critic step
    # keeps the hand computation below, made at the initial parameters, valid
    agent = make_agent(get_preset(name).replace(critic_lr=0.0), (obs_dim,), A, action_repeat=2)
    agent.permutation_fn = lambda n: PERM
    g = torch.Generator().manual_seed(1)
    batch = Batch(torch.randn(4, obs_dim, generator=g), torch.rand(4, A, generator=g), R, torch.randn(4, obs_dim,
                  generator=g))
    return agent, batch


@pytest.mark.parametrize("name", ["dbc", "dbc-normed", "mico", "simsr", "rap"])
def test_agent_metric_target_uses_the_fixed_permutation(name):
    """The agent's logged metric target equals a hand computation from its own parts on a 4-sample batch."""
    agent, b = _agent_target(name)
    x, a, xn = b.obs, b.action, b.next_obs
    with torch.no_grad():
        z = agent.encoder(x)
        zbar_next = agent.encoder_target(xn)
        r = R
        rev = agent.reward_var_decoder(z)[1].pow(2) if agent.reward_var_decoder is not None else None
    want = []
    for i in range(4):
        j = int(PERM[i])
        if name in ("dbc", "dbc-normed", "rap"):
            pred = agent.transition(z, a)
            mu, sd = pred.mean.detach(), pred.std.detach()
            if name == "dbc-normed":
                # the MaxNorm radius: 50 x action repeat on the model mean (and encoder output)
                assert agent.max_norm_radius == pytest.approx(100.0)
                dt = sum(h(float(mu[i, d] - mu[j, d])) + h(float(sd[i, d] - sd[j, d])) for d in range(mu.shape[1]))
                dt /= mu.shape[1]
            else:
                dt = float(torch.sqrt((mu[i] - mu[j]) ** 2 + (sd[i] - sd[j]) ** 2).mean())
            dt = min(dt, agent.metric_bound)
            if name == "rap":
                want.append(float((r[i] - r[j]) ** 2 - rev[i] - rev[j]))
            else:
                want.append(h(float(r[i] - r[j])) + 0.99 * dt)
        elif name == "mico":
            u, v = zbar_next[i], zbar_next[j]
            c = float(torch.nn.functional.cosine_similarity(u, v, dim=0, eps=1e-9))
            th = math.atan2(math.sqrt(max(1 - c * c, 1e-9)), c)
            want.append(abs(float(r[i] - r[j])) + 0.99 * (float(u @ u + v @ v) + 0.1 * th))
    terms = agent.update(b)
    if name == "simsr":   # sampled next latents: check the structure (|dr| mean + c_T * mean(1 - cos) in [0, 2])
        dR = sum(abs(float(R[i] - R[PERM[i]])) for i in range(4)) / 4
        assert terms["metric/d_R"].item() == pytest.approx(dR)
        assert 0.0 <= terms["metric/d_T"].item() <= 2.0
        assert terms["metric/target"].item() == pytest.approx(dR + 0.99 * terms["metric/d_T"].item(), rel=1e-5)
    else:
        assert terms["metric/target"].item() == pytest.approx(sum(want) / 4, rel=1e-4, abs=1e-5)


def test_simsr_sampled_target_by_hand():
    """SimSR's next latents: one reparameterised sample of the probabilistic model, then 1 - cos."""
    agent, b = _agent_target("simsr")
    with torch.no_grad():
        z = agent.encoder(b.obs)
        pred = agent.transition(z, b.action)
    # reproduce: the agent draws eps for the critic's a' (B x A) and then the model sample (B x F)
    torch.manual_seed(123)
    _ = torch.randn(4, 2)
    eps = torch.randn(4, agent.branch_dim)
    nxt = pred.raw_mean + pred.std * eps
    want = []
    for i in range(4):
        j = int(PERM[i])
        c = float(torch.nn.functional.cosine_similarity(nxt[i], nxt[j], dim=0, eps=1e-9))
        want.append(abs(float(R[i] - R[j])) + 0.99 * (1 - c))
    torch.manual_seed(123)
    terms = agent.update(b)
    assert terms["metric/target"].item() == pytest.approx(sum(want) / 4, rel=1e-4)
