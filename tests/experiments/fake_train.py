"""A stand-in for `python -m metricrl train key=value ... out=DIR` (tests only).

Writes config.yaml, eval.csv, train.csv and summary.json like the real trainer, with values that are
a deterministic function of the config, so aggregation results are known:

    return_id(step) = base + 100 * step / budget,  base = 10 * seed + AGENT_BASE[agent] + TASK_BASE(task)
    return_ood = return_id - 50 for image/video distractions (empty otherwise)
    df_id = 0.5 + 0.01 * seed (empty for distraction=none); df_ood = df_id - 0.1 when OOD exists

Knobs (extra keys the real trainer does not have): fake_fail=true (exit 1 after writing half of the
eval points, summary status "failed"), fake_kill=true (write summary status "running", as the real
trainer does at each checkpoint, then SIGKILL itself), fake_sleep=SECONDS, fake_noise=SCALE (realistic-looking runs:
a per-run offset, a saturating curve and per-point noise, all seeded by the config; default 0 = the
exact formulas above). The same knobs as environment variables, for callers that check every key (the demo):
FAKE_TRAIN_SLEEP=SECONDS, FAKE_TRAIN_FAIL=<agent> (that agent's runs fail). Re-running on a dir with a partial run
appends to resumes.txt (the real trainer resumes from its checkpoint).
"""

from __future__ import annotations

import csv
import hashlib
import math
import os
import random
import signal
import json
import sys
import time
from pathlib import Path

import yaml

AGENT_BASE = {"sac": 100, "deepmdp": 200, "dbc": 300, "dbc-normed": 400, "mico": 500, "rap": 600, "simsr": 700}
COLUMNS = ["step", "frames", "grad_steps", "wall_time", "return_id", "return_ood", "df_id", "df_ood",
           "pos_id", "neg_id", "pos_ood", "neg_ood"]


def parse(v: str):
    try:
        return yaml.safe_load(v)
    except yaml.YAMLError:
        return v


def task_base(task: str) -> int:
    return sum(map(ord, task)) % 50


def main(argv: list[str]) -> int:
    if argv and argv[0] == "train":
        argv = argv[1:]
    cfg: dict = {"agent": "sac", "task": "cheetah/run", "obs": "state", "distraction": "none", "seed": 1,
                 "steps": 1000, "eval_every": None}
    agent_fields: dict = {}
    for item in argv:
        k, v = item.split("=", 1)
        if k.startswith("agent."):
            agent_fields[k[6:]] = parse(v)
        else:
            cfg[k] = parse(v) if k not in ("task", "agent", "out") else v
    out = Path(cfg.pop("out"))
    out.mkdir(parents=True, exist_ok=True)
    budget = int(cfg["steps"])
    every = int(cfg.get("eval_every") or max(1, budget // 10))
    name = str(cfg["agent"])
    cfg["agent"] = {"name": name, "feature_dim": 50, **agent_fields}
    if (out / "config.yaml").exists() and not (out / "summary.json").exists():
        with open(out / "resumes.txt", "a") as f:
            f.write("resumed\n")
    prev = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None
    if prev and prev.get("status") != "finished":
        with open(out / "resumes.txt", "a") as f:
            f.write("resumed\n")
    (out / "config.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    print(f"fake train {name} {cfg['task']} seed={cfg['seed']} -> {out}", flush=True)
    time.sleep(float(cfg.get("fake_sleep") or os.environ.get("FAKE_TRAIN_SLEEP") or 0))
    if cfg.get("fake_kill"):
        (out / "summary.json").write_text(json.dumps({"status": "running", "step": 0}))
        os.kill(os.getpid(), signal.SIGKILL)
    seed = int(cfg["seed"])
    base = 10 * seed + AGENT_BASE.get(name.removesuffix("-ln"), 50) + task_base(str(cfg["task"]))
    has_ood = str(cfg["distraction"]).startswith(("images", "video"))
    has_df = cfg["distraction"] != "none"
    steps = list(range(every, budget + 1, every))
    fail = bool(cfg.get("fake_fail")) or os.environ.get("FAKE_TRAIN_FAIL") == name
    if fail:
        steps = steps[: len(steps) // 2]
    noise = float(cfg.get("fake_noise") or 0)
    rng = random.Random(hashlib.sha256(repr(sorted(map(str, cfg.items()))).encode()).hexdigest())
    offset = rng.gauss(0, 1) * noise
    rows = []
    for i, step in enumerate(steps):
        r = base + 100.0 * step / budget
        df = 0.5 + 0.01 * seed
        if noise:
            r = (base + offset) * (1 - math.exp(-4 * step / budget)) + rng.gauss(0, 0.2) * noise
            df = min(1.0, max(0.0, df + 0.1 * rng.gauss(0, 1) * noise / 100))
        rows.append({
            "step": step, "frames": step * 4, "grad_steps": step // 5, "wall_time": 0.1 * i,
            "return_id": r, "return_ood": r - 50 if has_ood else "",
            "df_id": df if has_df else "", "df_ood": df - 0.1 if has_ood else "",
            "pos_id": 1.0 if has_df else "", "neg_id": 3.0 if has_df else "",
            "pos_ood": 1.0 if has_ood else "", "neg_ood": 3.0 if has_ood else "",
        })
    with open(out / "eval.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    with open(out / "train.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "critic_loss", "actor_loss"])
        for s in steps:
            w.writerow([s, 1.0 / s, -1.0])
    last = rows[-1] if rows else {}
    lo, hi = (1_950_000, 2_050_000) if budget >= 2_050_000 else (0.95 * budget, budget)
    summary = {"status": "failed" if fail else "finished", "step": steps[-1] if steps else 0,
               "budget": budget, "window": [lo, hi],
               **{k: last.get(k) for k in ("return_id", "return_ood", "df_id", "df_ood")},
               "fake_cwd": str(Path.cwd()),  # where relative paths (media_dir=clips) were read from
               "fake_plugins": os.environ.get("METRICRL_PLUGINS")}
    (out / "summary.json").write_text(json.dumps(summary))
    return 1 if fail else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
