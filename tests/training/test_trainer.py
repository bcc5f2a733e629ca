"""End-to-end runs of the training loop: files, columns, resume after SIGKILL / SIGTERM, divergence."""

from __future__ import annotations

import csv
import json
import math
import re
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import torch

from metricrl.training import build_config, parse_overrides
from metricrl.training.trainer import DivergenceError, Trainer, train

BENCHMARKED = ["sac", "deepmdp", "dbc", "dbc-normed", "mico", "rap", "simsr"]
EVAL_COLS = ["step", "frames", "grad_steps", "wall_time", "return_id", "return_ood", "df_id", "df_ood",
             "pos_id", "neg_id", "pos_ood", "neg_ood"]
# Tiny protocol: 2 envs, 10-step episodes, 16-sample batches.
TINY = ["num_envs=2", "eval_episodes=2", "max_episode_steps=10", "batch_size=16", "init_steps=40",
        "init_updates=4", "steps=80", "eval_every=40", "quiet=true", "threads=1", "replay_capacity=1000",
        "df_k=4", "checkpoint_minutes=0"]


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _run(tmp_path, *args) -> Path:
    cfg = build_config(parse_overrides([*TINY, *args, f"out={tmp_path}"]))
    return train(cfg)


@pytest.mark.parametrize("agent", BENCHMARKED)
def test_state_run_writes_documented_files(tmp_path, agent):
    run = _run(tmp_path, f"agent={agent}", "task=cheetah/run", "obs=state", "distraction=gaussian")
    for name in ("config.yaml", "eval.csv", "train.csv", "summary.json"):
        assert (run / name).is_file(), name
    rows = _rows(run / "eval.csv")
    assert list(rows[0])[: len(EVAL_COLS)] == EVAL_COLS
    assert [int(r["step"]) for r in rows] == [40, 80]
    for r in rows:
        assert math.isfinite(float(r["return_id"]))
        assert -1.0 <= float(r["df_id"]) <= 1.0
        assert float(r["pos_id"]) >= 0 and float(r["neg_id"]) >= 0
        assert r["return_ood"] == "" and r["df_ood"] == ""  # state settings have no held-out media
        assert int(r["frames"]) == int(r["step"]) * 4  # cheetah/run: action repeat 4
    train_rows = _rows(run / "train.csv")
    assert train_rows and all(math.isfinite(float(v)) for r in train_rows for k, v in r.items() if v != "")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["step"] == 80
    # grad steps: 4 burst updates at step 40, then 0.2 per transition for 40 more transitions = 8
    assert summary["grad_steps"] == 4 + 8
    # what config.yaml's nulls became: cheetah/run's action repeat 4, state hidden 256, DBC-normed's radius
    resolved = yaml.safe_load((run / "resolved.yaml").read_text())
    assert resolved["action_repeat"] == 4 and resolved["eval_every"] == 40 and resolved["episode_steps"] == 10
    # log_every: null in config.yaml, steps / 10 = 8 here, one train.csv row per 8 transitions (4 vector steps)
    assert yaml.safe_load((run / "config.yaml").read_text())["log_every"] is None and resolved["log_every"] == 8
    assert [int(r["step"]) for r in _rows(run / "train.csv")] == list(range(8, 81, 8))
    assert resolved["agent"]["hidden_dim"] == 256 and resolved["obs_shape"] == [17 + 32]
    assert resolved["agent"].get("max_norm_radius") == (200.0 if agent == "dbc-normed" else None)  # not 199.99999999999983
    assert resolved["agent"]["encoder_post"] == {"simsr": "l2_norm", "dbc-normed": "max_norm"}.get(agent, "none")


@pytest.mark.parametrize("agent", BENCHMARKED)
def test_pixel_run_writes_id_and_ood(tmp_path, agent, caplog):
    with caplog.at_level("INFO", logger="metricrl"):
        run = _run(tmp_path, f"agent={agent}", "task=cartpole/balance", "obs=pixels", "distraction=video",
                   "num_frames=30", "steps=60", "eval_every=60", "batch_size=8", "init_steps=40")
    # no media folders: the start line says the backgrounds are the bundled clips, not the paper's
    assert any("(pixels, video; training and OOD backgrounds from the bundled offline media" in r.getMessage()
               for r in caplog.records)
    rows = _rows(run / "eval.csv")
    assert len(rows) == 1
    for key in ("return_id", "return_ood", "df_id", "df_ood", "pos_id", "neg_id", "pos_ood", "neg_ood"):
        assert math.isfinite(float(rows[0][key])), key
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"


def test_pixel_run_in_bf16_then_resumed_in_fp32(tmp_path):
    """precision is a runtime key: a bf16 run continues in fp32 from its (float32) checkpoint."""
    pix = ["agent=sac", "task=cartpole/balance", "obs=pixels", "distraction=video", "num_frames=30",
           "eval_every=60", "batch_size=8", "init_steps=40"]
    run = _run(tmp_path, *pix, "steps=60", "precision=bf16")
    assert "precision: bf16" in (run / "config.yaml").read_text()
    row = _rows(run / "eval.csv")[0]
    assert all(math.isfinite(float(row[k])) for k in ("return_id", "df_id", "df_ood"))
    run = _run(tmp_path, *pix, "steps=120", "precision=fp32")
    assert [int(r["step"]) for r in _rows(run / "eval.csv")] == [60, 120]
    assert json.loads((run / "summary.json").read_text())["step"] == 120


def test_train_csv_keeps_columns_that_first_appear_after_its_first_row(tmp_path):
    """First row at step 10: before any update and any finished episode (20 transitions with 2 envs)."""
    run = _run(tmp_path, "agent=sac", "task=cheetah/run", "distraction=gaussian", "log_every=10")
    rows = _rows(run / "train.csv")
    assert [int(r["step"]) for r in rows] == list(range(10, 90, 10))
    assert {"episode_return", "critic/loss", "actor/loss", "alpha/value"} <= set(rows[0])
    assert rows[0]["episode_return"] == "" and rows[0]["critic/loss"] == ""
    # a row at an episode's last step (20, 40, ...) already has that episode's return
    assert all(r["episode_return"] != "" for r in rows if int(r["step"]) >= 20)
    assert all(math.isfinite(float(r["critic/loss"])) for r in rows if int(r["step"]) >= 40)


def test_wall_time_counts_each_second_once_across_checkpoints(tmp_path, monkeypatch):
    """A checkpoint banks the elapsed training time; later readings must not count it again."""
    from metricrl.training import trainer as trainer_mod
    from metricrl.training.logging import LossWindow

    cfg = build_config(parse_overrides([*TINY, "agent=sac", "task=cheetah/run", f"out={tmp_path}"]))
    tr = Trainer(cfg)
    tr._build()
    tr.recent_returns, tr.window = [], LossWindow()
    clock = [1000.0]
    monkeypatch.setattr(trainer_mod.time, "time", lambda: clock[0])
    tr._t0 = clock[0]
    clock[0] += 10.0
    tr.save_checkpoint()
    assert tr._wall() == 10.0
    clock[0] += 5.0
    assert tr._wall() == 15.0
    tr.save_checkpoint()
    clock[0] += 1.0
    assert tr._wall() == 16.0 and tr.counters.wall_time == 15.0


def test_settings_that_waste_a_run_are_warned_about(tmp_path, caplog):
    cfg = build_config(parse_overrides([*TINY, "task=cartpole/balance", "steps=20", f"threads={(os.cpu_count() or 1) + 1}",
                                        "agent=sac", "agent.lambda_M=0.3", f"out={tmp_path}"]))
    with caplog.at_level("WARNING", logger="metricrl"):
        train(cfg)
    text = caplog.text
    assert "init_steps=40 > steps=20" in text and "no gradient update" in text
    assert f"threads={(os.cpu_count() or 1) + 1} is more than this machine's" in text
    assert "agent.lambda_M=0.3 has no effect with agent=sac: it has no metric loss" in text  # a wrong preset?
    assert json.loads((tmp_path / "summary.json").read_text())["grad_steps"] == 0
    caplog.clear()  # steps = init_steps: the burst runs at the last step, so nothing to warn about
    with caplog.at_level("WARNING", logger="metricrl"):
        train(build_config(parse_overrides([*TINY, "task=cartpole/balance", "steps=40", f"out={tmp_path / 'b'}"])))
    assert "init_steps" not in caplog.text
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["grad_steps"] == 4


