"""keep_replay=false: a finished run deletes its replay buffer's files and keeps a checkpoint that evaluates."""

from __future__ import annotations

import csv
import json
import logging
import signal
from pathlib import Path

import pytest
import yaml

from metricrl.training import ConfigError, build_config, parse_overrides
from metricrl.training import checkpoint as ckpt
from metricrl.training.evaluate_run import evaluate_run, load_agent
from metricrl.training.trainer import DivergenceError, Preempted, Trainer, train

# 2 envs, 10-step episodes: 4 episodes, evaluations at 40 and 80
TINY = ["num_envs=2", "eval_episodes=2", "max_episode_steps=10", "batch_size=16", "init_steps=40",
        "init_updates=4", "steps=80", "eval_every=40", "quiet=true", "threads=1", "replay_capacity=1000",
        "df_k=4", "checkpoint_minutes=0", "agent=sac", "task=cartpole/balance"]


def _trainer(out: Path, *args) -> Trainer:
    return Trainer(build_config(parse_overrides([*TINY, *args, f"out={out}"])))


def _run(out: Path, *args) -> Path:
    return train(build_config(parse_overrides([*TINY, *args, f"out={out}"])))


def _segments(run: Path) -> list[Path]:
    return sorted((run / "checkpoint").rglob("*.npz"))


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_a_finished_run_drops_its_replay_and_still_evaluates_but_does_not_extend(tmp_path, caplog, monkeypatch):
    run = _run(tmp_path / "run", "keep_replay=false")
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"
    assert not (run / "checkpoint" / "replay").exists() and _segments(run) == []
    assert ckpt.replay_dropped(run / "checkpoint")["step"] == 80
    # the previous checkpoint goes too (~100 MB of a pixel run): the finished state.pt is complete
    assert (run / "checkpoint" / "state.pt").is_file() and not (run / "checkpoint" / "state.prev.pt").exists()
    # agent, optimizers, RNG and counters are all still there: evaluate reproduces the final eval row
    last = _rows(run / "eval.csv")[-1]
    row = evaluate_run(run)
    assert row["step"] == 80 and row["return_id"] == pytest.approx(float(last["return_id"]), rel=1e-9)
    assert load_agent(run, device="cpu").grad_steps == int(last["grad_steps"])
    # the same command again: nothing to do
    mtime = (run / "eval.csv").stat().st_mtime_ns
    with caplog.at_level(logging.INFO, logger="metricrl"):
        _run(tmp_path / "run", "keep_replay=false")
    assert "already finished at step 80; nothing to do" in caplog.text
    assert (run / "eval.csv").stat().st_mtime_ns == mtime
    # a larger budget would train on an empty buffer: refused before anything is built or rewritten
    config = (run / "config.yaml").read_text()
    monkeypatch.setattr(Trainer, "_build", lambda self: pytest.fail("built envs and agent"))
    for keep in ("false", "true"):
        with pytest.raises(ConfigError, match=r"replay buffer .* was dropped when the run finished at step 80 "
                                              r"\(keep_replay=false\): it cannot be extended to steps=120; "
                                              r"start a new run"):
            _run(tmp_path / "run", "steps=120", f"keep_replay={keep}")
    assert (run / "config.yaml").read_text() == config
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"
    assert (run / "eval.csv").stat().st_mtime_ns == mtime


def test_the_default_keeps_the_replay_and_a_rerun_with_keep_replay_false_drops_it(tmp_path):
    from metricrl.training.config import default_out

    assert build_config().keep_replay is True
    assert default_out(build_config({"keep_replay": False})) == default_out(build_config())  # a runtime key
    run = _run(tmp_path / "run")
    assert (run / "checkpoint" / "replay" / "manifest.json").is_file() and _segments(run)
    assert ckpt.replay_dropped(run / "checkpoint") is None
    # a runtime key: the finished run accepts the changed setting (no "different configuration") and drops it
    _run(tmp_path / "run", "keep_replay=false")
    assert _segments(run) == [] and ckpt.replay_dropped(run / "checkpoint") is not None


