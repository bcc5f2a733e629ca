import importlib
import sys

import pytest

from metricrl.experiments import sweeps as sw
from metricrl.experiments.sweeps import SweepError, load_sweep, main_sweep, named_sweeps


def test_task_lists():
    assert len(sw.STATE_TASKS) == 20 and len(set(sw.STATE_TASKS)) == 20
    assert len(sw.PIXEL_TASKS) == 14 and len(set(sw.PIXEL_TASKS)) == 14
    assert set(sw.CASE_STUDY_TASKS) <= set(sw.STATE_TASKS)
    envs = importlib.import_module("metricrl.envs")
    for name, ours in (("STATE_TASKS", sw.STATE_TASKS), ("PIXEL_TASKS", sw.PIXEL_TASKS),
                       ("CASE_STUDY_TASKS", sw.CASE_STUDY_TASKS)):
        theirs = getattr(envs, name, None)
        if theirs is not None:
            names = [getattr(t, "name", t) for t in theirs]
            assert list(names) == ours or set(names) == set(ours), name


def test_paper_has_370_task_configurations():
    paper = load_sweep("paper")
    parts = {s.name: len(s.task_configurations()) for s in paper.sweeps}
    assert parts == {"state_noise_std": 100, "state_noise_dim": 100, "pixel_id": 84, "state_rp": 30,
                     "pixel_ood": 56}
    state_iid = parts["state_noise_std"] + parts["state_noise_dim"]
    assert state_iid == 200
    assert len(paper.task_configurations()) == 370


def test_named_sweep_run_counts():
    counts = {n: len(load_sweep(n).runs()) for n in named_sweeps()}
    assert counts["state_noise_std"] == 20 * 5 * 7 * 12
    assert counts["state_noise_dim"] == 20 * 5 * 7 * 12
    assert counts["state_rp"] == 6 * 5 * 7 * 12
    assert counts["pixel_id"] == 14 * 6 * 7 * 5
    assert counts["pixel_ood"] == 14 * 4 * 7 * 5
    assert counts["ablation_ln"] == 6 * 7 * 2 * 12
    assert counts["ablation_dbc_normed"] == 6 * 4 * 12
    assert counts["ablation_simsr_zp"] == 6 * 4 * 12
    assert counts["isolated_pixels"] == 6 * 2 * (1 + 6 + 4) * 5     # tasks x {video_gray, video} x agents x seeds
    # shared runs are trained once: sigma=1/m=32 in both state sweeps, pixel OOD = pixel ID runs
    assert counts["paper"] == 2 * 8400 - 20 * 7 * 12 + 2520 + 2940
    seeds = {r.seed for r in load_sweep("pixel_id").runs()}
    assert seeds == {1, 2, 3, 4, 5}
    assert {r.seed for r in load_sweep("state_rp").runs()} == set(range(1, 13))


def test_shared_dirs_between_sweeps(tmp_path):
    a = {r.run_dir for r in load_sweep("pixel_ood").runs(tmp_path)}
    b = {r.run_dir for r in load_sweep("pixel_id").runs(tmp_path)}
    assert a <= b


def test_agents_are_known_presets():
    agents_mod = importlib.import_module("metricrl.agents")
    list_presets = getattr(agents_mod, "list_presets", None)
    if list_presets is None:
        pytest.skip("metricrl.agents.list_presets not available yet")
    known = set(list_presets())
    used = {r.overrides["agent"] for n in named_sweeps() for r in load_sweep(n).runs()}
    assert used <= known, sorted(used - known)


