"""Where each loss's gradient goes (reference-facts §0, §3.2, §7.6)."""

import pytest
import torch

from conftest import pixel_batch, state_batch
from metricrl.agents import get_preset, make_agent

AGENTS = ["sac", "deepmdp", "dbc", "dbc-normed", "mico", "rap", "simsr", "dbc-normed-target", "simsr-basic",
          "simsr-withrp", "dbc-ln", "simsr-ln"]
ISOLATED = ["isolated-dbc", "isolated-dbc-normed", "isolated-mico", "isolated-simsr", "isolated-zp",
            "isolated-deepmdp", "isolated-dbc-zp", "isolated-mico-zp", "isolated-simsr-zp-ln"]


def _grads(loss, params):
    gs = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return [g for g in gs if g is not None and g.abs().sum() > 0]


def _make(name, pixel):
    spec = get_preset(name).replace(hidden_dim=32) if pixel else get_preset(name)
    shape = (9, 84, 84) if pixel else (56,)
    return make_agent(spec, shape, 6, 2), (pixel_batch(B=4) if pixel else state_batch())


@pytest.mark.parametrize("pixel", [False, True], ids=["state", "pixel"])
@pytest.mark.parametrize("name", AGENTS)
def test_gradient_flow(name, pixel):
    agent, b = _make(name, pixel)
    losses = agent.loss_graph(b)
    shared = list(agent.encoder.trunk.parameters())                 # tied between actor and critic
    critic_enc = list(agent.encoder.parameters())
    actor_head = list(agent.actor.parameters())
    # the actor loss reaches no shared encoder weight (and no critic-encoder weight at all)
    assert _grads(losses["actor"], critic_enc) == []
    assert _grads(losses["actor"], actor_head), "the actor loss must train the actor"
    if pixel:
        assert _grads(losses["actor"], list(agent.actor.head.parameters())), "pixel actor trains its own fc+LN"
    assert _grads(losses["critic"], shared)
    if "latent" in losses:
        # metric / auxiliary losses reach the critic encoder and not the actor
        assert _grads(losses["latent"], shared)
        assert _grads(losses["latent"], actor_head) == []
        assert _grads(losses["latent"], list(agent.critic.parameters())) == []
    else:
        assert name.startswith("sac")


@pytest.mark.parametrize("name", ["mico", "dbc-normed-target", "dbc-normed-huber-target", "isolated-mico"])
def test_target_trick_sends_no_gradient_to_the_ema_encoder(name):
    agent, b = _make(name, False)
    ema = list(agent.metric_encoder_target.parameters())
    for p in ema:
        p.requires_grad_(True)
    losses = agent.loss_graph(b)
    assert all(g is None for g in torch.autograd.grad(losses["latent"], ema, allow_unused=True))
    for p in ema:
        p.requires_grad_(False)
    assert agent.spec.target_trick


@pytest.mark.parametrize("pixel", [False, True], ids=["state", "pixel"])
@pytest.mark.parametrize("name", ISOLATED)
def test_isolated_losses_stay_on_their_side(name, pixel):
    agent, b = _make(name, pixel)
    assert agent.eval_encoder is agent.metric_encoder and agent.metric_encoder is not agent.encoder
    losses = agent.loss_graph(b)
    phi_tilde = list(agent.metric_encoder.parameters())
    phi = list(agent.encoder.parameters()) + list(agent.actor.parameters())
    for k in ("critic", "actor"):
        assert _grads(losses[k], phi_tilde) == [], f"RL loss {k} reached phi_tilde"
    assert _grads(losses["latent"], phi) == [], "phi_tilde's losses reached the agent"
    sp = agent.spec
    shaping = sp.has_metric or (sp.zp and not sp.zp_detach) or (sp.rp != "none" and not sp.rp_detach)
    assert bool(_grads(losses["latent"], phi_tilde)) == shaping


def test_isolated_zp_variants_really_apply_zp_to_phi_tilde():
    for m in ("dbc", "dbc-normed", "mico", "simsr"):
        plain, plus = get_preset(f"isolated-{m}"), get_preset(f"isolated-{m}-zp")
        assert plus.zp and not plus.zp_detach and plus.transition != "none"
        assert plain.replace(zp=True, zp_detach=False, transition="probabilistic", name=plus.name,
                             description=plus.description) == plus
    agent, b = _make("isolated-mico-zp", False)
    t = agent.update(b)
    assert "aux/zp" in t and "metric/loss" in t
    # isolated SimSR samples next latents from a model trained by ZP on detached phi_tilde
    s = get_preset("isolated-simsr")
    assert s.next_latent == "transition_sample" and s.zp and s.zp_detach and s.iso_encoder_post == "l2_norm"
    assert s.encoder_post == "auto"    # the base agent's encoder is not L2-normalised (reference bug fixed)
