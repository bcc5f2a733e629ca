"""Replay-buffer throughput / memory and denoising-factor scoring time.

    python benchmarks/bench_replay_eval.py [--quick] [--no-real-env]

Prints:
* replay add and sample throughput for state (56-dim, 10 envs, batch 128) and pixels (9x84x84 stacks
  rebuilt from single frames, 10 envs, batch 128), and bytes per pixel transition at 1M capacity;
* DF scoring time of one state evaluation (10 envs x 250 steps = 2,500 anchors, 16 positives and 16
  negatives each, MLP encoder 56->256->256->50) with metricrl's batched path, against a naive
  per-anchor Python loop (what the reference does: per anchor, emit its positives, draw its negatives,
  encode anchor / positives / negatives separately), timed in the same run; with and without the
  reference's per-draw ``multivariate_normal`` noise;
* optionally the full ``evaluate`` (rollout + DF) on the real cheetah/run state env.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from metricrl.evaluation import evaluate
from metricrl.evaluation.rollout import collect_rollout, rollout_df
from metricrl.training.replay import ReplayBuffer


def _timeit(fn, repeat=1):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


# ------------------------------------------------------------------------------------------ replay
def bench_replay(kind, steps, capacity, num_envs=10, batch=128, sample_iters=200):
    rng = np.random.default_rng(0)
    if kind == "state":
        obs_shape, k, dtype = (56,), 1, np.float32
        frame_shape = obs_shape
    else:
        obs_shape, k, dtype = (9, 84, 84), 3, np.uint8
        frame_shape = (3, 84, 84)
    buf = ReplayBuffer(capacity, num_envs, obs_shape, 6, frame_stack=k, obs_dtype=dtype, min_episode_len=125)
    # a pool of pre-made frames so the timing is the buffer's, not the data generation's
    if dtype == np.uint8:
        pool = rng.integers(0, 256, size=(64, num_envs, *frame_shape), dtype=np.uint8)
    else:
        pool = rng.standard_normal((64, num_envs, *frame_shape)).astype(np.float32)
    act = rng.uniform(-1, 1, (num_envs, 6)).astype(np.float32)
    rew = rng.uniform(0, 1, num_envs).astype(np.float32)

    def stack(frames):
        return frames[-1] if k == 1 else np.concatenate(frames, axis=1)

    ep_len = 250
    hist = []
    t_add = 0.0
    for s in range(steps):
        first = s % ep_len == 0
        if first:
            hist = [pool[s % 64]] * k
        obs = stack(hist[-k:])
        hist.append(pool[(s + 1) % 64])
        nxt = stack(hist[-k:])
        t0 = time.perf_counter()
        buf.add(obs, act, rew, nxt, first=first)
        t_add += time.perf_counter() - t0
    srng = np.random.default_rng(1)
    buf.sample(batch, srng)
    t0 = time.perf_counter()
    for _ in range(sample_iters):
        buf.sample(batch, srng)
    t_sample = time.perf_counter() - t0
    print(
        f"replay {kind:6s}: add {steps * num_envs / t_add:12,.0f} transitions/s "
        f"({t_add / steps * 1e6:7.1f} us per vector step of {num_envs})   "
        f"sample(batch={batch}) {sample_iters / t_sample:9,.0f} batches/s "
        f"({t_sample / sample_iters * 1e3:6.3f} ms)   len={len(buf):,}"
    )
    return buf


# ------------------------------------------------------------------------------------------ DF
class FakeStateVec:
    """56-dim state eval env: obs = [24 clean; 32 Gaussian noise], 250 steps, 10 envs."""

    def __init__(self, num_envs=10, T=250, clean=24, noise=32, seed=0):
        self.num_envs, self.T, self.c, self.m = num_envs, T, clean, noise
        self.obs_shape, self.clean_shape, self.action_dim = (clean + noise,), (clean,), 6
        self.rng = np.random.default_rng(seed)

    def _obs(self):
        clean = np.sin(self.t * 0.05 + np.arange(self.num_envs)[:, None] + np.arange(self.c))
        clean = clean.astype(np.float32)
        noise = self.rng.standard_normal((self.num_envs, self.m)).astype(np.float32)
        return np.concatenate([clean, noise], 1), clean

    def reset(self):
        self.t = 0
        o, c = self._obs()
        return o, {"clean_obs": c}

    def step(self, actions):
        self.t += 1
        o, c = self._obs()
        trunc = np.full(self.num_envs, self.t >= self.T)
        return o, np.ones(self.num_envs), np.zeros(self.num_envs, bool), trunc, {"clean_obs": c}

    def emit(self, clean, k, rng):
        noise = rng.standard_normal((clean.shape[0], k, self.m)).astype(np.float32)
        return np.concatenate([np.repeat(clean[:, None], k, 1), noise], 2)


def naive_df(encoder, ro, venv, rng, k=16, mvn=False):
    """Per-anchor Python loop as in the reference (§13.5): emit, draw, encode, score one anchor at a time."""
    m_noise = venv.m
    cov = np.eye(m_noise)
    n = ro.obs.shape[0]
    pos_sum = neg_sum = 0.0
    encoder.eval()
    with torch.no_grad():
        for i in range(n):
            clean = ro.clean_obs[i]
            if mvn:  # the reference draws each positive's noise with np.random.multivariate_normal
                noise = np.stack([rng.multivariate_normal(np.zeros(m_noise), cov) for _ in range(k)])
            else:
                noise = rng.standard_normal((k, m_noise))
            pos = np.concatenate([np.repeat(clean[None], k, 0), noise], 1).astype(np.float32)
            neg = ro.obs[rng.integers(0, n, size=k)]
            fa = encoder(torch.from_numpy(ro.obs[i : i + 1]))
            fp = encoder(torch.from_numpy(pos))
            fn = encoder(torch.from_numpy(neg))
            pos_sum += torch.linalg.vector_norm(fp - fa, dim=-1).mean().item()
            neg_sum += torch.linalg.vector_norm(fn - fa, dim=-1).mean().item()
    return (neg_sum - pos_sum) / (neg_sum + pos_sum)


def _mlp(n_in):
    return torch.nn.Sequential(
        torch.nn.Linear(n_in, 256), torch.nn.ReLU(),
        torch.nn.Linear(256, 256), torch.nn.ReLU(),
        torch.nn.Linear(256, 50),
    )


def bench_df(quick=False, real_env=True):
    torch.manual_seed(0)
    mlp = _mlp(56)
    venv = FakeStateVec()
    zero = lambda o: np.zeros((o.shape[0], 6), np.float32)  # noqa: E731
    ro = collect_rollout(zero, venv)
    n = ro.obs.shape[0]
    res = {}

    def fast():
        res["fast"] = rollout_df(mlp, ro, venv, np.random.default_rng(0))

    def naive(mvn=False):
        res["mvn" if mvn else "naive"] = naive_df(mlp, ro, venv, np.random.default_rng(0), mvn=mvn)

    t_fast = _timeit(fast, repeat=3)
    t_naive = _timeit(naive)
    print(f"DF state eval ({n} anchors x 16 pos + 16 neg, MLP 56-256-256-50, "
          f"CPU threads={torch.get_num_threads()}):")
    print(f"  metricrl batched rollout_df        {t_fast * 1e3:9.1f} ms   DF={res['fast'][0].df:+.4f}")
    print(f"  naive per-anchor loop              {t_naive * 1e3:9.1f} ms   DF={res['naive']:+.4f}   "
          f"ratio {t_naive / t_fast:6.1f}x")
    if not quick:
        t_mvn = _timeit(lambda: naive(mvn=True))
        print(f"  naive loop + multivariate_normal   {t_mvn * 1e3:9.1f} ms   DF={res['mvn']:+.4f}   "
              f"ratio {t_mvn / t_fast:6.1f}x  (the reference's noise draws)")
    if real_env:
        try:
            from metricrl.envs import make_vector
        except Exception as e:  # pragma: no cover
            print(f"  (real env skipped: {e})")
            return
        v = make_vector("cheetah/run", obs="state", distraction="gaussian", seed=0, num_envs=10, split="eval")
        enc = _mlp(v.obs_shape[0])
        pol = lambda o: np.zeros((o.shape[0], v.action_dim), np.float32)  # noqa: E731
        t0 = time.perf_counter()
        ro_real = collect_rollout(pol, v)
        t_roll = time.perf_counter() - t0
        t0 = time.perf_counter()
        d, na = rollout_df(enc, ro_real, v, np.random.default_rng(0))
        t_df = time.perf_counter() - t0
        t0 = time.perf_counter()
        full = evaluate(pol, enc, v, np.random.default_rng(0))
        t_eval = time.perf_counter() - t0
        print(f"  real cheetah/run state gaussian ({v.obs_shape[0]}-dim, {na} anchors): "
              f"rollout {t_roll:.2f} s, DF {t_df * 1e3:.0f} ms (incl. env emit), "
              f"evaluate() total {t_eval:.2f} s, DF={full.df.df:+.4f}")
        v.close()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true",
                    help="smaller replay runs, skip the multivariate_normal loop")
    ap.add_argument("--no-real-env", action="store_true")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--df-only", action="store_true", help="skip the replay part")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.df_only:
        bench_df(quick=args.quick, real_env=not args.no_real_env)
        return
    bench_replay("state", steps=3000 if args.quick else 20000, capacity=100_000)
    bench_replay("pixels", steps=300 if args.quick else 1500, capacity=10_000)
    px = ReplayBuffer.nbytes_for(1_000_000, 10, (9, 84, 84), 6, 3, np.uint8)
    st = ReplayBuffer.nbytes_for(1_000_000, 10, (56,), 6, 1, np.float32)
    print(f"memory at 1M transitions: pixels {px / 1e9:.2f} GB ({px / 1e6:,.0f} bytes per transition; "
          f"reference stacked storage 63.5 GB = 63,504 B), state {st / 1e9:.3f} GB")
    bench_df(quick=args.quick, real_env=not args.no_real_env)


if __name__ == "__main__":
    main()