def test_a_media_dir_without_its_held_out_folder_is_warned_about(tmp_path, monkeypatch, caplog):
    import metricrl.training.trainer as T

    class Stop(Exception):
        pass

    def stop(*a, **k):  # the warning comes before any env is built: stop there
        raise Stop

    monkeypatch.setattr(T, "pick_device", stop)
    a, b = tmp_path / "train", tmp_path / "eval"
    from PIL import Image

    for d, c in ((a, 40), (b, 200)):  # usable media for both kinds: a clip (a sequence folder) and an image
        (d / "clip").mkdir(parents=True)
        for i in range(2):
            Image.new("RGB", (32, 32), (c, 10 * i, 90)).save(d / "clip" / f"{i}.png")
        Image.new("RGB", (32, 32), (c, 90, 10)).save(d / "still.png")
    pix = [*TINY, "obs=pixels", "task=cartpole/balance"]
    for i, (extra, expect) in enumerate([
            (["distraction=video", f"media_dir={a}"], f"media_dir={a} is set but media_eval_dir is not: the OOD "
             "evaluation env uses the built-in offline clips"),
            (["distraction=images_gray", f"media_eval_dir={b}"], f"media_eval_dir={b} is set but media_dir is "
             "not: the training env uses the built-in offline images"),  # images: not "clips"
            (["distraction=video", f"media_dir={a}", f"media_eval_dir={b}"], None),
            (["distraction=noise", f"media_dir={a}"], f"media_dir={a} has no effect with distraction=noise "
             "(media_dir shapes distraction=images, images_gray, video, video_gray)"),
            # settings of the other obs type (a sweep-wide override reaching every run) are warned, not refused
            (["obs=state", "distraction=gaussian", "media_dir=/no/such/folder"],
             "media_dir=/no/such/folder has no effect with obs=state (a pixel setting)"),
            (["distraction=video", "noise_std=4", "noise_dim=8"],
             "noise_dim=8, noise_std=4.0 have no effect with obs=pixels (state settings)")]):
        caplog.clear()
        with caplog.at_level("WARNING", logger="metricrl"), pytest.raises(Stop):
            Trainer(build_config(parse_overrides([*pix, *extra, f"out={tmp_path / str(i)}"])))._build()
        assert (expect in caplog.text) if expect else ("media" not in caplog.text and "no effect" not in
                                                        caplog.text), (extra, caplog.text)


def test_a_replay_buffer_larger_than_the_memory_limit_fails_before_training(tmp_path, monkeypatch, caplog):
    import metricrl.training.host as H
    from metricrl.training import ConfigError
    from metricrl.training.replay import ReplayBuffer

    # TINY: replay_capacity=1000 (typed: kept as typed) transitions of cheetah/run's 17 + 32 dims
    need = ReplayBuffer.nbytes_for(1000, 2, (49,), 6, 1, np.float32, min_episode_len=10)
    monkeypatch.setattr(H, "memory_limits", lambda: (need // 2, need // 2))
    with pytest.raises(ConfigError, match=r"replay buffer of 1,000 transitions needs .* more than this machine's"):
        _run(tmp_path, "task=cheetah/run", "distraction=gaussian")
    assert not (tmp_path / "eval.csv").exists() and not (tmp_path / "summary.json").exists()  # before any work
    monkeypatch.setattr(H, "memory_limits", lambda: (10 * need, need))  # fits the machine, not what is free now
    with caplog.at_level("WARNING", logger="metricrl"):
        run = _run(tmp_path, "task=cheetah/run", "distraction=gaussian")
    assert "may be killed for memory late" in caplog.text
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"


def test_a_pilot_with_its_final_replay_capacity_extends_into_the_full_run(tmp_path):
    """docs/training.md: "train a pilot you mean to extend with the final replay_capacity=". The capacity was
    capped at the pilot's budget whatever was typed, so the extended pilot trained on a smaller buffer and its
    returns parted from the full run's after the pilot's end."""
    base = [a for a in TINY if not a.startswith("replay_capacity=")] + ["agent=sac", "task=cartpole/balance"]

    def run(out, *args):
        return train(build_config(parse_overrides([*base, *args, f"out={out}"])))

    args = ["replay_capacity=160", "log_every=40"]
    pilot = run(tmp_path / "pilot", *args, "steps=80")
    assert yaml.safe_load((pilot / "resolved.yaml").read_text())["replay_capacity"] == 160
    run(tmp_path / "pilot", *args, "steps=160")
    full = run(tmp_path / "full", *args, "steps=160")
    drop = ("wall_time", "eval_seconds")
    strip = lambda rows: [{k: v for k, v in r.items() if k not in drop} for r in rows]   # noqa: E731
    assert strip(_rows(pilot / "eval.csv")) == strip(_rows(full / "eval.csv")) and len(_rows(full / "eval.csv")) == 4
    # null (the default) is still the paper's 1M capped at the budget; runs that recorded 1000000 resume
    short = run(tmp_path / "short")
    assert yaml.safe_load((short / "resolved.yaml").read_text())["replay_capacity"] == 80
    text = (short / "config.yaml").read_text()
    assert "replay_capacity: null" in text
    (short / "config.yaml").write_text(text.replace("replay_capacity: null", "replay_capacity: 1000000"))
    assert run(tmp_path / "short") == short   # "nothing to do", not "a different configuration"


def test_the_memory_check_comes_before_the_allocation_and_a_failed_start_leaves_no_config(tmp_path, monkeypatch):
    """Without a cgroup limit the kernel refuses an oversized np.empty itself: the capacity advice must come
    before the buffer exists, an allocation failure is a ConfigError too, and neither leaves a config.yaml that
    would refuse the corrected command in the same out=."""
    import metricrl.training.host as H
    import metricrl.training.replay as R
    from metricrl.training import ConfigError

    def refuse(self, *a, **k):
        raise MemoryError("Unable to allocate 25.7 GiB for an array")

    monkeypatch.setattr(R.ReplayBuffer, "__init__", refuse)
    monkeypatch.setattr(H, "memory_limits", lambda: (1000, 1000))
    with pytest.raises(ConfigError, match=r"more than this machine's .* pass replay_capacity="):
        _run(tmp_path, "task=cheetah/run", "distraction=gaussian")
    assert not (tmp_path / "config.yaml").exists()
    monkeypatch.setattr(H, "memory_limits", lambda: (None, None))
    with pytest.raises(ConfigError, match="cannot be allocated .* smaller replay_capacity="):
        _run(tmp_path, "task=cheetah/run", "distraction=gaussian")
    assert not (tmp_path / "config.yaml").exists()
    monkeypatch.undo()
    run = _run(tmp_path, "task=cheetah/run", "distraction=gaussian", "replay_capacity=500")  # the corrected command
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"


def test_the_disk_warning_counts_only_the_replay_generation_in_use(tmp_path, monkeypatch, caplog):
    import shutil
    from collections import namedtuple

    from metricrl.training.replay import ReplayBuffer

    run = _run(tmp_path, "task=cheetah/run", "distraction=gaussian", "replay_capacity=40")  # a wrapped ring
    replay = run / "checkpoint" / "replay"
    in_use = ReplayBuffer.checkpoint_bytes(replay)
    all_files = sum(f.stat().st_size for f in replay.glob("*.npz"))
    assert 0 < in_use < all_files  # the generation before is kept next to it
    tr = Trainer(build_config(parse_overrides([*TINY, "task=cheetah/run", "distraction=gaussian", "replay_capacity=40",
                                               "steps=120", f"out={run}"])))
    tr._build()
    need = tr.buffer.nbytes
    # the state files: the next checkpoint writes a temporary copy of state.pt's size while both exist
    ck = run / "checkpoint"
    state = (ck / "state.pt").stat().st_size
    more = max(0, 3 * state - state - ((ck / "state.prev.pt").stat().st_size if (ck / "state.prev.pt").exists() else 0))
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**12, 0, need - in_use + more - 1))
    with caplog.at_level("WARNING", logger="metricrl"):
        tr._check_disk()
    assert "checkpoints will write the replay buffer and the trainer state" in caplog.text  # 1 byte short
    caplog.clear()
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**12, 0, need - in_use + more))
    with caplog.at_level("WARNING", logger="metricrl"):
        tr._check_disk()
    assert "checkpoints will write" not in caplog.text
    for env in (tr.env, tr.eval_id):
        env.close()


def test_memory_limits_reads_this_machine():
    from metricrl.training.host import memory_limits

    total, avail = memory_limits()
    if total is None:
        pytest.skip("no /proc/meminfo")
    assert 0 < avail <= total and total >= 2**28


def test_no_df_for_clean_setting(tmp_path):
    run = _run(tmp_path, "agent=sac", "task=cheetah/run", "distraction=none")
    rows = _rows(run / "eval.csv")
    assert all(r["df_id"] == "" for r in rows) and all(r["return_id"] != "" for r in rows)


def _cli(args, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "metricrl", "train", *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, **kw)


RESUME = [*TINY, "agent=dbc-normed", "task=cheetah/run", "distraction=gaussian", "steps=400", "eval_every=100",
          "log_every=40", "init_updates=20"]


def _wait_for(pred, proc, timeout=120):
    t = time.time()
    while not pred():
        if proc.poll() is not None:
            raise AssertionError(f"run ended early:\n{proc.stdout.read().decode()}")
        if time.time() - t > timeout:
            proc.kill()
            raise AssertionError("timed out")
        time.sleep(0.02)


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in ("wall_time", "eval_seconds", "steps_per_s")} for r in rows]


