"""Score a run's latest checkpoint: `metricrl evaluate <run_dir> [key=value ...]`.

The agent is rebuilt from the run's ``config.yaml`` and its checkpoint, then evaluated exactly as the runner
evaluates (deterministic episodes on the ID env and, with held-out media, the OOD env; DF on the evaluated
encoder). Evaluation settings may change, e.g. another noise level, other held-out media, more episodes:
the distraction family is the researcher's to vary, the observation space is not (it must fit the agent).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from metricrl import yamlio
from metricrl.training import checkpoint as ckpt
from metricrl.training.config import MEDIA_KEYS, RUNTIME_KEYS, ConfigError, TrainConfig, build_config, \
    distraction_uses, env_settings, load_run_config, recorded_media, resolve_agent_spec, run_locked
from metricrl.training.run_folder import check_task_settings

log = logging.getLogger("metricrl")

# Keys a re-evaluation may change. The rest (task, obs, agent, seed: it also fixes the projection A and the ID
# media) define what the agent was trained on.
EVAL_KEYS = frozenset({
    "distraction", "noise_std", "noise_mean", "media_dir", "media_eval_dir", "num_frames", "pixel_noise_std",
    "render_quality", "max_episode_steps", "eval_episodes", "df", "df_k", "df_max_anchors", "device", "threads",
    "precision", "flush_denormal",
})
# Settings that only one observation type reads (env_settings passes the others nowhere)
OBS_KEYS = {"state": frozenset({"noise_std", "noise_mean"}),
            "pixels": frozenset({"media_dir", "media_eval_dir", "num_frames", "pixel_noise_std", "render_quality"})}
# What the agent is: its method and the observation function it learned to read (the rest of TrainConfig are
# training settings, which an evaluation does not use).
IDENTITY_KEYS = frozenset({"agent", "task", "obs", "seed", "noise_dim", "proj_std", "action_repeat"})


def _check_overrides(overrides: dict) -> None:
    bad = sorted(k for k in overrides if k not in EVAL_KEYS)
    if not bad:
        return
    known = {f.name for f in dataclasses.fields(TrainConfig)} | {"agent"}
    parts = []
    if "eval_seed" in bad:
        parts.append("eval_seed is an argument of its own: evaluate_run(run_dir, overrides, eval_seed=k)")
    for k in (k for k in bad if k not in known and k != "eval_seed"):
        close = difflib.get_close_matches(k, sorted(EVAL_KEYS | {"eval_seed", "json"}), n=2)
        parts.append(f"unknown setting {k}" + (f" (did you mean {' or '.join(close)}?)" if close else ""))
    ident = [k for k in bad if k in IDENTITY_KEYS]
    if ident:
        parts.append(f"{', '.join(ident)} cannot change in an evaluation (they define what the agent was trained on)")
    training = [k for k in bad if k in known and k not in IDENTITY_KEYS]
    if training:
        parts.append(f"{', '.join(training)}: {'a training setting' if len(training) == 1 else 'training settings'}"
                     " that an evaluation does not use")
    raise ConfigError(f"{'; '.join(parts)}; evaluation settings: {', '.join(sorted(EVAL_KEYS))}")


def _media_hint(saved: dict, overrides: dict) -> str:
    """Why a media folder of the run is not found from here: config.yaml keeps the path as it was typed."""
    rel = [k for k in MEDIA_KEYS if k not in overrides and saved.get(k)
           and not Path(str(saved[k])).expanduser().is_absolute()]
    if not rel:
        return ""
    return (f" (the run's config.yaml holds the relative path {', '.join(f'{k}={saved[k]}' for k in rel)}, read "
            f"from the current folder {Path.cwd()}: run from the folder it was trained in, or pass "
            f"{' '.join(f'{k}=<absolute path>' for k in rel)})")


def _same_folder(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return Path(str(a)).expanduser().resolve() == Path(str(b)).expanduser().resolve()


def run_status(run_dir: str | Path) -> str | None:
    """``training`` while a trainer holds the run's lock, else summary.json's status (finished, diverged,
    failed, interrupted, preempted, running = stopped without a word, e.g. killed); None without either."""
    run_dir = Path(run_dir)
    if run_locked(run_dir):
        return "training"
    try:
        return str(json.loads((run_dir / "summary.json").read_text())["status"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _warn_unfinished(run_dir: Path, status: str | None, step: int, budget: int) -> None:
    if status == "training":
        log.warning("%s is still training: evaluating its latest checkpoint (step %d of %d)", run_dir, step, budget)
    elif status not in (None, "finished"):
        what = {"diverged": "diverged; its last checkpoint is from before the divergence",
                "running": "stopped without finishing (killed?)"}.get(status, f"stopped ({status})")
        log.warning("%s %s: evaluating the checkpoint at step %d of %d", run_dir, what, step, budget)


def _saved_config(run_dir: Path) -> dict:
    """config.yaml less ``out``, its relative media folders replaced by the absolute ones the trainer recorded in
    resolved.yaml (so that an evaluation from any working folder reads the clips the run trained on)."""
    saved = load_run_config(run_dir / "config.yaml")
    saved.pop("out", None)
    for k, trained in recorded_media(run_dir).items():
        if saved.get(k) and not os.path.isabs(os.path.expanduser(str(saved[k]))):
            saved[k] = trained
    return saved


def run_config(run_dir: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """The validated TrainConfig of a run folder (its config.yaml; ``out`` = ``run_dir``, where it lies now),
    with evaluation ``overrides`` applied (the keys of :data:`EVAL_KEYS` only)."""
    run_dir = Path(run_dir).expanduser()
    if not (run_dir / "config.yaml").is_file():
        raise ConfigError(f"{run_dir} holds no config.yaml: pass the out= folder of a metricrl train run")
    overrides = dict(overrides or {})
    _check_overrides(overrides)
    saved = _saved_config(run_dir)
    obs = saved.get("obs", TrainConfig.obs)
    idle = sorted(k for k in overrides if k in EVAL_KEYS and any(k in keys for o, keys in OBS_KEYS.items() if o != obs))
    if idle:  # would be recorded as a change that changed nothing
        raise ConfigError(f"{', '.join(idle)} {'does' if len(idle) == 1 else 'do'} not apply to this {obs} run "
                          f"(settings of {obs} runs: {', '.join(sorted(OBS_KEYS.get(obs, ())))}, distraction)")
    try:
        cfg = build_config({**saved, **overrides, "out": str(run_dir)})
    except ConfigError as e:
        raise ConfigError(f"{e}{_media_hint(saved, overrides) if 'media' in str(e) else ''}") from e
    d, uses = str(cfg.distraction), distraction_uses(cfg.distraction)
    idle = sorted(k for k in overrides if k in uses and not uses[k])
    if idle:  # e.g. pixel_noise_std=2 on a video run: the same numbers, recorded as a change
        raise ConfigError(f"{', '.join(idle)} {'has' if len(idle) == 1 else 'have'} no effect with "
                          f"distraction={d}: the evaluation would equal the plain one (pass distraction= too to "
                          "change the kind of distraction)")
    return cfg


def _load_into(agent, run_dir: Path, fit_hint: str = "") -> dict:
    """Load the run's newest readable checkpoint into ``agent`` -> the trainer state (counters etc.)."""
    try:
        state, _ = ckpt.load_state(run_dir / "checkpoint")
    except ckpt.CheckpointError as e:
        raise ConfigError(str(e)) from None
    try:
        agent.load_checkpoint_state(state["agent"])
    except (RuntimeError, KeyError, ValueError) as e:
        if fit_hint:
            raise ConfigError(fit_hint) from e
        raise ConfigError(f"the checkpoint in {run_dir} does not fit the agent of its config.yaml "
                          f"({str(e).splitlines()[0]})") from e
    return state


