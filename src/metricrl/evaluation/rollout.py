"""Evaluation of one eval vector env: episodic return and the denoising factor of an encoder.

Protocol (reference-facts.md §10; decisions.md #12):

* ``venv.reset()`` then ``policy(obs)`` (deterministic, supplied by the caller, e.g.
  ``lambda o: agent.act(o, sample=False)``) until every env has truncated; undiscounted returns are
  summed per env, ``return_mean`` is their mean (10 envs -> 10 episodes).
* Anchors: every observation returned by ``venv.step`` during the rollout (reset observations
  excluded), in step-major / env-minor order, with ``info["clean_obs"]``. All anchors, positives and
  negatives come from the *same* env (ID DF from the ID eval env, OOD DF from the OOD one).
* Per anchor: ``df_k`` positives ``venv.emit(clean_obs, df_k, rng)`` (same task-relevant state, fresh
  distraction) and ``df_k`` negatives drawn uniformly with replacement from the rollout's observations
  (possibly the anchor itself, as in the reference).
* Batched: every rollout observation is encoded once; anchors and negatives reuse those features (a
  negative *is* a rollout observation); positives are emitted, encoded and scored ``chunk_size`` anchors
  at a time and accumulated; by default a chunk is one encoder batch of positives (pixels: 8 anchors x 16
  = 128 stacks, 8 MB), which keeps the emitted images in the caches and memory bounded.

Random draws, in this order, all from ``rng``: the anchor subset (only with ``max_anchors``), all
negative indices ``(num_anchors, df_k)``, then the positives chunk by chunk.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from .df import DFAccumulator, DFResult, auto_batch_size, encode, eval_mode

__all__ = ["Rollout", "EvalResult", "collect_rollout", "rollout_df", "evaluate"]


@dataclass
class Rollout:
    """Observations of a finished eval rollout (anchors), step-major / env-minor."""

    obs: np.ndarray  # (M, *obs_shape), every obs returned by venv.step (resets excluded)
    clean_obs: np.ndarray  # (M, *clean_shape), the matching info["clean_obs"]
    returns: np.ndarray  # (E,) undiscounted return of each episode
    lengths: np.ndarray  # (E,) steps of each episode


@dataclass
class EvalResult:
    return_mean: float
    returns: np.ndarray  # (E,) per-episode undiscounted returns
    lengths: np.ndarray  # (E,) per-episode lengths (agent steps)
    df: DFResult | None  # None when compute_df=False
    num_anchors: int  # anchors used for the DF (0 without DF)
    extras: dict = field(default_factory=dict)

    def as_row(self, suffix: str = "") -> dict[str, float | None]:
        """``{return<suffix>, df<suffix>, pos<suffix>, neg<suffix>}``, e.g. suffix="_id" for eval.csv."""
        d = self.df
        return {
            f"return{suffix}": self.return_mean,
            f"df{suffix}": None if d is None else d.df,
            f"pos{suffix}": None if d is None else d.pos,
            f"neg{suffix}": None if d is None else d.neg,
        }


def collect_rollout(
    policy: Callable[[np.ndarray], Any],
    venv: Any,
    num_episodes: int | None = None,
    max_steps: int = 1_000_000,
    seed: int | None = None,
) -> Rollout:
    """Run ``num_episodes`` episodes (default ``venv.num_envs``: one per env) and keep the observations.

    More episodes than envs run several vector episodes; with fewer, only envs ``0..num_episodes-1`` of
    the last vector episode count. ``seed``: the first reset reseeds env i with seed + i (gym's
    ``reset(seed=...)``), so the episodes depend on ``seed`` alone, not on what the env ran before. An env
    that ends before the others (not expected: all envs truncate together) contributes no rewards or anchors
    after its end.
    """
    n = int(venv.num_envs)
    num_episodes = n if num_episodes is None else int(num_episodes)
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    obs_chunks, clean_chunks, returns, lengths = [], [], [], []
    remaining = num_episodes
    while remaining > 0:
        take = min(n, remaining)
        remaining -= take
        obs, _ = venv.reset() if seed is None else venv.reset(seed=seed)
        seed = None  # later vector episodes continue the reseeded streams
        alive = np.arange(n) < take
        ret = np.zeros(n, dtype=np.float64)
        length = np.zeros(n, dtype=np.int64)
        steps = 0
        while alive.any():
            if steps >= max_steps:
                raise RuntimeError(f"eval episode did not truncate within {max_steps} steps")
            actions = np.asarray(policy(obs))
            obs, rew, term, trunc, info = venv.step(actions)
            steps += 1
            ret += np.where(alive, np.asarray(rew, dtype=np.float64), 0.0)
            length += alive
            if alive.all():
                obs_chunks.append(np.array(obs, copy=True))
                clean_chunks.append(np.array(info["clean_obs"], copy=True))
            else:
                obs_chunks.append(np.asarray(obs)[alive])
                clean_chunks.append(np.asarray(info["clean_obs"])[alive])
            alive &= ~(np.asarray(term, dtype=bool) | np.asarray(trunc, dtype=bool))
        returns.append(ret[:take])
        lengths.append(length[:take])
    return Rollout(
        obs=np.concatenate(obs_chunks, 0),
        clean_obs=np.concatenate(clean_chunks, 0),
        returns=np.concatenate(returns),
        lengths=np.concatenate(lengths),
    )


#: feature elements of the negatives gathered at once (float32, then float64 in the distance): ~100 MB
NEG_CHUNK_ELEMENTS = 1 << 22


def _generator(rng) -> np.random.Generator:
    """``rng``: a numpy Generator, or an int seeding one (numpy's convention); checked before any rollout."""
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return np.random.default_rng(int(rng))
    raise ValueError(f"rng must be a numpy.random.Generator or a non-negative int seed, got {rng!r} "
                     "(e.g. np.random.default_rng(0))")


def rollout_df(
    encoder: Callable[[torch.Tensor], torch.Tensor],
    rollout: Rollout,
    venv: Any,
    rng: np.random.Generator | int,
    df_k: int = 16,
    max_anchors: int | None = None,
    chunk_size: int | None = None,
    batch_size: int | None = None,
    device: Any = None,
) -> tuple[DFResult, int]:
    """DF over a rollout's anchors (see module docstring); returns ``(DFResult, num_anchors)``.

    ``max_anchors``: score a uniform subset (without replacement) of that many anchors; negatives are
    still drawn from all rollout observations. Default None: all anchors, as the paper.
    """
    rng = _generator(rng)
    if df_k < 1:
        raise ValueError(f"df_k must be >= 1, got {df_k}")
    if chunk_size is None:  # one encoder batch of positives per chunk: emitted pixels stay in the caches
        chunk_size = max(1, (batch_size or auto_batch_size(rollout.obs.shape[1:])) // df_k)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    m = rollout.obs.shape[0]
    if m < 2:   # one observation would be its own only negative: DF = -1 for any encoder
        raise ValueError(f"the DF needs at least 2 rollout observations (the negatives are the rollout's "
                         f"observations), got {m}")
    if max_anchors is not None and max_anchors < 1:
        raise ValueError(f"max_anchors must be >= 1 or None, got {max_anchors}")
    if max_anchors is not None and max_anchors < m:
        anchor_idx = np.sort(rng.choice(m, size=int(max_anchors), replace=False))
    else:
        anchor_idx = np.arange(m)
    neg_idx = rng.integers(0, m, size=(anchor_idx.size, df_k))
    acc = DFAccumulator()
    with eval_mode(encoder), torch.no_grad():
        feats = encode(encoder, rollout.obs, batch_size, device)  # each rollout obs once
        dev = feats.device
        fa_all = feats[torch.from_numpy(anchor_idx).to(dev)]
        neg_t = torch.from_numpy(neg_idx).to(dev)
        step = max(1, NEG_CHUNK_ELEMENTS // (df_k * feats.shape[1]))  # the gathered (c, K, d) negatives stay small
        for s in range(0, anchor_idx.size, step):               # (a paper-sized eval is one chunk)
            acc.add_negatives(fa_all[s : s + step], feats[neg_t[s : s + step]])
        for s in range(0, anchor_idx.size, chunk_size):
            idx = anchor_idx[s : s + chunk_size]
            pos = venv.emit(rollout.clean_obs[idx], df_k, rng)  # (c, K, *obs_shape)
            if pos.shape[:2] != (idx.size, df_k) or tuple(pos.shape[2:]) != tuple(rollout.obs.shape[1:]):
                raise ValueError(
                    f"venv.emit returned shape {pos.shape}, "
                    f"expected {(idx.size, df_k, *rollout.obs.shape[1:])}"
                )
            fp = encode(encoder, pos.reshape(idx.size * df_k, *pos.shape[2:]), batch_size, device)
            acc.add_positives(fa_all[s : s + idx.size], fp.reshape(idx.size, df_k, -1))
    return acc.result(), int(anchor_idx.size)


def evaluate(
    policy: Callable[[np.ndarray], Any],
    encoder: Callable[[torch.Tensor], torch.Tensor] | None,
    venv: Any,
    rng: np.random.Generator | int,
    num_episodes: int | None = None,
    df_k: int = 16,
    compute_df: bool = True,
    max_anchors: int | None = None,
    device: Any = None,
    chunk_size: int | None = None,
    batch_size: int | None = None,
    seed: int | None = None,
) -> EvalResult:
    """Return and (optionally) DF of one eval vector env; see the module docstring for the protocol.

    ``device``: where the encoder runs; default None = the encoder's own parameter device.
    ``encoder`` may be None when ``compute_df=False``. ``seed``: see :func:`collect_rollout`.
    """
    if compute_df:   # checked before the episodes, not after them; without the DF nothing is drawn
        if encoder is None:
            raise ValueError("compute_df=True needs an encoder (e.g. agent.eval_encoder)")
        rng = _generator(rng)
        if df_k < 1:
            raise ValueError(f"df_k must be >= 1, got {df_k}")
    ro = collect_rollout(policy, venv, num_episodes, seed=seed)
    df, n_anchors = (None, 0)
    if compute_df:
        df, n_anchors = rollout_df(encoder, ro, venv, rng, df_k, max_anchors, chunk_size, batch_size, device)
    return EvalResult(
        return_mean=float(ro.returns.mean()),
        returns=ro.returns,
        lengths=ro.lengths,
        df=df,
        num_anchors=n_anchors,
    )
