"""`metricrl evaluate`: a run's checkpoint re-scored with its own or changed evaluation settings."""

from __future__ import annotations

import csv
import fcntl
import json
import logging
import os
import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from metricrl.training import ConfigError, build_config, parse_overrides
from metricrl.training.evaluate_run import evaluate_run, load_agent, run_status, write_result
from metricrl.training.trainer import train

TINY = ["num_envs=2", "eval_episodes=2", "max_episode_steps=10", "batch_size=16", "init_steps=40",
        "init_updates=4", "steps=40", "eval_every=40", "quiet=true", "threads=1", "replay_capacity=1000",
        "df_k=4", "checkpoint_minutes=1000", "task=cheetah/run", "obs=state", "distraction=gaussian"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("ev") / "run"
    # two evaluations (steps 40, 80): the second's episodes must not depend on the first's
    train(build_config(parse_overrides([*TINY, "steps=80", "agent=sac", f"out={out}"])))  # no feature normalisation
    return out


def test_own_settings_reproduce_the_runs_final_evaluation(run_dir):
    # the final checkpoint is the agent of the last eval row; episodes and DF draws are seeded by the step
    rows = list(csv.DictReader(open(run_dir / "eval.csv")))
    assert [r["step"] for r in rows] == ["40", "80"]
    row = evaluate_run(run_dir)
    assert row["step"] == int(rows[-1]["step"]) == 80 and row["changed"] == {}
    for key in ("return_id", "df_id", "pos_id", "neg_id"):
        assert row[key] == pytest.approx(float(rows[-1][key]), rel=1e-9), key
    assert 0 < row["pos_id"] < row["neg_id"] or row["df_id"] <= 0  # a real DF with its two scores
    assert row["df_id"] == pytest.approx((row["neg_id"] - row["pos_id"]) / (row["neg_id"] + row["pos_id"]))


def test_an_evaluation_does_not_depend_on_the_evaluations_before_it(run_dir, tmp_path):
    # same run evaluated only at its end: the step-80 row is the one of the run that also evaluated at 40
    other = tmp_path / "once"
    train(build_config(parse_overrides([*TINY, "steps=80", "eval_every=80", "agent=sac", f"out={other}"])))
    a, b = (list(csv.DictReader(open(d / "eval.csv")))[-1] for d in (run_dir, other))
    assert a["step"] == b["step"] == "80"
    for key in ("grad_steps", "return_id", "df_id", "pos_id", "neg_id"):
        assert a[key] == b[key], key


def test_changed_noise_is_recorded_and_changes_the_scores(run_dir):
    own = evaluate_run(run_dir)
    loud = evaluate_run(run_dir, {"noise_std": 8.0})
    assert loud["changed"] == {"noise_std": 8.0}
    # 32 noise dims at sigma 8 dominate the encoder's input: the positives move much further
    assert loud["pos_id"] > 2 * own["pos_id"]
    quiet_ = evaluate_run(run_dir, {"noise_std": 0.0})
    assert quiet_["pos_id"] == pytest.approx(0.0, abs=1e-6) and quiet_["df_id"] == pytest.approx(1.0)


def test_eval_seed_changes_the_episodes_deterministically(run_dir):
    a, b = evaluate_run(run_dir, eval_seed=3), evaluate_run(run_dir, eval_seed=3)
    assert a["return_id"] == b["return_id"] and a["df_id"] == b["df_id"]
    assert a["return_id"] != evaluate_run(run_dir)["return_id"]


@pytest.mark.parametrize("ov, match", [
    ({"task": "walker/walk"}, "task cannot change in an evaluation"),
    ({"seed": 2}, "seed cannot change"),
    ({"noise_std": -1.0}, "noise_std"),
    ({"distraction": "none"}, r"observations have shape \(17,\), which the agent trained with distraction=gaussian"),
])
def test_refused_settings(run_dir, ov, match):
    with pytest.raises(ConfigError, match=match):
        evaluate_run(run_dir, ov)


@pytest.mark.parametrize("ov, match", [
    ({"noise_sdt": 4}, r"unknown setting noise_sdt \(did you mean noise_std or pixel_noise_std\?\)"),
    ({"eval_episode": 4}, r"unknown setting eval_episode \(did you mean eval_episodes"),
    ({"num_envs": 4, "steps": 9}, "num_envs, steps: training settings that an evaluation does not use"),
    ({"eval_seed": 1}, r"eval_seed is an argument of its own: evaluate_run\(run_dir, overrides, eval_seed=k\)"),
])
def test_typos_and_training_settings_are_told_apart_from_the_agents_identity(run_dir, ov, match):
    # these used to read "... cannot change in an evaluation (they define what the agent was trained on)"
    with pytest.raises(ConfigError, match=match) as e:
        evaluate_run(run_dir, ov)
    assert "define what the agent was trained on" not in str(e.value)


def test_an_unfinished_run_is_evaluated_with_a_warning_and_its_status(run_dir, tmp_path, caplog):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    assert run_status(copy) == "finished" and evaluate_run(copy)["run_status"] == "finished"
    summary = json.loads((copy / "summary.json").read_text())
    (copy / "summary.json").write_text(json.dumps({**summary, "status": "diverged"}))
    with caplog.at_level(logging.WARNING, logger="metricrl"):
        row = evaluate_run(copy, {"df": False})
    assert row["run_status"] == "diverged" and "diverged; its last checkpoint is from before" in caplog.text
    with open(copy / ".lock", "a+") as lock:  # what a trainer holds while it runs
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="metricrl"):
            assert evaluate_run(copy, {"df": False})["run_status"] == "training"
        assert "is still training: evaluating its latest checkpoint (step 80 of 80)" in caplog.text
    assert run_status(copy) == "diverged"  # the lock is released with the process (here: the file)


