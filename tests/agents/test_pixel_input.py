import torch
import torch.nn.functional as F

from metricrl.nets import make_encoder, pixels_to_float


def _pixels(b=3, hw=20):
    return torch.randint(0, 256, (b, 9, hw, hw), generator=torch.Generator().manual_seed(0), dtype=torch.uint8)


def test_pixels_to_float_is_the_reference_scaling_in_channels_last():
    x = _pixels()
    y = pixels_to_float(x)
    assert y.dtype == torch.float32 and y.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(y, x.float() / 255.0)


def test_encoder_takes_uint8_or_prescaled_floats_alike_and_matches_plain_convs():
    torch.manual_seed(0)
    enc = make_encoder((9, 20, 20), 8, "layer_norm")
    x = _pixels()
    with torch.no_grad():
        a, b = enc.trunk(x), enc.trunk(pixels_to_float(x))
        # independent computation: NCHW convs on x / 255, ReLU, flattened in (H, W, C) order
        h = x.float() / 255.0
        for conv in enc.trunk.convs:
            h = F.relu(F.conv2d(h, conv.weight, conv.bias, stride=conv.stride))
        ref = h.permute(0, 2, 3, 1).reshape(x.shape[0], -1)
    assert torch.equal(a, b)
    assert a.shape == (3, enc.trunk_dim)
    torch.testing.assert_close(a, ref, rtol=1e-5, atol=1e-6)
