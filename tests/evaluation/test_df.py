"""denoising_factor / evaluate against fake vector envs with known clean and noise parts."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from metricrl.evaluation import DFResult, denoising_factor, evaluate
from metricrl.evaluation.rollout import collect_rollout, rollout_df

CLEAN, NOISE = 3, 5


class FakeStateVec:
    """obs = [clean; N(0, 1) noise]; clean = f(env, t, action); reward_{t, i} = (i + 1) * t."""

    def __init__(self, num_envs=4, T=12, seed=0):
        self.num_envs, self.T = num_envs, T
        self.obs_shape, self.clean_shape, self.action_dim = (CLEAN + NOISE,), (CLEAN,), 2
        self.rng = np.random.default_rng(seed)
        self.emit_calls = 0

    def _obs(self):
        i = np.arange(self.num_envs, dtype=np.float32)
        clean = np.stack([i, np.full_like(i, self.t), np.sin(i + 0.3 * self.t + self.acc)], 1)
        clean = clean.astype(np.float32)
        noise = self.rng.standard_normal((self.num_envs, NOISE)).astype(np.float32)
        return np.concatenate([clean, noise], 1), clean

    def reset(self):
        self.t, self.acc = 0, np.zeros(self.num_envs, np.float32)
        obs, clean = self._obs()
        return obs, {"clean_obs": clean}

    def step(self, actions):
        assert actions.shape == (self.num_envs, self.action_dim)
        self.t += 1
        self.acc = self.acc + actions[:, 0]
        obs, clean = self._obs()
        rew = (np.arange(self.num_envs) + 1.0) * self.t
        trunc = np.full(self.num_envs, self.t >= self.T)
        return obs, rew, np.zeros(self.num_envs, bool), trunc, {"clean_obs": clean}

    def emit(self, clean, k, rng):
        self.emit_calls += 1
        b = clean.shape[0]
        noise = rng.standard_normal((b, k, NOISE)).astype(np.float32)
        return np.concatenate([np.repeat(clean[:, None], k, 1), noise], 2)


class FakePixelVec(FakeStateVec):
    """uint8 (9, 6, 6): rows 0-1 encode the clean state, rows 2-5 are random background."""

    def __init__(self, num_envs=3, T=5, seed=0):
        super().__init__(num_envs, T, seed)
        self.obs_shape, self.clean_shape = (9, 6, 6), (9, 2, 6)

    def _pix(self, clean, noise_shape_lead, rng):
        bg = rng.integers(0, 256, size=(*noise_shape_lead, 9, 4, 6), dtype=np.uint8)
        return np.concatenate([clean, bg], axis=-2)

    def _obs(self):
        base = np.arange(self.num_envs)[:, None, None, None] * 40 + self.t * 7 + np.arange(6)
        clean = np.broadcast_to(base % 256, (self.num_envs, 9, 2, 6)).astype(np.uint8)
        return self._pix(clean, (self.num_envs,), self.rng), clean

    def emit(self, clean, k, rng):
        clean = np.repeat(clean[:, None], k, 1)
        return self._pix(clean, (clean.shape[0], k), rng)


def oracle(x):
    return x[:, :CLEAN].float()


def noise_only(x):
    return x[:, CLEAN:].float()


def constant(x):
    return torch.zeros(x.shape[0], 4)


def zero_policy(o):
    return np.zeros((o.shape[0], 2), np.float32)


def wiggle_policy(o):
    return np.stack([np.tanh(o[:, 0] - o[:, 2]), np.zeros(o.shape[0])], 1).astype(np.float32)


def _triplets(rng, b=40, k=6):
    clean = rng.standard_normal((b, CLEAN)).astype(np.float32)
    anchors = np.concatenate([clean, rng.standard_normal((b, NOISE)).astype(np.float32)], 1)
    pos = np.concatenate(
        [np.repeat(clean[:, None], k, 1), rng.standard_normal((b, k, NOISE)).astype(np.float32)], 2
    )
    neg = anchors[rng.integers(0, b, size=(b, k))]
    return anchors, pos, neg


def test_oracle_encoder_df_is_exactly_one():
    a, p, n = _triplets(np.random.default_rng(0))
    res = denoising_factor(oracle, a, p, n)
    assert isinstance(res, DFResult)
    assert res.pos == 0.0 and res.neg > 0 and res.df == 1.0


def test_noise_encoder_df_not_positive():
    venv = FakeStateVec(num_envs=8, T=40)
    res = evaluate(zero_policy, noise_only, venv, np.random.default_rng(1))
    assert res.df.df <= 0.01 and abs(res.df.df) < 0.05, res.df


def test_constant_encoder_df_zero_no_nan():
    a, p, n = _triplets(np.random.default_rng(0))
    res = denoising_factor(constant, a, p, n)
    assert res.df == 0.0 and res.pos == 0.0 and res.neg == 0.0
    assert not any(math.isnan(v) for v in (res.df, res.pos, res.neg))


def test_matches_brute_force_per_pair_loop():
    rng = np.random.default_rng(3)
    torch.manual_seed(0)
    lin = torch.nn.Linear(CLEAN + NOISE, 4)
    a, p, n = _triplets(rng, b=5, k=3)
    n = n[:, :2]  # K' != K is allowed
    res = denoising_factor(lin, a, p, n, batch_size=3)
    w, bias = lin.weight.detach().double().numpy(), lin.bias.detach().double().numpy()

    def phi(x):
        return w @ x.astype(np.float64) + bias

    pos = [np.sqrt(((phi(a[i]) - phi(p[i, j])) ** 2).sum()) for i in range(5) for j in range(3)]
    neg = [np.sqrt(((phi(a[i]) - phi(n[i, j])) ** 2).sum()) for i in range(5) for j in range(2)]
    mp, mn = sum(pos) / len(pos), sum(neg) / len(neg)
    assert res.pos == pytest.approx(mp, rel=1e-5)
    assert res.neg == pytest.approx(mn, rel=1e-5)
    assert res.df == pytest.approx((mn - mp) / (mn + mp), rel=1e-5)


def test_batch_size_and_chunking_do_not_change_result():
    torch.manual_seed(0)
    mlp = torch.nn.Sequential(torch.nn.Linear(CLEAN + NOISE, 16), torch.nn.ReLU(), torch.nn.Linear(16, 5))
    a, p, n = _triplets(np.random.default_rng(4), b=37, k=4)
    r1 = denoising_factor(mlp, a, p, n, batch_size=1)
    r2 = denoising_factor(mlp, torch.from_numpy(a), torch.from_numpy(p), torch.from_numpy(n), batch_size=4096)
    for x, y in zip((r1.df, r1.pos, r1.neg), (r2.df, r2.pos, r2.neg)):
        assert x == pytest.approx(y, rel=1e-6, abs=1e-9)
    ro = collect_rollout(wiggle_policy, FakeStateVec(num_envs=3, T=17))
    venv = FakeStateVec()
    d1, n1 = rollout_df(mlp, ro, venv, np.random.default_rng(9), df_k=5, chunk_size=7, batch_size=5)
    d2, n2 = rollout_df(mlp, ro, venv, np.random.default_rng(9), df_k=5, chunk_size=1000)
    assert n1 == n2 == 51
    for x, y in zip((d1.df, d1.pos, d1.neg), (d2.df, d2.pos, d2.neg)):
        assert x == pytest.approx(y, rel=1e-6, abs=1e-9)


def test_rollout_df_equals_denoising_factor_on_same_draws():
    """The batched evaluation path (features reused for anchors/negatives) equals the plain definition."""
    torch.manual_seed(1)
    lin = torch.nn.Linear(CLEAN + NOISE, 6)
    ro = collect_rollout(wiggle_policy, FakeStateVec(num_envs=2, T=9))
    venv = FakeStateVec()
    fast, _ = rollout_df(lin, ro, venv, np.random.default_rng(5), df_k=4, chunk_size=5)
    rng = np.random.default_rng(5)
    neg_idx = rng.integers(0, ro.obs.shape[0], size=(ro.obs.shape[0], 4))
    pos = np.concatenate([venv.emit(ro.clean_obs[s : s + 5], 4, rng) for s in range(0, ro.obs.shape[0], 5)])
    ref = denoising_factor(lin, ro.obs, pos, ro.obs[neg_idx])
    assert fast.df == pytest.approx(ref.df, rel=1e-6)
    assert fast.pos == pytest.approx(ref.pos, rel=1e-6) and fast.neg == pytest.approx(ref.neg, rel=1e-6)


def test_negatives_gathered_in_small_chunks_give_the_same_df(monkeypatch):
    """A large df_k gathers the (anchors, df_k, d) negatives chunk by chunk (40 GB at once for df_k = 1e6)."""
    import metricrl.evaluation.rollout as R

    torch.manual_seed(1)
    lin = torch.nn.Linear(CLEAN + NOISE, 6)
    ro = collect_rollout(wiggle_policy, FakeStateVec(num_envs=2, T=9))
    whole, _ = rollout_df(lin, ro, FakeStateVec(), np.random.default_rng(5), df_k=4)
    seen = []
    acc_add = R.DFAccumulator.add_negatives
    monkeypatch.setattr(R, "NEG_CHUNK_ELEMENTS", 4 * 6 * 5)   # 5 anchors' negatives at a time
    monkeypatch.setattr(R.DFAccumulator, "add_negatives",
                        lambda self, a, f: (seen.append(f.shape), acc_add(self, a, f)))
    chunked, _ = rollout_df(lin, ro, FakeStateVec(), np.random.default_rng(5), df_k=4)
    assert seen[0] == (5, 4, 6) and len(seen) == 4 and sum(s[0] for s in seen) == 18
    assert chunked.pos == whole.pos                                   # same draws
    assert chunked.neg == pytest.approx(whole.neg, rel=1e-12) and chunked.df == pytest.approx(whole.df, rel=1e-12)


def test_eval_mode_and_training_flags_restored():
    net = torch.nn.Sequential(torch.nn.Linear(CLEAN + NOISE, 8), torch.nn.Dropout(0.9), torch.nn.Linear(8, 3))
    net.train()
    net[2].eval()  # mixed flags must come back exactly
    a, p, n = _triplets(np.random.default_rng(0))
    r1 = denoising_factor(net, a, p, n)
    r2 = denoising_factor(net, a, p, n)
    assert r1 == r2  # dropout off during DF
    assert net.training and net[0].training and net[1].training and not net[2].training
    x = torch.from_numpy(a)
    out = denoising_factor(lambda t: net(t), a, p, n)  # plain callables are accepted
    assert math.isfinite(out.df)
    assert torch.is_grad_enabled() and x.grad is None


def test_shape_errors():
    a, p, n = _triplets(np.random.default_rng(0))
    with pytest.raises(ValueError, match="positives"):
        denoising_factor(oracle, a, p[:, :, :4], n)
    with pytest.raises(ValueError, match="negatives"):
        denoising_factor(oracle, a, p, n[:3])


def test_evaluate_returns_and_anchor_count():
    venv = FakeStateVec(num_envs=4, T=12)
    res = evaluate(wiggle_policy, oracle, venv, np.random.default_rng(0))
    expected = (np.arange(4) + 1.0) * 12 * 13 / 2
    np.testing.assert_allclose(res.returns, expected)
    assert res.return_mean == pytest.approx(expected.mean())
    assert res.num_anchors == 4 * 12 and (res.lengths == 12).all()
    assert res.df.df == 1.0 and res.df.pos == 0.0
    row = res.as_row("_id")
    assert row["df_id"] == 1.0 and row["return_id"] == res.return_mean
    # more episodes than envs, fewer than envs, no DF
    more = evaluate(zero_policy, None, FakeStateVec(num_envs=4, T=3), None, num_episodes=6, compute_df=False)
    np.testing.assert_allclose(more.returns, [6, 12, 18, 24, 6, 12])
    assert more.df is None and more.num_anchors == 0
    rng = np.random.default_rng(0)
    fewer = evaluate(zero_policy, oracle, FakeStateVec(num_envs=4, T=3), rng, num_episodes=2)
    np.testing.assert_allclose(fewer.returns, [6, 12])
    assert fewer.num_anchors == 2 * 3
    sub = evaluate(zero_policy, oracle, FakeStateVec(num_envs=4, T=10), rng, max_anchors=7)
    assert sub.num_anchors == 7 and sub.df.df == 1.0


def test_evaluate_positives_are_chunked_not_per_anchor():
    venv = FakeStateVec(num_envs=10, T=50)
    res = evaluate(zero_policy, noise_only, venv, np.random.default_rng(0), chunk_size=250)
    assert res.num_anchors == 500 and venv.emit_calls == 2


def test_evaluate_pixels_uint8():
    seen = []

    class PixEnc(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.scale = torch.nn.Parameter(torch.ones(()))

        def forward(self, x):
            seen.append(x.dtype)
            return (x[:, :, :2, :].float() / 255.0).flatten(1) * self.scale  # clean rows only

    venv = FakePixelVec(num_envs=3, T=5)
    res = evaluate(zero_policy, PixEnc(), venv, np.random.default_rng(0), df_k=4, chunk_size=4)
    assert set(seen) == {torch.uint8}
    assert res.num_anchors == 15 and res.df.df == 1.0
    torch.manual_seed(0)
    conv = torch.nn.Sequential(torch.nn.Conv2d(9, 4, 3), torch.nn.Flatten(), torch.nn.LazyLinear(5))
    res2 = evaluate(zero_policy, lambda x: conv(x.float() / 255.0), venv, np.random.default_rng(0), df_k=4)
    assert -1.0 <= res2.df.df <= 1.0 and res2.df.pos > 0


def test_real_state_env_integration():
    envs = pytest.importorskip("metricrl.envs")
    if not hasattr(envs, "make_vector"):
        pytest.skip("metricrl.envs.make_vector not available")
    venv = envs.make_vector("cheetah/run", obs="state", distraction="gaussian", seed=0, num_envs=2,
                            split="eval", time_limit=40)
    m = venv.clean_shape[0]
    res = evaluate(lambda o: np.zeros((o.shape[0], venv.action_dim), np.float32),
                   lambda x: x[:, :m].float(), venv, np.random.default_rng(0))
    assert res.num_anchors == 2 * venv.max_steps and res.returns.shape == (2,)
    assert np.isfinite(res.return_mean)
    assert res.df.df == pytest.approx(1.0, abs=1e-6)
    noisy = evaluate(lambda o: np.zeros((o.shape[0], venv.action_dim), np.float32),
                     lambda x: x[:, m:].float(), venv, np.random.default_rng(0))
    assert noisy.df.df < 0.1
    venv.close()


def test_auto_batch_size_caps_the_float_input_bytes():
    from metricrl.evaluation.df import auto_batch_size

    assert auto_batch_size((56,)) == 2048  # state: capped by max_batch
    assert auto_batch_size((9, 84, 84)) == 128  # 32 MiB // (4 * 63504) = 132 -> power of two below
    assert auto_batch_size((3, 84, 84)) == 256
    assert auto_batch_size((10**8,)) == 1  # larger than the cap: one at a time, never 0


def test_id_df_on_a_fixed_image_background_is_exactly_one_for_any_encoder():
    """decisions #12: the ID env shows the run's one image, so emit's positives equal their anchors and DF = 1 (up
    to float rounding) for an untrained agent; the OOD env (each env its own held-out image) does not give 1."""
    import warnings

    from metricrl.agents import make_agent
    from metricrl.training.config import build_config, env_settings, parse_overrides, resolve_agent_spec
    from metricrl.training.scoring import make_eval_envs, score_agent

    cfg = build_config(parse_overrides(["obs=pixels", "task=cartpole/balance", "distraction=images", "agent=sac",
                                        "eval_episodes=2", "max_episode_steps=6", "df_max_anchors=8", "df_k=4"]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ei, eo = make_eval_envs(cfg, env_settings(cfg))
    obs, info = ei.reset()
    positives = ei.emit(info["clean_obs"], 3, np.random.default_rng(0))
    assert all(np.array_equal(positives[:, k], obs) for k in range(3))    # byte for byte the anchors
    agent = make_agent(resolve_agent_spec(cfg), ei.obs_shape, ei.action_dim, 4)
    row = score_agent(agent, ei, eo, cfg, "cpu", step=0)
    # pos is 0 up to the encoder's float rounding (the same image in another batch position / batch size)
    assert row["pos_id"] <= 1e-4 * row["neg_id"] and row["df_id"] == pytest.approx(1.0, abs=1e-4)
    assert row["pos_ood"] > 0.01 * row["neg_ood"] and row["df_ood"] < 0.99
    ei.close(), eo.close()


def test_nan_features_give_nan_df_not_zero():
    # a diverged encoder used to score DF = 0.0 (den = NaN failed the "> 0" test): a plausible, wrong figure
    a, p, n = _triplets(np.random.default_rng(0))
    res = denoising_factor(lambda x: x * float("nan"), a, p, n)
    assert math.isnan(res.df) and math.isnan(res.pos) and math.isnan(res.neg)
    assert DFResult.from_scores(0.0, 0.0).df == 0.0  # the constant encoder's 0 stays


def test_lists_are_accepted_and_bad_encoder_outputs_are_named():
    a, p, n = _triplets(np.random.default_rng(0), b=3, k=2)
    want = denoising_factor(oracle, a, p, n)
    assert denoising_factor(oracle, a.tolist(), p.tolist(), n.tolist()) == want
    with pytest.raises(ValueError, match="must return a torch tensor of features"):
        denoising_factor(lambda x: x.numpy(), a, p, n)
    with pytest.raises(ValueError, match=r"b = 3 observations"):
        denoising_factor(lambda x: x[:1], a, p, n)


def test_float_pixels_in_0_255_are_refused_by_the_pixel_encoder():
    from metricrl.nets.encoders import make_encoder

    enc = make_encoder((9, 24, 24), 8, "layer_norm")
    x = np.random.default_rng(0).integers(0, 256, (2, 3, 9, 24, 24), dtype=np.uint8)
    a, p = x[:, 0], x[:, 1:]
    want = denoising_factor(enc, a, p, p[::-1])
    scaled = denoising_factor(enc, a / 255.0, p / 255.0, p[::-1] / 255.0)  # floats in [0, 1]: the same encoding
    assert scaled.df == pytest.approx(want.df, abs=1e-6) and scaled.pos == pytest.approx(want.pos, rel=1e-5)
    with pytest.raises(ValueError, match="float pixels above 1"):  # were encoded 255x too bright, silently
        denoising_factor(enc, a.astype(np.float32), p.astype(np.float32), p[::-1].astype(np.float32))


def test_a_float_module_on_uint8_pixels_gets_a_hint():
    # a researcher's own nn.Module (float weights) is handed the raw uint8 observations: torch's "mat1 and mat2
    # must have the same dtype" does not say why; the error must say what the encoder is given and the fix
    net = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(3 * 4 * 4, 2))
    a = np.zeros((2, 3, 4, 4), np.uint8)
    k = np.ones((2, 3, 3, 4, 4), np.uint8)
    with pytest.raises(ValueError, match=r"raw torch.uint8 observations .* x.float\(\) / 255"):
        denoising_factor(net, a, k, k)
    ok = denoising_factor(lambda x: net(x.float() / 255), a, k, k)  # the fix the message gives works
    assert np.isfinite(ok.df)


def test_a_conv_module_on_uint8_pixels_gets_the_hint_too():
    # torch's conv error ("Input type (unsigned char) and bias type (float)") has neither "dtype" nor "Byte"
    conv = torch.nn.Sequential(torch.nn.Conv2d(3, 2, 3), torch.nn.Flatten())
    a = np.zeros((2, 3, 5, 5), np.uint8)
    k = np.ones((2, 2, 3, 5, 5), np.uint8)
    with pytest.raises(ValueError, match=r"raw torch.uint8 observations .* x.float\(\) / 255"):
        denoising_factor(conv, a, k, k)


def test_a_float64_module_gets_float64_observations_and_a_wrapped_one_a_hint():
    a, p, n = _triplets(np.random.default_rng(0), b=3, k=2)
    net = torch.nn.Linear(CLEAN + NOISE, 4).double()
    seen = []
    net.register_forward_pre_hook(lambda m, args: seen.append(args[0].dtype))
    want = denoising_factor(lambda x: net(x.double()), a, p, n)
    assert denoising_factor(net, a, p, n) == want and set(seen) == {torch.float64}
    with pytest.raises(ValueError, match=r"float32 observations .* pass the module itself, or convert .* x.double\(\)"):
        denoising_factor(lambda x: net(x), a, p, n)


def test_a_bound_method_of_a_module_is_put_in_eval_mode():
    net = torch.nn.Sequential(torch.nn.Linear(CLEAN + NOISE, 8), torch.nn.Dropout(0.9), torch.nn.Linear(8, 3))
    a, p, n = _triplets(np.random.default_rng(0))
    r1, r2 = denoising_factor(net.forward, a, p, n), denoising_factor(net.forward, a, p, n)
    assert r1 == r2 == denoising_factor(net, a, p, n) and net.training  # dropout off, flag restored


def test_an_encoder_returning_numpy_is_told_to_return_a_tensor():
    a, p, n = _triplets(np.random.default_rng(0), b=3, k=2)
    with pytest.raises(ValueError, match=r"got a numpy.ndarray of shape \(3, 8\) \(return torch.as_tensor"):
        denoising_factor(lambda x: x.numpy(), a, p, n)


def test_float_0_255_images_given_to_a_wrapped_encoder_are_warned_about():
    from metricrl.nets.encoders import make_encoder

    enc = make_encoder((9, 24, 24), 8, "layer_norm")
    x = np.random.default_rng(0).integers(0, 256, (2, 3, 9, 24, 24), dtype=np.uint8)
    a, p = x[:, 0].astype(np.float32), x[:, 1:].astype(np.float32)
    with pytest.warns(RuntimeWarning, match=r"float images with whole values above 1 \(0..255 pixels\?\)"):
        denoising_factor(lambda t: enc(t), a, p, p[::-1])   # the check cannot see the pixel encoder inside
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        denoising_factor(lambda t: enc(t), a / 255, p / 255, (p / 255)[::-1])   # scaled (a reversed view): none
        s = np.random.default_rng(1).standard_normal((4, 2, 8)).astype(np.float32) * 5   # state: not images
        denoising_factor(lambda t: t, s[:, 0], s[:, 1:], s[:, 1:])


def test_an_out_of_memory_error_is_not_turned_into_a_dtype_hint():
    def oom(x):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: not enough memory: "
                           "you tried to allocate 123456789 bytes.")

    a = np.zeros((2, 3, 4, 4), np.uint8)
    k = np.ones((2, 2, 3, 4, 4), np.uint8)
    with pytest.raises(RuntimeError, match="not enough memory"):
        denoising_factor(oom, a, k, k)


def test_a_rollout_of_one_observation_is_refused_not_scored_minus_one():
    """Its only negative is itself (distance 0): DF = -1 whatever the encoder."""
    ro = collect_rollout(wiggle_policy, FakeStateVec(num_envs=1, T=1))
    assert ro.obs.shape[0] == 1
    with pytest.raises(ValueError, match="at least 2 rollout observations"):
        rollout_df(lambda x: x, ro, FakeStateVec(num_envs=1, T=1), np.random.default_rng(0), df_k=4)


def test_rng_may_be_an_int_seed_and_a_bad_one_is_refused_before_the_episodes():
    # an int was an AttributeError ('int' object has no attribute 'integers') after the whole rollout
    seeded = evaluate(zero_policy, noise_only, FakeStateVec(num_envs=3, T=6), 5)
    same = evaluate(zero_policy, noise_only, FakeStateVec(num_envs=3, T=6), np.random.default_rng(5))
    assert seeded.df == same.df and seeded.num_anchors == 18
    calls = []

    def policy(o):
        calls.append(1)
        return zero_policy(o)
    for bad in (None, "0", -1, True, 1.5):
        with pytest.raises(ValueError, match="rng must be a numpy.random.Generator or a non-negative int seed"):
            evaluate(policy, noise_only, FakeStateVec(num_envs=3, T=6), bad)
    with pytest.raises(ValueError, match="df_k must be >= 1"):
        evaluate(policy, noise_only, FakeStateVec(num_envs=3, T=6), 0, df_k=0)
    assert calls == []   # refused before any episode
