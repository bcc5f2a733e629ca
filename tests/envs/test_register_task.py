"""register_task: a DeepMind Control task outside the paper's table runs like the paper's, from Python, the
command line (a plugin in $METRICRL_PLUGINS) and gymnasium; bad registrations are refused, naming the fix."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from metricrl import envs, plugins
from metricrl.envs import tasks as T

NEW = "point_mass/hard"   # in dm_control's suite, not in the paper's table (which has point_mass/easy only)


@pytest.fixture
def cleanup():
    """Registrations are process-wide: undo them, gymnasium ids included, for the other tests of this worker."""
    tasks, ids = dict(T.TASKS), set(gym.registry)
    yield
    T.TASKS.clear()
    T.TASKS.update(tasks)
    for env_id in set(gym.registry) - ids:
        del gym.registry[env_id]


def test_a_registered_task_runs_with_state_and_pixels_and_its_own_action_repeat(cleanup):
    assert NEW not in T.TASKS and NEW not in envs.ALL_TASKS
    task = envs.register_task(NEW, action_repeat=5, camera_id=1)
    assert envs.get_task("point_mass-hard") == task and task.registered and task.episode_steps == 200
    assert envs.get_task(NEW, obs="state") == envs.get_task(NEW, obs="pixels") == task
    env = envs.make(NEW, obs="state", distraction="gaussian", noise_dim=3, seed=0)
    obs, info = env.reset()
    assert obs.shape == (4 + 3,) and info["clean_obs"].shape == (4,)   # point_mass: position (2) + velocity (2)
    steps, truncated, total = 0, False, 0.0
    while not truncated:
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        steps, total = steps + 1, total + reward
        assert not terminated and 0.0 <= reward <= 5.0   # up to action_repeat per agent step
    assert steps == 1000 // 5
    env.close()
    pix = envs.make(NEW, obs="pixels", distraction="images_gray", seed=0)
    frame, _ = pix.reset()
    assert frame.shape == (9, 84, 84) and frame.dtype == np.uint8 and frame.std() > 0
    pix.close()
    g = gym.make(envs.gym_id(NEW, "state", "random_projection"), seed=0)
    assert g.reset()[0].shape == (4 + 32,)
    g.close()


def test_the_camera_chosen_is_the_one_rendered(cleanup):
    frames = []
    for cam in (0, 1):
        envs.register_task(NEW, camera_id=cam)
        e = envs.make(NEW, obs="pixels", distraction="none", seed=3)
        frames.append(e.reset()[0])
        e.close()
    assert not np.array_equal(frames[0], frames[1])   # point_mass's cam0 and cam1 look at it from elsewhere


@pytest.mark.parametrize("kwargs, match", [
    (dict(name="cheetah/fly"), r"no task 'cheetah/fly': domain 'cheetah' has cheetah/run"),
    (dict(name="chetah/run"), r"no domain 'chetah'; did you mean 'cheetah/run'\?"),
    (dict(name="humanoid"), r"use 'domain/task'"),
    (dict(name=3), r"use 'domain/task'"),
    (dict(name=NEW, action_repeat=0), r"action_repeat=0: an integer from 1 to 1000"),
    (dict(name=NEW, action_repeat=2.5), r"action_repeat=2.5"),
    (dict(name=NEW, action_repeat=True), r"action_repeat=True"),
    (dict(name=NEW, camera_id=-1), r"camera_id=-1: a camera index >= 0"),
    (dict(name=NEW, camera_id=2), r"camera_id=2: point_mass/hard has 2 camera\(s\), 0 to 1"),
    (dict(name="cheetah/run", action_repeat=2), r"one of the paper's: it runs as the paper does \(action repeat 4\)"),
    (dict(name="lqr/lqr_2_1"), r"LQR's reward \(1 - cost\) has no lower bound .* it cannot be registered"),
])
def test_bad_registrations_are_refused_and_register_nothing(kwargs, match, cleanup):
    before = dict(T.TASKS)
    with pytest.raises(ValueError, match=match):
        envs.register_task(**kwargs)
    assert T.TASKS == before


def test_a_paper_task_changes_only_with_overwrite_and_says_so(cleanup, caplog):
    with caplog.at_level("WARNING", logger="metricrl"):
        envs.register_task("cheetah/run", action_repeat=2, overwrite=True)
    assert envs.get_task("cheetah/run").action_repeat == 2
    assert "the paper's settings replaced (overwrite=True): action_repeat 4 -> 2" in caplog.text
    with pytest.raises(ValueError, match="one of the paper's"):   # overwritten once: still the paper's name
        envs.register_task("cheetah/run", action_repeat=8)
    for _ in range(2):   # a pixel-only task of the paper stays out of the state benchmark
        envs.register_task("point_mass/easy", camera_id=1, overwrite=True)
    assert (T.TASKS["point_mass/easy"].state, T.TASKS["point_mass/easy"].pixels) == (False, True)
    with pytest.raises(ValueError, match="not one of the paper's 20 state tasks"):
        envs.get_task("point_mass/easy", obs="state")


def test_a_plugins_overwrite_of_a_paper_task_applies_at_the_first_lookup(tmp_path, monkeypatch, cleanup):
    """get_task imported the plugins for unknown names only: make() and the gymnasium ids of a paper task ran with
    the paper's settings until something in the process happened to look up a preset."""
    plugin = tmp_path / "ow.py"
    plugin.write_text("from metricrl.envs import register_task\n"
                      "register_task('cartpole/swingup', action_repeat=2, overwrite=True)\n")
    monkeypatch.setattr(plugins, "_PLUGINS_LOADED", False)
    monkeypatch.setenv(plugins.PLUGIN_ENV, str(plugin))
    monkeypatch.delitem(sys.modules, "metricrl_plugin_ow", raising=False)
    env = gym.make("metricrl/cartpole-swingup-state-none-v0", seed=0)
    assert env.unwrapped.action_repeat == 2
    env.close()