def test_sigkill_resume_equals_uninterrupted(tmp_path):
    ref = train(build_config(parse_overrides([*RESUME, f"out={tmp_path / 'ref'}"])))

    out = tmp_path / "killed"
    proc = _cli([*RESUME, f"out={out}"])
    _wait_for(lambda: (out / "train.csv").exists() and len(_rows(out / "train.csv")) >= 3
              and (out / "checkpoint" / "state.pt").exists(), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    killed_at = json.loads((out / "summary.json").read_text())
    assert killed_at["status"] == "running"

    proc = _cli([*RESUME, f"out={out}"])
    assert proc.wait(300) == 0, proc.stdout.read().decode()

    ev_ref, ev = _rows(ref / "eval.csv"), _rows(out / "eval.csv")
    assert [r["step"] for r in ev] == ["100", "200", "300", "400"]  # no duplicate or missing rows
    assert _strip(ev) == _strip(ev_ref)  # identical returns, DF, grad steps
    assert _strip(_rows(out / "train.csv")) == _strip(_rows(ref / "train.csv"))
    s_ref, s = (json.loads((d / "summary.json").read_text()) for d in (ref, out))
    assert s["status"] == "finished" and s["step"] == s_ref["step"] == 400
    assert s["grad_steps"] == s_ref["grad_steps"]

    # the restored replay buffer holds every transition of the run
    from metricrl.training import checkpoint as ckpt

    state = ckpt.load(out / "checkpoint" / "state.pt")
    a = state["agent"]
    b = ckpt.load(ref / "checkpoint" / "state.pt")["agent"]
    _assert_same_tensors(a, b)
    tr = Trainer(build_config(parse_overrides([*RESUME, f"out={out}"])))
    tr._build()
    tr.buffer.load(out / "checkpoint" / "replay")
    assert len(tr.buffer) == 400


# 50 slots per env for 200 transitions per env: the replay ring wraps four times
WRAPPED = [*RESUME, "replay_capacity=100"]


def test_a_kill_between_the_replay_save_and_the_state_save_resumes_exactly_in_a_wrapped_ring(tmp_path, monkeypatch):
    """The replay generation the committed state refers to is kept until the next save: a kill after the new
    replay manifest but before the new state.pt restores that exact buffer (the rewind fallback dropped the
    overwritten transitions of a wrapped ring, and every batch after the resume differed)."""
    from metricrl.training import checkpoint as ckpt

    ref = train(build_config(parse_overrides([*WRAPPED, f"out={tmp_path / 'ref'}"])))
    out = tmp_path / "killed"

    class Killed(BaseException):
        pass

    real, calls = ckpt.save_state, []

    def killed_in_the_8th(obj, folder):
        calls.append(1)
        if len(calls) == 8:  # the replay of this checkpoint is saved, its state is not
            raise Killed
        real(obj, folder)

    monkeypatch.setattr(ckpt, "save_state", killed_in_the_8th)
    with pytest.raises(Killed):
        train(build_config(parse_overrides([*WRAPPED, f"out={out}"])))
    monkeypatch.undo()
    train(build_config(parse_overrides([*WRAPPED, f"out={out}"])))
    assert _strip(_rows(out / "eval.csv")) == _strip(_rows(ref / "eval.csv"))
    assert _strip(_rows(out / "train.csv")) == _strip(_rows(ref / "train.csv"))
    _assert_same_tensors(ckpt.load(out / "checkpoint" / "state.pt")["agent"],
                         ckpt.load(ref / "checkpoint" / "state.pt")["agent"])
    # the superseded generation was dropped again: two manifests' worth of segment files at most
    names = sorted(p.name for p in (out / "checkpoint" / "replay").iterdir())
    assert "manifest.json" in names and len([n for n in names if n.endswith(".npz")]) <= 4, names


def _tb_steps(run_dir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tb"))
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


@pytest.mark.parametrize("resumable", [False, True], ids=["before the first checkpoint", "after a checkpoint"])
def test_rows_and_tensorboard_events_of_a_killed_attempt_are_not_doubled(tmp_path, monkeypatch, resumable):
    """Killed before its first checkpoint, a rerun starts over: the attempt's eval/train rows used to stay in
    front of the new ones (each row twice). TensorBoard hides the events past the step a run continues from."""
    args = [*RESUME, "tensorboard=true", f"checkpoint_minutes={0 if resumable else 1000}"]
    ref = train(build_config(parse_overrides([*args, f"out={tmp_path / 'ref'}"])))
    out = tmp_path / "killed"

    class Killed(BaseException):
        pass

    real, evals = Trainer.evaluate, []

    def killed_after_the_3rd_eval(self):
        row = real(self)
        evals.append(row["step"])
        if len(evals) == 3:
            self.sinks.close()  # the events reach the disk, as a writer's periodic flush would have done
            raise Killed
        return row

    monkeypatch.setattr(Trainer, "evaluate", killed_after_the_3rd_eval)
    with pytest.raises(Killed):
        train(build_config(parse_overrides([*args, f"out={out}"])))
    monkeypatch.undo()
    assert len(_rows(out / "eval.csv")) == 3
    train(build_config(parse_overrides([*args, f"out={out}"])))
    assert [r["step"] for r in _rows(out / "eval.csv")] == ["100", "200", "300", "400"]
    assert _strip(_rows(out / "eval.csv")) == _strip(_rows(ref / "eval.csv"))
    assert _strip(_rows(out / "train.csv")) == _strip(_rows(ref / "train.csv"))
    assert _tb_steps(out, "eval/return_id") == [100, 200, 300, 400]


@pytest.mark.parametrize("ring", [RESUME, WRAPPED], ids=["ring not full", "wrapped ring"])
def test_a_corrupt_checkpoint_falls_back_to_the_previous_one_and_still_equals_uninterrupted(
        tmp_path, monkeypatch, caplog, ring):
    RESUME = ring  # noqa: N806 - the test body below runs with either ring
    ref = train(build_config(parse_overrides([*RESUME, f"out={tmp_path / 'ref'}"])))
    out = tmp_path / "crashed"
    saves = []
    real_save = Trainer.save_checkpoint

    def save_then_crash(self):
        real_save(self)
        saves.append(self.counters.step)
        if len(saves) == 8:  # checkpoint_minutes=0: one per 20-transition episode
            raise RuntimeError("simulated crash")

    monkeypatch.setattr(Trainer, "save_checkpoint", save_then_crash)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(build_config(parse_overrides([*RESUME, f"out={out}"])))
    monkeypatch.undo()
    state_pt, prev = out / "checkpoint" / "state.pt", out / "checkpoint" / "state.prev.pt"
    assert prev.is_file()
    state_pt.write_bytes(state_pt.read_bytes()[:1000])  # truncated: a full disk, a bad copy

    with caplog.at_level("WARNING", logger="metricrl"):
        train(build_config(parse_overrides([*RESUME, f"out={out}"])))
    assert "could not be read" in caplog.text and "using state.prev.pt instead" in caplog.text
    assert _strip(_rows(out / "eval.csv")) == _strip(_rows(ref / "eval.csv"))
    assert _strip(_rows(out / "train.csv")) == _strip(_rows(ref / "train.csv"))
    from metricrl.training import checkpoint as ckpt
    _assert_same_tensors(ckpt.load(state_pt)["agent"], ckpt.load(ref / "checkpoint" / "state.pt")["agent"])

    # both unreadable: a clear error before any work, naming the files and the way out
    for p in (state_pt, prev):
        p.write_bytes(b"garbage")
    from metricrl.training import ConfigError
    with pytest.raises(ConfigError, match=r"state\.pt: .*state\.prev\.pt: .*corrupt or truncated"):
        train(build_config(parse_overrides([*RESUME, "steps=500", f"out={out}"])))


def test_a_full_disk_stops_the_run_with_a_message_and_it_resumes_once_space_is_back(tmp_path, monkeypatch):
    import errno

    import metricrl.training.trainer as T

    real, calls = T.ckpt.save_state, []

    def fills_up(obj, folder):
        calls.append(obj["counters"]["step"])
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(obj, folder)

    monkeypatch.setattr(T.ckpt, "save_state", fills_up)
    out = tmp_path / "run"
    with pytest.raises(T.DiskFullError, match="no space left for the run.s files") as e:
        train(build_config(parse_overrides([*RESUME, f"out={out}"])))
    assert f"last complete checkpoint (step {calls[1]}) is intact" in str(e.value)
    assert "rerun the same command to resume" in str(e.value)
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"
    monkeypatch.undo()
    train(build_config(parse_overrides([*RESUME, f"out={out}"])))
    assert [r["step"] for r in _rows(out / "eval.csv")] == ["100", "200", "300", "400"]
    assert json.loads((out / "summary.json").read_text())["status"] == "finished"


def test_a_full_disk_inside_torch_save_is_the_same_clear_stop(tmp_path, monkeypatch):
    """On a full disk torch.save raises RuntimeError("... unexpected pos ...") with the file's OSError as its
    context: the run still stops with DiskFullError, and no partial temp file is left."""
    import errno
    import io

    import metricrl.training.checkpoint as C
    import metricrl.training.trainer as T

    real_save, calls = C.torch.save, []

    class Full(io.RawIOBase):  # a file that takes 1,000 bytes, then ENOSPC, as a full tmpfs does
        def __init__(self, f):
            self.f, self.n = f, 0

        def writable(self):
            return True

        def write(self, b):
            self.n += len(b)
            if self.n > 1000:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.f.write(b)

    def save(obj, f, *a, **k):
        if isinstance(obj, dict) and "counters" in obj:
            calls.append(obj["counters"]["step"])
            if len(calls) == 3:
                return real_save(obj, Full(f), *a, **k)
        return real_save(obj, f, *a, **k)

    monkeypatch.setattr(C.torch, "save", save)
    out = tmp_path / "run"
    with pytest.raises(T.DiskFullError, match="No space left on device") as e:
        train(build_config(parse_overrides([*RESUME, f"out={out}"])))
    assert f"last complete checkpoint (step {calls[1]}) is intact" in str(e.value)
    assert json.loads((out / "summary.json").read_text())["status"] == "failed"
    assert not list((out / "checkpoint").glob("*.tmp*"))
    monkeypatch.undo()
    train(build_config(parse_overrides([*RESUME, f"out={out}"])))
    assert [r["step"] for r in _rows(out / "eval.csv")] == ["100", "200", "300", "400"]


def test_damaged_run_files_get_messages_not_tracebacks(tmp_path, caplog, capsys):
    from metricrl.experiments.report import main_report
    from metricrl.training import ConfigError
    from metricrl.training.evaluate_run import evaluate_run

    run = _run(tmp_path, "task=cartpole/balance")
    good = (run / "config.yaml").read_text()
    (run / "summary.json").write_text('{"status": "fin')  # a copy cut short
    with caplog.at_level("WARNING", logger="metricrl"):
        _run(tmp_path, "task=cartpole/balance", "steps=120")  # extends the run as if the summary were fine
    assert "summary.json cannot be read" in caplog.text
    assert json.loads((run / "summary.json").read_text())["step"] == 120

    (run / "config.yaml").write_text("agent: {name: [\n")
    with pytest.raises(ConfigError, match=r"config.yaml cannot be read .*delete it and rerun"):
        _run(tmp_path, "task=cartpole/balance", "steps=120")
    with pytest.raises(ConfigError, match=r"config.yaml cannot be read"):
        evaluate_run(run)
    assert main_report([str(run), "--out", str(tmp_path / "rep"), "--quiet", "--no-figures"]) == 0
    cap = capsys.readouterr()
    assert "0 runs (0 unfinished, 1 unreadable)" in cap.out and f"skipped {run}: unreadable" in cap.err
    (run / "config.yaml").unlink()  # the advice: the original command writes it anew and goes on
    _run(tmp_path, "task=cartpole/balance", "steps=160")
    assert (run / "config.yaml").read_text().replace("steps: 160", "steps: 120") == good.replace(
        "steps: 80", "steps: 120")
    assert [r["step"] for r in _rows(run / "eval.csv")] == ["40", "80", "120", "160"]


def test_an_unreadable_replay_segment_falls_back_to_the_generation_before_or_stops_with_a_clear_error(
        tmp_path, caplog):
    from metricrl.training import ConfigError

    ref = _run(tmp_path / "ref", "task=cartpole/balance", "log_every=8")
    _run(tmp_path / "ref", "task=cartpole/balance", "log_every=8", "steps=120")    # extended without any damage
    run = _run(tmp_path / "run", "task=cartpole/balance", "log_every=8")
    replay = run / "checkpoint" / "replay"
    now, before = (json.loads((replay / name).read_text())["segments"]["frames"]
                   for name in ("manifest.json", "manifest.prev.json"))
    seg_no, version = next((k, v) for k, v in now.items() if before.get(k) != v)   # new in the latest generation
    (replay / f"frames-{int(seg_no):06d}.v{version}.npz").write_bytes(b"not a zip")
    class Killed(Exception):
        pass

    def killed(self):   # the first checkpoint after the fallback never happens (SIGKILL, OOM)
        raise Killed

    with caplog.at_level("WARNING", logger="metricrl"), pytest.MonkeyPatch.context() as mp:
        mp.setattr(Trainer, "save_checkpoint", killed)
        with pytest.raises(Killed):
            _run(tmp_path / "run", "task=cartpole/balance", "log_every=8", "steps=120")
    assert re.search(r"replay segment .* cannot be read .*resuming from state.prev.pt \(step \d+\)", caplog.text)
    caplog.clear()
    with caplog.at_level("WARNING", logger="metricrl"):   # resumes the state it fell back to, on its replay
        _run(tmp_path / "run", "task=cartpole/balance", "log_every=8", "steps=120")
    assert "ahead of the trainer state" not in caplog.text and "deleted since" not in caplog.text, caplog.text
    assert _strip(_rows(run / "eval.csv")) == _strip(_rows(ref / "eval.csv"))   # the steps since, done again
    assert _strip(_rows(run / "train.csv")) == _strip(_rows(ref / "train.csv"))

    # both generations damaged: nothing to fall back to
    (run / "summary.json").unlink()
    for seg in replay.glob("*.npz"):
        seg.write_bytes(b"not a zip")
    with pytest.raises(ConfigError, match="replay segment .* cannot be read.*the checkpoint before cannot be "
                                          "resumed either"):
        _run(tmp_path / "run", "task=cartpole/balance", "log_every=8", "steps=160")


def _assert_same_tensors(a, b):
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same_tensors(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same_tensors(x, y)
    else:
        assert a == b


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGUSR2])  # Slurm; Ctrl-C;
# ssh dropped; sbatch --signal=USR2@90 (what submitit asks for) when a train command is not started by our TrainJob
def test_sigterm_checkpoints_and_resumes(tmp_path, sig):
    out = tmp_path / "run"
    args = [*RESUME, "checkpoint_minutes=100", f"out={out}"]
    proc = _cli(args)
    _wait_for(lambda: (out / "train.csv").exists() and len(_rows(out / "train.csv")) >= 2, proc)
    proc.send_signal(sig)
    assert proc.wait(60) == 143
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "preempted" and (out / "checkpoint" / "state.pt").exists()
    stopped_at = s["step"]
    assert stopped_at % 20 == 0  # at an episode boundary (2 envs x 10 steps)
    proc = _cli(args)
    assert proc.wait(300) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "finished" and s["step"] == 400
    assert [r["step"] for r in _rows(out / "eval.csv")] == ["100", "200", "300", "400"]


def _catches(pid: int, sig: int) -> bool:
    """The process has a handler for ``sig`` (the SigCgt mask of /proc/<pid>/status)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    except OSError:
        pass
    return False


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc/<pid>/status")
def test_a_sigterm_during_start_up_is_kept_and_the_run_checkpoints_at_its_first_episode_end(tmp_path):
    # before the trainer's handlers were in place (imports, envs: the first ~3 s) SIGTERM killed the process
    out = tmp_path / "run"
    args = [*RESUME, "checkpoint_minutes=100", f"out={out}"]
    proc = _cli(args)
    _wait_for(lambda: _catches(proc.pid, signal.SIGTERM), proc, timeout=60)  # `metricrl train` has started
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 143
    assert "SIGTERM during start-up: checkpointing at the end of the first episode" in proc.stdout.read().decode()
    s = json.loads((out / "summary.json").read_text())
    assert (s["status"], s["step"]) == ("preempted", 20) and (out / "checkpoint" / "state.pt").exists()
    assert _cli(args).wait(300) == 0
    assert json.loads((out / "summary.json").read_text())["step"] == 400


def test_under_nohup_sighup_is_still_ignored(tmp_path):
    out = tmp_path / "run"
    proc = _cli([*RESUME, "checkpoint_minutes=100", "steps=4000", f"out={out}"],
                preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))  # what nohup does
    _wait_for(lambda: (out / "train.csv").exists(), proc)
    proc.send_signal(signal.SIGHUP)
    time.sleep(2)
    assert proc.poll() is None  # still training
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 143


def test_second_ctrl_c_stops_at_once_and_the_run_stays_resumable(tmp_path):
    out = tmp_path / "run"
    # episodes of 2 x 400 steps (a few seconds each), so that the second Ctrl-C lands mid-episode
    args = [*RESUME, "checkpoint_minutes=0", "max_episode_steps=400", "steps=2400", "eval_every=800",
            "log_every=400", "batch_size=128", "init_steps=800", f"out={out}"]
    proc = _cli(args)
    _wait_for(lambda: (out / "checkpoint" / "state.pt").exists() and (out / "train.csv").exists()
              and len(_rows(out / "train.csv")) >= 3, proc)
    proc.send_signal(signal.SIGINT)
    time.sleep(0.1)  # two signals before the handler runs would reach Python as one
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 130
    assert b"interrupted; rerun the same command" in proc.stdout.read()
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted"
    # where the rerun resumes: the last checkpoint, at or before the step it stopped at
    ck = torch.load(out / "checkpoint" / "state.pt", weights_only=False)
    assert isinstance(s["checkpoint_step"], int) and 0 < s["checkpoint_step"] <= s["step"]
    assert s["checkpoint_step"] == ck["counters"]["step"], (s, ck["counters"])
    proc = _cli(args)
    assert proc.wait(300) == 0
    assert [r["step"] for r in _rows(out / "eval.csv")] == ["800", "1600", "2400"]


def test_a_file_system_without_flock_trains_unguarded_with_a_warning(tmp_path, monkeypatch, caplog):
    import errno
    import fcntl

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    with caplog.at_level("WARNING", logger="metricrl"):
        run = _run(tmp_path, "task=cartpole/balance")
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"
    assert "cannot lock" in caplog.text and "No locks available" in caplog.text

    from metricrl.experiments.launch import is_busy
    assert not is_busy(run)  # and a sweep launches it rather than calling it busy


def test_a_second_process_on_the_same_run_dir_is_refused_and_sigkill_frees_it(tmp_path):
    out = tmp_path / "run"
    args = [*RESUME, "checkpoint_minutes=0", "steps=4000", f"out={out}"]
    first = _cli(args)
    _wait_for(lambda: (out / "train.csv").exists(), first)
    second = subprocess.run([sys.executable, "-m", "metricrl", "train", *args], capture_output=True, text=True,
                            timeout=120)
    assert second.returncode == 2
    assert f"another process (pid {first.pid}) is training in {out}" in second.stderr
    first.kill()
    first.wait(30)
    third = _cli([*RESUME, "checkpoint_minutes=0", "steps=4000", f"out={out}"])  # the lock died with the process
    assert third.wait(300) == 0
    assert json.loads((out / "summary.json").read_text())["status"] == "finished"


def test_out_with_a_tilde_is_the_home_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    tr = Trainer(build_config(parse_overrides([*TINY, "agent=sac", "out=~/runs/a"])))
    assert tr.run_dir == tmp_path / "runs" / "a" and (tmp_path / "runs" / "a" / "config.yaml").is_file()
    assert not (tmp_path / "~").exists()


def _wrap_after_build(trainer, update=None, step=None):
    """Once ``trainer`` has built its agent and envs, route ``agent.update`` through ``update(real, batch)`` and
    ``env.step`` through ``step(real, action)`` (to inject a NaN, an overflow or a signal at a chosen point)."""
    build = trainer._build

    def patched():
        build()
        if update is not None:
            real_u = trainer.agent.update
            trainer.agent.update = lambda batch: update(real_u, batch)
        if step is not None:
            real_s = trainer.env.step
            trainer.env.step = lambda action: step(real_s, action)

    trainer._build = patched
    return trainer


@pytest.mark.parametrize("checkpoint_minutes", [0, 1000])
def test_nan_loss_stops_with_clear_error_and_keeps_checkpoint(tmp_path, checkpoint_minutes, caplog):
    cfg = build_config(parse_overrides([*TINY, "agent=sac", "task=cheetah/run", "steps=200", "log_every=20",
                                        f"out={tmp_path}", f"checkpoint_minutes={checkpoint_minutes}"]))
    trainer = Trainer(cfg)

    def bad_update(real, batch):
        terms = real(batch)
        if trainer.agent.grad_steps > 10:
            terms["critic/loss"] = terms["critic/loss"] * float("nan")
        return terms

    _wrap_after_build(trainer, update=bad_update)
    if checkpoint_minutes:  # diverged before the first (time-based) checkpoint: the message must not claim one
        with pytest.raises(DivergenceError, match="non-finite.*diverged before its first checkpoint"):
            trainer.run()
        assert not (tmp_path / "checkpoint" / "state.pt").exists()
        return
    with pytest.raises(DivergenceError, match="non-finite.*last checkpoint .* is from before the divergence"):
        trainer.run()
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "diverged"
    state = torch.load(tmp_path / "checkpoint" / "state.pt", weights_only=False)
    assert state["agent"] is not None and state["counters"]["step"] < 200
    assert all(np.isfinite(float(v)) for r in _rows(tmp_path / "train.csv") for k, v in r.items() if v)
    caplog.clear()
    with caplog.at_level("WARNING", logger="metricrl"):   # the same command again: it says what will happen
        Trainer(cfg)._finished_step()
    assert "this run diverged before (at step" in caplog.text and "will most likely diverge again" in caplog.text


@pytest.mark.parametrize("net", ["critic", "actor"])
def test_weights_that_overflow_under_a_finite_loss_are_never_checkpointed(tmp_path, net):
    """A step can overflow the weights while every logged loss is still finite (a huge lr): the checkpoint at
    the next episode boundary stops the run before its evaluation (the actor's NaN actions: the env refuses them)
    and its checkpoint; the checkpoint on disk stays the last finite one."""
    cfg = build_config(parse_overrides([*TINY, "agent=sac", "task=cheetah/run", "steps=200", f"out={tmp_path}"]))
    trainer = Trainer(cfg)

    def overflowing_update(real, batch):
        terms = real(batch)
        if trainer.agent.grad_steps == 12:   # the last update before the step-80 boundary (gs 8 at step 60)
            with torch.no_grad():
                next(getattr(trainer.agent, net).parameters()).view(-1)[0] = float("inf")
        return terms

    _wrap_after_build(trainer, update=overflowing_update)
    with pytest.raises(DivergenceError, match=rf"non-finite weights \['{net}\.[\w.]+'\] at step 80 .*"
                                              r"last checkpoint .* is from before the divergence"):
        trainer.run()
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "diverged"
    state = torch.load(tmp_path / "checkpoint" / "state.pt", weights_only=False)
    assert state["counters"]["step"] == 60
    assert all(torch.isfinite(v).all() for v in state["agent"]["nets"].values())


def test_nan_weights_mid_episode_stop_as_a_divergence_not_an_env_error(tmp_path):
    """Weights that overflow mid-episode make the policy's actions NaN, which the env refuses (ValueError): the
    run must stop as diverged, naming the weights, with the last checkpoint kept, not fail with the env's error."""
    cfg = build_config(parse_overrides([*TINY, "agent=sac", "task=cheetah/run", "steps=200", f"out={tmp_path}"]))
    trainer = Trainer(cfg)

    def overflowing_update(real, batch):
        terms = real(batch)
        if trainer.agent.grad_steps == 10:   # mid-episode (episodes end at steps 20, 40, 60, 80, ...)
            with torch.no_grad():
                trainer.agent.actor.mlp[0].weight.fill_(float("nan"))
        return terms

    _wrap_after_build(trainer, update=overflowing_update)
    with pytest.raises(DivergenceError, match=r"non-finite weights \['actor\.mlp\.0\.weight'\] at step 7\d "):
        trainer.run()
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "diverged"
    assert torch.load(tmp_path / "checkpoint" / "state.pt", weights_only=False)["counters"]["step"] == 60


def test_rerun_with_other_config_in_same_dir_is_refused(tmp_path):
    _run(tmp_path, "agent=sac", "task=cheetah/run")
    from metricrl.training import ConfigError

    with pytest.raises(ConfigError, match="different configuration"):
        _run(tmp_path, "agent=sac", "task=cheetah/run", "noise_std=2.0")
    # a changed agent field is named leaf by leaf, not as two dumps of the whole spec
    with pytest.raises(ConfigError) as e:
        _run(tmp_path, "agent=sac", "task=cheetah/run", "agent.critic_tau=0.02", "agent.actor_lr=0.0005")
    msg = str(e.value)
    assert "agent.actor_lr: 0.001 -> 0.0005; agent.critic_tau: 0.01 -> 0.02)" in msg
    assert "encoder_tau" not in msg and "description" not in msg


def test_an_unwritable_out_is_a_config_error_before_anything_is_built(tmp_path):
    from metricrl.training import ConfigError

    blocker = tmp_path / "file"
    blocker.write_text("")  # a file where the run folder's parent should be
    with pytest.raises(ConfigError, match=r"cannot create the run folder .*file/run.*pass an out=<dir>"):
        Trainer(build_config(parse_overrides([*TINY, f"out={blocker / 'run'}"])))


def test_rerunning_a_finished_run_does_nothing_and_more_steps_extend_it(tmp_path):
    run = _run(tmp_path, "agent=sac", "task=cheetah/run")
    mtime = (run / "eval.csv").stat().st_mtime_ns
    _run(tmp_path, "agent=sac", "task=cheetah/run")
    assert (run / "eval.csv").stat().st_mtime_ns == mtime
    _run(tmp_path, "agent=sac", "task=cheetah/run", "steps=120")  # a larger budget continues the run
    assert [r["step"] for r in _rows(run / "eval.csv")] == ["40", "80", "120"]
    assert json.loads((run / "summary.json").read_text())["step"] == 120


def test_checkpoint_of_incompatible_networks_is_refused_clearly(tmp_path):
    from metricrl.training.config import ConfigError

    args = ("agent=sac", "task=cartpole/balance", "obs=state", "distraction=gaussian")
    run = _run(tmp_path, *args)
    path = run / "checkpoint" / "state.pt"
    state = torch.load(path, weights_only=False)
    nets = state["agent"]["nets"]
    key = next(k for k in nets if k.endswith("w1"))
    nets[key] = nets[key].reshape(-1)  # a parameter of another shape, as an older version wrote it
    torch.save(state, path)
    with pytest.raises(ConfigError, match="incompatible metricrl version"):
        _run(tmp_path, *args, "steps=120")


PREEMPT = [*TINY, "agent=sac", "task=cartpole/balance", "steps=100", "init_updates=20", "log_every=20",
           "eval_every=40", "checkpoint_minutes=100"]


@pytest.mark.parametrize("when, extra, sig_step, sig_gs, again", [
    ("burst", [], None, 5, False),                       # inside the 20-update burst
    ("last_episode", [], 82, None, False),               # the episode that ends the run (its row is at 100)
    ("before_an_eval", [], 62, None, False),             # the episode that ends at the evaluation at 80
    ("budget_mid_episode", ["steps=90"], 82, None, False),   # the budget ends inside the episode
    ("again_during_the_resume_last", [], 82, None, True),    # a second signal while the resume pays the debt
    ("again_during_the_resume_mid", [], 62, None, True),
    # rows due mid-episode after the signal (at 66, 72, 78): each keeps its own step and grad steps
    ("rows_mid_episode", ["log_every=6"], 62, None, False),
    ("rows_mid_episode_again", ["log_every=6"], 62, None, True),
])
def test_a_preemption_owes_nothing_after_the_resume(tmp_path, when, extra, sig_step, sig_gs, again):
    """SIGTERM (as Slurm sends it) anywhere: the run stops at the episode's end without finishing the burst or
    evaluating; the resume does the owed updates, then the train.csv row they belong to, then the evaluation,
    so the run ends with the uninterrupted run's gradient steps and (step, grad_steps) of every eval and train
    row, also when the resume itself is pre-empted while it pays."""
    from metricrl.training.trainer import Preempted

    args = [*PREEMPT, *extra]
    ref = train(build_config(parse_overrides([*args, f"out={tmp_path / 'ref'}"])))
    out = tmp_path / "run"
    trainer = Trainer(build_config(parse_overrides([*args, f"out={out}"])))

    def update_then_signal(real, batch):
        terms = real(batch)
        if trainer.agent.grad_steps == sig_gs:
            trainer._on_signal(signal.SIGTERM, None)
        return terms

    def step_then_signal(real, action):
        out_ = real(action)
        if trainer.counters.step + trainer.cfg.num_envs == sig_step:
            trainer._on_signal(signal.SIGTERM, None)
        return out_

    _wrap_after_build(trainer, update=update_then_signal, step=step_then_signal)
    with pytest.raises(Preempted):
        trainer.run()
    stopped = json.loads((out / "summary.json").read_text())
    ref_summary = json.loads((ref / "summary.json").read_text())
    assert stopped["status"] == "preempted" and stopped["grad_steps"] < ref_summary["grad_steps"]
    if when == "burst":
        assert stopped["grad_steps"] == 5   # the burst stopped at the signal; its other 15 updates are owed
    if again:
        second = Trainer(build_config(parse_overrides([*args, f"out={out}"])))

        def signal_while_paying(real, batch):
            terms = real(batch)
            if second.agent.grad_steps == stopped["grad_steps"] + 2:
                second._on_signal(signal.SIGTERM, None)
            return terms

        _wrap_after_build(second, update=signal_while_paying)
        with pytest.raises(Preempted):
            second.run()
        assert json.loads((out / "summary.json").read_text())["grad_steps"] == stopped["grad_steps"] + 2
    train(build_config(parse_overrides([*args, f"out={out}"])))
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "finished" and s["grad_steps"] == ref_summary["grad_steps"]

    def key(name, run):
        return [(r["step"], r["grad_steps"]) for r in _rows(run / name)]

    assert key("eval.csv", out) == key("eval.csv", ref)
    assert key("train.csv", out) == key("train.csv", ref)


def test_log_lines_during_the_progress_bar_start_their_own_line(tmp_path, capsys, monkeypatch):
    # they were written at the cursor, glued to the bar: "...| 40/80 [00:01, ...][12:51:45 INFO] checkpoint at ..."
    import logging

    import metricrl.training.trainer as T

    monkeypatch.setattr(T, "_on_terminal", lambda: True)  # the bar is for terminals (capsys is not one)

    handler = logging.StreamHandler(sys.stderr)  # what the command line sets up (logging.basicConfig)
    handler.setFormatter(logging.Formatter("[%(levelname)s] %(message)s"))
    root, mlog = logging.getLogger(), logging.getLogger("metricrl")
    old_level = mlog.level
    root.addHandler(handler)
    mlog.setLevel(logging.INFO)
    try:
        _run(tmp_path, "agent=sac", "task=cartpole/balance", "quiet=false", "progress=true")
    finally:
        root.removeHandler(handler)
        mlog.setLevel(old_level)
    err = capsys.readouterr().err
    pieces = [p for line in err.split("\n") for p in line.split("\r")]
    logged = [p for p in pieces if "[INFO]" in p]
    assert any("checkpoint at step 40" in p for p in logged)  # checkpoint_minutes=0: one at each boundary
    assert any(p.startswith("sac cartpole/balance:") for p in pieces)  # the bar was drawn
    assert all(p.startswith("[INFO]") for p in logged), [p for p in logged if not p.startswith("[INFO]")]
    # and the stopped run names its signal: "stopped by signal 2" meant nothing to a user
    from metricrl.training.trainer import _signal_name

    assert _signal_name(signal.SIGINT) == "SIGINT (Ctrl-C)" and _signal_name(signal.SIGTERM) == "SIGTERM"


def test_eval_every_off_the_episode_grid_says_how_evaluations_fall(tmp_path, caplog):
    # 2 envs x 10 steps = 20 transitions per episode; eval_every=30: the first boundary at or after 30, 60, ...
    # (the warning said "rounded up", which read as one evaluation every 40)
    import logging

    with caplog.at_level(logging.WARNING, logger="metricrl"):
        run = _run(tmp_path, "agent=sac", "task=cartpole/balance", "steps=120", "eval_every=30")
    assert [int(r["step"]) for r in _rows(run / "eval.csv")] == [40, 60, 100, 120]
    assert "the gaps between them vary; pass eval_every=<a multiple of 20>" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="metricrl"):   # one periodic evaluation at most: no gaps to vary
        _run(tmp_path / "short", "agent=sac", "task=cartpole/balance", "steps=50", "eval_every=30")
        # the default cadence (50 episodes of 10 steps = 500) on 3 envs (30 per episode), a budget of two of them
        _run(tmp_path / "default", "agent=sac", "task=cartpole/balance", "steps=1000", "num_envs=3",
             "eval_every=null")
    assert caplog.text.count("the gaps between them vary") == 1, caplog.text
    assert "eval_every=500 (the default: 50 episodes)" in caplog.text


def test_rerun_compares_behaviour_not_preset_prose_and_names_another_preset_once(tmp_path):
    from metricrl.training import ConfigError

    def trainer(*args):
        return Trainer(build_config(parse_overrides([*TINY, "task=cartpole/balance", f"out={tmp_path}", *args])))

    trainer("agent=sac")  # writes config.yaml
    path = tmp_path / "config.yaml"
    d = yaml.safe_load(path.read_text())
    d["agent"]["description"] = "SAC, as an older metricrl described it"  # a newer version reworded the preset
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    trainer("agent=sac")  # was refused: "a different configuration (agent.description: ...)"
    with pytest.raises(ConfigError) as e:
        trainer("agent=dbc", "seed=2")
    msg = str(e.value)
    assert "(agent: 'sac' -> 'dbc'; seed: 1 -> 2)" in msg  # not a dozen agent.<field> lines before the seed


def test_weights_that_overflow_in_the_updates_a_resume_owes_stop_as_a_divergence(tmp_path):
    """A run pre-empted in the episode before an evaluation owes that episode's updates and the evaluation; the
    resume does them first. Weights that overflow in those owed updates must stop the run as diverged before
    the evaluation (whose NaN actions the env refuses with a ValueError: status failed), as the uninterrupted run
    checks them at the episode boundary before its evaluation."""
    from metricrl.training.trainer import Preempted

    args = [*PREEMPT, "log_every=1000", f"out={tmp_path}"]  # no train.csv row owed: nothing else checks them
    trainer = Trainer(build_config(parse_overrides(args)))

    def step_then_signal(real, action):
        out_ = real(action)
        if trainer.counters.step + trainer.cfg.num_envs == 62:  # the episode that ends at the evaluation at 80
            trainer._on_signal(signal.SIGTERM, None)
        return out_

    _wrap_after_build(trainer, step=step_then_signal)
    with pytest.raises(Preempted):
        trainer.run()
    stopped = json.loads((tmp_path / "summary.json").read_text())
    assert stopped["step"] == 80 and not any(int(r["step"]) == 80 for r in _rows(tmp_path / "eval.csv"))

    resumed = Trainer(build_config(parse_overrides(args)))

    def overflowing_update(real, batch):
        terms = real(batch)
        with torch.no_grad():
            resumed.agent.actor.mlp[0].weight.fill_(float("nan"))
        return terms

    _wrap_after_build(resumed, update=overflowing_update)
    with pytest.raises(DivergenceError, match=r"non-finite (loss terms|weights) .* at step 80 "):
        resumed.run()
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "diverged"


@pytest.mark.parametrize("console", ["warning", "none"])
def test_the_progress_bar_keeps_the_users_console_logging_as_set(tmp_path, capsys, console, monkeypatch):
    """Log lines go above the bar, but through the console the user set up: a console handler at WARNING (INFO
    going to a file only) must not start printing INFO lines, and with no console handler on the root logger
    (the metricrl logger writing to a file of its own) nothing must appear on the console."""
    import logging

    import metricrl.training.trainer as T

    monkeypatch.setattr(T, "_on_terminal", lambda: True)
    log_file = tmp_path / "metricrl.log"
    file_handler = logging.FileHandler(log_file)
    root, mlog = logging.getLogger(), logging.getLogger("metricrl")
    old_level = mlog.level
    if console == "warning":
        handler = logging.StreamHandler(sys.stderr)
        handler.setLevel(logging.WARNING)
        root.addHandler(handler)
        root.addHandler(file_handler)
    else:
        mlog.addHandler(file_handler)
    mlog.setLevel(logging.INFO)
    try:
        _run(tmp_path / "run", "agent=sac", "task=cartpole/balance", "quiet=false", "progress=true")
    finally:
        for h in root.handlers[-2:] if console == "warning" else ():
            root.removeHandler(h)
        mlog.removeHandler(file_handler)
        mlog.setLevel(old_level)
        file_handler.close()
    assert "checkpoint at step 40" in log_file.read_text()  # the INFO lines went to the file ...
    assert "checkpoint at step 40" not in capsys.readouterr().err  # ... and only there


def test_off_a_terminal_progress_is_one_log_line_per_evaluation_not_bar_redraws(tmp_path, capsys):
    # a sweep's run.log / a Slurm .out: tqdm wrote ~700 B/s of carriage-return redraws into the file
    import logging

    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("[%(levelname)s] %(message)s"))
    root, mlog = logging.getLogger(), logging.getLogger("metricrl")
    old_level = mlog.level
    root.addHandler(handler)
    mlog.setLevel(logging.INFO)
    try:
        _run(tmp_path, "agent=sac", "task=cartpole/balance", "steps=120", "quiet=false", "progress=true")
    finally:
        root.removeHandler(handler)
        mlog.setLevel(old_level)
    err = capsys.readouterr().err
    assert "\r" not in err and "sac cartpole/balance:" not in err  # no bar
    lines = [ln for ln in err.splitlines() if ln.startswith("[INFO] step ")]
    steps = [int(r["step"]) for r in _rows(tmp_path / "eval.csv")]
    assert [int(ln.split()[2].split("/")[0]) for ln in lines] == steps == [40, 80, 120]
    assert all("/120 (" in ln and "return_id=" in ln and "steps/s, ETA " in ln for ln in lines)


