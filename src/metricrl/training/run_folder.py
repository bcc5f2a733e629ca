"""A run folder's own records besides the checkpoint: whether the configuration asked for now is the run's
(config.yaml, its media folders), summary.json (status, step and scores) and what to do when the folder
cannot be written."""

from __future__ import annotations

import contextlib
import csv
import errno
import json
import logging
import os
from pathlib import Path

import numpy as np

from metricrl.training.config import (
    DEFAULT_REPLAY_CAPACITY, ConfigError, TrainConfig, config_differences, load_run_config, media_abspaths,
    recorded_media,
)
from metricrl.training.scoring import reporting_window

log = logging.getLogger("metricrl")


def write_fix(e: OSError) -> str:
    """What to do when the run folder cannot be written."""
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        return "the disk is full: free space (or pass out= on a bigger disk) and rerun the same command"
    if e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        return "the folder is not writable here: pass an out=<dir> you can write to (a copy of the run resumes there)"
    return "check the folder, then rerun the same command"


def _with_defaults_filled(d: dict) -> dict:
    """``null`` where it stands for a value that follows from the run (the task's action repeat, the obs type's
    hidden width) replaced by that value: typing the default (``action_repeat=4`` on cartpole) is the same run."""
    from metricrl.envs import get_task

    d = dict(d)
    if "replay_capacity" in d and d["replay_capacity"] is None:   # the paper's 1M (runs before 2026-12-24 wrote it)
        d["replay_capacity"] = DEFAULT_REPLAY_CAPACITY
    try:
        if d.get("action_repeat") is None and isinstance(d.get("task"), str):
            d["action_repeat"] = get_task(d["task"]).action_repeat
    except ValueError:
        pass
    agent = d.get("agent")
    if isinstance(agent, dict) and "hidden_dim" in agent and agent["hidden_dim"] is None:
        d["agent"] = {**agent, "hidden_dim": 1024 if d.get("obs") == "pixels" else 256}   # Agent's own rule
    return d


def run_differences(old: dict, new: dict) -> list[str]:
    """:func:`config_differences`, another preset named by its name, not by its ten differing fields."""
    diffs = config_differences(_with_defaults_filled(old), _with_defaults_filled(new))
    if any(d.startswith("agent.name:") for d in diffs):
        diffs = [d.replace("agent.name:", "agent:", 1) for d in diffs
                 if d.startswith("agent.name:") or not d.startswith("agent.")]
    return diffs


def check_media_folders(run_dir: Path, cfg: TrainConfig) -> None:
    """A relative media_dir resumed from another working folder names other clips: refused, not trained on."""
    trained = recorded_media(run_dir)  # {}: not started yet, or a run from before that record
    for key, here in media_abspaths(cfg).items():
        was = trained.get(key)
        if not was or was == here:
            continue
        if not os.path.isdir(was):  # another machine / mount: cannot tell, the folder given now is used
            log.warning("%s=%s is %s here; the run trained on %s, which this machine does not have",
                        key, getattr(cfg, key), here, was)
        elif not (os.path.isdir(here) and os.path.samefile(was, here)):  # two names of one folder are fine
            raise ConfigError(
                f"{key}={getattr(cfg, key)} is {here} from this folder ({Path.cwd()}), but the run in "
                f"{run_dir} trained on {was}; rerun the command from the folder it was started in")


def check_task_settings(run_dir: Path, cfg: TrainConfig, action: str = "resume it, or pass a new out=<dir>") -> None:
    """The task's own settings, which config.yaml does not hold (its action repeat unless ``action_repeat=`` was
    given, and the camera of pixel runs), are those the run trained with (resolved.yaml): a task of
    ``register_task`` registered otherwise since would go on as another run, with nothing to tell."""
    from metricrl.envs import get_task

    try:
        was = load_run_config(Path(run_dir) / "resolved.yaml")
    except ConfigError:
        return   # not started yet, or a run from before that record
    task = get_task(cfg.task)
    diffs = []
    try:
        if cfg.action_repeat is None and was.get("action_repeat") is not None \
                and float(was["action_repeat"]) != float(task.action_repeat):
            diffs.append(("action_repeat", was["action_repeat"], task.action_repeat))
        if cfg.obs == "pixels" and was.get("camera_id") is not None and int(was["camera_id"]) != task.camera_id:
            diffs.append(("camera_id", was["camera_id"], task.camera_id))
    except (TypeError, ValueError):   # an edited resolved.yaml: informational, the trainer rewrites it
        return
    if diffs:
        from metricrl.envs.tasks import _PAPER

        then = ", ".join(f"{k}={a}" for k, a, _ in diffs)
        paper = _PAPER.get(cfg.task)
        if paper is not None and all(float(a) == float(getattr(paper, k)) for k, a, _ in diffs):
            fix = f"remove the register_task({cfg.task!r}, ..., overwrite=True) that changes the paper's settings"
        else:
            fix = (f"register it as it was (register_task({cfg.task!r}, {then}"
                   f"{', overwrite=True' if paper is not None else ''}))")
        raise ConfigError(
            f"{run_dir} trained {cfg.task} with {then}, but the task is registered with "
            f"{', '.join(f'{k}={b}' for k, _, b in diffs)} now: {fix} in the METRICRL_PLUGINS file to {action}")


