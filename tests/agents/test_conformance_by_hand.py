"""Conformance audit against reference-facts §3-§7 and decisions.md: every loss of one update recomputed by hand
from the agents' raw weights (plain tensor ops, no metricrl distance or loss function), the initialisation of
§3.1 and the soft-update rates. The Gaussian noise is fixed (``torch.randn_like`` -> EPS) so that the actor's
samples, RP's z_hat' and SimSR's sampled next latents are reproducible by hand; the EMA encoders and the
target critic are perturbed so that online / EMA mix-ups show."""

import copy
import math

import pytest
import torch

from metricrl.nets import models
import torch.nn.functional as F

from metricrl.agents import Batch, get_preset, make_agent

EPS = 0.3
PERM = torch.tensor([2, 0, 3, 1])
AR = 2.0                                   # action repeat: C = 100 x AR, MaxNorm radius 50 x AR


def lin(m, x):
    return x @ m.weight.T + m.bias


def ln(m, x):
    mu, var = x.mean(-1, keepdim=True), x.var(-1, unbiased=False, keepdim=True)
    return (x - mu) / torch.sqrt(var + m.eps) * m.weight + m.bias


def huber(d):
    return torch.where(d.abs() < 1, 0.5 * d * d, d.abs() - 0.5)


def max_norm_l1(z, radius):
    return z / torch.clamp(z.abs().sum(-1, keepdim=True) / radius, min=1.0)


def cos(u, v):
    return (u * v).sum(-1) / torch.clamp(u.norm(dim=-1) * v.norm(dim=-1), min=1e-9)


def mico(x, y, beta):
    c = cos(x, y)
    return x.pow(2).sum(-1) + y.pow(2).sum(-1) + beta * torch.atan2(torch.sqrt(torch.clamp(1 - c * c, min=1e-9)), c)


def encode(enc, x, post, ln_mod=None):
    """State MLP obs -> 256 -> 256 -> F with LeakyReLU(0.01), then the post-processing tokens in order."""
    t = enc.trunk
    lrelu = lambda v: torch.where(v > 0, v, 0.01 * v)   # noqa: E731
    z = lin(t[4], lrelu(lin(t[2], lrelu(lin(t[0], x)))))
    for tok in post:
        if tok == "l2":
            z = z / z.norm(dim=-1, keepdim=True)
        elif tok == "ln":
            z = ln(ln_mod if ln_mod is not None else enc.head.ln, z)
        elif tok == "mn":
            z = max_norm_l1(z, 50 * AR)
    return z


def transition(T, z, a):
    """-> (mean after MaxNorm, std in (1e-4, 10), MaxNorm(raw mean + std * EPS))."""
    h = torch.relu(ln(T.trunk[1], lin(T.trunk[0], torch.cat([z, a], -1))))
    raw = lin(T.fc_mu, h)
    norm = (lambda v: v) if T.radius is None else (lambda v: max_norm_l1(v, 50 * AR))
    sd = 1e-4 + (10 - 1e-4) * torch.sigmoid(lin(T.fc_sigma, h))
    return norm(raw), sd, norm(raw + sd * EPS)


def decoder(D, x):
    return lin(D.net[1], torch.relu(ln(D.net[0][1], lin(D.net[0][0], x))))


def twin_q(q, z, a):
    x = torch.cat([z, a], -1)
    out = []
    for i in range(2):
        h = torch.relu(x @ q.w1[i] + q.b1[i])
        h = torch.relu(h @ q.w2[i] + q.b2[i])
        out.append((h @ q.w3[i] + q.b3[i]).squeeze(-1))
    return torch.stack(out)