def test_an_unknown_task_names_register_task_and_lists_registered_ones(cleanup):
    envs.register_task(NEW)
    with pytest.raises(ValueError, match=r"Unknown task 'point_mass/harder'\. Did you mean 'point_mass/hard'\?.*"
                                         r"point_mass/hard \(another DeepMind Control task: "
                                         r"metricrl.envs.register_task"):
        envs.get_task("point_mass/harder")


def test_a_plugin_registering_a_task_is_found_by_get_task_and_the_tasks_command(tmp_path, monkeypatch, cleanup,
                                                                                 capsys):
    plugin = tmp_path / "my_tasks.py"
    plugin.write_text(f"from metricrl.envs import register_task\nregister_task({NEW!r}, action_repeat=8)\n")
    monkeypatch.setattr(plugins, "_PLUGINS_LOADED", False)
    monkeypatch.setenv(plugins.PLUGIN_ENV, str(plugin))
    monkeypatch.delitem(sys.modules, "metricrl_plugin_my_tasks", raising=False)
    assert envs.get_task(NEW).action_repeat == 8   # not yet known: the plugins are imported, then it is
    from metricrl.cli import main

    assert main(["tasks"]) == 0
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(NEW))
    assert line.split() == [NEW, "8", "-", "-", "registered"]


