"""The default update follows the reference's order of steps (reference-facts §3.2, §7.3); the fused update is
an opt-in (``sequential_update=False``). The oracle below is a deliberately naive re-statement of the
reference's steps with ``.backward()`` and the agent's own modules and optimizers."""

import pytest
import torch
import torch.nn.functional as F

from conftest import state_batch
from metricrl.agents import MethodSpec, get_preset, list_presets, make_agent
from metricrl.metrics.metric_loss import metric_loss


def _oracle_update(ag, b):
    s = ag.spec
    obs, nxt, act, rew = b.obs, b.next_obs, b.action, b.reward
    opt = ag.optimizers
    # 1. critic (target under no_grad from the online actor on x' and the target critic on phi_bar(x'))
    with torch.no_grad():
        _, a2, lp2 = ag.actor.sample(ag.actor.head(ag.encoder.trunk(nxt)))
        q2 = torch.min(ag.critic_target(ag.encoder_target(nxt), a2), dim=0).values
        y = rew + s.discount * (q2 - ag.log_alpha.exp() * lp2)
    q = ag.critic(ag.encoder(obs), act)
    closs = F.mse_loss(q[0], y) + F.mse_loss(q[1], y)
    for o in opt.values():
        o.zero_grad(set_to_none=True)
    closs.backward()
    opt["critic"].step()
    out = {"critic/loss": closs.detach()}
    # 2. latent losses on a fresh phi(x) after the critic step
    if s.has_latent_losses:
        for o in opt.values():
            o.zero_grad(set_to_none=True)
        z = ag.encoder(obs)
        with torch.no_grad():
            z_next = ag.encoder(nxt)
        pred = ag.transition(z, act)
        zp = ag.transition.nll(pred, z_next)
        rp = F.mse_loss(ag.reward_decoder(ag.transition.sample(pred)), rew)
        with torch.no_grad():
            pm = ag.transition(z, act)
        mt = metric_loss(ag.metric_cfg, z, z, rew, torch.randperm(z.shape[0]), next_mean=pm.mean, next_std=pm.std)
        latent = s.lambda_ZP * zp + s.lambda_RP * rp + s.lambda_M * mt["loss"]
        latent.backward()
        opt["encoder"].step()
        opt["decoder"].step()
        out["latent/loss"] = latent.detach()
    # 3. actor and alpha on fresh detached features
    for o in opt.values():
        o.zero_grad(set_to_none=True)
    with torch.no_grad():
        z = ag.encoder(obs)
    _, pi, lp = ag.actor.sample(ag.actor.head(z))
    qpi = torch.min(ag.critic(z, pi), dim=0).values
    alpha = ag.log_alpha.exp()
    aloss = (alpha.detach() * lp - qpi).mean()
    alpha_loss = (alpha * (-lp - ag.target_entropy).detach()).mean()
    (aloss + alpha_loss).backward()
    opt["actor"].step()
    opt["alpha"].step()
    out["actor/loss"] = aloss.detach()
    # 4. soft updates
    with torch.no_grad():
        for tgt, src, tau in ((ag.critic_target, ag.critic, s.critic_tau), (ag.encoder_target, ag.encoder, s.encoder_tau)):
            for pt, p in zip(tgt.parameters(), src.parameters()):
                pt.mul_(1 - tau).add_(tau * p)
    return out


def test_default_is_the_reference_order_everywhere():
    assert MethodSpec().sequential_update is True
    for name in list_presets():
        assert get_preset(name).sequential_update is True, name


@pytest.mark.parametrize("name", ["sac", "dbc"])
def test_default_update_matches_a_naive_reference_order_update(name):
    b = state_batch(B=32)
    torch.manual_seed(1)
    ours = make_agent(name, (56,), 6, 2)
    torch.manual_seed(1)
    ref = make_agent(name, (56,), 6, 2)
    for step in range(4):
        torch.manual_seed(100 + step)
        t = ours.update(b)
        torch.manual_seed(100 + step)
        r = _oracle_update(ref, b)
        for k, v in r.items():
            torch.testing.assert_close(t[k], v, rtol=1e-4, atol=1e-6, msg=f"{name} step {step} {k}")
    # Parameters to 1% of one Adam step (lr 1e-3): Adam divides by sqrt(v), so float rounding in a near-zero
    # gradient (another GEMM kernel, another summation order) moves a weight by up to a fraction of lr (seen on
    # an AMD EPYC: 1 of 65,536 weights off by 1.7e-6 after 3 updates); a wrong order moves many by ~lr
    for (k, v), (_, w) in zip(ours.nets.state_dict().items(), ref.nets.state_dict().items()):
        torch.testing.assert_close(v, w, rtol=1e-4, atol=1e-5, msg=k)
    # ... and that tolerance tells the orders apart: the opt-in fused update is one step stale
    torch.manual_seed(1)
    fused = make_agent(get_preset(name).replace(sequential_update=False), (56,), 6, 2)
    for step in range(4):
        torch.manual_seed(100 + step)
        fused.update(b)
    worst = max(((v - w).abs() - 1e-4 * w.abs()).max().item()
                for v, w in zip(fused.nets.state_dict().values(), ref.nets.state_dict().values()))
    assert worst > 1e-4, worst


@pytest.mark.parametrize("name", ["dbc", "isolated-dbc", "sac"])
def test_fused_update_is_an_opt_in_and_differs_from_the_reference_order(name):
    b = state_batch()
    torch.manual_seed(0)
    fused = make_agent(get_preset(name).replace(sequential_update=False), (56,), 6, 2)
    torch.manual_seed(0)
    seq = make_agent(name, (56,), 6, 2)
    for _ in range(3):
        torch.manual_seed(5)
        tf = fused.update(b)
        torch.manual_seed(5)
        ts = seq.update(b)
    assert all(torch.isfinite(v) for v in tf.values())
    assert tf.keys() == ts.keys()
    assert not torch.equal(fused.actor.mlp[0].weight, seq.actor.mlp[0].weight)   # one step stale
