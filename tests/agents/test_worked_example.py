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


PLUGIN = '''
import torch.nn.functional as F
from metricrl.agents import get_preset, register_preset
from metricrl.metrics import huber, register_distance

@register_distance("psi", "cos_huber")
def cos_huber(x, y, **_):
    """(1 - cos(x, y)) + scaled Huber distance."""
    return (1.0 - F.cosine_similarity(x, y, dim=-1, eps=1e-9)) + huber(x - y).mean(-1)

register_preset(get_preset("dbc-normed").replace(
    name="dbc-cos", description="DBC-normed with a cosine + scaled-Huber d_Psi, target trick and LayerNorm",
    d_psi="cos_huber", target_trick=True, layer_norm=True))
'''


def test_a_users_method_runs_from_the_command_line_through_metricrl_plugins(tmp_path):
    """The docs' method in a file of the user's, named in METRICRL_PLUGINS: train, resume, evaluate, presets
    and sweeps (whose trainers inherit the environment) all find it; without it the error says how."""
    import json
    import os
    import subprocess
    import sys

    plugin = tmp_path / "my_methods.py"
    plugin.write_text(PLUGIN)
    env = dict(os.environ, METRICRL_PLUGINS=str(plugin))
    tiny = ["agent=dbc-cos", "task=cartpole/balance", "num_envs=2", "eval_episodes=2", "max_episode_steps=10",
            "init_steps=40", "init_updates=4", "batch_size=16", "eval_every=40", "quiet=true", "threads=1",
            "df_k=4", "checkpoint_minutes=0"]

    def cli(*args, environ=env):
        return subprocess.run([sys.executable, "-m", "metricrl", *args], capture_output=True, text=True,
                              env=environ, timeout=300)

    out = tmp_path / "run"
    r = cli("train", *tiny, "steps=40", f"out={out}")
    assert r.returncode == 0, r.stderr
    r = cli("train", *tiny, "steps=80", f"out={out}")  # resume: a fresh process, the plugin loaded again
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["step"] == 80
    assert "d_psi: cos_huber" in (out / "config.yaml").read_text()
    r = cli("evaluate", str(out))
    assert r.returncode == 0 and "ID  return" in r.stdout, r.stderr
    r = cli("presets")
    assert any(line.split()[0] == "dbc-cos" for line in r.stdout.splitlines() if line.strip())
    sweep = tmp_path / "s.yaml"
    sweep.write_text("base: {obs: state, distraction: gaussian, task: cartpole/balance}\n"
                     "grid: {agent: [dbc-normed, dbc-cos]}\nseeds: [1, 2]\n")
    r = cli("sweep", str(sweep), f"root={tmp_path / 'runs'}", "dry_run=true")
    assert r.returncode == 0 and "4 runs in sweep" in r.stdout, r.stderr

    no_plugin = {k: v for k, v in env.items() if k != "METRICRL_PLUGINS"}
    r = cli("train", *tiny, f"out={tmp_path / 'other'}", environ=no_plugin)
    assert r.returncode == 2 and "unknown preset 'dbc-cos'" in r.stderr and "METRICRL_PLUGINS" in r.stderr
    bad = dict(env, METRICRL_PLUGINS=str(tmp_path / "nope.py"))
    r = cli("train", *tiny, f"out={tmp_path / 'other'}", environ=bad)
    assert r.returncode == 2 and "METRICRL_PLUGINS: cannot import" in r.stderr and "Traceback" not in r.stderr


def test_installed_packages_register_methods_through_the_entry_point_group(monkeypatch, tmp_path):
    import importlib.metadata
    import sys

    import metricrl.agents.presets as P
    from metricrl import plugins

    pkg = tmp_path / "my_pkg_methods.py"
    pkg.write_text(PLUGIN.replace('name="dbc-cos"', 'name="dbc-cos-ep"').replace('"cos_huber"', '"cos_huber_ep"'))
    monkeypatch.syspath_prepend(str(tmp_path))
    ep = importlib.metadata.EntryPoint(name="mine", value="my_pkg_methods", group=P.PLUGIN_GROUP)
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda group=None: [ep] if group == P.PLUGIN_GROUP else [])
    monkeypatch.setattr(plugins, "_PLUGINS_LOADED", False)
    monkeypatch.delenv(P.PLUGIN_ENV, raising=False)
    try:
        assert P.get_preset("dbc-cos-ep").d_psi == "cos_huber_ep"
        assert P.load_plugins() == []  # once per process
    finally:
        P._PRESETS.pop("dbc-cos-ep", None)
        sys.modules.pop("my_pkg_methods", None)
