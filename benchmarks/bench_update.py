"""ms per gradient update for every benchmarked preset, state and pixel, with ratios to SAC.

    python benchmarks/bench_update.py                       # state + pixel
    python benchmarks/bench_update.py --no-pixel --state-iters 300
    python benchmarks/bench_update.py --fused               # opt-in sequential_update=False (one step stale)
    python benchmarks/bench_update.py --no-pixel --warm 1000  # steady state of a run (after 1,000 updates)
    python benchmarks/bench_update.py --no-state --precision fp32,bf16   # pixel: fp32 vs bf16 encoder, A/B

Setting: walker/walk, state obs 24 + 32 noise dims, |A| = 6, batch 128, action repeat 2; pixel 9x84x84, batch 128.
Timings: presets are timed round-robin in one process (so background load hits all alike); each figure is the
median over rounds of the mean wall-clock time of a block of consecutive updates, after warm-up.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time

import torch

from metricrl.agents import BENCHMARKED, Batch, get_preset, make_agent

PAPER_RATIO = {
    "state": {"sac": 1.0, "deepmdp": 1.42, "dbc": 1.76, "dbc-normed": 1.95, "mico": 1.39, "rap": 2.08, "simsr": 1.68},
    "pixel": {"sac": 1.0, "deepmdp": 1.44, "dbc": 2.03, "dbc-normed": 2.12, "mico": 1.53, "rap": 2.20, "simsr": 1.75},
}
# the reference implementation's CPU times (state, ms per update), measured on the 2-core CPU host of issue #3:
# a fixed figure, comparable only on that host and only with device=cpu
REFERENCE_MS = {"sac": 10.1, "deepmdp": 15.5, "dbc": 20.5, "dbc-normed": 21.7, "mico": 15.3, "rap": 28.4,
                "simsr": 20.1}


def _batch(pixel: bool, B: int, A: int, g: torch.Generator) -> Batch:
    if pixel:
        obs = torch.randint(0, 256, (B, 9, 84, 84), generator=g, dtype=torch.uint8)
        nxt = torch.randint(0, 256, (B, 9, 84, 84), generator=g, dtype=torch.uint8)
    else:
        obs, nxt = torch.randn(B, 56, generator=g), torch.randn(B, 56, generator=g)
    return Batch(obs, torch.rand(B, A, generator=g) * 2 - 1, torch.rand(B, generator=g) * 2, nxt)


def make_bench_agent(name: str, pixel: bool, batch_size: int, sequential: bool, precision: str = "fp32",
                     device: str = "cpu"):
    torch.manual_seed(0)
    spec = get_preset(name).replace(sequential_update=sequential)
    agent = make_agent(spec, (9, 84, 84) if pixel else (56,), 6, action_repeat=2, precision=precision,
                       device=device)
    g = torch.Generator().manual_seed(0)
    batches = [_batch(pixel, batch_size, 6, g) for _ in range(2)]
    return agent, [Batch(*(t.to(device) for t in b)) for b in batches]


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_presets(names, pixel: bool, iters: int, rounds: int, batch_size: int, sequential: bool,
                 warm: int | None = None, precisions=("fp32",), device: str = "cpu") -> dict:
    """Round-robin over presets (so that load from other processes hits all of them alike); per preset the
    median over rounds of the mean time of ``iters`` consecutive updates, after ``warm`` untimed updates.
    Keys: (preset name, precision)."""
    agents = {(n, p): make_bench_agent(n, pixel, batch_size, sequential, p, device)
              for n in names for p in precisions}
    for agent, batches in agents.values():                 # warm-up
        for i in range(warm if warm is not None else 1 if pixel else 10):
            agent.update(batches[i % 2])
    times = {n: [] for n in agents}
    for _ in range(rounds):
        for n, (agent, batches) in agents.items():
            _sync(device)
            t0 = time.perf_counter()
            for i in range(iters):
                agent.update(batches[i % 2])
            _sync(device)
            times[n].append((time.perf_counter() - t0) / iters * 1e3)
    return {n: statistics.median(t) for n, t in times.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--state-iters", type=int, default=20, help="updates per timed block (state)")
    ap.add_argument("--state-rounds", type=int, default=15)
    ap.add_argument("--pixel-iters", type=int, default=1, help="updates per timed block (pixel)")
    ap.add_argument("--pixel-rounds", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    ap.add_argument("--no-pixel", action="store_true")
    ap.add_argument("--no-state", action="store_true")
    ap.add_argument("--fused", action="store_true",
                    help="sequential_update=False (opt-in fused update; default: the reference order)")
    ap.add_argument("--presets", nargs="*", default=list(BENCHMARKED))
    ap.add_argument("--warm", type=int, default=None,
                    help="untimed updates per preset before timing (default 10 state, 1 pixel); ~1000 shows the "
                         "steady state of a run, where Adam moments reach the denormal range")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (GPU timings; the paper's ratios are GPU ones)")
    ap.add_argument("--precision", default="fp32",
                    help="pixel encoder precision(s), comma-separated: fp32, bf16 (state always runs fp32)")
    ap.add_argument("--no-flush-denormal", action="store_true",
                    help="keep float32 denormals (the runner flushes them: flush_denormal=true)")
    ap.add_argument("--csv", default=None,
                    help="also write method,obs,precision,ms rows here (`metricrl report --update-times FILE` "
                         "turns them into tab:model_update_time)")
    args = ap.parse_args(argv)
    torch.set_flush_denormal(not args.no_flush_denormal)  # before the first parallel op, like the runner
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available")
    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    if "bf16" in args.precision.split(",") and dev == "cpu":
        from metricrl.training.host import cpu_has_bf16

        if not cpu_has_bf16():
            print("warning: this CPU has no AVX512-BF16 / AMX: bfloat16 convolutions are emulated and slower than "
                  "fp32 here (the bf16 rows measure the emulation)")
    print(f"torch {torch.__version__}, device={dev}, threads={torch.get_num_threads()}, batch={args.batch_size}, "
          f"sequential_update={not args.fused}, flush_denormal={not args.no_flush_denormal}")
    rows: list[tuple] = []
    for mode in ("state", "pixel"):
        if (mode == "pixel" and args.no_pixel) or (mode == "state" and args.no_state):
            continue
        pixel = mode == "pixel"
        iters = args.pixel_iters if pixel else args.state_iters
        rounds = args.pixel_rounds if pixel else args.state_rounds
        precisions = args.precision.split(",") if pixel else ["fp32"]
        res = time_presets(args.presets, pixel, iters, rounds, args.batch_size, not args.fused, args.warm,
                           precisions, args.device)
        rows += [(name, "pixels" if pixel else "state", p, ms) for (name, p), ms in res.items()]
        for prec in precisions:
            sub = {name: ms for (name, p), ms in res.items() if p == prec}
            sac = sub.get("sac")
            print(f"\n{mode} ({'9x84x84' if pixel else 'obs 56'}, |A|=6, batch {args.batch_size}"
                  f"{', precision ' + prec if pixel else ''})")
            hdr = f"{'preset':<12}{'ms/update':>10}{'ratio':>8}{'paper':>8}"
            cpu_ref = not pixel and args.device == "cpu"   # REFERENCE_MS are CPU times: no ratio to GPU ms
            if cpu_ref:
                hdr += f"{'ref ms':>9}{'ours/ref':>9}"
            elif len(precisions) > 1 and prec != precisions[0]:
                hdr += f"{'vs ' + precisions[0]:>9}"
            print(hdr)
            for name, ms in sub.items():
                ratio = ms / sac if sac else float("nan")
                line = f"{name:<12}{ms:>10.2f}{ratio:>8.2f}{PAPER_RATIO[mode].get(name, float('nan')):>8.2f}"
                if cpu_ref and name in REFERENCE_MS:
                    line += f"{REFERENCE_MS[name]:>9.1f}{ms / REFERENCE_MS[name]:>9.2f}"
                elif pixel and len(precisions) > 1 and prec != precisions[0]:
                    line += f"{ms / res[(name, precisions[0])]:>9.2f}"
                print(line)
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["method", "obs", "precision", "ms"])
            w.writerows((n, o, p, f"{ms:.4f}") for n, o, p, ms in rows)
        print(f"\nwrote {args.csv}: metricrl report <runs> --update-times {args.csv}")


if __name__ == "__main__":
    main()