def test_a_terminal_of_zero_columns_gets_log_lines_not_a_bar(monkeypatch):
    # under `script -qc` the pty reports 0 columns: tqdm drew nothing and, as a terminal, no log lines came either
    import fcntl
    import pty
    import struct
    import termios

    import metricrl.training.trainer as T

    master, slave = pty.openpty()
    try:
        with open(slave, "w", closefd=False) as tty:
            monkeypatch.setattr(sys, "stderr", tty)
            for cols, expected in ((0, False), (120, True)):
                fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, cols, 0, 0))
                assert T._on_terminal() is expected, cols
    finally:
        os.close(master)
        os.close(slave)


def test_encoder_post_without_ln_on_a_preset_that_adds_ln_is_warned_about(tmp_path, caplog):
    def warned(*args):
        caplog.clear()
        with caplog.at_level("WARNING", logger="metricrl"):
            Trainer(build_config(parse_overrides([*TINY, "task=cartpole/balance", *args,
                                                  f"out={tmp_path / str(len(list(tmp_path.iterdir())))}"])))
        return caplog.text

    text = warned("agent=dbc-ln", "agent.encoder_post=none")
    assert "agent.encoder_post=none: agent=dbc-ln sets layer_norm=true, which still adds LayerNorm (layer_norm)" in text
    assert "agent.layer_norm=false" in text
    assert "encoder_post" not in warned("agent=dbc-ln", "agent.encoder_post=none", "agent.layer_norm=false")
    assert "encoder_post" not in warned("agent=dbc", "agent.encoder_post=none")
    text = warned("agent=isolated-simsr-ln", "agent.iso_encoder_post=none")
    assert "agent.iso_encoder_post=none: agent=isolated-simsr-ln sets iso_layer_norm=true" in text
    assert "encoder_post" not in warned("agent=isolated-simsr-ln", "agent.encoder_post=layer_norm")