def test_a_trainer_process_finds_the_task_of_its_plugin(tmp_path):
    """What a sweep's trainer (or a resume) does: a fresh process, the plugin named in the environment only."""
    plugin = tmp_path / "my_tasks.py"
    plugin.write_text(f"from metricrl.envs import register_task\nregister_task({NEW!r}, action_repeat=8)\n")
    env = {**os.environ, plugins.PLUGIN_ENV: str(plugin), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "metricrl", "train", f"task={NEW}", "agent=sac", "distraction=gaussian",
           "num_envs=2", "eval_episodes=2", "steps=250", "init_steps=100", "init_updates=2", "batch_size=16",
           "eval_every=250", "df_k=4", "quiet=true", "threads=1", f"out={out}"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    # 125 agent steps per episode at action repeat 8: two envs end their first episode at step 250
    assert summary["status"] == "finished" and summary["step"] == 250 and summary["task"] == NEW
    import yaml

    assert yaml.safe_load((out / "resolved.yaml").read_text())["episode_steps"] == 125
    done = subprocess.run(cmd, env={k: v for k, v in env.items() if k != plugins.PLUGIN_ENV},
                          capture_output=True, text=True, timeout=300)
    # without the plugin: the task is named as dm_control's, and how to register it
    assert done.returncode != 0 and "Unknown task 'point_mass/hard': it is a DeepMind Control task the paper does " \
        "not run; register it first: register_task('point_mass/hard')" in done.stderr


TINY = ["num_envs=2", "eval_episodes=2", "max_episode_steps=10", "batch_size=8", "init_steps=20", "init_updates=2",
        "eval_every=20", "quiet=true", "threads=1", "replay_capacity=200", "df_k=4", "checkpoint_minutes=0",
        "agent=sac", f"task={NEW}", "agent.hidden_dim=32", "agent.feature_dim=8"]


def test_a_run_does_not_resume_or_evaluate_under_another_registration_of_its_task(tmp_path, cleanup):
    """config.yaml holds action_repeat=null (the task's) and no camera: a plugin edited between two attempts
    resumed the run with another action repeat, or rendered it from another camera, and said nothing."""
    from metricrl.training import ConfigError, train
    from metricrl.training.evaluate_run import evaluate_run

    envs.register_task(NEW, action_repeat=5)
    state = [*TINY, "distraction=gaussian", f"out={tmp_path / 's'}"]
    train([*state, "steps=40"])
    envs.register_task(NEW, action_repeat=4)
    with pytest.raises(ConfigError, match=r"trained point_mass/hard with action_repeat=5, but the task is registered "
                                          r"with action_repeat=4 now: register it as it was \(register_task\("
                                          r"'point_mass/hard', action_repeat=5\)\) .* to resume it, or pass a "
                                          r"new out=<dir>"):
        train([*state, "steps=60"])
    with pytest.raises(ConfigError, match=r"action_repeat=5\)\) in the METRICRL_PLUGINS file to evaluate it$"):
        evaluate_run(tmp_path / "s")
    from metricrl.training.evaluate_run import load_agent

    with pytest.raises(ConfigError, match=r"action_repeat=5\)\) in the METRICRL_PLUGINS file to load it$"):
        load_agent(tmp_path / "s")   # its action repeat sizes the metric bounds
    (tmp_path / "s" / "config.yaml").unlink()   # the checkpoint's config stands in for it: still checked
    with pytest.raises(ConfigError, match=r"with action_repeat=5, but the task is registered with action_repeat=4"):
        train([*state, "steps=60"])
    envs.register_task(NEW, action_repeat=5)
    assert json.loads((train([*state, "steps=60"]) / "summary.json").read_text())["step"] == 60   # as it was: resumes

    envs.register_task(NEW, camera_id=1)
    pixels = [*TINY, "obs=pixels", "distraction=none", "agent.hidden_dim=16", f"out={tmp_path / 'p'}"]
    train([*pixels, "steps=40"])
    envs.register_task(NEW, camera_id=0)
    with pytest.raises(ConfigError, match=r"with camera_id=1, but the task is registered with camera_id=0"):
        train([*pixels, "steps=60"])


def test_a_sweep_over_runs_of_a_task_registered_otherwise_since_stops_before_launching(tmp_path, capsys, cleanup):
    from metricrl.experiments import sweeps as sw
    from metricrl.training import build_config, parse_overrides
    from metricrl.training.config import resolve_agent_spec, save_yaml, to_dict

    envs.register_task(NEW, action_repeat=5)
    f = tmp_path / "mine.yaml"
    f.write_text(f"base: {{obs: state, distraction: gaussian, task: {NEW}, steps: 1500, agent: sac}}\nseeds: [1, 2]\n")
    args = [str(f), f"root={tmp_path / 'runs'}", "dry_run=true", "progress=false"]
    _, runs, _ = sw.resolve_runs(args)
    for r in runs:   # what `metricrl train` writes before its first episode: config.yaml and resolved.yaml
        cfg = build_config(parse_overrides([*r.args(), f"out={r.run_dir}"]))
        r.run_dir.mkdir(parents=True)
        save_yaml(to_dict(cfg, resolve_agent_spec(cfg)), r.run_dir / "config.yaml")
    save_yaml({"action_repeat": 5, "camera_id": 0}, runs[1].run_dir / "resolved.yaml")   # seed 1: not started
    assert sw.main_sweep(args) == 0, capsys.readouterr().err
    envs.register_task(NEW, action_repeat=4)
    capsys.readouterr()
    assert sw.main_sweep(args) == 2
    err = capsys.readouterr().err
    assert "1 configuration(s) of this sweep differ from the runs already in their folders" in err, err
    assert f"{runs[1].run_dir}: {runs[1].run_dir} trained {NEW} with action_repeat=5, but the task is registered " \
        "with action_repeat=4 now" in err
    assert "to resume them" in err and "or a changed task as it was" in err


def test_the_task_check_leaves_runs_without_a_readable_record_alone(tmp_path, cleanup):
    from metricrl.training import build_config
    from metricrl.training.run_folder import check_task_settings

    envs.register_task(NEW, action_repeat=5)
    cfg = build_config({"task": NEW, "obs": "pixels", "out": str(tmp_path)})
    check_task_settings(tmp_path, cfg)                        # no resolved.yaml: a run not started yet
    for text in ("action_repeat: five\n", "[1, 2]\n", ": :\n", "camera_id: [0]\n"):
        (tmp_path / "resolved.yaml").write_text(text)
        check_task_settings(tmp_path, cfg)                    # edited by hand: the trainer rewrites it
    (tmp_path / "resolved.yaml").write_text("action_repeat: 5\ncamera_id: 1\n")
    with pytest.raises(ValueError, match="with camera_id=1, but the task is registered with camera_id=0"):
        check_task_settings(tmp_path, cfg)


def test_the_fix_named_for_a_paper_task_trained_under_another_setting_works(tmp_path, cleanup):
    from metricrl.training import ConfigError, build_config
    from metricrl.training.run_folder import check_task_settings

    cfg = build_config({"task": "cartpole/swingup", "out": str(tmp_path)})
    (tmp_path / "resolved.yaml").write_text("action_repeat: 4\n")   # trained under an overwrite, gone since
    with pytest.raises(ConfigError, match=r"register it as it was \(register_task\('cartpole/swingup', "
                                          r"action_repeat=4, overwrite=True\)\)") as e:
        check_task_settings(tmp_path, cfg)
    envs.register_task("cartpole/swingup", action_repeat=4, overwrite=True)   # what it says
    check_task_settings(tmp_path, cfg)
    (tmp_path / "resolved.yaml").write_text("action_repeat: 8\n")   # trained as the paper's, overwritten since
    with pytest.raises(ConfigError, match=r"remove the register_task\('cartpole/swingup', \.\.\., overwrite=True\)"):
        check_task_settings(tmp_path, cfg)
    assert "overwrite=True" in str(e.value)
