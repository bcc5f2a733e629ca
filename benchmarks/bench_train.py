"""End-to-end training throughput, start-up time and evaluation cost (issue #4 speed figures).

    .venv/bin/python benchmarks/bench_train.py                 # all benchmarked agents, state + pixel SAC
    .venv/bin/python benchmarks/bench_train.py --agents sac,simsr --steps 8000
    .venv/bin/python benchmarks/bench_train.py --agents none --precision fp32,bf16   # pixel SAC only, both

State: cheetah/run, Gaussian m = 32, sigma = 1, action repeat 4, 10 envs, paper protocol (0.2 updates per
transition). Steady state = transitions/s over the train.csv rows after the warm-up burst. The reference
implementation measured on this machine: SAC 299 transitions/s, SimSR 193, MICo 186, DBC 177, DeepMDP 173,
DBC-normed 143, RAP 117; start-up 50-98 s; one evaluation with DF 20 s; pixel SAC 5.7 transitions/s.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

REFERENCE = {"sac": 299, "deepmdp": 173, "dbc": 177, "dbc-normed": 143, "mico": 186, "rap": 117, "simsr": 193}


def run(args: list[str], out: Path):
    from metricrl.training import build_config, parse_overrides
    from metricrl.training.trainer import Trainer

    cfg = build_config(parse_overrides([*args, f"out={out}", "quiet=true", "checkpoint_minutes=1000"]))
    import logging

    t0 = time.time()
    tr = Trainer(cfg)
    quiet = logging.getLogger("metricrl")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # run() builds again and logs its warnings once
    try:
        tr._build()
    finally:
        quiet.setLevel(level)
    startup = time.time() - t0
    tr.run()  # builds again (cheap: media and models are cached/small) and trains
    rows = list(csv.DictReader(open(out / "train.csv")))
    # steady state: rows whose window starts after the warm-up burst (which runs at step init_steps)
    steady = [float(r["steps_per_s"]) for prev, r in zip(rows, rows[1:]) if int(prev["step"]) >= cfg.init_steps]
    if not steady:
        raise SystemExit(f"bench_train: no train.csv row after the warm-up and burst in {out}; pass a larger --steps")
    ev = list(csv.DictReader(open(out / "eval.csv")))
    eval_s = float(ev[-1]["eval_seconds"]) if ev else float("nan")
    wall = float(rows[-1]["wall_time"])
    total_eval = sum(float(r["eval_seconds"]) for r in ev)
    return startup, sum(steady) / len(steady), eval_s, total_eval / max(wall, 1e-9)


def eval_share(eval_s: float, trans_per_s: float, every: int = 12_500) -> float:
    return 100 * eval_s / (eval_s + every / trans_per_s)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--agents", default="sac,deepmdp,dbc,dbc-normed,mico,rap,simsr")
    p.add_argument("--steps", type=int, default=12_000)
    p.add_argument("--pixel-steps", type=int, default=3_000)
    p.add_argument("--no-pixel", action="store_true")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: the runner's default)")
    p.add_argument("--fused", action="store_true",
                   help="agent.sequential_update=false (the opt-in fused update; default: the reference order)")
    p.add_argument("--precision", default="fp32",
                   help="pixel run precision(s), comma-separated: fp32, bf16 (precision=bf16: mixed-precision "
                        "pixel encoder)")
    a = p.parse_args()
    from metricrl.agents import get_preset

    agents = [x for x in a.agents.split(",") if x not in ("", "none")]
    try:
        for agent in agents:   # before any training: a typo must not cost the runs before it
            get_preset(agent)
    except ValueError as e:
        p.error(str(e))
    for name, steps, least in (("--steps", a.steps, 3000), ("--pixel-steps", a.pixel_steps, 1500)):
        if steps < least:   # warm-up (1,000 transitions) plus rows after the burst, or the figure is the warm-up's
            p.error(f"{name} {steps}: at least {least}, so that train.csv has rows after the warm-up and burst")
    print(f"{'agent':<12} {'obs':<7} {'startup s':>9} {'trans/s':>8} {'ref':>6} {'x ref':>6} {'eval s':>7} "
          f"{'eval %':>7}")
    with tempfile.TemporaryDirectory() as tmp:
        # a fresh folder per run: a repeated name must not resume (and re-read) the earlier run
        for i, agent in enumerate(agents):
            common = [f"agent={agent}", "task=cheetah/run", "obs=state", "distraction=gaussian",
                      f"steps={a.steps}", f"eval_every={a.steps}", f"log_every={a.steps // 6}",
                      f"threads={a.threads}"] + (["agent.sequential_update=false"] if a.fused else [])
            s, tps, ev, frac = run(common, Path(tmp) / f"{i}-{agent}")
            ref = REFERENCE.get(agent)   # the 7 benchmarked presets only: '-' for an ablation or a plugin
            ref_s, x_s = (f"{ref:>6}", f"{tps / ref:>6.2f}") if ref else (f"{'-':>6}", f"{'-':>6}")
            print(f"{agent:<12} {'state':<7} {s:>9.2f} {tps:>8.0f} {ref_s} {x_s} {ev:>7.2f} "
                  f"{eval_share(ev, tps):>6.1f}%", flush=True)
        for prec in [] if a.no_pixel else a.precision.split(","):
            # the steady state excludes the warm-up burst, so the pixel run shortens it (1,000 updates: ~7 min)
            common = ["agent=sac", "task=cheetah/run", "obs=pixels", "distraction=video", "init_updates=50",
                      f"steps={a.pixel_steps}", f"eval_every={a.pixel_steps}", f"log_every={a.pixel_steps // 3}",
                      f"threads={a.threads}", f"precision={prec}"]
            s, tps, ev, frac = run(common, Path(tmp) / f"pixel-{prec}")
            print(f"{'sac ' + prec:<12} {'pixels':<7} {s:>9.2f} {tps:>8.1f} {5.7:>6} {tps / 5.7:>6.2f} {ev:>7.2f} "
                  f"{eval_share(ev, tps):>6.1f}%", flush=True)
    print("eval s: one evaluation (10 ID episodes + DF; pixels also 10 OOD episodes + DF). eval %: its share of a")
    print("run's wall time at this speed, with the paper's cadence (one evaluation per 12,500 transitions).")
    print("In a full 2.5M-step run there are 200 evaluations (every 12,500 transitions at action repeat 4).")


if __name__ == "__main__":
    main()