def load_agent(run_dir: str | Path, device: str | None = None):
    """The trained agent of a run folder: rebuilt from its config.yaml, with the weights of its latest checkpoint
    (e.g. in a notebook: ``agent.act(obs, sample=False)``, ``agent.eval_encoder(torch.as_tensor(obs))``,
    ``denoising_factor(agent.eval_encoder, ...)``). ``device`` None: the run's own setting (auto = CUDA when
    there is one). ``agent.grad_steps`` says how far it was trained."""
    from metricrl.agents import make_agent
    from metricrl.envs import get_task, make_vector
    from metricrl.training.host import pick_device

    run_dir = Path(run_dir).expanduser()
    ov: dict[str, Any] = {} if device is None else {"device": device}
    if (run_dir / "config.yaml").is_file() and load_run_config(run_dir / "config.yaml").get("obs") == "pixels":
        # the agent does not depend on the media (nor its shapes): the run's folders need not exist here
        ov.update(media_dir=None, media_eval_dir=None)
    cfg = run_config(run_dir, ov)
    if not ckpt.has_state(run_dir / "checkpoint"):
        raise ConfigError(f"{run_dir} has no checkpoint yet (checkpoint/state.pt)")
    check_task_settings(run_dir, cfg, "load it")   # its action repeat sizes the metric bounds
    try:  # the shapes the trainer recorded; without resolved.yaml, those of one env of the run's settings
        r = yamlio.load((run_dir / "resolved.yaml").read_text())
        obs_shape, action_dim = tuple(int(x) for x in r["obs_shape"]), int(r["action_dim"])
    except (OSError, ValueError, KeyError, TypeError):
        env = make_vector(cfg.task, obs=cfg.obs, distraction=cfg.distraction, seed=cfg.seed, num_envs=1,
                          split="train", **env_settings(cfg))
        obs_shape, action_dim = tuple(env.obs_shape), env.action_dim
        env.close()
    agent = make_agent(resolve_agent_spec(cfg), obs_shape=obs_shape, action_dim=action_dim,
                       action_repeat=cfg.action_repeat or get_task(cfg.task).action_repeat,
                       device=str(pick_device(cfg.device)), precision=cfg.precision)
    _load_into(agent, run_dir)
    return agent


