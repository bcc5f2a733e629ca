import pytest

from metricrl.agents import BENCHMARKED, Batch, MethodSpec, get_preset, list_presets, make_agent


def test_replace_validates_field_names():
    s = get_preset("dbc-normed").replace(lambda_M=0.3)
    assert s.lambda_M == 0.3 and get_preset("dbc-normed").lambda_M == 0.5
    with pytest.raises(ValueError, match="valid fields.*lambda_M"):
        s.replace(lambda_m=0.3)


def test_presets_listed_with_descriptions():
    p = list_presets()
    for name in BENCHMARKED + ("sac-ln", "dbc-normed-ln", "dbc-normed-huber", "dbc-normed-target",
                               "dbc-normed-huber-target", "simsr-basic", "simsr-basic-nozp", "simsr-withrp",
                               "isolated-zp", "isolated-deepmdp", "isolated-dbc-zp", "isolated-mico-ln",
                               "isolated-simsr-zp-ln-nobaseln"):
        assert name in p and isinstance(p[name], str) and p[name]
    # `metricrl presets` tells every preset apart (isolated-simsr-zp once read exactly like isolated-simsr)
    same = {d: [n for n in p if p[n] == d] for d in p.values()}
    assert all(len(ns) == 1 for ns in same.values()), [ns for ns in same.values() if len(ns) > 1]
    assert "+ ZP (gradient into phi_tilde)" in p["isolated-simsr-zp"] and "detached" not in p["isolated-simsr-zp"]
    with pytest.raises(ValueError, match="valid presets"):
        get_preset("dbc_normed")


def test_all_fields_plain_types():
    for name in list_presets():
        for v in get_preset(name).to_dict().values():
            assert v is None or isinstance(v, (str, int, float, bool))


def test_paper_exceptions():
    rap = get_preset("rap")
    assert (rap.actor_lr, rap.critic_lr, rap.encoder_lr, rap.beta, rap.feature_dim) == (5e-4, 5e-4, 5e-4, 1e-6, 100)
    assert (rap.lambda_ZP, rap.lambda_RP, rap.lambda_SR) == (1e-4, 1e-4, 0.5)
    mico = get_preset("mico")
    assert mico.beta == 0.1 and mico.target_trick and mico.metric_loss == "huber" and not mico.zp and mico.rp == "none"
    simsr = get_preset("simsr")
    assert simsr.encoder_post == "l2_norm" and simsr.zp and simsr.next_latent == "transition_sample"


@pytest.mark.parametrize("preset, kw", [
    ("isolated-zp", dict(zp=False)),
    ("isolated-zp", dict(lambda_ZP=0.0)),                     # trained nothing, silently (phi_tilde's DF: random)
    ("isolated-deepmdp", dict(zp_detach=True, rp_detach=True)),
    ("isolated-dbc", dict(lambda_M=0.0)),
    ("isolated-simsr", dict(lambda_M=0.0)),
])
def test_an_isolated_phi_tilde_that_no_loss_trains_is_refused(preset, kw):
    # before: accepted, then "stack expects a non-empty TensorList" at the first update (or no learning at all)
    with pytest.raises(ValueError, match="no loss trains phi_tilde"):
        get_preset(preset).replace(**kw)


def test_an_update_whose_latent_losses_all_skip_the_encoder_runs():
    import torch

    from metricrl.agents import Batch, make_agent
    spec = get_preset("dbc").replace(lambda_M=0.0, zp_detach=True, rp_detach=True)   # SAC + detached models
    ag = make_agent(spec, (6,), 2, action_repeat=4)
    g = torch.Generator().manual_seed(0)
    b = Batch(torch.randn(8, 6, generator=g), torch.rand(8, 2, generator=g), torch.rand(8, generator=g),
              torch.randn(8, 6, generator=g))
    before = {k: v.clone() for k, v in ag.transition.state_dict().items()}
    for _ in range(2):
        terms = ag.update(b)
    assert torch.isfinite(terms["aux/zp"]) and ag.grad_steps == 2
    assert any(not torch.equal(before[k], v) for k, v in ag.transition.state_dict().items())  # the model trains