def test_run_dir_deterministic_and_distinct(tmp_path):
    s = load_sweep("ablation_ln")
    r1, r2 = s.runs(tmp_path), s.runs(tmp_path)
    assert [r.run_dir for r in r1] == [r.run_dir for r in r2]
    assert len({r.run_dir for r in r1}) == len(r1)
    d = sw.run_dir(tmp_path, "g", {"task": "cheetah/run", "obs": "state", "distraction": "gaussian",
                                   "noise_std": 1.0, "agent": "sac", "agent.lambda_M": 0.3, "seed": 3})
    assert d.parts[-4] == "cheetah-run" and d.parts[-5] == "g"
    assert d.name == "seed_3" and "noise_std=1" in str(d) and "lambda_M=0.3" in str(d)
    same = sw.run_dir(tmp_path, "g", {"seed": 3, "agent": "sac", "task": "cheetah/run", "obs": "state",
                                      "distraction": "gaussian", "noise_std": "1", "agent.lambda_M": "0.3",
                                      "threads": 4})
    assert d == same  # order, 1 vs 1.0, runtime keys do not matter
    # every key a run may resume with changed (the trainer's runtime keys) leaves the folder as is
    for extra in ({"precision": "bf16"}, {"tensorboard": True}, {"log_every": 100}, {"checkpoint_minutes": 5},
                  {"wandb": True, "wandb_project": "x"}, {"flush_denormal": False}, {"progress": False}):
        assert sw.run_dir(tmp_path, "g", {"task": "cheetah/run", "obs": "state", "distraction": "gaussian",
                                          "noise_std": 1.0, "agent": "sac", "agent.lambda_M": 0.3, "seed": 3,
                                          **extra}) == d, extra
    other = sw.run_dir(tmp_path, "g", {"task": "cheetah/run", "obs": "state", "distraction": "gaussian",
                                       "noise_std": 1.0, "agent": "sac", "agent.lambda_M": 0.3, "seed": 3,
                                       "steps": 1000})
    assert other != d
    # keys a sweep leaves to the trainer are named by the trainer's defaults, not "default-task/default-default"
    bare = sw.run_dir(tmp_path, "g", {"agent": "simsr", "seed": 1})
    assert bare.parts[-4:-1][:2] == ("cheetah-run", "state-gaussian") and bare.parts[-2].startswith("simsr-")
    assert sw.run_dir(tmp_path, "g", {"obs": "pixels", "seed": 1}).parts[-3] == "pixels-video"