def test_load_agent_holds_the_checkpoints_weights_and_phi_tilde_for_isolated_agents(run_dir, tmp_path):
    from metricrl.evaluation import denoising_factor

    agent = load_agent(run_dir, device="cpu")
    state = torch.load(run_dir / "checkpoint" / "state.pt", weights_only=False)["agent"]
    mine = agent.nets.state_dict()
    assert set(mine) == set(state["nets"]) and all(torch.equal(v, mine[k]) for k, v in state["nets"].items())
    assert agent.grad_steps == state["grad_steps"] and agent.spec.name == "sac" and agent.obs_shape == (49,)
    obs = np.random.default_rng(0).standard_normal((5, 49)).astype(np.float32)
    assert denoising_factor(agent.eval_encoder, obs, obs[:, None], obs[::-1, None]).pos == 0.0
    # isolated: the evaluated encoder is phi_tilde, with the checkpoint's weights
    iso = tmp_path / "iso"
    train(build_config(parse_overrides([*TINY, "agent=isolated-dbc", f"out={iso}"])))
    agent = load_agent(iso)
    saved = torch.load(iso / "checkpoint" / "state.pt", weights_only=False)["agent"]["nets"]
    assert agent.eval_encoder is agent.metric_encoder is not agent.encoder
    assert torch.equal(agent.eval_encoder.trunk[0].weight, saved["metric_encoder.trunk.0.weight"])
    # `metricrl evaluate` says whose DF it is, and it is eval.csv's
    row = evaluate_run(iso)
    assert row["df_encoder"] == "phi_tilde" and evaluate_run(run_dir)["df_encoder"] == "phi"
    last = pd.read_csv(iso / "eval.csv").iloc[-1]
    assert row["df_id"] == pytest.approx(last["df_id"], abs=1e-6)


def test_a_bad_eval_seed_from_python_is_named(run_dir):
    # the CLI checked it; evaluate_run(run, eval_seed=-1) was numpy's 'expected non-negative integer'
    for bad in (-1, 1.5, True, "1"):
        with pytest.raises(ConfigError, match="eval_seed must be a non-negative integer"):
            evaluate_run(run_dir, eval_seed=bad)


def test_missing_run_or_checkpoint(tmp_path):
    with pytest.raises(ConfigError, match="no config.yaml"):
        evaluate_run(tmp_path)
    (tmp_path / "config.yaml").write_text("agent: {name: sac}\n")
    with pytest.raises(ConfigError, match="no checkpoint yet"):
        evaluate_run(tmp_path)