@pytest.mark.parametrize("kw, msg", [
    (dict(d_R="rap", metric_loss="mse", transition="probabilistic"), "reward variance"),
    (dict(reward_variance=True, lambda_SR=0.0), "reward signal"),
    (dict(max_norm=True, c_T=1.0), "MaxNorm needs a bound"),
    (dict(max_norm=True, max_norm_radius=-1.0), "positive"),
    (dict(metric_loss="huber", d_psi="mico", d_T="psi", next_latent="ema_encoder", target_trick=True,
          encoder_tau=0.0), "EMA encoder"),
    (dict(metric_loss="mse", d_psi="nope"), "valid psi distances"),
    (dict(metric_loss="mse", transition="none"), "needs a transition model"),
    (dict(zp=True), r"zp=True needs a transition model, but transition='none' \(set agent.transition="),
    (dict(rp="next_latent"), r"^MethodSpec 'custom': rp='next_latent' needs a transition model"),
    (dict(iso_encoder_post="l2_norm"), r"iso_encoder_post='l2_norm' describes phi_tilde and needs isolated=True "
                                       r"\(reset it too, e.g. agent.iso_encoder_post=auto\)"),
    (dict(metric_loss="mse", transition="probabilistic", d_T="psi"), "next_latent"),
    (dict(isolated=True), "no loss trains phi_tilde"),
    (dict(encoder_post="tanh"), "encoder_post"),
    (dict(hidden_dim=1.5), "hidden_dim"),
    (dict(target_trick=True), "without a metric loss"),
    (dict(metric_loss="mse", transition="probabilistic"), "nothing trains it"),
    # a deterministic model has no sigma: the closed form would silently drop it (mean |d mu| for L2_mean)
    (dict(metric_loss="mse", transition="deterministic", zp=True, d_T="L2_mean",
          next_latent="transition_gaussian"), "no sigma: use d_T='psi' with next_latent='transition_mean'"),
])
def test_impossible_combinations_fail_at_construction(kw, msg):
    with pytest.raises(ValueError, match=msg):
        MethodSpec(**kw)


@pytest.mark.parametrize("kw, msg", [
    (dict(lambda_M="abc"), "lambda_M must be a number, got 'abc'"),
    (dict(lambda_M="1e-4"), "lambda_M must be a number"),        # text is not parsed here (the CLI does it)
    (dict(zp=1), "zp must be true or false, got 1"),
    (dict(feature_dim=2.5), "feature_dim must be an integer, got 2.5"),
    (dict(feature_dim=True), "feature_dim must be an integer, got True"),
    (dict(discount=None), "discount must be a number, got None"),
    (dict(max_norm_radius="x"), "max_norm_radius must be a number or null"),
    (dict(actor_lr=-1e-3), "actor_lr must be >= 0"),
    (dict(lambda_ZP=-1.0), "lambda_ZP must be >= 0"),
    (dict(init_temperature=0.0), "init_temperature must be positive"),
    (dict(discount=1.5), r"discount must lie in \[0, 1\]"),
    (dict(alpha_beta1=1.0), r"alpha_beta1 .* must lie in \[0, 1\)"),
    (dict(log_std_min=3.0), "log_std_min < log_std_max"),
])
def test_wrong_types_and_ranges_fail_naming_the_field(kw, msg):
    with pytest.raises(ValueError, match=msg):
        get_preset("simsr").replace(**kw)


def test_integer_for_a_float_field_becomes_a_float_and_zero_lr_freezes():
    s = get_preset("simsr").replace(lambda_M=1, critic_lr=0)
    assert s.lambda_M == 1.0 and isinstance(s.lambda_M, float) and isinstance(s.critic_lr, float)
    assert s.to_dict()["lambda_M"] == 1.0 and MethodSpec.from_dict(s.to_dict()) == s


def test_bad_obs_shape():
    with pytest.raises(ValueError, match="obs_shape"):
        make_agent("sac", (3, 4), 2, 2)


def test_wrong_observation_shapes_fail_naming_the_agents_obs_shape():
    import numpy as np

    from metricrl.agents import Batch

    a = make_agent("sac", (7,), 2, action_repeat=2)
    assert a.act(np.zeros(7, np.float32)).shape == (2,) and a.act(np.zeros((3, 7), np.float32)).shape == (3, 2)
    for bad in (np.zeros(6, np.float32), np.zeros((3, 6), np.float32), np.zeros((2, 3, 7), np.float32)):
        with pytest.raises(ValueError, match=r"obs_shape \(7,\)"):
            a.act(bad)
    with pytest.raises(ValueError, match=r"update: batch obs \(4, 6\).*obs_shape \(7,\)"):
        a.update(Batch(np.zeros((4, 6), np.float32), np.zeros((4, 2), np.float32), np.zeros(4, np.float32),
                       np.zeros((4, 6), np.float32)))


def test_pixel_agents_take_one_uint8_observation_and_name_a_misfit():
    """The uint8 -> float conversion (channels_last needs rank 4) ran before act added the batch dimension."""
    import numpy as np
    import torch

    from metricrl.agents import Batch

    torch.manual_seed(0)
    a = make_agent(get_preset("dbc").replace(hidden_dim=32), (9, 20, 20), 2, action_repeat=4)
    obs = np.random.default_rng(0).integers(0, 256, (9, 20, 20), dtype=np.uint8)
    one = a.act(obs, sample=False)
    assert one.shape == (2,)
    assert np.allclose(one, a.act(obs[None], sample=False)[0], atol=1e-6)   # same as a batch of one
    assert a.act(torch.from_numpy(obs), sample=False).shape == (2,)
    for bad in (obs[0], obs[None, None], obs[:, :10]):
        with pytest.raises(ValueError, match=r"obs_shape \(9, 20, 20\)"):
            a.act(bad)
    wrong = np.zeros((4, 20, 20), np.uint8)
    with pytest.raises(ValueError, match=r"update: batch obs \(4, 20, 20\).*obs_shape \(9, 20, 20\)"):
        a.update(Batch(wrong, np.zeros((4, 2), np.float32), np.zeros(4, np.float32), wrong))