def test_a_checkpoint_is_refused_by_another_configuration_even_without_its_config_yaml(tmp_path):
    from metricrl.training.config import ConfigError

    args = ("agent=sac", "task=cartpole/balance", "obs=state", "distraction=gaussian", "steps=40")
    run = _run(tmp_path, *args)
    (run / "config.yaml").unlink()          # what the corrupt-config.yaml message says to do
    (run / "summary.json").unlink()
    resolved = (run / "resolved.yaml").read_text()
    with pytest.raises(ConfigError, match=r"trained with another configuration \(seed: 1 -> 2\).*config.yaml was "
                                          r"missing.*original command"):
        _run(tmp_path, *args, "seed=2")
    assert not (run / "config.yaml").exists()   # so the original command is not refused by the wrong one
    assert (run / "resolved.yaml").read_text() == resolved   # refused before the set-up rewrote it
    with pytest.raises(ConfigError, match=r"noise_std: 1.0 -> 8.0"):
        _run(tmp_path, *args, "noise_std=8")
    with pytest.raises(ConfigError, match=r"another configuration \(agent: 'sac' -> 'deepmdp'\)"):
        _run(tmp_path, *args, "agent=deepmdp")
    state_pt = run / "checkpoint" / "state.pt"
    old = torch.load(state_pt, weights_only=False)
    torch.save({k: v for k, v in old.items() if k != "config"}, state_pt)   # a checkpoint of an older version
    with pytest.raises(ConfigError, match="does not fit this command's agent"):
        _run(tmp_path, *args, "agent=deepmdp")
    assert not (run / "config.yaml").exists()
    torch.save(old, state_pt)
    _run(tmp_path, *args, "steps=80")       # the original command (a longer budget is a runtime key) resumes
    s = json.loads((run / "summary.json").read_text())
    assert s["status"] == "finished" and s["step"] == 80
    assert [r["step"] for r in _rows(run / "eval.csv")] == ["40", "80"]