def test_cli_prints_and_writes_json(run_dir, tmp_path):
    p = subprocess.run([sys.executable, "-m", "metricrl", "evaluate", str(run_dir), "noise_std=2", "threads=1"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "noise_std=2.0" in p.stdout and "ID  return" in p.stdout and "DF" in p.stdout
    saved = json.loads((run_dir / "evaluations" / "step80-noise_std=2.0.json").read_text())
    assert saved["changed"] == {"noise_std": 2.0} and saved["step"] == 80
    # every eval.csv metric column is a key, null where a state run has no OOD env (as eval.csv's empty cells)
    assert all(saved[k] is None for k in ("return_ood", "df_ood", "pos_ood", "neg_ood"))
    assert all(isinstance(saved[k], float) for k in ("return_id", "df_id", "pos_id", "neg_id"))
    assert "OOD" not in p.stdout
    out = write_result(run_dir, saved, tmp_path / "x.json")
    assert json.loads(out.read_text()) == saved
    bad = subprocess.run([sys.executable, "-m", "metricrl", "evaluate", str(run_dir), "obs=pixels"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "obs cannot change" in bad.stderr and "Traceback" not in bad.stderr


def _clips(folder, n, seed):
    from PIL import Image

    rng = np.random.default_rng(seed)
    for c in range(n):
        (folder / f"clip{c}").mkdir(parents=True)
        for t in range(8):
            Image.fromarray(rng.integers(0, 256, (42, 42, 3), dtype=np.uint8)).save(folder / f"clip{c}" / f"{t}.png")


@pytest.fixture(scope="module")
def pixel_run(tmp_path_factory):
    # trained from `home` with media folders given as relative paths, the way one types them
    home = tmp_path_factory.mktemp("pix")
    _clips(home / "media" / "train", 2, 0)
    _clips(home / "media" / "eval", 2, 1)
    args = [a for a in TINY if not a.startswith(("obs=", "distraction=", "task="))]
    cwd = os.getcwd()
    os.chdir(home)
    try:
        train(build_config(parse_overrides([*args, "agent=sac", "task=cartpole/balance", "obs=pixels",
                                            "distraction=video_gray", "num_frames=16", "media_dir=media/train",
                                            "media_eval_dir=media/eval", "out=run"])))
    finally:
        os.chdir(cwd)
    return home


def test_pixel_run_with_held_out_media_reproduces_id_and_ood_returns(pixel_run, monkeypatch):
    monkeypatch.chdir(pixel_run)
    last = list(csv.DictReader(open("run/eval.csv")))[-1]
    row = evaluate_run("run")
    assert row["changed"] == {}
    for key in ("return_id", "return_ood", "df_id", "df_ood", "pos_ood", "neg_ood"):
        assert row[key] == pytest.approx(float(last[key]), rel=1e-9), key


def test_relative_media_folders_of_a_run_evaluated_from_elsewhere(pixel_run, tmp_path, monkeypatch):
    # config.yaml keeps media/train as typed; resolved.yaml records the folders the run trained on, so an
    # evaluation from any working folder reads those (it failed: media/train is not found from here)
    monkeypatch.chdir(tmp_path)
    last = list(csv.DictReader(open(pixel_run / "run" / "eval.csv")))[-1]
    row = evaluate_run(pixel_run / "run")
    assert row["changed"] == {}
    for key in ("return_id", "return_ood", "df_id", "df_ood"):
        assert row[key] == pytest.approx(float(last[key]), rel=1e-9), key
    media = {"media_dir": str(pixel_run / "media" / "train"), "media_eval_dir": str(pixel_run / "media" / "eval")}
    assert evaluate_run(pixel_run / "run", media)["changed"] == {}  # the same folders, spelled absolutely
    # a run from before resolved.yaml recorded them: the error says why and how
    old = tmp_path / "old"
    shutil.copytree(pixel_run / "run", old)
    resolved = yaml.safe_load((old / "resolved.yaml").read_text())
    (old / "resolved.yaml").write_text(yaml.safe_dump({k: v for k, v in resolved.items() if "media" not in k}))
    with pytest.raises(ConfigError, match=r"relative path media_dir=media/train, media_eval_dir=media/eval, read "
                                          r"from the current folder .*pass media_dir=<absolute path>"):
        evaluate_run(old)
    row = evaluate_run(old, media)  # the absolute folders stand in for the run's relative ones
    assert row["changed"] == media  # (from here the relative path names another folder)
    assert row["return_ood"] == pytest.approx(float(last["return_ood"]), rel=1e-9)


def test_a_resume_from_another_folder_does_not_train_on_other_clips(pixel_run, tmp_path, monkeypatch):
    # the same command (relative media folders) from another working folder that has its own media/train:
    # refused before anything is built, instead of resuming on other clips
    run = tmp_path / "run"
    shutil.copytree(pixel_run / "run", run)
    _clips(tmp_path / "media" / "train", 2, 5)
    _clips(tmp_path / "media" / "eval", 2, 6)
    monkeypatch.chdir(tmp_path)
    args = [a for a in TINY if not a.startswith(("obs=", "distraction=", "task="))]
    cfg = build_config(parse_overrides([*args, "agent=sac", "task=cartpole/balance", "obs=pixels",
                                        "distraction=video_gray", "num_frames=16", "media_dir=media/train",
                                        "media_eval_dir=media/eval", f"out={run}"]))
    with pytest.raises(ConfigError, match=rf"media_dir=media/train is {tmp_path}/media/train from this folder .* "
                                          rf"trained on {pixel_run}/media/train; rerun the command from the folder"):
        train(cfg)


def test_settings_of_the_other_observation_type_are_refused(run_dir, pixel_run):
    # used to be accepted and recorded as a change (and a file name) although the env never reads them
    with pytest.raises(ConfigError, match="media_dir does not apply to this state run"):
        evaluate_run(run_dir, {"media_dir": str(pixel_run)})
    with pytest.raises(ConfigError, match="noise_std does not apply to this pixels run"):
        evaluate_run(pixel_run / "run", {"noise_std": 2.0})


def test_bf16_is_recorded_as_a_change(pixel_run, monkeypatch):
    monkeypatch.chdir(pixel_run)
    assert evaluate_run("run", {"precision": "bf16", "eval_episodes": 1, "df": False})["changed"] == {
        "precision": "bf16", "eval_episodes": 1, "df": False}


def test_load_agent_from_a_copied_pixel_run_without_its_media(pixel_run, tmp_path):
    copy = tmp_path / "elsewhere"
    shutil.copytree(pixel_run / "run", copy)
    agent = load_agent(copy, device="cpu")  # config.yaml's relative media folders do not exist from here
    state = torch.load(copy / "checkpoint" / "state.pt", weights_only=False)["agent"]
    assert agent.obs_shape == (9, 84, 84) and agent.grad_steps == state["grad_steps"] > 0
    mine = agent.nets.state_dict()
    assert all(torch.equal(v, mine[k]) for k, v in state["nets"].items())
    obs = np.random.default_rng(0).integers(0, 256, (2, 9, 84, 84), dtype=np.uint8)
    assert agent.act(obs, sample=False).shape == (2, 1)


def test_ctrl_c_during_evaluate_exits_130_and_writes_nothing(run_dir, monkeypatch, capsys):
    import metricrl.training.evaluate_run as E
    from metricrl import cli

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(E, "evaluate_run", interrupted)
    before = sorted((run_dir / "evaluations").glob("*")) if (run_dir / "evaluations").exists() else []
    assert cli.main(["evaluate", str(run_dir)]) == 130
    assert "interrupted; nothing was written" in capsys.readouterr().err
    after = sorted((run_dir / "evaluations").glob("*")) if (run_dir / "evaluations").exists() else []
    assert after == before


def test_json_into_an_existing_folder_gets_the_default_name(run_dir, tmp_path):
    row = {"step": 80, "changed": {"noise_std": 2.0}, "eval_seed": 3, "return_id": 1.5}
    # json=<folder> used to end in IsADirectoryError after the whole evaluation, leaving <folder>.tmp behind
    out = write_result(run_dir, row, tmp_path)
    assert out == tmp_path / "step80-noise_std=2.0-seed3.json" and json.loads(out.read_text()) == row
    assert not (tmp_path.parent / f"{tmp_path.name}.tmp").exists() and [p.name for p in tmp_path.iterdir()] == [out.name]
    assert write_result(run_dir, row, tmp_path / "new" / "x.json") == tmp_path / "new" / "x.json"
    # a row of one's own written to a named file needs no changed / eval_seed (a KeyError after 1679863)
    mine = write_result(run_dir, {"step": 80, "return_id": 2.5}, tmp_path / "mine.json")
    assert json.loads(mine.read_text()) == {"step": 80, "return_id": 2.5}


def test_cli_json_destinations(run_dir, tmp_path, monkeypatch, capsys):
    from metricrl import cli
    from metricrl.training import evaluate_run as E

    calls = []
    row = {"step": 80, "changed": {}, "eval_seed": 0, "return_id": 1.5, "eval_seconds": 0.1}
    monkeypatch.setattr(E, "evaluate_run", lambda *a, **k: calls.append(a) or dict(row))
    # json=newdir/ (trailing slash): a folder holding the default name, not a file called newdir
    assert cli.main(["evaluate", str(run_dir), f"json={tmp_path / 'newdir'}/"]) == 0
    assert json.loads((tmp_path / "newdir" / "step80.json").read_text()) == row
    # a destination that cannot be written is refused before the evaluation runs
    (tmp_path / "afile").write_text("x")
    assert cli.main(["evaluate", str(run_dir), f"json={tmp_path / 'afile' / 'r.json'}"]) == 2
    assert "cannot create the folder" in capsys.readouterr().err and len(calls) == 1
    # a write that fails after the evaluation prints the figures instead of losing them in a traceback
    monkeypatch.setattr(E, "write_result", lambda *a, **k: (_ for _ in ()).throw(OSError(28, "No space left")))
    assert cli.main(["evaluate", str(run_dir), f"json={tmp_path / 'r.json'}"]) == 1
    cap = capsys.readouterr()
    assert "could not write the result" in cap.err and json.loads(cap.out) == row


def test_results_on_two_folders_of_the_same_name_do_not_overwrite_each_other(run_dir, tmp_path):
    # Kinetics-style held-out folders are all called eval: the file name keeps their name plus a path hash
    rows = [{"step": 80, "changed": {"media_eval_dir": str(tmp_path / d / "eval")}, "eval_seed": 0, "return_ood": r}
            for d, r in (("a", 1.0), ("b", 2.0))]
    paths = [write_result(run_dir, r, f"{tmp_path / 'out'}/") for r in rows]
    assert paths[0] != paths[1] and all(p.name.startswith("step80-media_eval_dir=eval.") for p in paths)
    assert [json.loads(p.read_text())["return_ood"] for p in paths] == [1.0, 2.0]


def test_json_true_or_empty_is_refused_before_the_evaluation(run_dir, tmp_path, monkeypatch, capsys):
    """json=true wrote a file named 'True'; an empty json= wrote into the working folder."""
    from metricrl import cli
    from metricrl.training import evaluate_run as E

    def never(*a, **k):
        raise AssertionError("evaluated")

    monkeypatch.setattr(E, "evaluate_run", never)
    monkeypatch.chdir(tmp_path)
    for arg in ("json=true", "json=", "json=null"):
        assert cli.main(["evaluate", str(run_dir), arg]) == 2, arg
        assert "pass the path of the JSON file to write" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_setting_the_runs_distraction_does_not_read_is_refused(run_dir, pixel_run):
    """pixel_noise_std=2 on a video run gave the plain evaluation's numbers, recorded as a change."""
    with pytest.raises(ConfigError, match=r"pixel_noise_std has no effect with distraction=video_gray"):
        evaluate_run(pixel_run / "run", {"pixel_noise_std": 2.0})
    with pytest.raises(ConfigError, match=r"noise_std has no effect with distraction=none"):
        evaluate_run(run_dir, {"distraction": "none", "noise_std": 2.0})
    # with the distraction that reads it, it is a change (the config builds; nothing is evaluated here)
    from metricrl.training.evaluate_run import run_config

    assert run_config(pixel_run / "run", {"distraction": "noise", "pixel_noise_std": 2.0}).pixel_noise_std == 2.0
    assert run_config(run_dir, {"noise_std": 2.0}).noise_std == 2.0


def test_json_onto_a_file_of_the_run_or_a_non_json_file_is_refused_before_the_evaluation(run_dir, tmp_path,
                                                                                          monkeypatch, capsys):
    """json=<run>/eval.csv replaced the learning history with the result (and killed a training writing it)."""
    from metricrl import cli
    from metricrl.training import evaluate_run as E

    def never(*a, **k):
        raise AssertionError("evaluated")

    monkeypatch.setattr(E, "evaluate_run", never)
    before = {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()}
    (tmp_path / "notes.txt").write_text("mine")
    for target in (run_dir / "eval.csv", run_dir / "summary.json", run_dir / "config.yaml",
                   run_dir / "checkpoint" / "new.json", tmp_path / "notes.txt"):
        assert cli.main(["evaluate", str(run_dir), f"json={target}"]) == 2, target
        err = capsys.readouterr().err
        assert f"json={target} would overwrite" in err and "pass a new .json path" in err
    assert {p: p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} == before
    assert (tmp_path / "notes.txt").read_text() == "mine"
    row = {"step": 80, "changed": {}, "eval_seed": 0, "return_id": 1.5, "eval_seconds": 0.1}
    monkeypatch.setattr(E, "evaluate_run", lambda *a, **k: dict(row))   # these still go
    for target in (run_dir / "evaluations" / "mine.json", run_dir / "noise8.json", tmp_path / "old.json"):
        (tmp_path / "old.json").write_text("{}")
        assert cli.main(["evaluate", str(run_dir), f"json={target}"]) == 0, target
        assert json.loads(target.read_text()) == row