def finished_step(run_dir: Path, steps: int) -> int | None:
    """The step summary.json says the run finished at, when that meets the budget ``steps`` (nothing to do), else
    None."""
    done = run_dir / "summary.json"
    if not done.exists():
        return None
    try:
        prev = json.loads(done.read_text())
    except (OSError, ValueError) as e:  # rewritten by the run; the checkpoint decides where to go on
        log.warning("%s cannot be read (%s); it is written anew", done, e)
        return None
    if prev.get("status") == "finished" and prev.get("step", 0) >= steps:
        return int(prev["step"])
    if prev.get("status") == "diverged":
        log.warning("this run diverged before (at step %s): resumed from its last checkpoint with the same "
                    "seed and config it will most likely diverge again; change the config (a new out=) "
                    "unless the code changed", prev.get("step"))
    return None


def write_summary(run_dir: Path, cfg: TrainConfig, status: str, step: int, grad_steps: int,
                  wall_time: float | None = None, checkpoint_step: int | None = None) -> None:
    """summary.json: the run's status and step, and its scores, the mean of the eval.csv rows inside the reporting
    window; ``wall_time`` is recorded for a finished run, ``checkpoint_step`` (where a rerun resumes) for a stopped
    one. Written whole (a temporary file renamed), or in place on a full disk."""
    lo, hi = reporting_window(cfg)
    summary = {"status": status, "step": step, "budget": cfg.steps, "window": [lo, hi], "grad_steps": grad_steps,
               "agent": cfg.agent["name"], "task": cfg.task, "obs": cfg.obs, "distraction": cfg.distraction,
               "seed": cfg.seed}
    rows = []
    path = run_dir / "eval.csv"
    if path.exists():
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    inside = [r for r in rows if lo <= float(r["step"]) <= hi]
    summary["eval_points_in_window"] = len(inside)
    for key in ("return_id", "return_ood", "df_id", "df_ood"):
        vals = [float(r[key]) for r in inside if r.get(key) not in (None, "")]
        summary[key] = float(np.mean(vals)) if vals else None
    if rows:
        summary["last_eval"] = {k: (None if v in ("", None) else int(float(v)) if k in ("step", "frames", "grad_steps")
                                    else float(v)) for k, v in rows[-1].items()}   # counters stay integers
    if status == "finished":
        summary["wall_time"] = wall_time
    if status in ("interrupted", "failed", "diverged"):   # where a rerun resumes from (step: where it stopped)
        summary["checkpoint_step"] = checkpoint_step
    text, final = json.dumps(summary, indent=2).encode(), run_dir / "summary.json"
    tmp = run_dir / "summary.json.tmp"
    try:
        tmp.write_bytes(text)
        os.replace(tmp, final)
    except OSError as e:
        with contextlib.suppress(OSError):  # a full disk: leave no partial temporary file
            tmp.unlink(missing_ok=True)
        if e.errno not in (errno.ENOSPC, errno.EDQUOT) or not _overwrite_in_place(final, text):
            raise


def _overwrite_in_place(path: Path, text: bytes) -> bool:
    """A full disk has no block for a new file, but the old summary.json's own blocks take a new text no larger
    than their size (the failed summary is about as long as the running one): without this, a run stopped by a
    full disk kept a summary that said ``running``. False where that cannot be done."""
    try:
        if not path.exists() or len(text) > max(path.stat().st_blocks * 512, path.stat().st_size):
            return False
        with path.open("r+b") as f:
            f.write(text)
            f.truncate()
        return True
    except OSError:
        return False