def test_a_finished_run_without_its_config_yaml_refuses_another_configuration(tmp_path):
    """'already finished; nothing to do' must not first write the other command's config.yaml."""
    from metricrl.training.config import ConfigError

    args = ("agent=sac", "task=cartpole/balance", "obs=state", "distraction=gaussian", "steps=40")
    run = _run(tmp_path, *args)
    original = (run / "config.yaml").read_text()
    (run / "config.yaml").unlink()
    for other, diff in (("seed=3", r"seed: 1 -> 3"), ("agent=dbc", r"agent: 'sac' -> 'dbc'")):
        with pytest.raises(ConfigError, match=rf"trained with another configuration \({diff}\).*config.yaml was missing"):
            _run(tmp_path, *args, other)
        assert not (run / "config.yaml").exists()
    _run(tmp_path, *args)                          # the original command: nothing to do, its config.yaml back
    assert (run / "config.yaml").read_text() == original
    assert json.loads((run / "summary.json").read_text())["step"] == 40


def test_an_unwritable_run_folder_is_a_one_line_error_and_a_finished_one_has_nothing_to_do(tmp_path, monkeypatch):
    import builtins
    import errno as errno_

    import metricrl.training.trainer as T
    from metricrl.training.config import ConfigError

    args = ("agent=sac", "task=cartpole/balance", "steps=40")
    run = _run(tmp_path / "fin", *args)
    before = (run / "config.yaml").stat().st_mtime_ns

    def refuse(path, *a, **k):
        if str(path).endswith(".lock"):
            raise OSError(errno_.EROFS, "Read-only file system", str(path))
        return builtins.open(path, *a, **k)

    monkeypatch.setattr(T, "open", refuse, raising=False)   # a read-only mount of the run folder
    assert _run(tmp_path / "fin", *args) == run                 # finished: nothing to write, nothing to do
    assert (run / "config.yaml").stat().st_mtime_ns == before  # an unchanged config.yaml is not rewritten

    def read_only(d, path):
        raise OSError(errno_.EROFS, "Read-only file system", str(path))

    with pytest.MonkeyPatch.context() as mp:   # a runtime key differs (out= by another path, threads=): the same
        mp.setattr(T, "save_yaml", read_only)
        assert _run(tmp_path / "fin", *args, "threads=2") == run
    (run / "summary.json").unlink()
    with pytest.raises(ConfigError, match=r"cannot write in .*Read-only file system.*not writable here: pass an "
                                          r"out=<dir> you can write to"):
        _run(tmp_path / "fin", *args)
    monkeypatch.undo()

    def full(d, path):
        raise OSError(errno_.ENOSPC, "No space left on device")

    monkeypatch.setattr(T, "save_yaml", full)
    with pytest.raises(ConfigError, match=r"cannot write .*config.yaml \(No space left on device\); the disk is full"):
        _run(tmp_path / "new", *args)


