"""What this machine (or job) gives a run: its device, threads, memory and CPU features, and what to say when
building a run's envs or networks runs out of memory."""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

import torch

from metricrl.training.config import ConfigError

log = logging.getLogger("metricrl")


def pick_device(name: str) -> torch.device:
    """``device=``: "auto" is CUDA where there is one, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def cpu_has_bf16() -> bool:
    """The CPU computes bfloat16 natively (AVX512-BF16 or AMX); without, torch emulates it, slower than fp32."""
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # older torch: assume yes rather than warn wrongly
        return True


def cgroup_memory_limit(proc_cgroup: str = "/proc/self/cgroup", root: str = "/sys/fs/cgroup"
                        ) -> tuple[int, int] | None:
    """(limit, usage) bytes of the tightest memory limit on this process's cgroup path (v2 or v1), walking
    up its parents (a Slurm job's limit sits on the job's cgroup, not on the step's); None without one."""
    try:
        lines = Path(proc_cgroup).read_text().splitlines()
    except OSError:
        return None
    candidates = []
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        if controllers == "":  # v2 unified
            base, files = Path(root), ("memory.max", "memory.current")
        elif "memory" in controllers.split(","):
            base, files = Path(root) / "memory", ("memory.limit_in_bytes", "memory.usage_in_bytes")
        else:
            continue
        d = base / path.lstrip("/")
        chain = [d, *d.parents]
        candidates += [(c, files) for c in chain if c == base or base in c.parents]
    best = None
    for d, (limit_f, used_f) in candidates:
        try:
            limit = int((d / limit_f).read_text().strip())  # "max" (no limit) raises ValueError
            used = int((d / used_f).read_text().strip())
        except (OSError, ValueError):
            continue
        if limit < (1 << 60) and (best is None or limit < best[0]):  # v1 writes "unlimited" as ~2**63
            best = (limit, used)
    return best


def memory_limits() -> tuple[int | None, int | None]:
    """(total, available) bytes this process may use: the machine's (/proc/meminfo) capped by its cgroup's
    limit (a Slurm job's --mem, a container); None where unknown (not Linux)."""
    info = {}
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            key, _, rest = line.partition(":")
            info[key] = int(rest.split()[0]) * 1024
    except (OSError, ValueError, IndexError):
        return None, None
    total, avail = info.get("MemTotal"), info.get("MemAvailable")
    cg = cgroup_memory_limit()
    if cg is not None and (total is None or cg[0] < total):
        total = cg[0]
        free = max(0, cg[0] - cg[1])
        avail = free if avail is None else min(avail, free)
    return total, avail


def check_replay_memory(capacity: int, need: int) -> None:
    """The replay buffer fills up over hours: say now, not at an OOM kill, when it cannot fit (``need`` bytes
    once full)."""
    total, avail = memory_limits()
    per = need / max(1, capacity)
    if total is not None and need > total:
        fits = int(0.8 * total / per) // 1000 * 1000
        raise ConfigError(
            f"the replay buffer of {capacity:,} transitions needs {human_size(need)} of memory once full, more than "
            f"this machine's (or job's) limit of {human_size(total)}: pass replay_capacity={max(fits, 1000)} or "
            "less, or run where more memory is available (e.g. slurm.mem_gb=...)")
    if avail is not None and need + (1 << 30) > avail:
        log.warning("the replay buffer needs %s once full and %s of memory is available now: the run may "
                    "be killed for memory late; free memory or lower replay_capacity", human_size(need),
                    human_size(avail))


def human_size(n: float) -> str:
    """A size for a message: GB, or MB below 1 GB (a small disk's "0.0 GB" told nothing)."""
    return f"{n / 2**30:.1f} GB" if n >= 2**30 else f"{n / 2**20:.1f} MB"


def default_threads() -> int:
    """Small machines: torch gets at most 2 threads (tiny matmuls lose to thread hand-off beyond that)."""
    return max(1, min(2, os.cpu_count() or 1))


@contextlib.contextmanager
def out_of_memory(what: str, keys: str):
    """A MemoryError (numpy) or torch's "can't allocate memory" while building ``what``: a ConfigError naming
    the settings that size it, not a traceback."""
    try:
        yield
    except MemoryError as e:
        raise ConfigError(f"out of memory building {what} ({str(e).splitlines()[0] if str(e) else 'MemoryError'}): "
                          f"lower {keys}") from None
    except RuntimeError as e:
        if "alloc" not in str(e).lower():
            raise
        first = next((ln.strip() for ln in str(e).splitlines() if "alloc" in ln.lower()), str(e))
        raise ConfigError(f"out of memory building {what} ({first}): lower {keys}") from None
