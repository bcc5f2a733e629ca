"""The ``slurm.*`` and ``ray.*`` options of a sweep, checked before anything is launched, and the memory a run
needs (Slurm's ``mem_gb``)."""

from __future__ import annotations

import functools
import math
import os
import re
from typing import Any, Sequence

from metricrl.experiments.sweeps import Run, parse_bool
from metricrl.experiments.launch.runs import LaunchError


def _parse_time(value: Any) -> int:
    """Minutes (rounded up) from a Slurm time: ``90`` (minutes), ``"90:30"`` (minutes:seconds), ``"01:30:00"``,
    ``"2-12"`` (days-hours), ``"1-00:30"``, ``"1-00:00:00"``; raises LaunchError for anything else or <= 0 (0
    means no limit to Slurm: pass a real one)."""
    text = str(value).strip()
    m = re.fullmatch(r"(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?", text)
    if not m:
        raise LaunchError(f"slurm.time={value!r}: expected minutes (90), MM:SS, HH:MM:SS, D-HH, D-HH:MM or "
                          "D-HH:MM:SS, as sbatch --time takes")
    days, a, b, c = (None if g is None else int(g) for g in m.groups())
    if days is None:
        seconds = (a * 60 if b is None else a * 60 + b if c is None else a * 3600 + b * 60 + c)
    else:
        seconds = days * 86400 + a * 3600 + (b or 0) * 60 + (c or 0)
    if seconds <= 0:
        raise LaunchError(f"slurm.time={value!r}: the time limit must be positive (0 is no limit to Slurm)")
    return -(-seconds // 60)


def _strict_bool(key: str, value: Any) -> bool:
    if (out := parse_bool(value)) is None:
        raise LaunchError(f"{key}={value!r}: expected true or false")
    return out


def _number(key: str, value: Any, kind=int, minimum: float = 0):
    try:
        out = kind(str(value).strip())
    except ValueError:
        out = None
    if out is None or not math.isfinite(out) or out < minimum:
        what = "an integer" if kind is int else "a number"
        raise LaunchError(f"{key}={value!r}: expected {what} >= {minimum:g}")
    return out


#: slurm.<key> options metricrl reads (any other key goes to sbatch as --key=value)
SLURM_OPTIONS = ("time", "mem_gb", "gpus", "cpus", "partition", "account", "qos", "constraint", "comment",
                 "array_parallelism", "max_array_size", "max_num_timeout", "cluster", "folder", "wait", "name")


RAY_OPTIONS = ("address", "num_cpus", "num_cpus_per_run", "num_gpus_per_run", "keep")


def slurm_options(options: dict | None, threads: int = 1) -> dict[str, Any]:
    """The ``slurm.*`` options checked and typed (LaunchError naming the bad one), without submitting anything:
    a dry run and the sweep's pre-check refuse what a launch would. Keys: timeout_min, mem ("auto" or GB),
    gpus, cpus, array_parallelism, max_array_size, max_num_timeout, cluster (None = slurm, needs sbatch),
    folder, wait, name, slurm (partition/account/... as submitit's slurm_* parameters), extra (other keys:
    sbatch's own options)."""
    opts = dict(options or {})
    out: dict[str, Any] = {"folder": opts.pop("folder", None), "name": str(opts.pop("name", "metricrl"))}
    cluster = opts.pop("cluster", None)
    if cluster is not None and str(cluster) not in ("slurm", "local", "debug"):
        raise LaunchError(f"slurm.cluster={cluster!r}: choose slurm, local (submitit runs the jobs on this machine) "
                          "or debug (in this process)")
    out["cluster"] = None if cluster is None else str(cluster)
    out["timeout_min"] = _parse_time(opts.pop("time", "24:00:00"))
    mem = str(opts.pop("mem_gb", "auto")).strip().lower()
    out["mem"] = "auto" if mem == "auto" else _number("slurm.mem_gb", mem, float, 0.001)
    out["gpus"] = _number("slurm.gpus", opts.pop("gpus", 0), int, 0)
    out["cpus"] = _number("slurm.cpus", opts.pop("cpus", threads), int, 1)
    out["array_parallelism"] = _number("slurm.array_parallelism", opts.pop("array_parallelism", 256), int, 1)
    out["max_array_size"] = _number("slurm.max_array_size", opts.pop("max_array_size", 1000), int, 1)
    out["max_num_timeout"] = _number("slurm.max_num_timeout", opts.pop("max_num_timeout", 10), int, 0)
    out["wait"] = _strict_bool("slurm.wait", opts.pop("wait", True))
    out["slurm"] = {f"slurm_{k}": opts.pop(k) for k in ("partition", "account", "qos", "constraint", "comment")
                    if k in opts}
    out["extra"] = opts
    return out


def ray_options(options: dict | None, threads: int = 1) -> dict[str, Any]:
    """The ``ray.*`` options checked and typed; an unknown key is an error (a typo would be dropped silently)."""
    opts = dict(options or {})
    unknown = sorted(set(opts) - set(RAY_OPTIONS))
    if unknown:
        import difflib

        hints = [f"{k} (did you mean {close[0]}?)" if (close := difflib.get_close_matches(k, RAY_OPTIONS, 1))
                 else k for k in unknown]
        raise LaunchError(f"unknown ray option(s): {', '.join('ray.' + h for h in hints)}; launcher=ray takes "
                          f"{', '.join('ray.' + k for k in RAY_OPTIONS)}")
    return {"address": opts.get("address") or None,
            "num_cpus": _number("ray.num_cpus", opts.get("num_cpus", os.cpu_count() or 1), int, 1),
            "num_cpus_per_run": _number("ray.num_cpus_per_run", opts.get("num_cpus_per_run", threads), float, 0.01),
            "num_gpus_per_run": _number("ray.num_gpus_per_run", opts.get("num_gpus_per_run", 0), float, 0),
            "keep": _strict_bool("ray.keep", opts.get("keep", "false"))}


def check_launcher_options(launcher: str, options: dict | None, threads: int = 1,
                           runs: Sequence[Run] | None = None) -> None:
    """What a launch of ``launcher`` with these options would refuse, refused now (for dry runs and the sweep's
    pre-check): bad values, unknown ray keys, local.* keys, a slurm.mem_gb too small for a run's buffer."""
    if launcher == "slurm":
        opts = slurm_options(options, threads)
        if runs and opts["mem"] != "auto":
            _check_memory(runs, opts["mem"])
    elif launcher == "ray":
        opts = ray_options(options, threads)
        if not opts["address"] and opts["num_cpus_per_run"] > opts["num_cpus"]:
            raise LaunchError(_ray_too_big("CPU", opts["num_cpus_per_run"], opts["num_cpus"], local=True))
    elif options:
        raise LaunchError(f"launcher={launcher} takes no {launcher}.* options, got "
                          f"{', '.join(f'{launcher}.{k}' for k in options)}")


def _ray_too_big(kind: str, need: float, have: float, local: bool) -> str:
    key = "num_cpus_per_run" if kind == "CPU" else "num_gpus_per_run"
    fix = (f"lower ray.{key} (default: threads) or raise ray.num_cpus" if kind == "CPU" and local
           else f"lower ray.{key}" + ("" if local else ", or add such a node to the cluster"))
    where = "the local Ray cluster" if local else "the Ray cluster"
    return (f"each run asks Ray for {need:g} {kind}(s) (ray.{key}) but {where} has {have:g}: "
            f"{'no run would ever start' if local else 'the runs wait until the cluster has such a node'}; {fix}")


#: what a trainer needs besides its replay buffer (torch, the envs, evaluation batches, checkpoint writes)
TRAINER_OVERHEAD_GB = 6.0


def run_memory_gb(run: Run) -> tuple[float, float]:
    """-> (GB the run's job needs, GB of it its replay buffer holds once full), from its config alone (no
    env is built: state observations are sized for the largest task, 80 dims + the noise dims)."""
    # seeds share one config; the device is the compute nodes' (validate_runs checked the rest)
    return _memory_gb(tuple(a for a in run.args() if not a.startswith(("seed=", "device="))))


@functools.lru_cache(maxsize=4096)
def _memory_gb(args: tuple[str, ...]) -> tuple[float, float]:
    from metricrl.training import build_config, parse_overrides
    from metricrl.training.config import replay_capacity
    from metricrl.training.replay import ReplayBuffer

    cfg = build_config(parse_overrides(list(args)))
    capacity = replay_capacity(cfg)
    if cfg.obs == "pixels":
        geometry = dict(obs_shape=(9, 84, 84), frame_stack=3, obs_dtype="uint8")
    else:
        geometry = dict(obs_shape=(80 + int(cfg.noise_dim or 0),), frame_stack=1, obs_dtype="float32")
    replay = ReplayBuffer.nbytes_for(capacity, cfg.num_envs, action_dim=12, **geometry) / 1e9
    return replay + TRAINER_OVERHEAD_GB, replay


def _check_memory(runs: Sequence[Run], mem: float) -> None:
    """An explicit slurm.mem_gb is refused only where the buffer alone cannot fit (the trainer's share is an
    estimate)."""
    need = {r.run_dir: run_memory_gb(r) for r in runs}
    short = [r for r in runs if need[r.run_dir][1] + 0.5 > mem]
    if short:
        n, replay = need[short[0].run_dir]
        raise LaunchError(
            f"slurm.mem_gb={mem:g} is too little for {len(short)} of {len(runs)} runs, e.g. {short[0].run_dir}: "
            f"its replay buffer holds {replay:.1f} GB once full, and the trainer needs ~{TRAINER_OVERHEAD_GB:g} "
            f"GB more; pass slurm.mem_gb={math.ceil(n)} or more, slurm.mem_gb=auto (each run asks for what it "
            "needs), or a smaller replay_capacity=; nothing was submitted")
