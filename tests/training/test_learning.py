"""Learning sanity: SAC learns a state task with IID Gaussian distraction within a small budget.

Measured here (cartpole/balance, Gaussian m = 32, sigma = 1, action repeat 4, 10 envs):
- a uniform random policy returns 284-293 per episode (mean of 10 episodes, 3 trials; best episode 378);
- SAC with one torch thread (as the test runs it), ID return at 20,000 transitions: seed 1 920, seed 2 864,
  seed 3 774 (87-91 s each on 2 idle cores; 2026-12-25).
The threshold 550 is far above anything the random policy reached and well below SAC's measured returns.
One thread: the test shares the cores with another pytest worker. With two threads and two busy processes
beside it the run took over 600 s (pytest-timeout) instead of about 65 s; with one thread, 138 s.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

from metricrl.envs import make_vector
from metricrl.training import build_config, parse_overrides
from metricrl.training.trainer import train

RANDOM_MAX = 400.0
THRESHOLD = 550.0


def test_random_policy_baseline_is_low():
    venv = make_vector("cartpole/balance", obs="state", distraction="gaussian", seed=123, num_envs=10)
    rng = np.random.default_rng(0)
    venv.reset()
    ret = np.zeros(10)
    while True:
        _, r, _, trunc, _ = venv.step(rng.uniform(-1, 1, (10, venv.action_dim)))
        ret += r
        if trunc.any():
            break
    assert ret.mean() < RANDOM_MAX < THRESHOLD


@pytest.mark.slow
def test_sac_learns_cartpole_balance_with_noise(tmp_path):
    cfg = build_config(parse_overrides([
        "agent=sac", "task=cartpole/balance", "obs=state", "distraction=gaussian", "noise_dim=32",
        "noise_std=1.0", "seed=1", "steps=20000", "eval_every=5000", "quiet=true", "threads=1", f"out={tmp_path}"]))
    train(cfg)
    rows = list(csv.DictReader(open(tmp_path / "eval.csv")))
    final = float(rows[-1]["return_id"])
    assert final > THRESHOLD, f"SAC returned {final:.1f} after 20k transitions (random policy < {RANDOM_MAX})"