def test_obs_shape_as_an_int_and_cuda_without_a_gpu_are_named():
    import torch

    with pytest.raises(ValueError, match=r"obs_shape must be a tuple.*\(10,\)"):
        make_agent("sac", 10, 2, 2)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device='cuda'.*no CUDA"):
            make_agent("sac", (10,), 2, 2, device="cuda")
    # the trainer's device=auto works here too; a typo is named (both were torch's RuntimeError listing 20 types)
    assert make_agent("sac", (10,), 2, 2, device="auto").device.type == ("cuda" if torch.cuda.is_available()
                                                                          else "cpu")
    for bad in ("gpu", "cuda-0"):
        with pytest.raises(ValueError, match=f"device='{bad}' is not a torch device: use 'cpu', 'cuda'"):
            make_agent("sac", (10,), 2, 2, device=bad)
    with pytest.raises(ValueError, match="device='meta': metricrl runs on 'cpu' or 'cuda'"):
        make_agent("sac", (10,), 2, 2, device="meta")


def test_a_metric_update_on_a_batch_of_one_is_refused():
    import numpy as np

    def batch(b):
        return Batch(np.random.rand(b, 10).astype(np.float32), np.zeros((b, 2), np.float32),
                     np.zeros(b, np.float32), np.random.rand(b, 10).astype(np.float32))
    for name in ("simsr", "mico", "rap", "isolated-dbc"):   # rap and mico gave a non-zero loss of x against itself
        with pytest.raises(ValueError, match=f"update: {name}'s metric loss compares pairs.*a batch of 1 has none"):
            make_agent(name, (10,), 2, 2).update(batch(1))
        assert set(make_agent(name, (10,), 2, 2).update(batch(2))) >= {"metric/loss"}
    assert "critic/loss" in make_agent("sac", (10,), 2, 2).update(batch(1))       # no pairs needed


def test_preset_typos_are_answered_and_register_preset_wants_a_spec():
    from metricrl.agents import register_preset

    with pytest.raises(ValueError, match=r"unknown preset 'dbc_normed' \(did you mean dbc-normed"):
        get_preset("dbc_normed")
    with pytest.raises(TypeError, match="register_preset needs a MethodSpec"):  # was AttributeError: .name
        register_preset("sac")


def test_update_names_a_batch_that_does_not_fit_the_agent():
    import numpy as np

    from metricrl.agents import Batch

    agent = make_agent("dbc", obs_shape=(5,), action_dim=2, action_repeat=2)
    rng = np.random.default_rng(0)
    o = rng.standard_normal((8, 5)).astype(np.float32)
    a, r = rng.uniform(-1, 1, (8, 2)).astype(np.float32), rng.random((8, 1)).astype(np.float32)
    # these reached torch ("Expected size for first two dimensions of batch2 tensor ..."); a (B, 2) reward was
    # flattened to 2B values
    for bad in (Batch(o, a[:, :1], r, o), Batch(o, a[:4], r, o), Batch(o, a, np.repeat(r, 2, 1), o)):
        with pytest.raises(ValueError, match=r"update: batch action .* action must be \(B, 2\), reward \(B,\)"):
            agent.update(bad)
    assert agent.grad_steps == 0
    agent.update(Batch(o, a, r[:, 0], o))  # (B,) rewards are fine
    assert agent.grad_steps == 1
    with pytest.raises(ValueError, match="action_dim must be an integer >= 1, got 0"):
        make_agent("sac", obs_shape=(5,), action_dim=0, action_repeat=2)
    with pytest.raises(ValueError, match="action_repeat must be > 0"):
        make_agent("sac", obs_shape=(5,), action_dim=1, action_repeat=0)


def test_an_agent_shows_what_it_is_in_a_notebook():
    import numpy as np

    a = make_agent("sac", (10,), 2, 2)      # was <metricrl.agents.agent.Agent object at 0x...>
    n = sum(p.numel() for m in (a.encoder, a.actor, a.critic) for p in m.parameters())   # the EMA targets: copies
    assert repr(a) == (f"Agent('sac', obs_shape=(10,), action_dim=2, device='cpu', grad_steps=0, "
                       f"learned_parameters={n:,})")
    b = np.random.rand(4, 10).astype(np.float32)
    a.update(Batch(b, np.zeros((4, 2), np.float32), np.zeros(4, np.float32), b))
    assert "grad_steps=1," in repr(a)
