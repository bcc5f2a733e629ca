"""The run configuration: overrides win over presets, bad keys/values fail before any work."""

from __future__ import annotations

import subprocess
import sys

import pytest

from metricrl.training import ConfigError, build_config, parse_overrides
from metricrl.training.config import resolve_agent_spec
from metricrl.training.scoring import reporting_window


def cfg(*args):
    return build_config(parse_overrides(list(args)))


def test_overrides_are_typed_and_win_over_presets():
    c = cfg("agent=dbc", "agent.lambda_M=0.25", "seed=3", "noise_std=8", "task=walker/walk")
    assert c.seed == 3 and c.noise_std == 8.0 and isinstance(c.noise_std, float)
    spec = resolve_agent_spec(c)
    assert spec.lambda_M == 0.25  # the preset's 0.5 loses to the command line
    assert resolve_agent_spec(cfg("agent=dbc")).lambda_M == 0.5


@pytest.mark.parametrize("args, match", [
    (["nosie_std=1"], "unknown config key 'nosie_std'.*noise_std"),
    (["obs=rgb"], "obs='rgb'.*state, pixels"),
    (["task=cheetah/walk"], "cheetah/run"),
    (["agent=dbcc"], "dbc"),
    (["agent=dbc", "agent.lamda_M=1"], "lamda_M"),
    (["distraction=video"], "pixel"),
    (["obs=pixels", "distraction=random_projection"], "random_projection"),
    (["steps=-5"], "steps must be positive"),
    (["seed=abc"], "seed must be an integer"),
    (["obs=pixels", "media_dir=/no/such/folder"], "media_dir=.*does not exist"),  # state runs: a warning
    (["device=cuda"], "CUDA"),
    (["window=[10,5]"], "window"),
    (["obs=pixels", "distraction=clean", "precision=fp16"], "precision='fp16'.*fp32, bf16"),
    (["precision=bf16"], "precision=bf16 applies to the pixel encoder only"),
    (["log_every=0"], "log_every must be positive"),
    (["checkpoint_minutes=-1"], "checkpoint_minutes must be >= 0"),
    (["max_episode_steps=0"], "max_episode_steps must be positive"),
    (["out=" + __file__], "is a file, not a run folder"),
    (["obs=pixels", "distraction=image"], r"choose one of none, images.*\. Did you mean images"),
    (["noise_std=-1"], "noise_std must be a finite number >= 0, got -1.0"),  # a sweep validates here only
    (["distraction=random_projection", "proj_std=0"], "proj_std must be a finite number > 0"),
    (["obs=pixels", "distraction=noise", "pixel_noise_std=-0.5"], "pixel_noise_std must be a finite number >= 0"),
    # accepted once, then a traceback mid-run (the first evaluation / update / summary) or silently never true
    (["df_max_anchors=0"], "df_max_anchors must be >= 1 or null"),
    (["window=[1,b]"], r"window must be \[lo, hi\], two numbers"),
    (["window=[a,b]"], r"window must be \[lo, hi\], two numbers"),
    (["replay_ratio=.inf"], "replay_ratio must be a finite number"),
    (["replay_ratio=.nan"], "replay_ratio must be a finite number"),
    (["checkpoint_minutes=.nan"], "checkpoint_minutes must be >= 0"),
    (["seed=-1"], "^seed must be >= 0, got -1"),  # was about projection_seed, a key nobody typed
    (["eval_every=abc"], "eval_every must be an integer or null"),
    # a close match regardless of case, and for agent.* fields too
    (["obs=State"], "Did you mean state"),
    (["agent=SAC"], "did you mean sac"),
    (["agent=dbc", "agent.lamda_M=1"], "agent.lamda_M: Did you mean lambda_M"),
])
def test_bad_input_fails_with_a_message_naming_the_key(args, match):
    import torch

    if args == ["device=cuda"] and torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    with pytest.raises(ConfigError, match=match):
        cfg(*args)


def test_distraction_default_follows_the_obs_type():
    # `obs=pixels` alone used to fail: the one default "gaussian" is a state setting
    assert cfg().distraction == "gaussian"
    assert cfg("obs=pixels").distraction == "video"
    assert cfg("obs=pixels", "distraction=null").distraction == "video"
    assert cfg("obs=pixels", "distraction=noise").distraction == "noise"  # a given value always wins
    assert cfg("obs=state", "distraction=none").distraction == "none"


