"""A user's distance or preset that would silently change what the paper's methods compute, or train on with a
wrong loss, is refused when it is registered or its preset validated (from a plugin audit)."""

from __future__ import annotations

import logging

import pytest
import torch

from metricrl.agents import get_preset, make_agent, register_preset
from metricrl import plugins
from metricrl.agents import presets as P
from metricrl.metrics import distances as D
from metricrl.metrics import register_distance


@pytest.fixture
def registries():
    """Leave the distance and preset registries as they were."""
    probed = getattr(D, "_PROBED", set())
    saved = {k: dict(v) for k, v in D._REGISTRIES.items()}, dict(P._PRESETS), set(probed)
    yield
    for k, v in saved[0].items():
        D._REGISTRIES[k].clear()
        D._REGISTRIES[k].update(v)
    P._PRESETS.clear()
    P._PRESETS.update(saved[1])
    probed.clear()
    probed.update(saved[2])


@pytest.mark.parametrize("body, match", [
    (lambda x, y, **_: (x - y).abs().mean(-1, keepdim=True), r"returned \(4, 1\) for a batch of 4 rows.*shape \(B,\)"),
    (lambda x, y, **_: (x - y).abs().mean(), r"returned \(\) for a batch of 4 rows"),
    (lambda x, y: (x - y).abs().mean(-1), r"fails on a test batch.*unexpected keyword argument 'beta'.*\*\*_"),
    (lambda x, y, **_: (x - y).abs().mean(-1) * float("nan"), r"returned a non-finite value on a test batch"),
])
def test_a_bad_psi_distance_is_refused_when_its_preset_is_made(registries, body, match):
    """A (B, 1) result broadcast against the (B,) target into a (B, B) MSE: 0.634 instead of 0.158 on 8 pairs,
    and the run trained to the end without a word."""
    register_distance("psi", "user_bad")(body)
    with pytest.raises(ValueError, match=r"MethodSpec 'mine': psi distance 'user_bad' " + match):
        register_preset(get_preset("dbc-normed").replace(name="mine", d_psi="user_bad"))
    with pytest.raises(ValueError, match="user_bad"):   # an override on a built-in preset: the same check
        get_preset("dbc").replace(d_psi="user_bad").validate()


def test_the_probe_calls_a_distance_as_the_metric_loss_will(registries):
    """A non-RAP preset passes var1 = var2 = None to d_R, and a deterministic model s1 = s2 = None to d_T: a
    distance that needs them passed a probe that always gave tensors, then failed after the warm-up."""
    register_distance("reward", "user_var")(lambda r1, r2, *, var1, var2: (r1 - r2).abs() + var1 + var2)
    with pytest.raises(ValueError, match=r"reward distance 'user_var' fails .* with var1 = var2 = None"):
        register_preset(get_preset("dbc").replace(name="mine-r", d_R="user_var"))
    register_distance("transition", "user_std")(lambda m1, m2, s1, s2: (m1 - m2).abs().sum(-1) + (s1 - s2).sum(-1))
    register_preset(get_preset("dbc").replace(name="mine-t", d_T="user_std"))   # probabilistic model: stds given
    with pytest.raises(ValueError, match=r"transition distance 'user_std' fails .* with s1 = s2 = None"):
        register_preset(get_preset("dbc").replace(name="mine-t2", d_T="user_std", transition="deterministic",
                                                   zp=False, rp="none", next_latent="transition_mean"))


def test_a_wrong_shape_reaching_the_metric_loss_is_an_error_not_a_broadcast():
    from metricrl.metrics import MetricConfig, metric_loss

    cfg = MetricConfig(d_psi="huber_mean", d_R="abs", d_T="psi")
    z = torch.randn(8, 5)
    with pytest.raises(ValueError, match=r"returned shape \(8, 1\) for 8 pairs"):
        metric_loss(cfg, z.unsqueeze(1), z.unsqueeze(1), torch.rand(8), torch.randperm(8), next_mean=z)


