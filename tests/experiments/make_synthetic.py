"""A realistic synthetic set of runs for looking at a report (not a test; tests import ``make``).

    python tests/experiments/make_synthetic.py ROOT        # then: metricrl report ROOT --out REPORT

4 state tasks x 7 methods x 3 noise settings x 4 seeds (+ LN variants of 2 methods, 2 pixel video
settings with OOD returns, one failed run and one run still "running"), written by the fake trainer
with ``fake_noise`` so that seeds differ and CIs are not degenerate.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from metricrl.experiments.launch import launch_sweep
from metricrl.experiments.sweeps import load_sweep

HERE = Path(__file__).parent
SWEEP = """
description: synthetic report check
base: {obs: state, distraction: gaussian, noise_dim: 32, steps: 20000, eval_every: 2000, fake_noise: 60}
grid:
  task: [cartpole/balance, walker/walk, cheetah/run, hopper/hop]
  noise_std: [0.2, 1, 4]
  agent: ["@methods", sac-ln, simsr-ln]
seeds: "1-4"
include:
  - {obs: pixels, distraction: video, task: walker/walk, agent: sac, seeds: [1, 2, 3]}
  - {obs: pixels, distraction: video, task: walker/walk, agent: simsr, seeds: [1, 2, 3]}
  - {obs: pixels, distraction: video, task: cheetah/run, agent: sac, seeds: [1, 2, 3]}
  - {obs: pixels, distraction: video, task: cheetah/run, agent: simsr, seeds: [1, 2]}
  - {obs: pixels, distraction: video, task: cheetah/run, agent: simsr, seeds: [3], fake_fail: true}
"""


def make(root: str | Path, jobs: int = 2) -> Path:
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    f = root / "synthetic.yaml"
    f.write_text(SWEEP)
    runs = load_sweep(str(f)).runs(root / "runs")
    launch_sweep(runs, "synthetic", root / "runs", "local", train_cmd=[sys.executable, str(HERE / "fake_train.py")],
                 jobs=jobs, progress=False)
    # one run still going: drop its summary's status
    last = runs[0].run_dir
    summary = json.loads((Path(last) / "summary.json").read_text())
    summary["status"] = "running"
    (Path(last) / "summary.json").write_text(json.dumps(summary))
    return root / "runs"


if __name__ == "__main__":
    print(make(sys.argv[1]))
