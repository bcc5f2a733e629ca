import pytest
import torch

from conftest import state_batch
from metricrl.agents import get_preset, make_agent
from metricrl.nets import PostProcess, make_encoder, max_norm


def test_max_norm_keeps_every_output_in_the_ball():
    z = torch.randn(64, 50) * torch.logspace(-2, 3, 64).unsqueeze(1)
    for p, r in ((1, 100.0), (2, 3.0)):
        out = max_norm(z, p, r)
        n = torch.linalg.vector_norm(out, ord=p, dim=-1)
        assert (n <= r * (1 + 1e-5)).all()
        small = torch.linalg.vector_norm(z, ord=p, dim=-1) <= r
        torch.testing.assert_close(out[small], z[small])


def test_l2_norm_and_l2_then_layer_norm():
    x = torch.randn(32, 56) * 10
    enc = make_encoder((56,), 50, "l2_norm")
    torch.testing.assert_close(enc(x).norm(dim=-1), torch.ones(32))
    enc2 = make_encoder((56,), 50, "l2_norm+layer_norm")
    out = enc2(x)
    torch.testing.assert_close(out.mean(-1), torch.zeros(32), atol=1e-5, rtol=0)
    assert PostProcess(50, "l2_norm+layer_norm").tokens == ("l2_norm", "layer_norm")
    # a zero feature row stays zero (norm clamped at 1e-12, as F.normalize), no NaN
    z = torch.cat([torch.zeros(1, 50), torch.randn(3, 50)])
    torch.testing.assert_close(PostProcess(50, "l2_norm")(z), z / z.norm(dim=-1, keepdim=True).clamp_min(1e-12))


@pytest.mark.parametrize("ar", [2, 4, 8])
def test_dbc_normed_radius_is_50_times_action_repeat(ar):
    agent = make_agent("dbc-normed", (56,), 6, action_repeat=ar)
    assert agent.max_norm_radius == pytest.approx(50.0 * ar)
    assert agent.metric_bound == pytest.approx(100.0 * ar)
    assert agent.encoder.head.tokens == ("max_norm",) and agent.encoder.head.p == 1.0
    assert agent.transition.radius == pytest.approx(50.0 * ar)
    x = torch.randn(16, 56) * 1e4
    assert (agent.encoder(x).abs().sum(-1) <= 50 * ar * (1 + 1e-5)).all()
    b = state_batch()
    pred = agent.transition(agent.encoder(b.obs) * 1e3, b.action)
    assert (pred.mean.abs().sum(-1) <= 50 * ar * (1 + 1e-5)).all()
    assert (agent.transition.sample(pred).abs().sum(-1) <= 50 * ar * (1 + 1e-5)).all()


def test_pixel_default_is_layer_norm_and_simsr_ln_is_l2_then_ln():
    pix = make_agent("sac", (9, 84, 84), 6, 4)
    assert pix.encoder.head[1].tokens == ("layer_norm",)
    assert make_agent("sac", (56,), 6, 4).encoder.head.tokens == ()
    assert make_agent("simsr-ln", (56,), 6, 4).encoder.head.tokens == ("l2_norm", "layer_norm")
    assert make_agent("dbc-normed-ln", (56,), 6, 4).encoder.head.tokens == ("layer_norm", "max_norm")
    assert make_agent("dbc-normed", (9, 84, 84), 6, 4).encoder.head[1].tokens == ("layer_norm", "max_norm")
    assert get_preset("rap").feature_dim == 100


def test_sac_ae_tanh_after_layer_norm_is_an_override():
    """encoder_post=layer_norm+tanh: tanh(LN(h)), SAC-AE's encoder output (the reference has LN only)."""
    agent = make_agent(get_preset("sac").replace(encoder_post="layer_norm+tanh"), (9, 84, 84), 6, 4)
    head = agent.encoder.head[1]
    assert head.tokens == ("layer_norm", "tanh")
    h = torch.randn(8, 50) * 5
    torch.testing.assert_close(head(h), torch.tanh(torch.nn.functional.layer_norm(h, (50,), head.ln.weight,
                                                                                  head.ln.bias, head.ln.eps)))
    out = agent.encoder(torch.randint(0, 256, (4, 9, 84, 84), dtype=torch.uint8).float())
    assert out.abs().max() < 1
