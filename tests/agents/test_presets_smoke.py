"""Every preset, state and pixel, runs 20 updates on random data with finite losses and changing parameters."""

import pytest
import torch

from conftest import pixel_batch, state_batch
from metricrl.agents import get_preset, list_presets, make_agent

N_UPDATES = 20


def _pixel_key(name):
    """Presets that resolve to the same pixel network and recipe (e.g. 'sac' and 'sac-ln': the pixel encoder
    has LayerNorm by default) are run once in pixel mode."""
    s = get_preset(name)
    d = s.to_dict()
    for k in ("name", "description", "layer_norm", "iso_layer_norm", "encoder_post", "iso_encoder_post"):
        d.pop(k)
    d["post"] = s.resolved_post(True)
    d["iso_post"] = s.resolved_post(True, isolated_encoder=True)
    return tuple(sorted(d.items()))


_seen = {}
PIXEL_PRESETS = [n for n in list_presets() if _seen.setdefault(_pixel_key(n), n) == n]


def _run(agent, batch):
    before = {k: v.detach().clone() for k, v in agent.nets.state_dict().items()}
    for _ in range(N_UPDATES):
        terms = agent.update(batch)
    for k, v in terms.items():
        assert torch.isfinite(v).all(), k
        assert v.dim() == 0 and not v.requires_grad, k
    after = agent.nets.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    groups = ["encoder.", "critic.", "actor.mlp", "critic_target.", "encoder_target."]
    if agent.spec.isolated:
        groups.append("metric_encoder.")
    for mod in ("transition", "reward_decoder", "reward_var_decoder"):
        if getattr(agent, mod) is not None:
            groups.append(mod + ".")
    for g in groups:
        assert any(k.startswith(g) for k in changed), f"no parameter of {g} changed"
    assert agent.grad_steps == N_UPDATES
    a = agent.act(batch.obs[:3].numpy(), sample=True)
    assert a.shape == (3, agent.action_dim) and (abs(a) <= 1).all()
    return terms


@pytest.mark.parametrize("name", list(list_presets()))
def test_state_preset(name):
    agent = make_agent(name, (56,), 6, action_repeat=2)
    terms = _run(agent, state_batch(B=32))
    if agent.spec.has_metric:
        assert "metric/loss" in terms
    if agent.spec.zp:
        assert "aux/zp" in terms


@pytest.mark.parametrize("name", PIXEL_PRESETS)
def test_pixel_preset(name):
    agent = make_agent(get_preset(name).replace(hidden_dim=64), (9, 84, 84), 6, action_repeat=4)
    _run(agent, pixel_batch(B=4))


def test_pixel_default_hidden_is_1024_and_state_256():
    assert make_agent("sac", (9, 84, 84), 6, 4).critic.hidden_dim == 1024
    assert make_agent("sac", (24,), 6, 4).critic.hidden_dim == 256
    assert make_agent("sac", (9, 84, 84), 6, 4).encoder.trunk_dim == 32 * 35 * 35
