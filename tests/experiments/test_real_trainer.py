"""A tiny sweep (2 runs) through the real `python -m metricrl train`, then a report on it."""

import sys

import pandas as pd
import pytest

from metricrl.experiments.launch import launch_sweep, run_state
from metricrl.experiments.report import main_report
from metricrl.experiments.sweeps import load_sweep

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]

SWEEP = """
base: {obs: state, distraction: gaussian, noise_dim: 4, task: cartpole/balance, steps: 400, num_envs: 2,
       init_steps: 100, init_updates: 10, max_episode_steps: 50, eval_every: 200, eval_episodes: 2,
       batch_size: 32, quiet: true}
grid:
  agent: [sac, simsr]
seeds: [1]
"""


def test_real_tiny_sweep(tmp_path):
    pytest.importorskip("metricrl.training.trainer")
    f = tmp_path / "real.yaml"
    f.write_text(SWEEP)
    root = tmp_path / "runs"
    runs = load_sweep(str(f)).runs(root)
    s = launch_sweep(runs, "real", root, "local", train_cmd=[sys.executable, "-m", "metricrl", "train"],
                     jobs=2, timeout=200, progress=False)
    assert s["done"] == 2, [(r.run_dir / "run.log").read_text()[-2000:] for r in runs]
    for r in runs:
        assert run_state(r.run_dir) == "finished"
        for name in ("config.yaml", "eval.csv", "train.csv", "summary.json"):
            assert (r.run_dir / name).is_file()
    again = launch_sweep(runs, "real", root, "local", train_cmd=[sys.executable, "-m", "metricrl", "train"],
                         jobs=2, timeout=200, progress=False)
    assert again["launched"] == 0 and again["skipped"] == 2
    out = tmp_path / "rep"
    assert main_report([str(root), "--out", str(out), "--no-figures"]) == 0
    pt = pd.read_csv(out / "per_task.csv")
    assert set(pt.method) == {"sac", "simsr"} and {"return_id", "df_id"} <= set(pt.metric)