def policy(actor, feat):
    m = actor.mlp
    mu, raw = lin(m[4], torch.relu(lin(m[2], torch.relu(lin(m[0], feat))))).chunk(2, -1)
    log_std = -10 + 0.5 * (2 - -10) * (torch.tanh(raw) + 1)
    pi = torch.tanh(mu + EPS * log_std.exp())
    logp = (-0.5 * EPS ** 2 - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * mu.shape[-1]
    return pi, logp - torch.log(F.relu(1 - pi ** 2) + 1e-6).sum(-1)


# preset -> (post-processing of phi, of the latent-branch encoder (phi_tilde when isolated))
CASES = {
    "sac": ([], None), "sac-ln": (["ln"], None), "deepmdp": ([], []), "deepmdp-ln": (["ln"], ["ln"]),
    "dbc": ([], []), "dbc-normed": (["mn"], ["mn"]), "dbc-normed-ln": (["ln", "mn"], ["ln", "mn"]),
    "dbc-normed-huber": (["mn"], ["mn"]), "dbc-normed-target": (["mn"], ["mn"]),
    "dbc-normed-huber-target": (["mn"], ["mn"]), "mico": ([], []), "mico-ln": (["ln"], ["ln"]), "rap": ([], []),
    "simsr": (["l2"], ["l2"]), "simsr-ln": (["l2", "ln"], ["l2", "ln"]), "simsr-basic": (["l2"], ["l2"]),
    "simsr-basic-nozp": (["l2"], ["l2"]), "simsr-withrp": (["l2"], ["l2"]),
    "isolated-dbc": (["ln"], []), "isolated-dbc-normed": (["ln"], ["mn"]), "isolated-mico": (["ln"], []),
    "isolated-mico-zp-ln": (["ln"], ["ln"]), "isolated-simsr": (["ln"], ["l2"]), "isolated-zp": (["ln"], []),
    "isolated-deepmdp-nobaseln": ([], []), "isolated-simsr-zp-ln": (["ln"], ["l2", "ln"]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_every_loss_of_an_update_by_hand(name, monkeypatch):
    post, branch_post = CASES[name]
    torch.manual_seed(0)
    ag = make_agent(name, (5,), 2, AR)
    s = ag.spec
    ag.permutation_fn = lambda n: PERM
    g = torch.Generator().manual_seed(1)
    x, a = torch.randn(4, 5, generator=g), torch.rand(4, 2, generator=g) * 2 - 1
    r, xn = torch.tensor([0.0, 1.0, 2.5, 0.5]), torch.randn(4, 5, generator=g)
    with torch.no_grad():
        for m in ag.nets.modules():
            if isinstance(m, torch.nn.LayerNorm):
                m.weight.add_(0.05)
                m.bias.add_(0.02)
        for tgt in (ag.encoder_target, ag.critic_target) + ((ag.metric_encoder_target,) if s.isolated else ()):
            for p in tgt.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))
    monkeypatch.setattr(torch, "randn_like", lambda t, **kw: torch.full_like(t, EPS))
    # isolated agents' model samples come from their own generator (agent.branch_rng): fixed the same way
    monkeypatch.setattr(models, "_randn", lambda t, generator=None: torch.full_like(t, EPS))
    losses = ag.loss_graph(Batch(x, a, r, xn))

    with torch.no_grad():
        alpha = math.exp(math.log(0.1))
        z = encode(ag.encoder, x, post)
        # critic: y = r + 0.99 (min Q_bar(phi_bar(x'), a') - alpha log pi(a'|x')), a' from the online actor whose
        # features are the tied trunk + the actor's own post-processing (its LN never trains for state)
        pin, lpn = policy(ag.actor, encode(ag.encoder, xn, post, ag.actor.head.ln))
        y = r + 0.99 * (twin_q(ag.critic_target, encode(ag.encoder_target, xn, post), pin).min(0).values - alpha * lpn)
        q = twin_q(ag.critic, z, a)
        torch.testing.assert_close(losses["critic"], ((q - y) ** 2).mean(1).sum(), rtol=1e-5, atol=1e-6)
        pi, lp = policy(ag.actor, encode(ag.encoder, x, post, ag.actor.head.ln))
        torch.testing.assert_close(losses["actor"], (alpha * lp - twin_q(ag.critic, z, pi).min(0).values).mean(),
                                   rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(losses["alpha"], (alpha * (-lp + 2.0)).mean(), rtol=1e-5, atol=1e-6)
        if branch_post is None:
            assert "latent" not in losses
            return

        enc, enc_bar = (ag.metric_encoder, ag.metric_encoder_target) if s.isolated else (ag.encoder, ag.encoder_target)
        zb, zb_next = encode(enc, x, branch_post), encode(enc, xn, branch_post)       # ZP target: sg(online phi(x'))
        zbar, zbar_next = encode(enc_bar, x, branch_post), encode(enc_bar, xn, branch_post)
        want = torch.zeros(())
        if ag.transition is not None:
            mu, sd, sample = transition(ag.transition, zb, a)
        if s.zp:
            want = want + s.lambda_ZP * (0.5 * ((mu - zb_next) / sd) ** 2 + sd.log()).mean()
        if s.rp == "next_latent":     # R(z_hat'), z_hat' a sample of the predicted next latent
            want = want + s.lambda_RP * ((decoder(ag.reward_decoder, sample).squeeze(-1) - r) ** 2).mean()
        elif s.rp == "state_action":  # DeepMDP: R(z, a)
            want = want + s.lambda_RP * ((decoder(ag.reward_decoder, torch.cat([zb, a], -1)).squeeze(-1) - r) ** 2).mean()
        if s.reward_variance:         # RAP: L_SR = 0.5 mean[0.5((mu_R - r)/sigma_R)^2 + log sigma_R], weight 0.5
            out = decoder(ag.reward_var_decoder, zb)
            mr, sr = out[:, 0], 1e-4 + (1 - 1e-4) * torch.sigmoid(out[:, 1])
            want = want + 0.5 * 0.5 * (0.5 * ((mr - r) / sr) ** 2 + sr.log()).mean()
            var = sr ** 2
        if s.metric_loss is not None:
            j = PERM
            z2 = zbar if s.target_trick else zb
            d_r = {"huber": lambda: huber(r - r[j]), "abs": lambda: (r - r[j]).abs(),
                   "rap": lambda: (r - r[j]) ** 2 - var - var[j]}[s.d_R]()
            if s.next_latent == "transition_gaussian":
                m2, s2, _ = transition(ag.transition, z2, a)
                d_t = (torch.sqrt((m2 - m2[j]) ** 2 + (s2 - s2[j]) ** 2).mean(-1) if s.d_T == "L2_mean"
                       else huber(m2 - m2[j]).mean(-1) + huber(s2 - s2[j]).mean(-1)).clamp(0, 100 * AR)
            else:
                nxt = zbar_next if s.next_latent == "ema_encoder" else transition(ag.transition, z2, a)[2]
            if s.d_psi == "huber_mean":
                d_psi = huber(zb - z2[j]).mean(-1)
            elif s.d_psi == "mico":
                d_psi = mico(zb, z2[j], s.beta)
                if s.d_T == "psi":
                    d_t = mico(nxt, nxt[j], s.beta)
            else:
                d_psi, d_t = 1 - cos(zb, z2[j]), 1 - cos(nxt, nxt[j])
            if s.metric_loss == "mse":
                lm = ((d_psi - (d_r + 0.99 * d_t)) ** 2).mean()
            elif s.metric_loss == "huber":
                lm = huber(d_psi - (d_r + 0.99 * d_t)).mean()
            else:                     # RAP: Huber((d_Psi - c_T d_T)^2, c_R d_R)
                lm = huber((d_psi - 0.99 * d_t) ** 2 - d_r).mean()
            want = want + 0.5 * lm
        torch.testing.assert_close(losses["latent"], want, rtol=1e-4, atol=1e-6)


def _orthogonal(w, gain=1.0):
    w = w / gain
    m = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
    return torch.allclose(m, torch.eye(m.shape[0]), atol=1e-4)


def test_initialisation_of_reference_facts_3_1():
    torch.manual_seed(0)
    ag = make_agent(get_preset("dbc-normed").replace(hidden_dim=64), (9, 84, 84), 6, 4)
    enc = ag.encoder
    assert enc.trunk_dim == 32 * 35 * 35
    for i, conv in enumerate(enc.trunk.convs):      # delta-orthogonal, ReLU gain, zero bias, no padding
        assert conv.stride == ((2, 2) if i == 0 else (1, 1)) and conv.padding == (0, 0)
        centre = torch.zeros_like(conv.weight, dtype=torch.bool)
        centre[:, :, 1, 1] = True
        assert conv.weight[~centre].abs().max() == 0 and conv.bias.abs().max() == 0
        assert _orthogonal(conv.weight[:, :, 1, 1], math.sqrt(2.0))
    fc, afc = enc.head[0], ag.actor.head[0]         # the actor's own fc: orthogonal too, not a copy
    assert _orthogonal(fc.weight) and _orthogonal(afc.weight) and not torch.equal(fc.weight, afc.weight)
    assert enc.head[1].tokens == ag.actor.head[1].tokens == ("layer_norm", "max_norm")
    assert enc.head[1].ln.weight.eq(1).all() and enc.head[1].ln.bias.eq(0).all()
    for w in (ag.critic.w1, ag.critic.w2, ag.critic.w3):
        assert all(_orthogonal(w[i].T) for i in range(2))
    for m in ag.actor.mlp:
        if isinstance(m, torch.nn.Linear):
            assert _orthogonal(m.weight) and m.bias.abs().max() == 0
    first = ag.transition.trunk[0]                  # latent models: PyTorch default init
    assert first.weight.abs().max() <= 1 / math.sqrt(first.weight.shape[1]) + 1e-6 and first.bias.abs().max() > 0
    assert ag.log_alpha.item() == pytest.approx(math.log(0.1)) and ag.target_entropy == -6.0
    assert (ag.actor.log_std_min, ag.actor.log_std_max) == (-10.0, 2.0)
    st = make_agent("sac-ln", (56,), 6, 4)
    for m in st.encoder.trunk:
        if isinstance(m, torch.nn.Linear):
            assert _orthogonal(m.weight) and m.bias.abs().max() == 0
        elif isinstance(m, torch.nn.LeakyReLU):
            assert m.negative_slope == 0.01
    for p, q in zip(list(st.encoder.parameters()) + list(st.critic.parameters()),
                    list(st.encoder_target.parameters()) + list(st.critic_target.parameters())):
        assert torch.equal(p, q)


def test_soft_update_rates_and_the_state_actors_layer_norm():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    b = Batch(torch.randn(8, 7, generator=g), torch.rand(8, 2, generator=g) * 2 - 1, torch.rand(8, generator=g),
              torch.randn(8, 7, generator=g))
    ag = make_agent("isolated-mico-ln", (7,), 2, 4)
    old = {k: copy.deepcopy(m.state_dict()) for k, m in
           (("q", ag.critic_target), ("e", ag.encoder_target), ("m", ag.metric_encoder_target))}
    ag.update(b)
    for key, tgt, src, tau in (("q", ag.critic_target, ag.critic, 0.01), ("e", ag.encoder_target, ag.encoder, 0.05),
                               ("m", ag.metric_encoder_target, ag.metric_encoder, 0.05)):
        for k, v in tgt.state_dict().items():
            torch.testing.assert_close(v, (1 - tau) * old[key][k] + tau * src.state_dict()[k])
    # state encoders: the actor is detached at the encoder output, so its own LayerNorm never trains
    assert ag.actor.head.ln.weight.eq(1).all() and ag.actor.head.ln.bias.eq(0).all()
    assert not ag.encoder.head.ln.weight.eq(1).all()


def _oracle_update(ag, b, perm):
    """The reference's order (§3.2, §7.2-§7.5) written naively with .backward() on the agent's own modules:
    critic step; ZP / RP / SR / metric on a fresh phi(x), sg(phi(x')) and the (unchanged) EMA encoder; encoder +
    decoder steps; actor + alpha on fresh detached features; soft updates."""
    from metricrl.metrics.metric_loss import metric_loss

    s, opt = ag.spec, ag.optimizers
    obs, nxt, act, rew = b.obs, b.next_obs, b.action, b.reward
    with torch.no_grad():
        _, a2, lp2 = ag.actor.sample(ag.actor.head(ag.encoder.trunk(nxt)))
        y = rew + s.discount * (ag.critic_target(ag.encoder_target(nxt), a2).min(0).values - ag.log_alpha.exp() * lp2)
    q = ag.critic(ag.encoder(obs), act)
    for o in opt.values():
        o.zero_grad(set_to_none=True)
    (F.mse_loss(q[0], y) + F.mse_loss(q[1], y)).backward()
    opt["critic"].step()
    for o in opt.values():
        o.zero_grad(set_to_none=True)
    z = ag.encoder(obs)
    with torch.no_grad():
        z_next, zbar, zbar_next = ag.encoder(nxt), ag.encoder_target(obs), ag.encoder_target(nxt)
    total = 0.0
    if s.zp:
        total = total + s.lambda_ZP * ag.transition.nll(ag.transition(z, act), z_next)
    if s.rp == "next_latent":
        total = total + s.lambda_RP * F.mse_loss(ag.reward_decoder(ag.transition.sample(ag.transition(z, act))), rew)
    elif s.rp == "state_action":
        total = total + s.lambda_RP * F.mse_loss(ag.reward_decoder(torch.cat([z, act], -1)), rew)
    var = None
    if s.reward_variance:
        mr, sr = ag.reward_var_decoder(z)
        total = total + s.lambda_SR * 0.5 * (0.5 * ((mr - rew) / sr) ** 2 + sr.log()).mean()
        var = sr.detach() ** 2
    if s.has_metric:
        z2 = zbar if s.target_trick else z
        with torch.no_grad():
            if s.next_latent == "ema_encoder":
                kw = dict(next_mean=zbar_next)
            elif s.next_latent == "transition_sample":
                kw = dict(next_mean=ag.transition.sample(ag.transition(z2, act)))
            else:
                pm = ag.transition(z2, act)
                kw = dict(next_mean=pm.mean, next_std=pm.std)
        total = total + s.lambda_M * metric_loss(ag.metric_cfg, z, z2, rew, perm, reward_var=var, **kw)["loss"]
    total.backward()
    opt["encoder"].step()
    if "decoder" in opt:
        opt["decoder"].step()
    for o in opt.values():
        o.zero_grad(set_to_none=True)
    with torch.no_grad():
        h = ag.encoder.trunk(obs)
        z = ag.encoder.head(h)
    _, pi, lp = ag.actor.sample(ag.actor.head(h).detach())     # state: detached after the actor's own LN
    alpha = ag.log_alpha.exp()
    ((alpha.detach() * lp - ag.critic(z, pi).min(0).values).mean()
     + (alpha * (-lp - ag.target_entropy).detach()).mean()).backward()
    opt["actor"].step()
    opt["alpha"].step()
    with torch.no_grad():
        for tgt, src, tau in ((ag.critic_target, ag.critic, s.critic_tau), (ag.encoder_target, ag.encoder, s.encoder_tau)):
            for pt, p in zip(tgt.parameters(), src.parameters()):
                pt.mul_(1 - tau).add_(tau * p)


@pytest.mark.parametrize("name", ["deepmdp", "dbc-normed-target", "mico", "rap", "simsr-withrp", "simsr-basic-ln"])
def test_update_follows_the_reference_order_for_every_kind_of_target(name):
    g = torch.Generator().manual_seed(3)
    b = Batch(torch.randn(8, 7, generator=g), torch.rand(8, 2, generator=g) * 2 - 1, torch.rand(8, generator=g) * 2,
              torch.randn(8, 7, generator=g))
    perm = torch.tensor([3, 0, 5, 1, 7, 2, 6, 4])
    torch.manual_seed(1)
    ours = make_agent(name, (7,), 2, AR)
    ours.permutation_fn = lambda n: perm
    torch.manual_seed(1)
    ref = make_agent(name, (7,), 2, AR)
    for step in range(3):
        torch.manual_seed(10 + step)
        ours.update(b)
        torch.manual_seed(10 + step)
        _oracle_update(ref, b, perm)
    # Adam turns float-noise in near-zero gradient entries into differences of ~1e-5; a wrong gradient or a wrong
    # order shows as differences of the order of the learning rate (1e-3)
    for (k, v), (_, w) in zip(ours.nets.state_dict().items(), ref.nets.state_dict().items()):
        torch.testing.assert_close(v, w, rtol=1e-4, atol=5e-5, msg=k)
    torch.testing.assert_close(ours.log_alpha, ref.log_alpha)