def test_an_empty_replay_manifest_is_named_not_a_bare_json_error(tmp_path):
    from metricrl.training.config import ConfigError

    args = ("agent=sac", "task=cartpole/balance", "steps=40", "keep_replay=true")
    run = _run(tmp_path, *args)
    (run / "summary.json").unlink()
    (run / "checkpoint" / "replay" / "manifest.json").write_text("")   # truncate -s 0
    with pytest.raises(ConfigError, match=r"replay checkpoint's .*manifest.json cannot be read \(JSONDecodeError"):
        _run(tmp_path, *args)


def test_eval_rows_deleted_by_hand_before_a_resume_are_warned_about(tmp_path, caplog):
    args = ("agent=sac", "task=cartpole/balance", "steps=80", "checkpoint_minutes=0")
    run = _run(tmp_path, *args)
    (run / "summary.json").unlink()
    lines = (run / "eval.csv").read_text().splitlines(keepends=True)
    (run / "eval.csv").write_text("".join(lines[:-1]))   # `sed -i '$d' eval.csv`
    with caplog.at_level("WARNING", logger="metricrl"):
        _run(tmp_path, *args)
    assert re.search(r"eval.csv holds 1 rows, the checkpoint at step 80 was taken after 2: 1 row\(s\) were deleted",
                     caplog.text), caplog.text


def test_a_summary_that_cannot_be_written_leaves_no_temporary_file_and_small_sizes_read_in_mb(tmp_path, monkeypatch):
    import errno as errno_

    import metricrl.training.trainer as T
    from metricrl.training.host import human_size

    assert human_size(5 * 2**20) == "5.0 MB" and human_size(3 * 2**30) == "3.0 GB"   # "0.0 GB is free" told nothing
    trainer = Trainer(build_config(parse_overrides([*TINY, "agent=sac", "task=cartpole/balance", f"out={tmp_path}"])))
    trainer.counters = T.Counters()   # as after the set-up

    def full(src, dst):
        raise OSError(errno_.ENOSPC, "No space left on device")

    monkeypatch.setattr(T.os, "replace", full)
    with pytest.raises(OSError, match="No space left"):
        trainer._write_summary("running")
    assert not (tmp_path / "summary.json.tmp").exists()


