"""The `metricrl` command line: help of every command, bad arguments as messages, no stray output files."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from metricrl.cli import main


@pytest.mark.parametrize("cmd", ["demo", "envdemo", "evaluate", "sweep", "train"])
def test_every_command_has_help_and_writes_nothing(cmd, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main([cmd, "--help"]) == 0
    assert "usage: metricrl " + cmd in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []  # envdemo took '--help' for its output folder and wrote 15 PNGs there


def test_top_level_usage_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for cmd in ("train", "presets", "tasks", "config", "sweep", "evaluate", "report", "demo", "envdemo"):
        assert f"metricrl {cmd}" in out, cmd


def test_a_mistyped_command_gets_a_suggestion(capsys):
    assert main(["trian", "agent=sac"]) == 2
    assert "unknown command 'trian'. Did you mean train?" in capsys.readouterr().err
    assert main(["reprot"]) == 2 and "Did you mean report?" in capsys.readouterr().err
    assert main(["xyz"]) == 2 and "unknown command 'xyz'.\n" in capsys.readouterr().err   # nothing close


def test_envdemo_arguments(tmp_path, capsys):
    assert main(["envdemo", "-x"]) == 2 and "unknown option '-x'" in capsys.readouterr().err
    assert main(["envdemo", str(tmp_path), "seed=x"]) == 2 and "'seed=x'" in capsys.readouterr().err
    assert main(["envdemo", str(tmp_path), "task=cheetah/runn"]) == 2
    assert "Did you mean 'cheetah/run'" in capsys.readouterr().err
    assert main(["envdemo", str(tmp_path / "g"), "task=acrobot/swingup"]) == 0  # a state-only task: 3 PNGs
    assert sorted(p.name for p in (tmp_path / "g").iterdir()) == [
        "acrobot-swingup_state_gaussian.png", "acrobot-swingup_state_none.png",
        "acrobot-swingup_state_random_projection.png"]


def test_output_into_a_closed_pipe_is_not_a_traceback():
    # `metricrl sweep ... dry_run=true | head -1`: the reader goes away; the listing must stop quietly
    p = subprocess.run(f"{sys.executable} -m metricrl sweep state_noise_std dry_run=true | head -1",
                       shell=True, capture_output=True, text=True, timeout=120)
    assert p.stdout.startswith("[new") and "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr


def test_envdemo_passes_env_settings_to_the_envs(tmp_path, capsys, monkeypatch):
    # a researcher previews their own settings / media: the settings reach the envs of their obs type
    import metricrl.envs.demo as demo

    made = []
    real_make = demo.make
    monkeypatch.setattr(demo, "make", lambda *a, **kw: made.append(kw) or real_make(*a, **kw))
    assert main(["envdemo", f"out_dir={tmp_path / 'g'}", "task=acrobot/swingup", "noise_dim=3", "noise_std=4"]) == 0
    state_envs = [kw for kw in made if kw.get("obs") == "state" and kw.get("distraction") != "none"]
    assert state_envs and all(kw["noise_dim"] == 3 and kw["noise_std"] == 4 for kw in state_envs)
    assert len(list((tmp_path / "g").iterdir())) == 3
    assert main(["envdemo", str(tmp_path / "h"), "task=acrobot/swingup", "noise_dim=abc"]) == 2
    assert "noise_dim" in capsys.readouterr().err
    assert main(["envdemo", str(tmp_path / "h"), "task=acrobot/swingup", "nosie_dim=3"]) == 2
    assert "nosie_dim" in capsys.readouterr().err and not (tmp_path / "h").exists()


def test_envdemo_draws_the_chosen_distractions_and_checks_every_env_first(tmp_path, capsys):
    from PIL import Image

    rng = np.random.default_rng(0)
    for split in ("train", "eval"):  # a researcher's folders of images: no clips for the video panels
        (tmp_path / split).mkdir()
        for i in range(2):
            Image.fromarray(rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)).save(tmp_path / split / f"{i}.png")
    media = [f"media_dir={tmp_path / 'train'}", f"media_eval_dir={tmp_path / 'eval'}"]
    out = tmp_path / "g"
    assert main(["envdemo", str(out), "task=cartpole/balance", *media]) == 2
    err = capsys.readouterr().err
    assert "distraction=images,images_gray" in err and not list(out.glob("*.png"))  # nothing drawn before
    assert main(["envdemo", str(out), "task=cartpole/balance", "distraction=images,images_gray", *media]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"cartpole-balance_pixels_{d}_{s}.png" for d in ("images", "images_gray") for s in ("eval", "train"))
    assert main(["envdemo", str(out), "task=cartpole/balance", "distraction=imagse"]) == 2
    assert "choose from none, " in capsys.readouterr().err


def test_presets_with_names_show_their_fields_and_listings_refuse_arguments(capsys):
    import yaml

    from metricrl.agents import get_preset

    assert main(["presets", "simsr", "dbc-normed"]) == 0
    shown = yaml.safe_load(capsys.readouterr().out)
    assert shown["simsr"] == get_preset("simsr").to_dict() and shown["dbc-normed"]["max_norm"] is True
    assert main(["presets", "simsrr"]) == 2 and "did you mean simsr" in capsys.readouterr().err
    assert main(["presets", "--help"]) == 0 and "usage: metricrl presets" in capsys.readouterr().out
    for cmd in ("config", "tasks"):
        assert main([cmd, "agent=simsr"]) == 2 and "takes no arguments" in capsys.readouterr().err
        assert main([cmd, "--help"]) == 0 and f"usage: metricrl {cmd}" in capsys.readouterr().out


def test_a_seed_too_large_for_the_rngs_is_named(capsys):
    assert main(["train", "seed=18446744073709551616", "steps=10"]) == 2
    assert "seed must be at most 2,147,483,647" in capsys.readouterr().err