def evaluate_run(run_dir: str | Path, overrides: dict[str, Any] | None = None, eval_seed: int = 0) -> dict:
    """Evaluate the latest checkpoint of ``run_dir`` -> a dict with the eval.csv columns (less wall_time) plus
    ``changed`` (the settings that differ from the run's), ``eval_seed`` and ``run_status`` (:func:`run_status`;
    a run that is not finished is also logged as a warning). ``eval_seed`` changes the episodes' seeds,
    the DF draws and the OOD frames (0: those of the runner's evaluation at the checkpoint's step, so a checkpoint
    taken at an evaluation — every finished run's — reproduces that eval.csv row)."""
    from metricrl.agents import make_agent
    from metricrl.envs import get_task
    from metricrl.training.host import default_threads, pick_device
    from metricrl.training.scoring import make_eval_envs, score_agent

    run_dir = Path(run_dir).expanduser()
    if isinstance(eval_seed, bool) or not isinstance(eval_seed, (int, np.integer)) or eval_seed < 0:
        raise ConfigError(f"eval_seed must be a non-negative integer, got {eval_seed!r}")
    overrides = dict(overrides or {})
    cfg = run_config(run_dir, overrides)
    if not ckpt.has_state(run_dir / "checkpoint"):
        raise ConfigError(f"{run_dir} has no checkpoint yet (checkpoint/state.pt): runs checkpoint every "
                          "checkpoint_minutes and at the end; evaluate after one was written")
    check_task_settings(run_dir, cfg, "evaluate it")
    saved = _saved_config(run_dir)
    spec = resolve_agent_spec(cfg)
    # media folders given anew stand in for the run's in `base` too: a relative path in config.yaml may not resolve
    # from here; they count as changed unless they name the same folder
    media = {k: overrides[k] for k in MEDIA_KEYS if k in overrides}
    base = build_config({**saved, **media, "out": str(run_dir)})
    compared = sorted(EVAL_KEYS - RUNTIME_KEYS | {"precision"})  # bf16 changes the numerics, device etc. do not
    changed = {k: getattr(cfg, k) for k in compared if getattr(cfg, k) != getattr(base, k)
               or (k in media and not _same_folder(getattr(cfg, k), saved.get(k)))}
    status = run_status(run_dir)

    torch.set_flush_denormal(cfg.flush_denormal)
    torch.set_num_threads(cfg.threads or default_threads())
    device = pick_device(cfg.device)
    try:
        eval_id, eval_ood = make_eval_envs(cfg, env_settings(cfg), seed_offset=int(eval_seed))
    except (ValueError, FileNotFoundError) as e:  # bad media folder, impossible setting: say what
        raise ConfigError(f"{e}{_media_hint(saved, overrides)}") from e
    try:
        action_repeat = cfg.action_repeat or get_task(cfg.task).action_repeat
        agent = make_agent(spec, obs_shape=tuple(eval_id.obs_shape), action_dim=eval_id.action_dim,
                           action_repeat=action_repeat, device=str(device), precision=cfg.precision)
        # e.g. distraction=none on a Gaussian-noise state run: fewer observation dimensions
        hint = (f"with {', '.join(f'{k}={v}' for k, v in changed.items())} the observations have shape "
                f"{tuple(eval_id.obs_shape)}, which the agent trained with distraction={base.distraction} cannot "
                "read; keep the observation space (e.g. vary noise_std instead of removing the noise)"
                if changed else "")
        state = _load_into(agent, run_dir, hint)
        step = state["counters"]["step"]
        _warn_unfinished(run_dir, status, step, cfg.steps)
        row: dict[str, Any] = {"step": step, "frames": step * action_repeat, "grad_steps": agent.grad_steps,
                               **score_agent(agent, eval_id, eval_ood, cfg, device, step, int(eval_seed))}
    finally:
        for env in (eval_id, eval_ood):
            if env is not None:
                env.close()
    for k in ("return_id", "return_ood", "df_id", "df_ood", "pos_id", "neg_id", "pos_ood", "neg_ood"):
        row.setdefault(k, None)  # as eval.csv: every column, empty (null) where the setting has no OOD or no DF
    row["changed"] = changed
    row["df_encoder"] = "phi_tilde" if spec.isolated else "phi"   # what the DF scored (agent.eval_encoder)
    row["eval_seed"] = int(eval_seed)
    row["run_status"] = status
    return row


