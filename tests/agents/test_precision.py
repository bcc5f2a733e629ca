"""precision='bf16': the pixel encoder's convs and fc compute in bfloat16 on float32 parameters."""

import pytest
import torch
import torch.nn.functional as F

from conftest import pixel_batch
from metricrl.agents import get_preset, make_agent
from metricrl.nets import make_encoder


def _pixels(b=4, hw=24, seed=0):
    return torch.randint(0, 256, (b, 9, hw, hw), generator=torch.Generator().manual_seed(seed), dtype=torch.uint8)


def _pair():
    torch.manual_seed(0)
    fp = make_encoder((9, 24, 24), 16, "none")
    bf = make_encoder((9, 24, 24), 16, "none")
    bf.load_state_dict(fp.state_dict())
    return fp, bf.set_precision("bf16")


def test_bf16_features_match_a_hand_bfloat16_computation_and_stay_close_to_fp32():
    fp, bf = _pair()
    x = _pixels()
    with torch.no_grad():
        z_fp, z_bf = fp(x), bf(x)
        # independent computation: NCHW bfloat16 convs on x / 255, ReLU, (H, W, C) flattening, bfloat16 fc
        h = x.to(torch.bfloat16) / 255.0
        for conv in bf.trunk.convs:
            h = F.relu(F.conv2d(h, conv.weight.bfloat16(), conv.bias.bfloat16(), stride=conv.stride))
        h = h.permute(0, 2, 3, 1).reshape(x.shape[0], -1)
        fc = bf.head[0]
        ref = F.linear(h, fc.weight.bfloat16(), fc.bias.bfloat16()).float()
    assert z_bf.dtype == torch.float32 and z_bf.shape == z_fp.shape
    assert bf.precision == "bf16" and fp.precision == "fp32"
    assert not torch.equal(z_bf, z_fp)                     # bfloat16 really ran
    torch.testing.assert_close(z_bf, ref, rtol=2e-2, atol=2e-2)
    rel = (z_bf - z_fp).norm() / z_fp.norm()
    assert rel < 2e-2, rel                                   # bfloat16 keeps ~3 significant digits


def test_bf16_gradients_reach_the_float32_parameters_and_point_the_same_way():
    fp, bf = _pair()
    x = _pixels()
    target = torch.randn(x.shape[0], 16, generator=torch.Generator().manual_seed(1))
    grads = {}
    for name, enc in (("fp", fp), ("bf", bf)):
        loss = (enc(x) - target).pow(2).mean()
        loss.backward()
        grads[name] = torch.cat([p.grad.flatten() for p in enc.parameters()])
        assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in enc.parameters())
    cos = F.cosine_similarity(grads["fp"], grads["bf"], dim=0)
    assert cos > 0.99, cos


def test_unknown_precision_and_state_agents_are_refused():
    enc = make_encoder((9, 24, 24), 16, "none")
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        enc.set_precision("fp16")
    with pytest.raises(ValueError, match="pixel encoder only"):
        make_agent("sac", (56,), 6, action_repeat=2, precision="bf16")


@pytest.mark.parametrize("name", ["sac", "mico", "simsr", "isolated-dbc"])
def test_bf16_agent_updates_finitely_and_acts(name):
    agent = make_agent(get_preset(name).replace(hidden_dim=64), (9, 84, 84), 6, action_repeat=4,
                       precision="bf16")
    encoders = [agent.encoder, agent.encoder_target, agent.metric_encoder, agent.metric_encoder_target]
    assert all(e.precision == "bf16" for e in encoders)
    batch = pixel_batch(B=4)
    before = {k: v.clone() for k, v in agent.nets.state_dict().items()}
    for _ in range(5):
        terms = agent.update(batch)
    assert all(torch.isfinite(v).all() for v in terms.values()), terms
    after = agent.nets.state_dict()
    assert all(v.dtype == before[k].dtype for k, v in after.items())        # parameters stay float32
    assert not torch.equal(before["encoder.trunk.convs.0.weight"], after["encoder.trunk.convs.0.weight"])
    a = agent.act(batch.obs[:2].numpy())
    assert a.dtype.name == "float32" and a.shape == (2, 6) and (abs(a) <= 1).all()
    with torch.no_grad():
        z = agent.eval_encoder(batch.obs)
    assert z.dtype == torch.float32 and torch.isfinite(z).all()