def test_replay_smaller_than_a_batch_names_both_values():
    with pytest.raises(ConfigError, match="batch_size=128 is larger than replay_capacity=10"):
        cfg("replay_capacity=10")


def test_exponent_numbers_parse_as_numbers():
    # PyYAML's YAML 1.1 rules read "1e-4" as a string; researchers write it everywhere
    c = cfg("agent=simsr", "agent.lambda_M=1e-4", "agent.encoder_lr=5E-4", "steps=1e5", "replay_ratio=2e-1")
    spec = resolve_agent_spec(c)
    assert spec.lambda_M == 1e-4 and spec.encoder_lr == 5e-4
    assert c.steps == 100_000 and isinstance(c.steps, int) and c.replay_ratio == 0.2
    assert cfg("task=cheetah/run").task == "cheetah/run" and cfg("seed=7").seed == 7


def test_non_numeric_agent_value_fails_before_any_work():
    with pytest.raises(ConfigError, match="agent.lambda_M.*lambda_M must be a number, got 'abc'"):
        cfg("agent=sac", "agent.lambda_M=abc")


def test_reporting_window_paper_and_short_runs():
    assert reporting_window(cfg("steps=2500000")) == (1_950_000, 2_050_000)
    assert reporting_window(cfg("steps=100000")) == (95_000, 100_000)
    assert reporting_window(cfg("steps=100000", "window=[10,20]")) == (10, 20)