def _folder_tag(folder) -> str:
    """A folder's name plus a hash of its absolute path: Kinetics-style held-out folders are all called
    ``eval``, and two evaluations on two of them must not overwrite one file."""
    import hashlib

    absolute = os.path.abspath(os.path.expanduser(str(folder)))
    return f"{Path(absolute).name}.{hashlib.sha1(absolute.encode()).hexdigest()[:6]}"


def write_result(run_dir: str | Path, row: dict, out: str | Path | None = None) -> Path:
    """``out`` (a folder, existing or written with a trailing /: the default name inside it) or
    ``<run_dir>/evaluations/step<step>[-<key>=<value>...][-seed<k>].json`` (atomic)."""
    def name() -> str:  # only when asked for: a row of one's own with a file name needs no changed / eval_seed
        tag = "-".join(f"{k}={_folder_tag(v) if 'dir' in k else v}" for k, v in row["changed"].items())
        n = f"step{row['step']}" + (f"-{tag}" if tag else "") + (f"-seed{row['eval_seed']}" if row["eval_seed"] else "")
        return f"{n[:150]}.json"

    if out is None:
        out = Path(run_dir) / "evaluations" / name()
    elif str(out).endswith(("/", "\\")) or Path(out).is_dir():
        out = Path(out) / name()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    try:
        tmp.write_text(json.dumps(row, indent=2))
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


__all__ = ["EVAL_KEYS", "evaluate_run", "load_agent", "run_config", "run_status", "write_result"]
