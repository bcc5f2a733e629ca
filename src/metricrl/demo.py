"""The README's main job: a short study on the offline default, then a report.

SAC and SimSR on a state task with IID Gaussian distraction (m = 32, sigma = 1), three seeds each, a small
budget; then `metricrl report` writes learning curves of return and DF (PNG) and a markdown table.
Finishes in 5 to 11 minutes on a 2-core machine (two hosts measured); every run checkpoints, so an interrupted demo resumes.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

DEFAULTS = dict(task="cartpole/balance", steps=20_000, seeds="1,2,3", agents="sac,simsr", out="demo_out")
PER_RUN = {"agent": "agents", "seed": "seeds"}  # train keys the demo sets for each run from its own lists


def main(argv: list[str] | None = None) -> int:
    from metricrl.training.config import ConfigError, build_config, parse_overrides
    from metricrl.training.trainer import DiskFullError, DivergenceError, Preempted, train

    opts = dict(DEFAULTS)
    extra = []
    for arg in argv or []:
        key, _, value = arg.partition("=")
        if key in opts:
            opts[key] = value
        elif key in PER_RUN:  # it would override every run's own: runs/sac/seed_1 training dbc, or seed 1 thrice
            print(f"metricrl demo: {key}= is set per run by the demo; pass {PER_RUN[key]}= (a comma-separated "
                  "list) instead", file=sys.stderr)
            return 2
        else:
            extra.append(arg)
    out = Path(opts["out"])
    run_dirs = []
    t0 = time.time()
    for agent in str(opts["agents"]).split(","):
        for seed in str(opts["seeds"]).split(","):
            run_dir = out / "runs" / agent / f"seed_{seed}"
            given = {a.split("=", 1)[0].strip().lstrip("+") for a in extra}  # the user's keys win, silently
            defaults = [d for d in ("obs=state", "distraction=gaussian", "eval_every=2500", "quiet=true")
                        if d.split("=", 1)[0] not in given]
            args = [f"agent={agent}", f"task={opts['task']}", f"seed={seed}", f"steps={opts['steps']}",
                    f"out={run_dir}", *defaults, *extra]
            try:
                cfg = build_config(parse_overrides(args))
            except ConfigError as e:
                print(f"metricrl demo: {e}", file=sys.stderr)
                return 2
            setting = (f"gaussian m={cfg.noise_dim}, sigma={cfg.noise_std:g}" if cfg.distraction == "gaussian"
                       else cfg.distraction)  # what the runs get, overrides included
            print(f"[demo] training {agent} seed {seed} on {cfg.task} ({cfg.obs}, {setting}), "
                  f"{cfg.steps} transitions -> {run_dir}", flush=True)
            t = time.time()
            try:
                train(cfg)
            except (Preempted, KeyboardInterrupt):
                print("[demo] interrupted; rerun the same command to continue (finished runs are kept, the "
                      "stopped one resumes from its checkpoint)", file=sys.stderr)
                return 130
            except (DiskFullError, DivergenceError, ConfigError) as e:  # e.g. a full disk: say so, no traceback
                print(f"metricrl demo: {e}", file=sys.stderr)
                return 1
            print(f"[demo]   done in {time.time() - t:.0f}s", flush=True)
            run_dirs.append(str(run_dir))
    from metricrl.experiments.report import main_report

    report_dir = out / "report"
    rc = main_report([*run_dirs, "--out", str(report_dir), "--quiet"])
    print(f"[demo] finished in {time.time() - t0:.0f}s; report in {report_dir} (open {report_dir}/report.md)")
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
