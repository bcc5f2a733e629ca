"""Score a run's latest checkpoint: `metricrl evaluate <run_dir> [key=value ...]`.

The agent is rebuilt from the run's ``config.yaml`` and its checkpoint, then evaluated exactly as the runner
evaluates (deterministic episodes on the ID env and, with held-out media, the OOD env; DF on the evaluated
encoder). Evaluation settings may change, e.g. another noise level, other held-out media, more episodes:
the distraction family is the researcher's to vary, the observation space is not (it must fit the agent).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from metricrl.training import checkpoint as ckpt
from metricrl.training.config import RUNTIME_KEYS, ConfigError, build_config, env_settings, load_run_config, \
    resolve_agent_spec

# Keys a re-evaluation may change. The rest (task, obs, agent, seed: it also fixes the projection A and the ID
# media) define what the agent was trained on.
EVAL_KEYS = frozenset({
    "distraction", "noise_std", "noise_mean", "media_dir", "media_eval_dir", "num_frames", "pixel_noise_std",
    "render_quality", "max_episode_steps", "eval_episodes", "df", "df_k", "df_max_anchors", "device", "threads",
    "precision", "flush_denormal",
})


def evaluate_run(run_dir: str | Path, overrides: dict[str, Any] | None = None, eval_seed: int = 0) -> dict:
    """Evaluate the latest checkpoint of ``run_dir`` -> a dict with the eval.csv columns plus ``changed``
    (the settings that differ from the run's) and ``eval_seed``. ``eval_seed`` changes the episodes' seeds,
    the DF draws and the OOD frames (0: those of the runner's evaluation at the checkpoint's step, so a checkpoint
    taken at an evaluation — every finished run's — reproduces that eval.csv row)."""
    from metricrl.agents import make_agent
    from metricrl.envs import get_task
    from metricrl.training.trainer import default_threads, make_eval_envs, pick_device, score_agent

    run_dir = Path(run_dir).expanduser()
    overrides = dict(overrides or {})
    if not (run_dir / "config.yaml").is_file():
        raise ConfigError(f"{run_dir} holds no config.yaml: pass the out= folder of a metricrl train run")
    if not ckpt.has_state(run_dir / "checkpoint"):
        raise ConfigError(f"{run_dir} has no checkpoint yet (checkpoint/state.pt): runs checkpoint every "
                          "checkpoint_minutes and at the end; evaluate after one was written")
    fixed = sorted(k for k in overrides if k not in EVAL_KEYS)
    if fixed:
        raise ConfigError(f"{', '.join(fixed)} cannot change in an evaluation (they define what the agent was "
                          f"trained on); evaluation settings: {', '.join(sorted(EVAL_KEYS))}")
    saved = load_run_config(run_dir / "config.yaml")
    saved.pop("out", None)
    cfg = build_config({**saved, **overrides, "out": str(run_dir)})
    spec = resolve_agent_spec(cfg)
    base = build_config({**saved, "out": str(run_dir)})
    changed = {k: getattr(cfg, k) for k in sorted(EVAL_KEYS - RUNTIME_KEYS) if getattr(cfg, k) != getattr(base, k)}

    torch.set_flush_denormal(cfg.flush_denormal)
    torch.set_num_threads(cfg.threads or default_threads())
    device = pick_device(cfg.device)
    try:
        eval_id, eval_ood = make_eval_envs(cfg, env_settings(cfg), seed_offset=int(eval_seed))
    except (ValueError, FileNotFoundError) as e:  # bad media folder, impossible setting: say what
        raise ConfigError(str(e)) from e
    try:
        action_repeat = cfg.action_repeat or get_task(cfg.task).action_repeat
        agent = make_agent(spec, obs_shape=tuple(eval_id.obs_shape), action_dim=eval_id.action_dim,
                           action_repeat=action_repeat, device=str(device), precision=cfg.precision)
        try:
            state, _ = ckpt.load_state(run_dir / "checkpoint")
        except ckpt.CheckpointError as e:
            raise ConfigError(str(e)) from None
        try:
            agent.load_checkpoint_state(state["agent"])
        except (RuntimeError, KeyError, ValueError) as e:
            if changed:  # e.g. distraction=none on a Gaussian-noise state run: fewer observation dimensions
                raise ConfigError(f"with {', '.join(f'{k}={v}' for k, v in changed.items())} the observations have "
                                  f"shape {tuple(eval_id.obs_shape)}, which the agent trained with "
                                  f"distraction={base.distraction} cannot read; keep the observation space "
                                  "(e.g. vary noise_std instead of removing the noise)") from e
            raise ConfigError(f"the checkpoint in {run_dir} does not fit the agent of its config.yaml "
                              f"({str(e).splitlines()[0]})") from e
        step = state["counters"]["step"]
        row: dict[str, Any] = {"step": step, "frames": step * action_repeat, "grad_steps": agent.grad_steps,
                               **score_agent(agent, eval_id, eval_ood, cfg, device, step, int(eval_seed))}
    finally:
        for env in (eval_id, eval_ood):
            if env is not None:
                env.close()
    row["changed"] = changed
    row["eval_seed"] = int(eval_seed)
    return row


def write_result(run_dir: str | Path, row: dict, out: str | Path | None = None) -> Path:
    """``out`` or ``<run_dir>/evaluations/step<step>[-<key>=<value>...][-seed<k>].json`` (atomic)."""
    if out is None:
        tag = "-".join(f"{k}={Path(str(v)).name if 'dir' in k else v}" for k, v in row["changed"].items())
        name = f"step{row['step']}" + (f"-{tag}" if tag else "") + (f"-seed{row['eval_seed']}"
                                                                    if row["eval_seed"] else "")
        out = Path(run_dir) / "evaluations" / f"{name[:150]}.json"
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(row, indent=2))
    tmp.replace(out)
    return out


__all__ = ["EVAL_KEYS", "evaluate_run", "write_result"]
