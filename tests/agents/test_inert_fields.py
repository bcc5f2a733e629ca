"""MethodSpec.inert_fields: the fields a spec ignores (the runner warns when a command line sets one).

Checked against behaviour, not against the rules' own text: for every benchmarked preset (and an isolated
and a MaxNorm one), changing any field it reports as inert leaves every parameter bit-identical after a
few updates; and no preset sets a field it would call inert."""

import pytest
import torch

from conftest import state_batch
from metricrl.agents import BENCHMARKED, MethodSpec, get_preset, list_presets, make_agent

# a different, valid value for every field inert_fields can name
OTHER = {
    "lambda_M": 0.3, "d_R": "abs", "d_T": "psi", "d_psi": "mico", "next_latent": "ema_encoder",
    "target_trick": True, "beta": 0.7, "mico_half_norm": True, "c_R": 0.5, "c_T": 0.5,
    "lambda_ZP": 0.3, "zp_detach": True, "lambda_RP": 0.3, "rp_detach": True, "lambda_SR": 0.3,
    "model_hidden_dim": 64, "decoder_lr": 3e-4, "decoder_weight_decay": 1e-3, "ensemble_size": 3,
    "sigma_min": 1e-3, "sigma_max": 5.0, "iso_feature_dim": 20, "iso_encoder_post": "l2_norm",
    "iso_layer_norm": True, "iso_max_norm": True, "iso_lr": 3e-4, "max_norm_p": 2, "max_norm_radius": 7.0,
    "encoder_lr": 3e-4,
}


def _params_after_updates(spec: MethodSpec, n=3):
    torch.manual_seed(0)
    agent = make_agent(spec, (56,), 6, action_repeat=2)
    torch.manual_seed(1)
    for i in range(n):
        agent.update(state_batch(seed=i))
    return [p.detach().clone() for p in agent.nets.parameters()] + [agent.log_alpha.detach().clone()]


@pytest.mark.parametrize("name", [*BENCHMARKED, "isolated-simsr", "dbc-normed-target"])
def test_changing_an_inert_field_changes_nothing(name):
    spec = get_preset(name)
    inert = spec.inert_fields()
    assert set(inert) <= set(OTHER), sorted(set(inert) - set(OTHER))
    ref = _params_after_updates(spec)
    for field in inert:
        changed = spec.replace(**{field: OTHER[field]})
        got = _params_after_updates(changed)
        assert len(got) == len(ref) and all(torch.equal(a, b) for a, b in zip(ref, got)), \
            f"{name}: {field} is reported inert ({inert[field]}) but changes the training"


def test_known_cases_and_no_preset_sets_an_inert_field():
    assert "lambda_M" in get_preset("sac").inert_fields() and "lambda_M" not in get_preset("dbc").inert_fields()
    assert "beta" in get_preset("dbc").inert_fields() and "beta" not in get_preset("mico").inert_fields()
    assert "c_T" in get_preset("sac").inert_fields()
    assert "c_T" not in get_preset("sac").replace(max_norm=True).inert_fields()  # the radius comes from c_R, c_T
    assert "encoder_lr" in get_preset("sac").inert_fields() and "encoder_lr" not in get_preset("deepmdp").inert_fields()
    default = MethodSpec()
    for name in list_presets():
        spec = get_preset(name)
        set_by_preset = {k for k, v in spec.to_dict().items()
                         if k not in ("name", "description") and v != getattr(default, k)}
        assert not set_by_preset & set(spec.inert_fields()), name
