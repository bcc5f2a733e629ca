#!/usr/bin/env bash
# GPU check of the agents (issue #3), for a machine with CUDA and PyTorch (no dm_control needed):
# every benchmarked preset runs updates on the GPU with finite terms (state, pixel fp32, pixel bf16), then the
# update-time table with ratios to SAC (the paper's ratios were measured on an L40S). ~3-5 min on an H100.
#   bash benchmarks/gpu_check.sh            # from the repository root
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH=src${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
PY=${PYTHON:-python3}
"$PY" - <<'PYEOF'
import torch
from metricrl.agents import BENCHMARKED
import sys; sys.path.insert(0, "benchmarks")
from bench_update import make_bench_agent
assert torch.cuda.is_available(), "no CUDA device"
print("device:", torch.cuda.get_device_name(), "torch", torch.__version__)
for pixel, prec in ((False, "fp32"), (True, "fp32"), (True, "bf16")):
    for name in BENCHMARKED:
        agent, batches = make_bench_agent(name, pixel, 128, True, prec, "cuda")
        for i in range(3):
            terms = agent.update(batches[i % 2])
        bad = [k for k, v in terms.items() if not torch.isfinite(v).all()]
        assert not bad and all(v.device.type == "cuda" for v in terms.values()), (name, bad)
        a = agent.act(batches[0].obs[:4])
        assert a.shape == (4, 6) and abs(a).max() <= 1
    print(f"ok: {'pixel' if pixel else 'state'} {prec}: {len(BENCHMARKED)} presets update and act on cuda")
PYEOF
"$PY" benchmarks/bench_update.py --device cuda --state-iters 50 --state-rounds 7 --pixel-iters 10 \
    --pixel-rounds 5 --warm 20 --precision fp32,bf16