def test_a_built_in_distance_or_preset_name_is_not_taken_over_silently(registries, caplog):
    before = D.get_distance("psi", "huber_mean")
    with pytest.raises(ValueError, match=r"psi distance 'huber_mean' is built in .* register yours under a new name"):
        register_distance("psi", "huber_mean")(lambda x, y, **_: (x - y).sum(-1) * 0)
    assert D.get_distance("psi", "huber_mean") is before
    with caplog.at_level(logging.WARNING, logger="metricrl"):
        register_distance("psi", "huber_mean", overwrite=True)(lambda x, y, **_: (x - y).abs().sum(-1))
    assert "replaces a built-in distance" in caplog.text
    with pytest.raises(ValueError, match=r"preset 'dbc' is built in .*replace\(name='my-dbc'"):
        register_preset(get_preset("dbc-normed").replace(name="dbc"))
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="metricrl"):
        register_preset(get_preset("dbc-normed").replace(name="dbc"), overwrite=True)
    assert "replaces the built-in preset 'dbc'" in caplog.text


def test_a_users_own_name_defined_again_is_replaced_quietly_as_in_a_notebook(registries, caplog):
    cells = [{}, {}]
    with caplog.at_level(logging.WARNING, logger="metricrl"):
        for cell, body in zip(cells, ("abs()", "pow(2)")):   # one notebook cell, run, edited and run again
            exec(f"def mine(x, y, **_):\n    return (x - y).{body}.sum(-1)\n", {"__name__": "__main__"}, cell)
            register_distance("psi", "nb_dist")(cell["mine"])
    assert D.get_distance("psi", "nb_dist") is cells[1]["mine"] and "registered twice" not in caplog.text
    with caplog.at_level(logging.WARNING, logger="metricrl"):
        register_distance("psi", "nb_dist")(lambda x, y, **_: (x - y).sum(-1))   # another function: told
    assert "psi distance 'nb_dist' is registered twice" in caplog.text


def test_an_ln_twin_of_a_users_preset_names_the_override(registries):
    register_preset(get_preset("dbc").replace(name="user-m", description="mine"))
    with pytest.raises(ValueError, match=r"'-ln' twins exist for the built-in presets only: pass agent=user-m "
                                         r"agent.layer_norm=true"):
        get_preset("user-m-ln")
    assert make_agent(get_preset("user-m").replace(layer_norm=True), (8,), 2, 2).encoder.head.tokens[0] == "layer_norm"


def test_a_plugin_listed_twice_is_imported_once(tmp_path, monkeypatch, registries):
    plugin = tmp_path / "twice.py"
    plugin.write_text("from metricrl.agents import get_preset, register_preset\n"
                      "register_preset(get_preset('sac').replace(name='twice-sac', description='x'))\n")
    monkeypatch.setattr(plugins, "_PLUGINS_LOADED", False)
    monkeypatch.setenv(P.PLUGIN_ENV, f"{plugin},{plugin}")
    assert P.load_plugins() == [str(plugin)]   # the second import said: preset 'twice-sac' already exists
    assert "twice-sac" in P.list_presets()


def test_the_import_time_distance_probe_starts_no_worker_threads(tmp_path):
    """The probe runs torch ops when the built-in presets are registered, at import. Worker threads started by a
    parallel op before the runner's torch.set_flush_denormal would keep denormals (measured: half of a 4M-element
    product unflushed after one parallel op first), slowing Adam 8x after ~800 updates (docs/agents.md Speed)."""
    import subprocess
    import sys

    code = ("import torch, metricrl.agents\n"
            "torch.set_flush_denormal(True); torch.set_num_threads(2)\n"
            "y = torch.full((1 << 22,), 1e-30) * 1e-10\n"
            "print(int((y != 0).sum()))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "0"


@pytest.mark.parametrize("name", ["my dbc", "", "a=b", "dbc/v2", "x,y", "dbc[lr]", "-dbc", " dbc"])
def test_a_preset_name_the_command_line_and_reports_cannot_carry_is_refused(registries, name):
    # 'my dbc' / 'a=b' registered, then agent=<name> could not be typed and report labels split on '['
    with pytest.raises(ValueError, match="preset name .*use letters, digits and"):
        register_preset(get_preset("dbc").replace(name=name))
    assert name not in P._PRESETS
    assert register_preset(get_preset("dbc").replace(name="my-dbc_v2.1+zp")).name in P._PRESETS


def test_register_distance_wants_a_function_and_a_name(registries):
    with pytest.raises(TypeError, match=r"register_distance\('psi', 'x2'\) decorates a function"):
        register_distance("psi", "x2")(3)        # was accepted; the first update then failed
    for bad in ("", " x", None):
        with pytest.raises(ValueError, match="distance name .*non-empty name"):
            register_distance("psi", bad)
    assert "x2" not in D._REGISTRIES["psi"]
