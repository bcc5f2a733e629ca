"""Warnings about settings that do nothing or look like a mistake: said when a run starts, never refused (a run
may mean them). What cannot work is refused by :mod:`metricrl.training.config` instead."""

from __future__ import annotations

import logging
import os

import torch

from metricrl.agents.spec import MethodSpec
from metricrl.training.config import (
    TrainConfig, distraction_uses, idle_distraction_settings, inert_env_settings, last_step,
)
from metricrl.training.host import cpu_has_bf16

log = logging.getLogger("metricrl")


def warn_agent_settings(cfg: TrainConfig, spec: MethodSpec) -> None:
    """agent.* overrides the preset ignores (agent.lambda_M on SAC: a wrong preset?), and an encoder_post without
    LayerNorm on a preset that adds it anyway."""
    inert = spec.inert_fields()
    for key in sorted(set(cfg.agent) & set(inert)):  # e.g. agent.lambda_M on SAC: a wrong preset?
        log.warning("agent.%s=%r has no effect with agent=%s: %s", key, cfg.agent[key], cfg.agent["name"],
                    inert[key])
    for post, ln in (("encoder_post", "layer_norm"), ("iso_encoder_post", "iso_layer_norm")):
        given = cfg.agent.get(post)  # e.g. encoder_post=none on a -ln preset: LN is still appended
        if (given is not None and "layer_norm" not in str(given) and getattr(spec, ln)
                and ln not in cfg.agent and (ln == "layer_norm" or spec.isolated)):
            log.warning("agent.%s=%s: agent=%s sets %s=true, which still adds LayerNorm (%s); pass "
                        "agent.%s=false too to drop it", post, given, cfg.agent["name"], ln,
                        spec.resolved_post(cfg.obs == "pixels", post.startswith("iso_")), ln)


def warn_run_settings(cfg: TrainConfig) -> None:
    """More threads than cores, a budget inside the warm-up, a window after the last step, settings of the other
    obs type or of another distraction, and a media folder given for one split only."""
    if cfg.threads > (os.cpu_count() or 1):
        log.warning("threads=%d is more than this machine's %d CPU cores: the threads contend and every "
                    "update slows down; leave threads=0 (auto) or pass at most %d", cfg.threads,
                    os.cpu_count() or 1, os.cpu_count() or 1)
    if last_step(cfg.steps, cfg.num_envs) < cfg.init_steps:
        log.warning("init_steps=%d > steps=%d: the run only collects random warm-up transitions and "
                    "makes no gradient update", cfg.init_steps, cfg.steps)
    if cfg.window is not None and cfg.window[0] > last_step(cfg.steps, cfg.num_envs):
        log.warning("window=[%g, %g] starts after this run's last step %d: no evaluation falls in it, so "
                    "summary.json has no score (fine for a run you will extend with a larger steps=)",
                    cfg.window[0], cfg.window[1], last_step(cfg.steps, cfg.num_envs))
    inert_env = inert_env_settings(cfg)
    if inert_env:
        kind, one = "pixel" if cfg.obs == "state" else "state", len(inert_env) == 1
        log.warning("%s %s no effect with obs=%s (%s)", ", ".join(f"{k}={getattr(cfg, k)}" for k in inert_env),
                    "has" if one else "have", cfg.obs, f"a {kind} setting" if one else f"{kind} settings")
    idle = idle_distraction_settings(cfg)
    if idle:  # noise_dim=64 with distraction=none: the run trains on clean observations
        from metricrl import envs

        kinds = envs.STATE_DISTRACTIONS if cfg.obs == "state" else envs.PIXEL_DISTRACTIONS
        log.warning("%s %s no effect with distraction=%s (%s)", ", ".join(
            f"{k}={getattr(cfg, k)}" for k in idle), "has" if len(idle) == 1 else "have", cfg.distraction,
            "; ".join(f"{k} shapes distraction={', '.join(d for d in kinds if distraction_uses(d)[k])}"
                      for k in idle))
    if cfg.obs == "pixels" and cfg.distraction.startswith(("images", "video")):
        unpaired = None
        if cfg.media_dir is not None and cfg.media_eval_dir is None:
            unpaired = ("media_dir", "media_eval_dir", "OOD evaluation")
        elif cfg.media_dir is None and cfg.media_eval_dir is not None:
            unpaired = ("media_eval_dir", "media_dir", "training")
        if unpaired:
            given, missing, env = unpaired
            kind = "images" if str(cfg.distraction).startswith("images") else "clips"
            log.warning("%s=%s is set but %s is not: the %s env uses the built-in offline %s instead; pass "
                        "%s=<folder> of the same kind of media", given, getattr(cfg, given), missing, env, kind,
                        missing)


def warn_eval_cadence(cfg: TrainConfig, eval_every: int, episode_len: int) -> None:
    """Evaluations fall at episode boundaries: an eval_every that is no multiple of one vector episode spaces them
    unevenly."""
    per_episode = cfg.num_envs * episode_len
    # only where two periodic evaluations fall inside the budget: a shorter run has no gaps to vary
    if eval_every % per_episode and cfg.steps >= 2 * eval_every:
        log.warning("evaluations happen at episode boundaries (every %d transitions with %d envs): each one at "
                    "the first boundary at or after a multiple of eval_every=%d%s, so the gaps between them "
                    "vary; pass eval_every=<a multiple of %d> for evenly spaced evaluations", per_episode,
                    cfg.num_envs, eval_every, "" if cfg.eval_every else " (the default: 50 episodes)",
                    per_episode)


def warn_precision(cfg: TrainConfig, device: torch.device) -> None:
    """precision=bf16 is experimental, and emulated (slower than fp32) on a CPU without bfloat16 units."""
    if cfg.precision == "bf16":
        log.warning("precision=bf16 is experimental: the pixel encoder runs in bfloat16 and learned slower than "
                    "fp32 in a 3-seed check (docs/agents.md \"Precision\"); compare with fp32 before "
                    "reporting results")
        if device.type == "cpu" and not cpu_has_bf16():
            log.warning("precision=bf16 on a CPU without AVX512-BF16 / AMX: bfloat16 convolutions are emulated "
                        "and slower than fp32 here; use precision=fp32")