def test_a_full_disk_still_turns_the_running_summary_into_failed(tmp_path, monkeypatch):
    """On a full disk no new file (summary.json.tmp) can be made, so the "failed" summary was lost and the run's
    summary.json kept saying "running" for every monitor and report. The old file's own blocks take it."""
    import errno as errno_

    import metricrl.training.trainer as T

    trainer = Trainer(build_config(parse_overrides([*TINY, "agent=sac", "task=cartpole/balance", f"out={tmp_path}"])))
    trainer.counters = T.Counters()
    trainer._last_ckpt_step = 40
    trainer._write_summary("running")
    for method in ("write_bytes", "write_text"):
        def full(self, data, *a, _real=getattr(Path, method), **k):
            if self.name.endswith(".tmp"):
                self.touch()   # created, then no block for its contents, as on a full tmpfs
                raise OSError(errno_.ENOSPC, "No space left on device")
            return _real(self, data, *a, **k)

        monkeypatch.setattr(Path, method, full)
    trainer._write_summary("failed")
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["status"] == "failed" and s["checkpoint_step"] == 40 and s["step"] == 0
    assert not (tmp_path / "summary.json.tmp").exists()
    (tmp_path / "summary.json").unlink()   # nothing to overwrite: the disk-full error is raised, as before
    with pytest.raises(OSError, match="No space left"):
        trainer._write_summary("failed")


def test_a_budget_that_is_not_a_multiple_of_num_envs_is_scored_at_its_last_step(tmp_path):
    """steps=80 on 3 envs ends at step 81 (27 vector steps), where the final evaluation is: the default window
    [76, 80] missed it and summary.json had no score."""
    from metricrl.experiments.report import load_run

    run = _run(tmp_path, "agent=sac", "task=cartpole/balance", "num_envs=3", "eval_every=80")
    s = json.loads((run / "summary.json").read_text())
    assert s["step"] == 81 and [r["step"] for r in _rows(run / "eval.csv")][-1] == "81"
    assert s["window"] == [76.0, 81.0] and s["eval_points_in_window"] == 1 and s["return_id"] is not None
    assert type(s["last_eval"]["step"]) is int and s["last_eval"]["step"] == 81      # a counter, not 81.0
    assert type(s["last_eval"]["return_id"]) is float
    rec, _ = load_run(run)
    assert rec.window == (76.0, 81.0) and not rec.fallback and rec.n_points == 1


def test_typing_a_default_that_follows_from_the_run_is_the_same_run(tmp_path):
    """action_repeat=null is the task's own (cartpole: 8), agent.hidden_dim=null is 256 on state: typing those
    values is the same configuration, another value is not."""
    from metricrl.envs import get_task
    from metricrl.training.config import ConfigError

    ar = get_task("cartpole/balance").action_repeat
    args = ("agent=sac", "task=cartpole/balance", "steps=40")
    run = _run(tmp_path, *args)
    _run(tmp_path, *args, f"action_repeat={ar}", "agent.hidden_dim=256")      # nothing to do, not refused
    _run(tmp_path, *args)                                                        # and back
    with pytest.raises(ConfigError, match=rf"action_repeat: {ar} -> {ar + 1}"):
        _run(tmp_path, *args, f"action_repeat={ar + 1}")
    with pytest.raises(ConfigError, match=r"agent.hidden_dim: 256 -> 64"):
        _run(tmp_path, *args, "agent.hidden_dim=64")
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"


def test_a_row_cut_short_after_the_checkpoint_counted_it_is_warned_about_and_padded(tmp_path, caplog):
    """The resume compared row counts only: a cut-off last row of eval.csv passed silently, short of cells."""
    args = ("agent=sac", "task=cartpole/balance")
    run = _run(tmp_path, *args)                        # finished at 80: eval rows at 40 and 80, checkpoint counts 2
    text = (run / "eval.csv").read_text()
    (run / "eval.csv").write_text(text[: len(text) - 40])   # the last row loses its last cells (and its newline)
    with caplog.at_level("WARNING", logger="metricrl"):
        _run(tmp_path, *args, "steps=120")                    # extends the run: resumes from the final checkpoint
    assert re.search(r"eval.csv: row\(s\) 2 cut short since the checkpoint at step 80", caplog.text), caplog.text
    with open(run / "eval.csv", newline="") as f:
        lines = list(csv.reader(f))
    assert len({len(line) for line in lines}) == 1          # rectangular again
    assert [line[0] for line in lines[1:]] == ["40", "80", "120"]
    assert not (run / "eval.tmp").exists()


def test_a_finished_run_whose_checkpoint_files_are_all_corrupt_says_so(tmp_path, caplog):
    args = ("agent=sac", "task=cartpole/balance")
    run = _run(tmp_path, *args)
    for f in (run / "checkpoint").glob("state*.pt"):
        f.write_bytes(b"not a checkpoint")
    with caplog.at_level("WARNING", logger="metricrl"):
        _run(tmp_path, *args)                               # nothing to do, but not silently
    assert "no checkpoint file in" in caplog.text and "cannot be extended, re-evaluated" in caplog.text
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"


@pytest.mark.parametrize("agent", ["simsr", "isolated-simsr"])
def test_the_same_command_twice_gives_the_same_numbers(tmp_path, agent):
    """docs/training.md: the same seed and command (and threads) give the same eval.csv and train.csv."""
    args = (f"agent={agent}", "task=cartpole/balance", "seed=3")
    a, b = _run(tmp_path / "a", *args), _run(tmp_path / "b", *args)
    timing = ("wall_time", "eval_seconds", "steps_per_s")
    for name in ("eval.csv", "train.csv"):
        ra, rb = ([{k: v for k, v in r.items() if k not in timing} for r in _rows(d / name)] for d in (a, b))
        assert ra == rb and len(ra) >= 2, name


def test_settings_the_distraction_ignores_and_a_window_past_the_run_are_warned_about(tmp_path, monkeypatch, caplog):
    import metricrl.training.trainer as T

    class Stop(Exception):
        pass

    def stop(*a, **k):  # both warnings come before any env is built
        raise Stop

    monkeypatch.setattr(T, "pick_device", stop)
    cases = [([*TINY, "distraction=none", "noise_dim=64"],
              "noise_dim=64 has no effect with distraction=none (noise_dim shapes distraction=gaussian, "
              "random_projection)"),
             ([*TINY, "obs=pixels", "distraction=images", "pixel_noise_std=5", "num_frames=10"],
              "num_frames=10, pixel_noise_std=5.0 have no effect with distraction=images (num_frames shapes "
              "distraction=video, video_gray; pixel_noise_std shapes distraction=noise)"),
             ([*TINY, "distraction=gaussian", "proj_std=2"], "proj_std=2.0 has no effect with distraction=gaussian"),
             ([*TINY, "window=[1e9,2e9]"], "window=[1e+09, 2e+09] starts after this run's last step 80")]
    for i, (args, expected) in enumerate(cases):
        caplog.clear()
        with caplog.at_level("WARNING", logger="metricrl"), pytest.raises(Stop):
            Trainer(build_config(parse_overrides([*args, f"out={tmp_path / str(i)}"])))._build()
        assert expected in caplog.text
    caplog.clear()  # the paper's settings: no word
    with caplog.at_level("WARNING", logger="metricrl"), pytest.raises(Stop):
        Trainer(build_config(parse_overrides([*TINY, "distraction=random_projection", "proj_std=2", "noise_dim=8",
                                              "window=[0,80]", f"out={tmp_path / 'ok'}"])))._build()
    assert "no effect" not in caplog.text and "window" not in caplog.text


@pytest.mark.parametrize("where, exc", [
    ("make_vector", MemoryError("Unable to allocate 1.93 TiB for an array with shape (100000000, 84, 84, 3)")),
    ("make_agent", RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't "
                                "allocate memory: you tried to allocate 200000000000 bytes.")),
])
def test_running_out_of_memory_while_building_is_a_message_naming_the_settings(tmp_path, monkeypatch, where, exc):
    import metricrl.agents
    import metricrl.envs
    from metricrl.training import ConfigError

    T = metricrl.envs if where == "make_vector" else metricrl.agents   # imported where the trainer builds

    def boom(*a, **k):
        raise exc

    monkeypatch.setattr(T, where, boom)
    with pytest.raises(ConfigError) as e:
        Trainer(build_config(parse_overrides([*TINY, f"out={tmp_path}"])))._build()
    assert "out of memory building" in str(e.value)
    assert ("num_frames" if where == "make_vector" else "agent.hidden_dim") in str(e.value)
    monkeypatch.setattr(T, where, lambda *a, **k: (_ for _ in ()).throw(RuntimeError("mat1 and mat2 shapes")))
    with pytest.raises(RuntimeError, match="mat1 and mat2"):  # other errors are not called memory
        Trainer(build_config(parse_overrides([*TINY, f"out={tmp_path / 'b'}"])))._build()


def test_train_checks_a_hand_made_or_edited_config_and_takes_overrides(tmp_path):
    import dataclasses

    from metricrl.training import ConfigError, TrainConfig

    # a TrainConfig made by hand (or edited after build_config) skipped validation: steps=-5 trained and wrote files
    bad = TrainConfig(agent="sac", distraction="gaussian", steps=-5, out=str(tmp_path / "bad"))
    with pytest.raises(ConfigError, match="steps must be positive"):
        train(bad)
    cfg = build_config(parse_overrides([*TINY, "agent=sac", f"out={tmp_path / 'edited'}"]))
    cfg.batch_size = 0
    with pytest.raises(ConfigError, match="batch_size must be positive"):
        train(cfg)
    with pytest.raises(ConfigError, match="batch_size"):
        train(dataclasses.replace(cfg, batch_size=-1))
    assert not (tmp_path / "bad").exists() and not (tmp_path / "edited").exists()
    # a list of key=value strings, or a dict of overrides, is what build_config(parse_overrides(...)) makes
    args = [*TINY, "agent=sac", f"out={tmp_path / 'a'}"]
    run = train(args)
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"
    assert train(parse_overrides(args)) == run                       # the same run folder: finished, nothing to do
    with pytest.raises(TypeError, match="train takes a TrainConfig"):
        train("agent=sac")