def test_a_kill_mid_deletion_never_resumes_into_a_partial_buffer(tmp_path, monkeypatch):
    class Killed(BaseException):
        pass

    def rmtree_then_die(path):  # one segment file gone, then the process dies
        next(Path(path).glob("*.npz")).unlink()
        raise Killed

    monkeypatch.setattr(ckpt.shutil, "rmtree", rmtree_then_die)
    with pytest.raises(Killed):
        _run(tmp_path / "run", "keep_replay=false")
    run = tmp_path / "run"
    assert _segments(run) and ckpt.replay_dropped(run / "checkpoint") is not None  # recorded before any deletion
    monkeypatch.undo()
    with pytest.raises(ConfigError, match="was dropped when the run finished"):
        _run(run, "steps=120")
    _run(run)  # the same command (keep_replay left at its default) finishes the deletion
    assert not (run / "checkpoint" / "replay").exists()
    assert json.loads((run / "summary.json").read_text())["status"] == "finished"


def test_a_preempted_or_diverged_run_keeps_its_replay(tmp_path):
    trainer = _trainer(tmp_path / "pre", "keep_replay=false")
    build = trainer._build

    def build_then_signal():
        build()
        real = trainer.env.step

        def step(action):
            if trainer.counters.step == 50:
                trainer._on_signal(signal.SIGTERM, None)
            return real(action)
        trainer.env.step = step

    trainer._build = build_then_signal
    with pytest.raises(Preempted):
        trainer.run()
    pre = tmp_path / "pre"
    assert json.loads((pre / "summary.json").read_text())["status"] == "preempted"
    assert _segments(pre) and ckpt.replay_dropped(pre / "checkpoint") is None
    _run(pre, "keep_replay=false")  # the resume finishes the run, and only then drops the replay
    assert json.loads((pre / "summary.json").read_text())["status"] == "finished" and _segments(pre) == []

    trainer = _trainer(tmp_path / "div", "keep_replay=false", "steps=200")
    build_d = trainer._build

    def build_then_nan():
        build_d()
        real = trainer.agent.update

        def update(batch):
            terms = real(batch)
            if trainer.agent.grad_steps > 10:
                terms["critic/loss"] = terms["critic/loss"] * float("nan")
            return terms
        trainer.agent.update = update

    trainer._build = build_then_nan
    with pytest.raises(DivergenceError):
        trainer.run()
    div = tmp_path / "div"
    assert json.loads((div / "summary.json").read_text())["status"] == "diverged"
    assert _segments(div) and ckpt.replay_dropped(div / "checkpoint") is None


def test_a_run_folder_from_before_keep_replay_resumes_with_it(tmp_path):
    run = _run(tmp_path / "run", "steps=40")
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    del cfg["keep_replay"]  # as a version without the setting wrote it
    (run / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    _run(run, "steps=80", "keep_replay=false")  # extended (not refused as another configuration), then dropped
    assert [r["step"] for r in _rows(run / "eval.csv")] == ["40", "80"] and _segments(run) == []


def test_dropping_never_deletes_the_only_checkpoint_file(tmp_path):
    (tmp_path / "replay").mkdir()
    (tmp_path / "replay" / "seg0.npy").write_bytes(b"x" * 10)
    (tmp_path / ckpt.PREVIOUS).write_bytes(b"y" * 7)          # state.pt unreadable / gone: prev is all there is
    assert ckpt.drop_replay(tmp_path, 5) == 10
    assert (tmp_path / ckpt.PREVIOUS).is_file() and not (tmp_path / "replay").exists()
    (tmp_path / ckpt.STATE).write_bytes(b"z" * 3)
    assert ckpt.drop_replay(tmp_path, 5) == 7 and not (tmp_path / ckpt.PREVIOUS).exists()
