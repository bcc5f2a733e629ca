import numpy as np
import pytest
import torch

from conftest import pixel_batch, state_batch
from metricrl.agents import get_preset, make_agent


@pytest.mark.parametrize("freq", [1, 2, 3])
def test_actor_updates_every_freq_gradient_steps(freq):
    agent = make_agent(get_preset("dbc").replace(actor_update_freq=freq, target_update_freq=freq), (56,), 6, 2)
    b = state_batch()
    updated = []
    for _ in range(7):
        before = agent.actor.mlp[0].weight.detach().clone()
        tgt_before = agent.critic_target.w1.detach().clone()
        terms = agent.update(b)
        changed = not torch.equal(before, agent.actor.mlp[0].weight)
        assert changed == ("actor/loss" in terms)
        assert changed == (not torch.equal(tgt_before, agent.critic_target.w1))
        updated.append(changed)
    assert updated == [i % freq == 0 for i in range(7)]
    assert agent.grad_steps == 7


@pytest.mark.parametrize("name,pixel", [("dbc-normed", False), ("rap", False), ("isolated-simsr-zp", False),
                                        ("mico", True), ("sac", False)])
def test_checkpoint_round_trip_gives_identical_next_updates(name, pixel):
    spec = get_preset(name).replace(hidden_dim=64) if pixel else get_preset(name)
    shape = (9, 84, 84) if pixel else (56,)
    b = pixel_batch(B=4) if pixel else state_batch()
    a = make_agent(spec, shape, 6, 2)
    for _ in range(3):
        a.update(b)
    state = a.checkpoint_state()
    torch.manual_seed(99)
    c = make_agent(spec, shape, 6, 2)           # different init
    c.load_checkpoint_state(state)
    assert c.grad_steps == a.grad_steps == 3
    for _ in range(2):
        torch.manual_seed(7)
        ta = a.update(b)
        torch.manual_seed(7)
        tc = c.update(b)
        assert ta.keys() == tc.keys()
        for k in ta:
            assert torch.equal(ta[k], tc[k]), k
    for (k, v), (_, w) in zip(a.nets.state_dict().items(), c.nets.state_dict().items()):
        assert torch.equal(v, w), k
    assert torch.equal(a.log_alpha, c.log_alpha)
    torch.manual_seed(3)
    x = a.act(b.obs[:2].numpy(), sample=False)
    assert np.array_equal(x, c.act(b.obs[:2], sample=False))


def test_checkpoint_rejects_another_spec():
    a = make_agent("dbc", (56,), 6, 2)
    c = make_agent(get_preset("dbc").replace(lambda_M=0.1), (56,), 6, 2)
    with pytest.raises(ValueError, match="lambda_M"):
        c.load_checkpoint_state(a.checkpoint_state())


def test_fused_update_opt_in_runs():
    b = state_batch()
    for name in ("dbc", "isolated-dbc"):
        agent = make_agent(get_preset(name).replace(sequential_update=False), (56,), 6, 2)
        for _ in range(3):
            t = agent.update(b)
        assert all(torch.isfinite(v) for v in t.values())


def test_act_accepts_numpy_and_tensor_and_is_deterministic_without_sampling():
    agent = make_agent("sac", (56,), 6, 2)
    obs = np.random.default_rng(0).standard_normal((5, 56)).astype(np.float32)
    a1, a2 = agent.act(obs, sample=False), agent.act(torch.from_numpy(obs), sample=False)
    assert isinstance(a1, np.ndarray) and a1.shape == (5, 6) and np.array_equal(a1, a2)
    assert agent.act(obs, sample=True).shape == (5, 6)
