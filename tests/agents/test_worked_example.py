"""The worked example of docs/agents.md ("Defining a new method"), verbatim."""

import torch
import torch.nn.functional as F

from conftest import state_batch


def test_worked_example_from_the_docs():
    # --- begin docs example ---
    from metricrl.agents import get_preset, list_presets, make_agent, register_preset
    from metricrl.metrics import huber, register_distance

    @register_distance("psi", "cos_huber")
    def cos_huber(x, y, **_):
        """(1 - cos(x, y)) + scaled Huber distance."""
        return (1.0 - F.cosine_similarity(x, y, dim=-1, eps=1e-9)) + huber(x - y).mean(-1)

    register_preset(get_preset("dbc-normed").replace(
        name="dbc-cos", description="DBC-normed with a cosine + scaled-Huber d_Psi, target trick and LayerNorm",
        d_psi="cos_huber", target_trick=True, layer_norm=True), overwrite=True)

    agent = make_agent("dbc-cos", obs_shape=(56,), action_dim=6, action_repeat=2)
    # --- end docs example ---
    assert "dbc-cos" in list_presets()
    assert agent.encoder.head.tokens == ("layer_norm", "max_norm")
    terms = agent.update(state_batch())
    assert torch.isfinite(terms["metric/loss"]) and "aux/zp" in terms