def test_cli_reports_bad_key_without_traceback():
    p = subprocess.run([sys.executable, "-m", "metricrl", "train", "agent=sac", "bogus=1"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "unknown config key 'bogus'" in p.stderr and "Traceback" not in p.stderr


def test_cli_help_and_listings():
    p = subprocess.run([sys.executable, "-m", "metricrl", "train", "--help"], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0 and "agent=<preset>" in p.stdout and "replay_ratio" in p.stdout
    p = subprocess.run([sys.executable, "-m", "metricrl", "presets"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0
    for name in ("sac", "deepmdp", "dbc", "dbc-normed", "mico", "rap", "simsr"):
        assert any(line.split()[0] == name for line in p.stdout.splitlines() if line.strip())


def test_cli_version():
    from metricrl import __version__

    p = subprocess.run([sys.executable, "-m", "metricrl", "--version"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.startswith(f"metricrl {__version__} (torch ")


def test_every_default_that_metricrl_config_prints_can_be_typed_back(capsys):
    # the table printed Python reprs: `None` (eval_every=None failed: 'must be an integer'), `{'name': 'sac'}`
    from metricrl.cli import main

    assert main(["config"]) == 0
    lines = [line.split() for line in capsys.readouterr().out.splitlines() if line.strip()]
    from dataclasses import fields

    from metricrl.training.config import TrainConfig

    assert [w[0] for w in lines] == [f.name for f in fields(TrainConfig)]
    default = cfg()
    for key, value, *meaning in lines:
        assert meaning, f"{key}: no meaning shown"
        assert cfg(f"{key}={value}") == default, (key, value)


def test_python_none_is_null_for_nullable_keys():
    assert cfg("eval_every=None").eval_every is None and cfg("window=None").window is None
    assert cfg("obs=pixels", "distraction=None").distraction == "video"
    with pytest.raises(ConfigError, match="steps must be an integer, got 'None'"):
        cfg("steps=None")


def test_a_path_with_non_utf8_bytes_stays_text():
    # argv holds such bytes as lone surrogates; libyaml cannot encode them (UnicodeEncodeError, not a YAMLError)
    import os

    from metricrl.training import parse_overrides
    assert parse_overrides([os.fsdecode(b"out=/data/runs/caf\xe9")]) == {"out": os.fsdecode(b"/data/runs/caf\xe9")}


def test_a_key_given_twice_warns_and_the_last_value_wins(caplog):
    with caplog.at_level("WARNING", logger="metricrl"):
        ov = parse_overrides(["out=A", "seed=1", "agent=sac", "out=B", "seed=1", "agent.lambda_M=0.3"])
    assert ov["out"] == "B" and ov["seed"] == 1
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == ["out is given twice (out=A, then out=B): the last one is used"]  # seed=1 twice: same value


def test_unknown_preset_names_the_close_ones_whatever_the_case():
    with pytest.raises(ConfigError, match=r"unknown preset 'SAC' \(did you mean sac or sac-ln\?\)") as e:
        build_config(parse_overrides(["agent=SAC"]))
    assert "Did you mean" not in str(e.value) and "'dbc-ln'" not in str(e.value)  # said once; no 66-name list


def test_log_every_defaults_to_a_tenth_of_the_budget_up_to_5000():
    from metricrl.training.config import resolved_log_every

    assert cfg("agent=sac", "steps=3000").log_every is None     # config.yaml keeps what was asked (null)
    assert resolved_log_every(cfg("agent=sac", "steps=3000")) == 300   # the README's quick try: ~10 rows
    assert resolved_log_every(cfg("agent=sac")) == 5000         # the paper's 2.5M: 500 rows, as before
    assert resolved_log_every(cfg("agent=sac", "steps=5")) == 1
    assert resolved_log_every(cfg("agent=sac", "steps=3000", "log_every=700")) == 700


def test_a_config_built_without_build_config_resolves_log_every_too(tmp_path):
    from metricrl.training.config import TrainConfig, resolved_log_every, validate

    c = TrainConfig(agent={"name": "sac"}, task="cartpole/balance", distraction="gaussian", steps=3000,
                    out=str(tmp_path / "r"))
    assert c.log_every is None and resolved_log_every(c) == 300
    validate(c)  # null until resolved: not a TypeError


def test_python_none_is_null_for_nullable_agent_fields_too():
    assert resolve_agent_spec(cfg("agent=sac", "agent.hidden_dim=None")).hidden_dim is None
    assert resolve_agent_spec(cfg("agent=dbc-normed", "agent.max_norm_radius=None")).max_norm_radius is None
    with pytest.raises(ConfigError, match="feature_dim"):
        resolve_agent_spec(cfg("agent=sac", "agent.feature_dim=None"))   # not nullable: still refused


def test_the_default_out_folder_is_the_same_for_the_same_agent_however_it_is_typed(tmp_path, monkeypatch):
    from metricrl.training.config import default_out

    monkeypatch.chdir(tmp_path)
    plain = default_out(cfg("agent=sac"))
    assert plain == default_out(cfg("agent=sac", "agent.lambda_M=0.5"))      # the preset's own value
    assert plain == default_out(cfg("agent=sac", "agent.feature_dim=50"))
    assert plain == default_out(cfg("agent=sac", "agent.description=my run"))  # prose
    assert default_out(cfg("agent=dbc", "agent.lambda_M=1")) == default_out(cfg("agent=dbc", "agent.lambda_M=1.0"))
    assert default_out(cfg("agent=dbc", "agent.lambda_M=1")) != default_out(cfg("agent=dbc"))
    assert default_out(cfg("agent=dbc", "agent.lambda_M=0.3")) != default_out(cfg("agent=dbc", "agent.lambda_M=1"))
    # a run an earlier version started under the raw overrides' hash is found there
    from pathlib import Path

    from metricrl.training.config import _out_path

    c = cfg("agent=sac", "agent.feature_dim=50")
    legacy = _out_path(c, dict(c.agent))
    assert str(legacy) != plain
    legacy.mkdir(parents=True)
    (legacy / "config.yaml").write_text("task: cheetah/run\n")
    assert default_out(c) == str(legacy) and not Path(plain).exists()


@pytest.mark.parametrize("args, match", [
    (("obs=state", "render_quality=best"), r"render_quality must be 'fast' or 'standard'.*unused with obs=state"),
    (("obs=state", "num_frames=0"), r"num_frames must be positive"),
    (("obs=pixels", "noise_std=-1"), r"noise_std must be a finite number >= 0.*unused with obs=pixels"),
    (("agent=sac", "agent.d_psi=L3"), r"d_psi|psi distance"),
    (("agent=sac", "agent.d_T=nope"), r"unknown transition distance d_T='nope'"),
])
def test_a_bad_value_of_an_unused_setting_is_refused_too(args, match):
    """A sweep-wide override is unused by some runs; a typo in it must not pass there and fail elsewhere."""
    with pytest.raises(ConfigError, match=match):
        c = cfg(*args)
        resolve_agent_spec(c)


def test_df_on_a_single_eval_observation_is_refused_at_once():
    with pytest.raises(ConfigError, match=r"df=true with eval_episodes=1 x max_episode_steps=1.*df=false"):
        cfg("eval_episodes=1", "max_episode_steps=1")
    assert not cfg("eval_episodes=1", "max_episode_steps=1", "df=false").df
    assert cfg("eval_episodes=2", "max_episode_steps=1").df


def test_a_missing_media_folder_and_a_file_are_told_apart(tmp_path):
    (tmp_path / "clip.mp4").write_bytes(b"")
    with pytest.raises(ConfigError, match=r"media_dir='.*nope' does not exist; pass a folder"):
        cfg("obs=pixels", f"media_dir={tmp_path / 'nope'}", f"media_eval_dir={tmp_path}")
    with pytest.raises(ConfigError, match=r"does not exist \(nor does its parent"):
        cfg("obs=pixels", f"media_dir={tmp_path / 'a' / 'b'}", f"media_eval_dir={tmp_path}")
    with pytest.raises(ConfigError, match=r"media_eval_dir='.*clip.mp4' is a file, not a folder \(its folder: "):
        cfg("obs=pixels", f"media_dir={tmp_path}", f"media_eval_dir={tmp_path / 'clip.mp4'}")


def test_overlapping_media_folders_are_named_both_without_one_settings_prefix(tmp_path):
    """The overlap is a property of the pair: the error must not read as if media_dir alone were wrong (it was
    prefixed 'media_dir=...:' even when media_eval_dir was the folder the user had just changed)."""
    import numpy as np
    from PIL import Image

    (tmp_path / "train" / "eval").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for f in ("a.png", "eval/b.png"):
        Image.fromarray(rng.integers(0, 256, (20, 20, 3), dtype=np.uint8)).save(tmp_path / "train" / f)
    with pytest.raises(ConfigError) as e:
        cfg("obs=pixels", "distraction=images", f"media_dir={tmp_path / 'train'}",
            f"media_eval_dir={tmp_path / 'train' / 'eval'}")
    msg = str(e.value)
    assert msg.startswith("distraction=images backgrounds: media_dir ") and "share 1 media file" in msg, msg
    assert "media_dir='" not in msg and "media_eval_dir='" not in msg, msg


@pytest.mark.parametrize("args, match", [
    # non-finite agent numbers passed the >= 0 checks, then diverged after the warm-up
    (["agent.critic_lr=.inf"], "critic_lr must be a finite number, got inf"),
    (["agent.init_temperature=.inf"], "init_temperature must be a finite number"),
    (["agent=simsr", "agent.lambda_M=.inf"], "lambda_M must be a finite number"),
    (["agent=dbc", "agent.sigma_min=.nan"], "sigma_min must be a finite number, got nan"),
    (["agent.log_std_min=-.inf"], "log_std_min must be a finite number"),
    # c_T >= 1 trained to the end on a metric loss of ~1e11
    (["agent=simsr", "agent.c_T=1e12"], "c_T must be < 1 with a metric loss"),
    (["agent=dbc", "agent.c_T=1"], "c_T must be < 1 with a metric loss"),
    (["agent.name=[1]"], r"unknown preset '\[1\]'"),                       # was a TypeError traceback
    # failed after every env was built, naming neither key
    (["replay_capacity=8", "batch_size=8", "init_steps=8", "num_envs=10"],
     "num_envs=10 is larger than replay_capacity=8"),
    (["threads=100000"], "threads=100000 is more than 1024"),             # BLAS crashed, then a segfault
    (["threads=1e12"], "threads=1000000000000 is more than 1024"),         # 'Overflow when unpacking long'
    (["df_k=1000000"], "df_k=1000000 is more than 10,000"),               # 40 GB at the first evaluation
    (["noise_dim=1000000000"], "noise_dim=1,000,000,000 is more than 10,000"),  # an OOM kill
    (["obs=pixels", "num_frames=100000000"], "num_frames=100,000,000 is more than 20,000"),
    (["window=[-10,-5]"], r"window=\[-10, -5\] starts below 0"),
    (["eval_episodes=1e12"], "eval_episodes=1000000000000 is more than 1024"),  # built envs until memory ran out
    (["num_envs=5000"], "num_envs=5000 is more than 1024"),
    (["action_repeat=1500"], "action_repeat=1500 is longer than an episode"),  # one overlong action per episode
    # every metric pair was (x, x): a zero target, so the metric loss trained nothing, silently
    (["agent=simsr", "batch_size=1"], "batch_size=1: agent=simsr's metric loss compares pairs"),
    (["agent=isolated-dbc", "batch_size=1"], "batch_size=1: agent=isolated-dbc's metric loss"),
])
def test_impossible_values_found_by_the_boundary_audit_are_refused(args, match):
    with pytest.raises(ConfigError, match=match):
        cfg(*args)


def test_a_long_action_repeat_is_fine_with_its_own_episode_length():
    assert cfg("action_repeat=1500", "max_episode_steps=2").action_repeat == 1500


@pytest.mark.parametrize("text", ["0123", "yes", "on", "no", "12:30", "1e5", "0x10", "~/runs/a", "[a, b]", "true"])
def test_text_keys_keep_the_text_as_typed(text):
    # YAML made out=0123 the folder 83, out=yes 'True', 12:30 '750', [a, b] "['a', 'b']"
    assert cfg(f"out={text}").out == text
    assert parse_overrides([f"media_dir={text}"])["media_dir"] == text
    assert parse_overrides([f"wandb_project={text}"])["wandb_project"] == text


def test_text_keys_still_take_null_and_refuse_structures_from_a_file():
    assert cfg("out=null").out is None and cfg("media_dir=None").media_dir is None
    assert parse_overrides(["media_dir=~"])["media_dir"] == "~"   # a home folder, not YAML's null
    with pytest.raises(ConfigError, match="out must be text or null, got True"):
        build_config({"out": True})                                  # `out: yes` in a sweep file
    with pytest.raises(ConfigError, match="media_dir must be text or null"):
        build_config({"media_dir": ["a", "b"]})
    assert build_config({"out": 83}).out == "83"                      # a number is still a name


def test_agent_integer_fields_take_whole_floats_as_the_top_level_keys_do():
    spec = resolve_agent_spec(cfg("agent.hidden_dim=1e3", "agent.feature_dim=2.0"))
    assert spec.hidden_dim == 1000 and type(spec.hidden_dim) is int
    assert spec.feature_dim == 2 and type(spec.feature_dim) is int
    with pytest.raises(ConfigError, match="feature_dim must be an integer, got 2.5"):
        cfg("agent.feature_dim=2.5")


def test_the_default_capacity_holds_one_vector_step():
    from metricrl.training.config import replay_capacity

    c = cfg("steps=20", "num_envs=64", "init_steps=20", "batch_size=16")
    assert replay_capacity(c) == 64                                   # was 20: refused after building 64 envs
    assert replay_capacity(cfg("steps=5000", "num_envs=10")) == 5000


def test_a_cuda_index_the_machine_does_not_have_is_named(monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(ConfigError, match=r"device=cuda:2 but this machine has 2 CUDA devices \(cuda:0 to cuda:1\)"):
        cfg("device=cuda:2")
    assert cfg("device=cuda:1").device == "cuda:1"


def test_a_batch_of_one_is_fine_without_a_metric_loss():
    cfg = build_config(parse_overrides(["agent=deepmdp", "batch_size=1", "init_steps=1"]))   # ZP + RP: no pairs
    assert cfg.batch_size == 1


def test_build_config_and_parse_overrides_name_a_wrong_argument_type():
    from metricrl.agents import get_preset

    with pytest.raises(TypeError, match=r"build_config takes a dict of overrides, e.g. build_config\(parse_overrides"):
        build_config(["agent=sac"])                       # was AttributeError: 'list' object has no attribute 'items'
    with pytest.raises(TypeError, match="parse_overrides takes a list of 'key=value' strings"):
        parse_overrides("agent=sac")                      # was read letter by letter: "expected key=value, got 'a'"
    with pytest.raises(ConfigError, match="agent= takes a preset name or a dict.*register_preset"):
        build_config({"agent": get_preset("dbc")})        # was TypeError: 'MethodSpec' is not iterable
    assert build_config({"agent": "dbc"}).agent == {"name": "dbc"}
