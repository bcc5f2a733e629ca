"""Isolated metric estimation compares phi_tilde objectives on one acting agent (paper §4.4: "regardless of the
metric learning method, a SAC agent collects data ... a fair comparison"): with the same seed and batches, the
acting SAC + LN of every isolated preset is bit-identical to sac-ln, and resuming keeps phi_tilde's stream."""

import pytest
import torch

from metricrl.agents import Batch, make_agent

ACTING = ("encoder", "actor", "critic", "encoder_target", "critic_target")


def _batches(obs_dim=12, n=4, B=32):
    g = torch.Generator().manual_seed(7)
    return [Batch(torch.randn(B, obs_dim, generator=g), torch.rand(B, 3, generator=g) * 2 - 1,
                  torch.rand(B, generator=g), torch.randn(B, obs_dim, generator=g)) for _ in range(n)]


def _train(name, batches, seed=0):
    torch.manual_seed(seed)
    agent = make_agent(name, (12,), 3, action_repeat=4)
    for b in batches:
        agent.update(b)
    act = agent.act(batches[0].obs[:5].numpy())            # sampled actions: the global RNG's next draws
    return agent, act, torch.get_rng_state()


@pytest.mark.parametrize("name", ["isolated-zp", "isolated-deepmdp", "isolated-mico-ln", "isolated-simsr-zp",
                                  "isolated-dbc-normed"])
def test_every_phi_tilde_objective_shares_sac_lns_acting_agent(name):
    batches = _batches()
    ref, ref_act, ref_rng = _train("sac-ln", batches)
    iso, iso_act, iso_rng = _train(name, batches)
    for k in ACTING:
        a, b = ref.nets[k].state_dict(), iso.nets[k].state_dict()
        assert all(torch.equal(a[p], b[p]) for p in a), (name, k)
    assert torch.equal(ref.log_alpha, iso.log_alpha)
    assert (ref_act == iso_act).all() and torch.equal(ref_rng, iso_rng)
    # and phi_tilde did learn (its own stream, not a copy of the acting agent's)
    assert iso.grad_steps == len(batches) and "metric_encoder" in iso.nets


def test_phi_tilde_stream_is_checkpointed():
    batches = _batches(n=6)
    torch.manual_seed(0)
    whole = make_agent("isolated-simsr", (12,), 3, action_repeat=4)
    for b in batches:
        whole.update(b)
    torch.manual_seed(0)
    first = make_agent("isolated-simsr", (12,), 3, action_repeat=4)
    for b in batches[:3]:
        first.update(b)
    state, rng = first.checkpoint_state(), torch.get_rng_state()
    torch.manual_seed(123)                                   # a fresh process: other global and branch states
    resumed = make_agent("isolated-simsr", (12,), 3, action_repeat=4)
    resumed.load_checkpoint_state(state)
    torch.set_rng_state(rng)                                 # the runner restores the global RNG
    for b in batches[3:]:
        resumed.update(b)
    a, b = whole.nets.state_dict(), resumed.nets.state_dict()
    assert all(torch.equal(a[p], b[p]) for p in a)


def test_building_an_isolated_agent_leaves_every_global_rng_as_it_was(monkeypatch):
    # torch.manual_seed inside the construction's fork would also reseed CUDA's generators for good (the fork
    # restores the CPU one only): the acting agent's GPU draws would then differ from sac-ln's
    torch.manual_seed(0)
    make_agent("sac-ln", (12,), 3, action_repeat=4)
    after_sac_ln = torch.get_rng_state()
    torch.manual_seed(0)
    calls = []
    monkeypatch.setattr(torch.cuda, "manual_seed_all", lambda s: calls.append(s))
    make_agent("isolated-simsr", (12,), 3, action_repeat=4)
    assert calls == [] and torch.equal(torch.get_rng_state(), after_sac_ln)


def test_a_branch_stream_saved_on_another_device_is_restarted_not_a_crash():
    torch.manual_seed(0)
    a = make_agent("isolated-zp", (12,), 3, action_repeat=4)
    for b in _batches(n=2):
        a.update(b)
    state = a.checkpoint_state()
    assert state["branch_rng"]["device"] == "cpu"
    state["branch_rng"] = {"device": "cuda", "state": torch.zeros(16, dtype=torch.uint8)}   # a GPU run's
    b = make_agent("isolated-zp", (12,), 3, action_repeat=4)
    with pytest.warns(UserWarning, match="saved on cuda and this agent runs on cpu"):
        b.load_checkpoint_state(state)
    b.update(_batches(n=1)[0])                                   # trains on
    legacy = a.checkpoint_state()
    legacy.pop("branch_rng")                                     # a checkpoint from before the branch stream
    make_agent("isolated-zp", (12,), 3, action_repeat=4).load_checkpoint_state(legacy)
