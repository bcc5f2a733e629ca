"""Throughput of the distracting DMC envs (prints figures; not a test).

    python benchmarks/bench_envs.py [--task cheetah/run] [--steps 500]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _rate(fn, n):
    t = time.perf_counter()
    fn(n)
    return n / (time.perf_counter() - t)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="cheetah/run")
    ap.add_argument("--steps", type=int, default=500)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    from metricrl.envs import make, make_vector
    print(f"import metricrl.envs: {time.perf_counter() - t0:.2f} s")
    task, n = args.task, args.steps
    rng = np.random.default_rng(0)

    def single(env):
        env.reset()
        a = rng.uniform(-1, 1, (max(n, 20), env.action_dim))   # the standard-quality case runs >= 20 steps

        def run(k):
            for i in range(k):
                *_, trunc, _ = env.step(a[i])
                if trunc:
                    env.reset()
        return run

    def vec(venv):
        venv.reset()
        a = rng.uniform(-1, 1, (n, venv.num_envs, venv.action_dim))

        def run(k):
            for i in range(k):
                *_, trunc, _ = venv.step(a[i])
                if trunc.any():
                    venv.reset()
        return run

    for dist in ("none", "gaussian", "random_projection"):
        env = make(task, obs="state", distraction=dist, seed=0)
        print(f"single state env [{dist:17s}] : {_rate(single(env), n):8.0f} agent steps/s")
    for dist, q in (("none", "standard"), ("none", "fast"), ("video", "fast"), ("video_gray", "fast"),
                    ("images", "fast"), ("noise", "fast")):
        env = make(task, obs="pixels", distraction=dist, seed=0, render_quality=q)
        k = n if q == "fast" else max(20, n // 10)
        print(f"single pixel env [{dist:10s} {q:8s}]: {_rate(single(env), k):8.0f} agent steps/s")

    t = time.perf_counter()
    v = make_vector(task, obs="state", distraction="gaussian", seed=0, num_envs=10)
    print(f"start-up, 10 state envs         : {time.perf_counter() - t:.2f} s")
    print(f"10 state envs [gaussian]        : {10 * _rate(vec(v), n):8.0f} transitions/s")
    t = time.perf_counter()
    vp = make_vector(task, obs="pixels", distraction="video", seed=0, num_envs=10)
    print(f"start-up, 10 pixel envs (video) : {time.perf_counter() - t:.2f} s")
    print(f"10 pixel envs [video]           : {10 * _rate(vec(vp), n // 5):8.0f} transitions/s")

    e = make(task, obs="state", distraction="gaussian", seed=0)
    clean = rng.normal(size=(1250, e.state_dim)).astype(np.float32)
    t = time.perf_counter()
    out = e.emit(clean, 16, np.random.default_rng(0))
    dt = time.perf_counter() - t
    print(f"emit state  B=1250 k=16 {out.shape}: {dt * 1e3:7.1f} ms ({out.shape[0] * out.shape[1] / dt:,.0f} obs/s)")
    e = make(task, obs="state", distraction="random_projection", seed=0)
    t = time.perf_counter()
    out = e.emit(clean, 16, np.random.default_rng(0))
    dt = time.perf_counter() - t
    print(f"emit proj   B=1250 k=16 {out.shape}: {dt * 1e3:7.1f} ms ({out.shape[0] * out.shape[1] / dt:,.0f} obs/s)")
    obs, info = vp.reset()
    clean = np.concatenate([info["clean_obs"]] * 25)
    for dist in ("video", "images", "noise"):
        pe = make(task, obs="pixels", distraction=dist, seed=0)
        t = time.perf_counter()
        out = pe.emit(clean, 16, np.random.default_rng(0))
        dt = time.perf_counter() - t
        print(f"emit pixels [{dist:6s}] B=250 k=16 {out.shape}: {dt:6.2f} s "
              f"({out.shape[0] * out.shape[1] / dt:,.0f} obs/s)")


if __name__ == "__main__":
    main()
