"""One evaluation of a run, as eval.csv records it: the eval envs (ID and OOD), the seeds of the evaluation at a
step, and the scores (returns and DF of the encoder to evaluate). The trainer and ``metricrl evaluate`` share
these, so that re-scoring a checkpoint reproduces the trainer's row."""

from __future__ import annotations

import time

import numpy as np

from metricrl.training.config import TrainConfig, default_window

EVAL_COLUMNS = ["step", "frames", "grad_steps", "wall_time", "return_id", "return_ood", "df_id", "df_ood",
                "pos_id", "neg_id", "pos_ood", "neg_ood", "eval_seconds"]


def reporting_window(cfg: TrainConfig) -> tuple[float, float]:
    """``window=`` if given, else :func:`config.default_window` of the budget."""
    if cfg.window is not None:
        return float(cfg.window[0]), float(cfg.window[1])
    return default_window(cfg.steps, cfg.num_envs)


def make_eval_envs(cfg: TrainConfig, settings: dict, seed_offset: int = 0):
    """-> (ID eval vector env, OOD eval vector env or None), ``cfg.eval_episodes`` envs each.

    The ID env shares the run's media (media_seed = seed: the same fixed image / frame bank) and projection A
    (projection_seed = seed); the OOD env (settings with held-out media only) uses the eval split, and its env
    i draws its own frames (media_seed + i). Each evaluation reseeds the episodes (:func:`eval_seeds`).
    ``seed_offset`` shifts the OOD media, never the projection or the ID media."""
    from metricrl.envs import make_vector

    seed = cfg.seed + seed_offset
    eval_id = make_vector(cfg.task, obs=cfg.obs, distraction=cfg.distraction, seed=seed + 10_000,
                          num_envs=cfg.eval_episodes, split="train", **settings)
    eval_ood = None
    if eval_id.has_ood:
        ood = dict(settings, media_seed=seed + 20_000)
        eval_ood = make_vector(cfg.task, obs=cfg.obs, distraction=cfg.distraction, seed=seed + 20_000,
                               num_envs=cfg.eval_episodes, split="eval", **ood)
    return eval_id, eval_ood


def eval_seeds(cfg: TrainConfig, step: int, eval_seed: int = 0) -> tuple[int, int, np.random.Generator]:
    """(ID episode seed, OOD episode seed, DF generator) of the evaluation at ``step``: a function of the run's
    seed, the step and ``eval_seed`` only, so an evaluation does not depend on the ones before it (a changed
    ``eval_every`` or a resume leaves it as is) and ``metricrl evaluate`` of a checkpoint taken at an
    evaluation reproduces that eval.csv row. Disjoint from the training envs' seeds seed + i."""
    ss = np.random.SeedSequence([cfg.seed, 10_000, int(eval_seed), int(step)])
    s_id, s_ood = (int(x) for x in ss.generate_state(2) % 2**31)
    return s_id, s_ood, np.random.default_rng([cfg.seed, 2, int(eval_seed), int(step)])


def score_agent(agent, eval_id, eval_ood, cfg: TrainConfig, device, step: int, eval_seed: int = 0) -> dict:
    """One evaluation as eval.csv records it: deterministic episodes on the ID env (and the OOD env when there
    is one), their mean returns and the DF of ``agent.eval_encoder``, plus ``eval_seconds``; seeded by
    :func:`eval_seeds`."""
    from metricrl.evaluation import evaluate

    t = time.time()
    row: dict = {}
    policy = lambda o: agent.act(o, sample=False)  # noqa: E731
    compute_df = cfg.df and cfg.distraction != "none"
    s_id, s_ood, rng = eval_seeds(cfg, step, eval_seed)
    for tag, venv, seed in (("id", eval_id, s_id), ("ood", eval_ood, s_ood)):
        if venv is None:
            continue
        res = evaluate(policy, agent.eval_encoder, venv, rng, df_k=cfg.df_k, compute_df=compute_df,
                       max_anchors=cfg.df_max_anchors, device=str(device), seed=seed)
        row[f"return_{tag}"] = float(res.return_mean)
        if res.df is not None:
            row[f"df_{tag}"], row[f"pos_{tag}"], row[f"neg_{tag}"] = res.df.df, res.df.pos, res.df.neg
    row["eval_seconds"] = time.time() - t
    return row