def test_file_format(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("""
base: {obs: state, distraction: gaussian}
grid:
  task: [cheetah/run, walker/walk]
  noise_std: [1, 2]
zip:
  - {agent: sac}
  - {agent: dbc, agent.lambda_M: 0.3}
include:
  - {task: hopper/hop, agent: simsr, noise_std: 8, seeds: [7]}
seeds: "1-2"
""")
    s = load_sweep(str(f))
    runs = s.runs(tmp_path / "r", overrides={"steps": "500"})
    assert len(runs) == 2 * 2 * 2 * 2 + 1
    assert all(r.overrides["steps"] == 500 for r in runs)
    assert runs[-1].overrides["seed"] == 7 and runs[-1].overrides["agent"] == "simsr"
    assert any(r.overrides.get("agent.lambda_M") == 0.3 for r in runs)
    assert all(str(r.run_dir).startswith(str(tmp_path / "r" / "mine")) for r in runs)
    assert len(s.task_configurations()) == 2 * 2 + 1


def test_exponent_numbers_in_a_sweep_file_are_numbers(tmp_path):
    f = tmp_path / "lr.yaml"
    f.write_text("base: {obs: state, distraction: gaussian, task: cheetah/run, agent: simsr}\n"
                 "grid: {agent.encoder_lr: [1e-4, 3e-4]}\nseeds: [1]\n")
    runs = load_sweep(str(f)).runs(tmp_path / "r")
    assert sorted(r.overrides["agent.encoder_lr"] for r in runs) == [1e-4, 3e-4]


def test_seeds_and_errors(tmp_path):
    assert sw.parse_seeds("1-3") == [1, 2, 3]
    assert sw.parse_seeds("1,4") == [1, 4]
    assert sw.parse_seeds(5) == [5]
    with pytest.raises(SweepError):
        sw.parse_seeds("a-b")
    with pytest.raises(SweepError, match="unknown sweep"):
        load_sweep("no_such_sweep")
    bad = tmp_path / "bad.yaml"
    bad.write_text("grid: {task: '@nope'}\n")
    with pytest.raises(SweepError, match="unknown list"):
        load_sweep(str(bad)).runs()
    bad.write_text("gird: {}\n")
    with pytest.raises(SweepError, match="unknown keys"):
        load_sweep(str(bad))


def test_invalid_run_configs_fail_before_anything_is_launched(tmp_path, capsys):
    f = tmp_path / "bad.yaml"
    f.write_text("base: {obs: state, distraction: gaussian, task: cartpole/balance, steps: 1500}\n"
                 "zip:\n  - {agent: sac}\n  - {agent: simsr, agent.lambda_M: -1}\n  - {agent: dbc, nosie_std: 2}\n"
                 "seeds: [1, 2]\n")
    for extra in ([], ["dry_run=true"]):
        assert main_sweep([str(f), f"root={tmp_path / 'runs'}", "progress=false", *extra]) == 2
        err = capsys.readouterr().err
        assert "4 of 6 runs have an invalid config; nothing was launched" in err
        assert "lambda_M must be >= 0" in err and "unknown config key 'nosie_std'" in err
    assert not (tmp_path / "runs").exists()


def test_device_cuda_from_a_login_node_without_a_gpu_is_checked_where_the_runs_train(tmp_path, capsys, monkeypatch):
    """`metricrl sweep ... launcher=slurm device=cuda slurm.gpus=1` is typed on a login node without a GPU: the
    check for a CUDA device belongs to the GPU nodes. Launched here (local), it is this machine's check."""
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    f = tmp_path / "g.yaml"
    f.write_text("base: {obs: state, distraction: gaussian, task: cartpole/balance, agent: sac}\nseeds: [1]\n")
    args = [str(f), f"root={tmp_path / 'runs'}", "dry_run=true", "device=cuda"]
    for where in (["launcher=slurm"], ["launcher=ray", "ray.address=auto"]):
        assert main_sweep([*args, *where]) == 0, capsys.readouterr().err
    capsys.readouterr()
    for here in ([], ["launcher=slurm", "slurm.cluster=local"], ["launcher=ray"]):
        assert main_sweep([*args, *here]) == 2
        assert "no CUDA device is available" in capsys.readouterr().err
    assert main_sweep([*args[:-1], "device=cdua", "launcher=slurm"]) == 2  # a typo is still a typo
    assert "device='cdua' is not valid" in capsys.readouterr().err
    for typo in ("cudaa", "cuda0", "cuda:x"):  # typos that begin with cuda are typos too, not the nodes' business
        assert main_sweep([*args[:-1], f"device={typo}", "launcher=slurm"]) == 2
        assert f"device={typo!r} is not valid" in capsys.readouterr().err
    assert main_sweep([*args[:-1], "device=cuda:1", "launcher=slurm"]) == 0  # a GPU index is the nodes' business


def test_filter_matching_nothing_is_an_error(capsys):
    assert main_sweep(["ablation_ln", "dry_run=true", "filter=task=walker/rn"]) == 2
    err = capsys.readouterr().err
    assert "matches none of the" in err and "walker/run" in err


def test_filter():
    runs = load_sweep("ablation_ln").runs()
    conds = sw.parse_filter("task=cheetah/run")
    assert [r for r in runs if sw.matches(r, conds)] == []
    conds = sw.parse_filter("task=walker/*,agent=sac|simsr-ln,seed!=1")
    sel = [r for r in runs if sw.matches(r, conds)]
    assert len(sel) == 2 * 11
    assert {r.overrides["agent"] for r in sel} == {"sac", "simsr-ln"}


def test_cli_list_and_dry_run(capsys, tmp_path):
    assert main_sweep(["--list"]) == 0
    out = capsys.readouterr().out
    assert "paper" in out and "20580 runs" in out and "370 task configs (294 distinct)" in out   # 370 - 20 - 56
    assert main_sweep(["ablation_ln", f"root={tmp_path}", "dry_run=true", "filter=task=hopper/hop,agent=dbc*",
                       "steps=1000"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1].startswith("48 runs")  # dbc, dbc-normed, dbc-ln, dbc-normed-ln x 12 seeds
    assert "steps=1000" in out[0] and str(tmp_path) in out[0]
    assert out[0].endswith("keep_replay=false")   # what the launch adds is shown too
    assert not any(tmp_path.iterdir())  # nothing launched
    assert main_sweep(["ablation_ln", "dry_run=true", "max_runs=3", "seeds=1"]) == 0
    assert "would launch 3" in capsys.readouterr().out
    assert main_sweep(["nope"]) == 2
    assert main_sweep(["paper", "launcher=pbs", "dry_run=true"]) == 2


def test_a_seed_key_in_a_sweep_file_gives_those_seeds(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text("base: {obs: state, distraction: gaussian, task: cheetah/run}\n"
                 "grid: {agent: [sac], seed: [1, 2, 3]}\n"
                 "include:\n  - {agent: dbc, seed: 7}\n")
    s = load_sweep(str(f))
    runs = s.runs(tmp_path / "r")
    assert sorted((r.overrides["agent"], r.seed) for r in runs) == [("dbc", 7), ("sac", 1), ("sac", 2), ("sac", 3)]
    assert len({r.run_dir for r in runs}) == 4
    assert len(s.task_configurations()) == 1        # seeds are not task configurations
    assert [r.seed for r in s.runs(tmp_path / "r", seeds=[5])] == [5, 5]   # the command line's seeds= wins


def test_meta_sweep_must_list_its_parts(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text("sweeps: []\n")
    with pytest.raises(SweepError, match="non-empty list"):
        load_sweep(str(f))
    f.write_text("sweeps: ablation_dbc_normed\n")   # one name: not iterated letter by letter
    assert len(load_sweep(str(f)).runs()) == 288
    f.write_text("sweeps: [ablation_dbc_normed]\ngrid: {agent: [sac]}\n")
    with pytest.raises(SweepError, match="meta-sweep"):
        load_sweep(str(f))


@pytest.mark.parametrize("arg, msg", [
    ("dry_run=flase", "dry_run='flase': expected true or false (or yes/no, on/off, 1/0)"),
    ("progress=nah", "expected true or false"),
    ("max_runs=-1", "max_runs=-1: expected an integer >= 0"),
    ("jobs=abc", "jobs='abc': expected an integer >= 1"),
    ("threads=0", "threads=0: expected an integer >= 1"),
    ("timeout=-5", "expected a number of seconds > 0"),
    ("seeds=", "has no runs"),
])
def test_bad_sweep_settings_are_errors_before_anything_runs(tmp_path, capsys, arg, msg):
    # a mistyped dry_run used to launch the whole sweep for real; max_runs=-1 dropped the last run
    cmd = "train_cmd=" + sys.executable + " -c 'import sys; sys.exit(3)'"
    assert main_sweep(["ablation_dbc_normed", f"root={tmp_path}", "filter=task=hopper/hop,seed=1", cmd, arg]) == 2
    assert msg in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_filter_with_a_key_no_run_has_names_the_keys(capsys):
    assert main_sweep(["ablation_dbc_normed", "dry_run=true", "filter=tsak=walker/run"]) == 2
    err = capsys.readouterr().err
    assert "no run has the key 'tsak'" in err and "task" in err and "None" not in err
    assert main_sweep(["ablation_dbc_normed", "dry_run=true", "filter=seed=1-3"]) == 2
    assert "seed takes 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12" in capsys.readouterr().err


def test_dbc_normed_ablation_is_on_layernorm():
    """Fig. 5.2DBC-normed is "DBC-normed with LayerNorm and its variants": every agent of the sweep has LN, and
    the variants differ from dbc-normed-ln only by the metric loss / target trick."""
    from metricrl.agents import get_preset

    agents = sorted({r.overrides["agent"] for r in load_sweep("ablation_dbc_normed").runs()})
    assert agents == ["dbc-normed-huber-ln", "dbc-normed-huber-target-ln", "dbc-normed-ln", "dbc-normed-target-ln"]
    base = get_preset("dbc-normed-ln")
    for a in agents:
        spec = get_preset(a)
        assert spec.layer_norm
        assert spec.metric_loss == ("huber" if "huber" in a else base.metric_loss)
        assert spec.target_trick == ("target" in a)


def test_pixel_runs_on_the_default_background_get_the_offline_media_warning(tmp_path):
    from metricrl.experiments.sweeps import offline_media_warning

    f = tmp_path / "px.yaml"
    f.write_text("base: {obs: pixels, task: cheetah/run}\ngrid:\n  agent: [sac]\nseeds: [1, 2]\n")
    runs = load_sweep(str(f)).runs(tmp_path / "runs")       # no distraction: the pixel default, video
    assert offline_media_warning(runs).startswith("2 of 2 runs have image / video backgrounds")


def test_media_folders_without_usable_media_of_a_runs_kind_are_refused_before_launch(tmp_path, capsys):
    # pixel_ood mixes images and video settings: an eval folder of images only let the images runs pass the
    # pre-check (it only looked for the folder) and failed every video run once launched
    from PIL import Image

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parents[1] / "envs"))
    from clipgen import write_clip

    train, imgs, empty, bad = (tmp_path / n for n in ("train", "imgs", "empty", "bad"))
    for d in (train, imgs, empty, bad):
        d.mkdir()
    write_clip(train / "a.mp4", n=4)
    Image.new("RGB", (40, 30), (200, 10, 10)).save(imgs / "a.png")
    (bad / "x.mp4").write_bytes(b"not a video" * 50)
    f = tmp_path / "ood.yaml"
    f.write_text("base: {obs: pixels, task: cheetah/run, agent: sac}\ngrid:\n  distraction: [images, video]\n"
                 "seeds: [1, 2]\n")
    args = [str(f), f"root={tmp_path / 'runs'}", "dry_run=true"]  # the default train command: its pre-check
    with pytest.warns(RuntimeWarning, match="holds a single image"):   # the images runs' OOD DF would be 1
        assert main_sweep(args + [f"media_dir={train}", f"media_eval_dir={imgs}"]) == 2
    err = capsys.readouterr().err
    assert "2 of 4 runs have an invalid config" in err and "distraction=video" in err and str(imgs) in err
    assert "holds no video clip" in err
    with pytest.warns(RuntimeWarning, match="could not be decoded") as caught:
        assert main_sweep(args + [f"media_dir={train}", f"media_eval_dir={bad}"]) == 2
    # the images runs (a frame of a clip) and the video runs each name the clip, in the same words
    assert [str(w.message).startswith(f"Skipping background clip {str(bad / 'x.mp4')!r}: it could not be decoded")
            for w in caught] == [True, True]
    assert "None of the 1 background clips could be decoded" in capsys.readouterr().err
    assert main_sweep(args + [f"media_dir={empty}", f"media_eval_dir={imgs}"]) == 2
    assert "4 of 4 runs have an invalid config" in capsys.readouterr().err
    # usable media for both kinds: the pre-check passes (a dry run launches nothing)
    write_clip(imgs / "b.mp4", n=4, seed=1)
    assert main_sweep(args + [f"media_dir={train}", f"media_eval_dir={imgs}"]) == 0
    assert "would launch 4 with launcher=local" in capsys.readouterr().out
    assert not any((tmp_path / "runs").rglob("config.yaml"))


def test_a_preset_edited_since_its_runs_were_made_stops_the_sweep(tmp_path, capsys, monkeypatch):
    """Folders are named by the overrides: after a plugin's preset changed (lambda_M 0.5 -> 0.1) a sweep said
    '4 finished; would launch 0' and the report then mixed both definitions under one name."""
    from metricrl.agents import get_preset, register_preset
    from metricrl.agents import presets as P
    from metricrl.training import build_config, parse_overrides
    from metricrl.training.config import resolve_agent_spec, save_yaml, to_dict

    monkeypatch.setattr(P, "_PRESETS", dict(P._PRESETS))
    register_preset(get_preset("dbc").replace(name="edited-m", description="mine", lambda_M=0.5))
    f = tmp_path / "m.yaml"
    f.write_text("base: {obs: state, distraction: gaussian, task: cartpole/balance, steps: 1500, agent: edited-m}\n"
                 "seeds: [1, 2]\n")
    args = [str(f), f"root={tmp_path / 'runs'}", "dry_run=true", "progress=false"]
    _, runs, _ = sw.resolve_runs(args)
    for r in runs:   # the runs as `metricrl train` wrote them (a config.yaml is what the check reads)
        cfg = build_config(parse_overrides([*r.args(), f"out={r.run_dir}"]))
        r.run_dir.mkdir(parents=True)
        save_yaml(to_dict(cfg, resolve_agent_spec(cfg)), r.run_dir / "config.yaml")
    assert main_sweep(args) == 0, capsys.readouterr().err   # unchanged: fine
    register_preset(get_preset("edited-m").replace(lambda_M=0.1), overwrite=True)
    capsys.readouterr()
    assert main_sweep(args) == 2
    err = capsys.readouterr().err
    assert "1 configuration(s) of this sweep differ from the runs already in their folders" in err, err
    assert "agent.lambda_M: 0.5 -> 0.1" in err and "Register the changed method under a new name" in err
    import torch   # runs bound for a cluster's GPUs, checked from a login node without one: still stopped

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main_sweep([*args, "device=cuda", "launcher=slurm"]) == 2
    assert "agent.lambda_M: 0.5 -> 0.1" in capsys.readouterr().err
    assert main_sweep([str(f), f"root={tmp_path / 'new'}", "dry_run=true", "progress=false"]) == 0   # a new root


@pytest.mark.parametrize("seeds, shown", [("seeds=-1", "got -1"), ("seeds=2147483648", "got 2147483648"),
                                          ("grid", "got -2")])
def test_seeds_outside_the_trainers_range_are_refused_before_anything_is_launched(tmp_path, capsys, seeds, shown):
    """validate_runs checked each configuration without its seed: every run then failed with 'seed must be >= 0'."""
    f = tmp_path / "s.yaml"
    f.write_text("base: {obs: state, distraction: gaussian, task: cartpole/balance, steps: 300}\n"
                 + ("grid: {agent: [sac], seed: [-2, 5]}\n" if seeds == "grid" else "grid: {agent: [sac, simsr]}\n"))
    extra = [] if seeds == "grid" else [seeds]
    for dry in ([], ["dry_run=true"]):
        assert main_sweep([str(f), f"root={tmp_path / 'runs'}", "progress=false", *extra, *dry]) == 2
        err = capsys.readouterr().err
        assert "nothing was launched" in err and "seed must be an integer in 0..2,147,483,647" in err and shown in err
    assert not (tmp_path / "runs").exists()


def test_a_seed_range_too_long_to_list_is_refused_at_once():
    with pytest.raises(SweepError, match="range '1-3000000' holds 3,000,000 seeds, more than 10,000"):
        sw.parse_seeds("1-3000000")
    assert len(sw.parse_seeds("1-10000")) == 10_000


def test_sweep_files_and_settings_that_failed_every_run_or_silently_changed_it_are_refused(tmp_path, capsys,
                                                                                           monkeypatch):
    """From a sweep boundary audit: each of these launched every run (which all failed the same way), or ran
    something other than the file says, or wrote outside root=."""
    ok = "base: {obs: state, distraction: gaussian, task: cartpole/balance, steps: 300}\ngrid: {agent: [sac]}\n"
    cases = [
        ("grid: {agent: [sac], agent: [simsr]}\n", [], "found the key 'agent' twice"),   # ran simsr only
        (ok + "grid: {agent: [simsr]}\n", [], "found the key 'grid' twice"),
        ("name: ../../x\n" + ok, [], "name: '../../x' names a folder under root=, so it must be a plain"),
        ("group: '..'\n" + ok, [], "group: '..' names a folder"),
        (ok.replace("steps: 300", "steps: 300, threads: 4"), [], "threads in the sweep's runs: the sweep sets it"),
        (ok, ["out=/tmp/somewhere"], "out in the sweep's runs"),
        (ok, [f"root={tmp_path / 'afile'}"], "is a file, not a folder"),
        (ok, [f"root={tmp_path / 'afile' / 'below'}"], "is a file, not a folder"),
        (ok, ["train_cmd="], "train_cmd is empty"),
        (ok, ["root="], "root= is empty"),                                   # ran in the working folder
        (ok, ["train_cmd=no_such_program_here --x"], "train_cmd: 'no_such_program_here' is not a program"),
    ]
    (tmp_path / "afile").write_text("x")
    for i, (text, extra, match) in enumerate(cases):
        f = tmp_path / f"s{i}.yaml"
        f.write_text(text)
        for dry in ([], ["dry_run=true"]):
            args = [str(f), "progress=false", *extra, *dry]
            if not any(a.startswith("root=") for a in extra):
                args.append(f"root={tmp_path / 'runs'}")
            assert main_sweep(args) == 2, (text, extra)
            assert match in capsys.readouterr().err, (text, extra)
    assert not (tmp_path / "runs").exists()
    monkeypatch.setenv("METRICRL_TRAIN_CMD", "no_such_program_here train")
    f = tmp_path / "ok.yaml"
    f.write_text(ok)
    assert main_sweep([str(f), f"root={tmp_path / 'runs'}", "dry_run=true"]) == 2
    assert "'no_such_program_here' is not a program" in capsys.readouterr().err


def test_a_folder_named_like_a_sweep_does_not_hide_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "state_noise_std").mkdir()
    assert len(load_sweep("state_noise_std").task_configurations()) == 100


def test_a_binary_sweep_file_is_named(tmp_path):
    f = tmp_path / "b.yaml"
    f.write_bytes(b"\x00\xff\xfe garbage")
    with pytest.raises(SweepError, match=r"b.yaml is not a text \(UTF-8\) YAML file"):
        load_sweep(str(f))


def test_a_sweep_file_that_defines_no_runs_is_refused(tmp_path):
    """An empty file launched one run of every trainer default (cheetah/run, 2.5M steps)."""
    f = tmp_path / "e.yaml"
    for text in ("", "seeds: [1, 2]\n", "description: todo\ngrid: {}\n"):
        f.write_text(text)
        with pytest.raises(SweepError, match="the sweep defines no runs"):
            load_sweep(str(f))


def test_a_meta_sweep_with_an_empty_part_name_is_refused(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text("sweeps: ''\n")          # said 'sweep file . does not exist'
    with pytest.raises(SweepError, match="'sweeps' must be a non-empty list"):
        load_sweep(str(f))
