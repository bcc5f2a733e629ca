"""Sweeps: the paper's experiment grids as data, expanded into deterministic runs.

A sweep is a small YAML file (see ``docs/experiments.md``)::

    description: "..."
    group: state                 # first directory level under root (default: the sweep name)
    base: {obs: state, distraction: gaussian, noise_dim: 32}   # fixed keys
    grid:                        # key -> list of values; cartesian product
      task: "@state_tasks"       # "@name" expands a named list (see NAMED_LISTS)
      noise_std: [0.2, 1, 2]
      agent: ["@methods", sac-ln]
    zip:                         # optional: list of dicts, each one variant crossed with the grid
      - {agent: dbc, agent.lambda_M: 0.3}
    include:                     # optional: extra configurations (merged on base), not crossed
      - {task: cheetah/run, agent: sac, noise_std: 16}
    seeds: "1-12"                # a list, an int, or "a-b" / "a,b,c"

or a meta-sweep ``sweeps: [name_or_path, ...]`` (the union; identical runs listed once).

Each run's directory is a pure function of its overrides (``run_dir``), so re-launching a sweep
skips finished runs and resumes unfinished ones.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fnmatch
import functools
import hashlib
import itertools
import json
import os
import re
import shlex
import shutil
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import yaml

from metricrl import yamlio
from metricrl.envs.distractions import uses_offline_media
from metricrl.training.config import DEFAULT_DISTRACTION, MAX_SEED, TrainConfig
from metricrl.training.config import RUNTIME_KEYS as _TRAIN_RUNTIME_KEYS

SWEEP_DIR = Path(__file__).with_name("sweeps")

STATE_TASKS = [
    "ball_in_cup/catch", "cartpole/balance", "cartpole/balance_sparse", "walker/stand",
    "cartpole/swingup", "walker/walk", "reacher/easy", "finger/spin", "quadruped/walk",
    "cartpole/swingup_sparse", "reacher/hard", "finger/turn_easy", "walker/run", "cheetah/run",
    "pendulum/swingup", "quadruped/run", "finger/turn_hard", "hopper/stand", "acrobot/swingup",
    "hopper/hop",
]
PIXEL_TASKS = [
    "cartpole/balance", "cartpole/balance_sparse", "walker/stand", "finger/spin", "cartpole/swingup",
    "ball_in_cup/catch", "walker/walk", "point_mass/easy", "cartpole/swingup_sparse", "reacher/easy",
    "pendulum/swingup", "cheetah/run", "walker/run", "hopper/hop",
]
CASE_STUDY_TASKS = [
    "cartpole/balance", "finger/turn_easy", "walker/run", "quadruped/run", "finger/turn_hard", "hopper/hop",
]
METHODS = ["sac", "deepmdp", "dbc", "dbc-normed", "mico", "rap", "simsr"]
METHODS_LN = [m + "-ln" for m in METHODS]
STATE_SEEDS = list(range(1, 13))
PIXEL_SEEDS = list(range(1, 6))

NAMED_LISTS: dict[str, list] = {
    "state_tasks": STATE_TASKS,
    "pixel_tasks": PIXEL_TASKS,
    "case_study_tasks": CASE_STUDY_TASKS,
    "methods": METHODS,
    "methods_ln": METHODS_LN,
    "state_seeds": STATE_SEEDS,
    "pixel_seeds": PIXEL_SEEDS,
}

#: keys a run may resume with changed (the trainer's RUNTIME_KEYS: device, threads, precision, sinks, logging ...):
#: excluded from the run-dir hash and label, so relaunching with another one resumes the same runs. `steps` is
#: the exception: a short test sweep must never mix with the full one.
RUNTIME_KEYS = _TRAIN_RUNTIME_KEYS - {"steps"}
#: keys shown elsewhere in the path (or paths, which are only hashed).
_PATH_KEYS = ("task", "obs", "distraction", "agent", "seed")
_UNLABELLED = frozenset({"media_dir", "media_eval_dir"})
#: keys of ``metricrl sweep`` itself; everything else on its command line is a run override.
SWEEP_SETTINGS = frozenset({
    "launcher", "root", "dry_run", "filter", "max_runs", "jobs", "threads", "train_cmd", "seeds",
    "timeout", "progress", "retry_diverged",
})


class SweepError(ValueError):
    """A sweep file or sweep command line is malformed."""


# ----------------------------------------------------------------------------- values
_SCALAR = re.compile(r"^\s*([-+]?[0-9.][0-9._eE+-]*|[-+]?\.?inf|\.nan|true|false|yes|no|on|off|null|~)\s*$",
                     re.IGNORECASE)


@functools.lru_cache(maxsize=4096)
def _parse_scalar(text: str) -> Any:
    for conv in (int, float):
        try:
            return conv(text.replace("_", "") if conv is int else text)
        except ValueError:
            pass
    try:
        return yamlio.load(text)
    except yaml.YAMLError:
        return text


def canon(value: Any) -> Any:
    """Canonical form of an override value: 1.0 -> 1, "true" -> True, numbers parsed from strings."""
    if isinstance(value, str):
        if not _SCALAR.match(value):
            return value
        parsed = _parse_scalar(value)
        if isinstance(parsed, (bool, int, float)) or parsed is None:
            value = parsed
        else:
            return value
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e15:
        return int(value)
    return value


def fmt(value: Any) -> str:
    """``key=value`` text of a canonical value (what the trainer receives)."""
    value = canon(value)
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


MAX_SEEDS_PER_RANGE = 10_000


def parse_seeds(spec: Any) -> list[int]:
    """``[1, 2]``, ``3`` (just seed 3), ``"1-12"`` (inclusive range) or ``"1,4,7"``."""
    if isinstance(spec, bool):
        raise SweepError(f"seeds: expected a list, an int or 'a-b', got {spec!r}")
    if isinstance(spec, int):
        return [spec]
    if isinstance(spec, (list, tuple)):
        out: list[int] = []
        for s in spec:
            out.extend(parse_seeds(s))
        return out
    if isinstance(spec, str):
        text = spec.strip()
        if text.startswith("@"):
            return parse_seeds(_named(text))
        out = []
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part[1:]:
                lo, hi = part.split("-", 1) if not part.startswith("-") else (part, "")
                try:
                    a, b = int(lo), int(hi)
                except ValueError as e:
                    raise SweepError(f"seeds: cannot parse range {part!r} (use e.g. 1-12)") from e
                if b < a:
                    raise SweepError(f"seeds: empty range {part!r}")
                if b - a >= MAX_SEEDS_PER_RANGE:   # 1-3000000 expanded for minutes before any check
                    raise SweepError(f"seeds: range {part!r} holds {b - a + 1:,} seeds, more than "
                                     f"{MAX_SEEDS_PER_RANGE:,}; the paper uses 1-12 (5 for pixels)")
                out.extend(range(a, b + 1))
            else:
                try:
                    out.append(int(part))
                except ValueError as e:
                    raise SweepError(f"seeds: cannot parse {part!r} (use e.g. 1-12 or 1,2,3)") from e
        return out
    raise SweepError(f"seeds: expected a list, an int or 'a-b', got {spec!r}")


def _named(ref: str) -> list:
    name = ref[1:]
    if name not in NAMED_LISTS:
        raise SweepError(f"unknown list reference {ref!r}; known: {', '.join('@' + k for k in NAMED_LISTS)}")
    return list(NAMED_LISTS[name])


def _values(key: str, spec: Any) -> list:
    """Grid values: a list whose items may be "@name" references or nested lists (flattened)."""
    if isinstance(spec, str) and spec.startswith("@"):
        return _named(spec)
    if not isinstance(spec, (list, tuple)):
        return [spec]
    out: list = []
    for item in spec:
        if isinstance(item, (list, tuple)) or (isinstance(item, str) and item.startswith("@")):
            out.extend(_values(key, item))
        else:
            out.append(item)
    if not out:
        raise SweepError(f"grid key {key!r} has no values")
    return out


# ----------------------------------------------------------------------------- runs
def slug(text: str) -> str:
    return "".join(c if (c.isalnum() or c in "._=+-") else "-" for c in str(text).replace("/", "-"))


def config_hash(overrides: dict[str, Any]) -> str:
    """Short hash of every result-relevant override except the seed."""
    items = sorted((k, fmt(v)) for k, v in overrides.items() if k not in RUNTIME_KEYS and k != "seed")
    return hashlib.sha1(json.dumps(items).encode()).hexdigest()[:8]


def run_dir(root: str | Path, group: str, overrides: dict[str, Any]) -> Path:
    """``<root>/<group>/<task>/<obs>-<distraction>[-k=v...]/<agent>[-agent.k=v...]-<hash>/seed_<n>``."""
    ov = {k: canon(v) for k, v in overrides.items()}
    # keys the sweep leaves to the trainer's defaults are named by those defaults (the hash covers overrides only)
    obs = str(ov.get("obs", TrainConfig.obs))
    task = slug(ov.get("task", TrainConfig.task))
    setting = [obs, str(ov.get("distraction", DEFAULT_DISTRACTION.get(obs, "default")))]
    agent_parts = [str(ov.get("agent", "sac"))]
    for k in sorted(ov):
        if k in _PATH_KEYS or k in RUNTIME_KEYS or k in _UNLABELLED:
            continue
        (agent_parts if k.startswith("agent.") else setting).append(
            f"{k[6:] if k.startswith('agent.') else k}={fmt(ov[k])}")
    setting_s = slug("-".join(setting))[:120]
    agent_s = slug("-".join(agent_parts))[:100] + "-" + config_hash(ov)
    seed = ov.get("seed", 0)
    return Path(root) / slug(group) / task / setting_s / agent_s / f"seed_{seed}"


@dataclass
class Run:
    sweep: str
    group: str
    overrides: dict[str, Any]      # includes "seed"
    run_dir: Path

    @property
    def seed(self) -> int:
        return int(self.overrides.get("seed", 0))

    def args(self) -> list[str]:
        return [f"{k}={fmt(v)}" for k, v in self.overrides.items()]

    def key(self) -> tuple:
        return tuple(sorted((k, fmt(v)) for k, v in self.overrides.items() if k not in RUNTIME_KEYS))


@dataclass
class Sweep:
    name: str
    description: str = ""
    group: str | None = None
    base: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, Any] = field(default_factory=dict)
    zip: list[dict[str, Any]] = field(default_factory=list)
    include: list[dict[str, Any]] = field(default_factory=list)
    seeds: list[int] = field(default_factory=lambda: [1])
    sweeps: list["Sweep"] = field(default_factory=list)   # meta-sweep parts
    path: Path | None = None

    # -- expansion
    def configs(self) -> list[dict[str, Any]]:
        """Task configurations x agents (everything but the seed), in file order."""
        if self.sweeps:
            return [c for s in self.sweeps for c in s.configs()]
        grid_keys = list(self.grid)
        grid_vals = [_values(k, self.grid[k]) for k in grid_keys]
        variants = self.zip or [{}]
        out = []
        for combo in itertools.product(*grid_vals) if grid_keys else [()]:
            for var in variants:
                cfg = dict(self.base)
                cfg.update(zip(grid_keys, combo))
                cfg.update(var)
                out.append({k: canon(v) for k, v in cfg.items()})
        for extra in self.include:
            cfg = dict(self.base)
            cfg.update(extra)
            out.append({k: canon(v) for k, v in cfg.items()})
        return out

    def runs(self, root: str | Path = "runs", overrides: dict[str, Any] | None = None,
             seeds: list[int] | None = None) -> list[Run]:
        """Every run (config x seed), with CLI ``overrides`` applied on top; duplicates listed once."""
        if self.sweeps:
            parts = [r for s in self.sweeps for r in s.runs(root, overrides, seeds)]
            return _dedupe([Run(self.name, r.group, r.overrides, r.run_dir) for r in parts])
        out = []
        extra = {k: canon(v) for k, v in (overrides or {}).items()}
        for cfg in self.configs():
            cfg = {**cfg, **{k: v for k, v in extra.items() if k != "seed"}}
            own = cfg.pop("seeds", None)
            if "seed" in cfg:  # `seed:` in base / grid / zip / include: that configuration's seed(s)
                one = cfg.pop("seed")
                own = one if own is None else [*parse_seeds(own), *parse_seeds(one)]
            run_seeds = seeds if seeds is not None else (parse_seeds(own) if own is not None else self.seeds)
            for s in run_seeds:
                ov = {**{k: v for k, v in cfg.items() if k != "seed"}, "seed": int(s)}
                group = self.group or self.name
                out.append(Run(self.name, group, ov, run_dir(root, group, ov)))
        return _dedupe(out)

    def task_configurations(self) -> list[dict[str, Any]]:
        """Distinct (task, setting) configurations of each part, summed over parts (the paper's count)."""
        if self.sweeps:
            return [c for s in self.sweeps for c in s.task_configurations()]
        seen: dict[tuple, dict] = {}
        for cfg in self.configs():
            c = {k: v for k, v in cfg.items()
                 if k not in ("agent", "seeds", "seed") and not k.startswith("agent.")}
            seen.setdefault(tuple(sorted((k, fmt(v)) for k, v in c.items())), c)
        return list(seen.values())


def _dedupe(runs: Iterable[Run]) -> list[Run]:
    seen: set = set()
    out = []
    for r in runs:
        key = r.run_dir
        if key in seen:
            continue
        seen.add(key)
        out.append(r)
    return out


# ----------------------------------------------------------------------------- loading
def named_sweeps() -> dict[str, Path]:
    return {p.stem: p for p in sorted(SWEEP_DIR.glob("*.yaml"))}


def load_sweep(name_or_path: str | Path, _stack: tuple = ()) -> Sweep:
    """A named sweep (``state_noise_std``) or a YAML file path."""
    text = str(name_or_path)
    path = Path(text)
    if not (text.endswith((".yaml", ".yml")) or path.is_file()):  # a folder named state_noise_std: the sweep
        known = named_sweeps()
        if text not in known:
            raise SweepError(f"unknown sweep {text!r}; named sweeps: {', '.join(known)} (or pass a .yaml path)")
        path = known[text]
    if not path.is_file():
        raise SweepError(f"sweep file {path} does not exist")
    if path.resolve() in _stack:
        raise SweepError(f"sweep {path} includes itself")
    try:
        data = yamlio.load(path.read_text(), unique_keys=True) or {}
    except yaml.YAMLError as e:
        raise SweepError(f"{path}: invalid YAML: {e}") from e
    except UnicodeDecodeError as e:
        raise SweepError(f"{path} is not a text (UTF-8) YAML file ({e.reason} at byte {e.start})") from None
    if not isinstance(data, dict):
        raise SweepError(f"{path}: a sweep file is a mapping (base/grid/zip/include/seeds or sweeps)")
    allowed = {"name", "description", "group", "base", "grid", "zip", "include", "seeds", "sweeps"}
    unknown = set(data) - allowed
    if unknown:
        raise SweepError(f"{path}: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    name = str(data.get("name", path.stem))
    for key in ("name", "group"):  # folders under root: name: ../../x wrote the summary outside it
        v = data.get(key)
        if v is not None and (not str(v).strip() or str(v).strip() in (".", "..") or any(c in str(v) for c in "/\\")):
            raise SweepError(f"{path}: {key}: {v!r} names a folder under root=, so it must be a plain folder name "
                             "(no '/', not '.' or '..'), e.g. my_sweep")
    if "sweeps" in data:
        refs = data["sweeps"]
        if isinstance(refs, str):
            refs = [refs]
        if not (isinstance(refs, list) and refs and all(isinstance(r, str) and r.strip() for r in refs)):
            raise SweepError(f"{path}: 'sweeps' must be a non-empty list of sweep names or .yaml files, got {refs!r}")
        other = sorted(set(data) - {"name", "description", "sweeps"})
        if other:
            raise SweepError(f"{path}: a meta-sweep (sweeps:) takes only name and description besides, "
                             f"not {other}")
        parts = []
        for part in refs:
            p = Path(part)
            ref = str(path.parent / p) if str(part).endswith((".yaml", ".yml")) and not p.is_absolute() else part
            parts.append(load_sweep(ref, _stack + (path.resolve(),)))
        return Sweep(name=name, description=str(data.get("description", "")), sweeps=parts, path=path)
    if not any(data.get(k) for k in ("base", "grid", "zip", "include")):  # one run of every default: 2.5M steps
        raise SweepError(f"{path}: the sweep defines no runs: give it base:, grid:, zip: or include: (e.g. "
                         "grid: {task: [cartpole/balance], agent: [sac, simsr]})")
    for key in ("base", "grid"):
        if not isinstance(data.get(key, {}) or {}, dict):
            raise SweepError(f"{path}: {key!r} must be a mapping of key -> value(s)")
    for key in ("zip", "include"):
        val = data.get(key, []) or []
        if not (isinstance(val, list) and all(isinstance(v, dict) for v in val)):
            raise SweepError(f"{path}: {key!r} must be a list of mappings")
    return Sweep(
        name=name, description=str(data.get("description", "")), group=data.get("group"),
        base=dict(data.get("base") or {}), grid=dict(data.get("grid") or {}),
        zip=list(data.get("zip") or []), include=list(data.get("include") or []),
        seeds=parse_seeds(data.get("seeds", [1])), path=path)


# ----------------------------------------------------------------------------- validation
def _seed_ok(seed: Any) -> bool:
    return isinstance(seed, int) and not isinstance(seed, bool) and 0 <= seed <= MAX_SEED


def validate_runs(runs: list[Run], here: bool = True) -> None:
    """Check every run's config as `metricrl train` would, before anything is launched: one check per distinct
    configuration (seeds share one). Raises SweepError naming the failing runs and the problem. ``here=False``:
    the runs train on other machines (Slurm, a Ray cluster), so this one's lack of a GPU says nothing."""
    from metricrl.training import ConfigError, build_config, parse_overrides

    seen: dict[tuple, str | None] = {}
    built: dict[tuple, Any] = {}   # the TrainConfig of each valid configuration (seed left at its default)
    bad: list[tuple[Run, str]] = []
    keys = []
    for r in runs:
        k = tuple(a for a in r.args() if not a.startswith("seed="))
        if not here:
            # only a well-formed CUDA device: device=cudaa or cuda0 stay typos to refuse here
            k = tuple("device=cpu" if re.fullmatch(r"device=cuda(:\d+)?", a) else a for a in k)
        keys.append(k)
        if k not in seen:
            try:
                built[k] = build_config(parse_overrides(list(k)))
                seen[k] = None
            except ConfigError as e:
                seen[k] = str(e)
        if seen[k] is not None:
            bad.append((r, seen[k]))
        elif not _seed_ok(sd := r.overrides.get("seed", 0)):  # left out of k: checked per run
            bad.append((r, f"seed must be an integer in 0..{MAX_SEED:,} (2**31 - 1), got {sd!r}"))
    if bad:
        shown = "\n".join(f"  {r.run_dir}: {msg}" for r, msg in bad[:5])
        more = f"\n  ... and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise SweepError(f"{len(bad)} of {len(runs)} runs have an invalid config; nothing was launched:\n"
                         f"{shown}{more}")
    stale = _stale_runs([(r, built[k]) for r, k in zip(runs, keys)])
    if stale:
        shown = "\n".join(f"  {r.run_dir}: {'; '.join(d)}" for r, d in stale[:5])
        more = f"\n  ... and {len(stale) - 5} more" if len(stale) > 5 else ""
        raise SweepError(
            f"{len(stale)} configuration(s) of this sweep differ from the runs already in their folders (folders "
            "are named by the overrides, not by a preset's contents, so an edited plugin preset or a changed "
            f"default lands in the same folder):\n{shown}{more}\nFinished runs would be skipped as if they were "
            "the new configuration, and the others refused. Register the changed method under a new name "
            "(get_preset(...).replace(name=...)) or a changed task as it was, or pass root=<a new folder>; nothing "
            "was launched.")


def _stale_runs(runs: list[tuple[Run, Any]]) -> list[tuple[Run, list[str]]]:
    """Per distinct configuration (``validate_runs``' TrainConfig, shared by its seeds), its first run that has a
    config.yaml: the differences between that file and what `metricrl train` would resolve now (empty: up to
    date). The configuration was resolved with device=cpu for runs bound for other machines (a runtime key)."""
    from metricrl.training.config import ConfigError, load_run_config, resolve_agent_spec, to_dict
    from metricrl.training.run_folder import check_task_settings, run_differences

    from metricrl.envs import get_task

    done: set[int] = set()
    stale = []
    for r, base in runs:
        diffs = []
        path = Path(r.run_dir) / "config.yaml"
        if id(base) not in done and path.is_file():
            done.add(id(base))
            try:
                cfg = dataclasses.replace(base, seed=r.seed, out=str(r.run_dir))
                diffs = run_differences(load_run_config(path), to_dict(cfg, resolve_agent_spec(cfg)))
            except Exception:  # noqa: BLE001 - an unreadable config.yaml is the trainer's to report, with its fix
                pass
        # a registered task's action repeat / camera, which config.yaml does not hold: each run's own record
        if get_task(base.task).registered and (Path(r.run_dir) / "resolved.yaml").is_file():
            try:
                check_task_settings(Path(r.run_dir), base, "resume them")
            except ConfigError as e:
                diffs.append(str(e))
        if diffs:
            stale.append((r, diffs))
    return stale


def offline_media_warning(runs: list[Run]) -> str:
    """A warning when pixel runs with image / video backgrounds have no media folders: they train on the bundled
    offline clips, not on the paper's Kinetics-400 driving_car clips ('' when none does)."""
    off = [r for r in runs if uses_offline_media(
        r.overrides.get("obs"), r.overrides.get("distraction", DEFAULT_DISTRACTION["pixels"]),
        r.overrides.get("media_dir"), r.overrides.get("media_eval_dir"))]
    if not off:
        return ""
    return (f"{len(off)} of {len(runs)} runs have image / video backgrounds without media_dir= and media_eval_dir=: "
            "they use the bundled offline media (382 training frames, one 120-frame eval clip; docs/envs.md "
            "\"Offline default\"), not the paper's Kinetics-400 driving_car clips (817 train / 90 eval). Pass "
            "media_dir=<train clips> media_eval_dir=<held-out clips> to reproduce the paper; the report flags "
            "these runs")


# ----------------------------------------------------------------------------- filtering
def parse_filter(expr: str) -> list[tuple[str, bool, list[str]]]:
    """``task=cheetah/*,agent=sac|simsr,seed!=3`` -> [(key, negate, [glob, ...]), ...] (all must hold)."""
    conds = []
    for part in (p.strip() for p in expr.split(",")):
        if not part:
            continue
        if "!=" in part:
            key, pat = part.split("!=", 1)
            neg = True
        elif "=" in part:
            key, pat = part.split("=", 1)
            neg = False
        else:
            raise SweepError(f"filter term {part!r}: expected key=pattern or key!=pattern")
        conds.append((key.strip(), neg, [p.strip() for p in pat.split("|")]))
    return conds


def matches(run: Run, conds: list[tuple[str, bool, list[str]]]) -> bool:
    for key, neg, pats in conds:
        value = fmt(run.overrides[key]) if key in run.overrides else ""
        hit = any(fnmatch.fnmatchcase(value, p) or (value == fmt(canon(p))) for p in pats)
        if hit == neg:
            return False
    return True


# ----------------------------------------------------------------------------- CLI
def _parse_kv(items: list[str]) -> tuple[dict[str, str], dict[str, str]]:
    settings: dict[str, str] = {}
    overrides: dict[str, str] = {}
    for item in items:
        if "=" not in item:
            raise SweepError(f"argument {item!r}: expected key=value")
        key, val = item.split("=", 1)
        key = key.strip()
        if key == "filter" and "filter" in settings:
            settings["filter"] += "," + val
        elif key in SWEEP_SETTINGS or key.startswith(("slurm.", "ray.")):
            settings[key] = val
        else:
            overrides[key] = val
    return settings, overrides


def parse_bool(value: Any) -> bool | None:
    """true/yes/on/1 -> True, false/no/off/0 -> False, anything else None (the caller says it is wrong)."""
    text = str(value).strip().lower()
    return True if text in {"1", "true", "yes", "on"} else False if text in {"0", "false", "no", "off"} else None


def _bool_setting(settings: dict[str, str], key: str, default: bool) -> bool:
    """A true/false sweep setting; anything else is an error (``dry_run=flase`` must not launch the sweep)."""
    if key not in settings:
        return default
    if (value := parse_bool(settings[key])) is not None:
        return value
    raise SweepError(f"{key}={settings[key]!r}: expected true or false (or yes/no, on/off, 1/0)")


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return float("nan")


def _natural(text: str) -> tuple:
    """Numbers in numeric order (2 before 10), then everything else alphabetically."""
    v = canon(text)
    return (0, v, "") if isinstance(v, (int, float)) and not isinstance(v, bool) else (1, 0, str(text))


def _int_setting(settings: dict[str, str], key: str, minimum: int) -> int | None:
    if key not in settings:
        return None
    try:
        value = int(settings[key])
    except ValueError:
        raise SweepError(f"{key}={settings[key]!r}: expected an integer >= {minimum}") from None
    if value < minimum:
        raise SweepError(f"{key}={value}: expected an integer >= {minimum}")
    return value


def list_sweeps(out=None) -> None:
    out = out or sys.stdout
    for name, path in named_sweeps().items():
        try:
            sw = load_sweep(path)
            n, tcs = len(sw.runs()), sw.task_configurations()
            # composite sweeps count each part's configurations, as the paper's 370 does; say where they repeat
            distinct = len({tuple(sorted((k, fmt(v)) for k, v in c.items())) for c in tcs})
            rep = f" ({distinct} distinct)" if distinct != len(tcs) else ""
            print(f"{name:22s} {n:7d} runs  {len(tcs):4d} task configs{rep}  {sw.description}", file=out)
        except SweepError as e:  # pragma: no cover - a broken packaged file
            print(f"{name:22s} ERROR {e}", file=out)


USAGE = """usage: metricrl sweep <name|file.yaml> [key=value ...] [launcher=local|slurm|ray] [root=DIR]
                      [dry_run=true] [filter=EXPR] [max_runs=N] [seeds=1-12] [jobs=auto|N]
                      [threads=N] [timeout=SECONDS] [train_cmd="..."] [retry_diverged=false]
                      [progress=false] [slurm.*=...] [ray.*=...]
       metricrl sweep --list
Any key=value that is not a sweep setting is applied to every run (e.g. steps=500000 device=cuda).
filter: comma-separated key=glob terms (all must hold), '|' for alternatives, != to exclude,
        e.g. filter=task=cheetah/run,agent=sac|simsr,seed!=3
"""


def resolve_runs(argv: list[str], root: str | Path = "runs") -> tuple[Sweep, list[Run], dict[str, str]]:
    """``[name|file.yaml, key=value ...]`` as ``metricrl sweep`` reads it -> (sweep, its runs after overrides,
    seeds and filter, the sweep settings); ``root`` unless ``root=`` is given. Shared with ``report --sweep``
    so that a sweep launched with overrides (``steps=100000``) is found at the same run folders."""
    sweep = load_sweep(argv[0])
    settings, overrides = _parse_kv(argv[1:])
    seeds = parse_seeds(settings["seeds"]) if "seeds" in settings else None
    if "seed" in overrides:
        seeds = parse_seeds(overrides.pop("seed"))
    runs = sweep.runs(Path(settings.get("root", root)).expanduser(), overrides, seeds)
    if not runs:
        raise SweepError(f"sweep {sweep.name!r} has no runs (an empty seed list?)")
    if "filter" in settings:
        conds = parse_filter(settings["filter"])
        kept = [r for r in runs if matches(r, conds)]
        if not kept:  # a typo in a task or agent name, most likely
            keys = sorted({k for k, _, _ in conds})
            have = sorted({k for r in runs for k in r.overrides})
            parts = []
            for k in keys:
                vals = sorted({fmt(r.overrides[k]) for r in runs if k in r.overrides}, key=_natural)
                parts.append(f"{k} takes {', '.join(vals[:12])}{', ...' if len(vals) > 12 else ''}" if vals
                             else f"no run has the key {k!r} (the runs' keys: {', '.join(have)})")
            raise SweepError(f"filter={settings['filter']!r} matches none of the {len(runs)} runs; "
                             + "; ".join(parts))
        runs = kept
    return sweep, runs, settings


@contextlib.contextmanager
def _signals_as_ctrl_c():
    """SIGTERM (``kill``, a batch system's stop) and SIGHUP (the terminal closed) stop a sweep as Ctrl-C does,
    so that its trainers (in their own sessions, out of the terminal's reach) checkpoint and exit instead of
    training on as orphans. A SIGHUP that is ignored (``nohup``) stays ignored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        from metricrl.experiments.launch import Stopped

        raise Stopped(signal.Signals(signum).name)

    from metricrl.experiments.launch import runs as launch_runs

    launch_runs._LAST_STOP = None   # a Ctrl-C of this sweep is not named after an earlier sweep's SIGTERM
    old = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        if signal.getsignal(sig) != signal.SIG_IGN:
            old[sig] = signal.signal(sig, stop)
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


_SWEEP_OWNED = ("out", "threads")
_SWEEP_OWNED_WHY = "out: each run's folder under root=; threads: the sweep's threads= setting, default 1"


def _check_root(root: Path) -> None:
    """root= must be, or be creatable as, a writable folder: a file there failed every run, then a traceback."""
    p = root
    while not p.exists() and p != p.parent:
        p = p.parent
    if p.exists() and not p.is_dir():
        raise SweepError(f"root={root}: {p} is a file, not a folder; pass root=<a folder> for the sweep's runs")
    if p.exists() and not os.access(p, os.W_OK | os.X_OK):
        raise SweepError(f"root={root}: the folder {p} is not writable; pass root=<a folder you can write>")


def main_sweep(argv: list[str]) -> int:
    """``metricrl sweep ...``; returns the exit status (1 when a run failed)."""
    argv = list(argv)
    if not argv or argv[0] in {"-h", "--help", "help"}:
        print(USAGE)
        return 0 if argv else 2
    if argv[0] in {"--list", "list", "-l"}:
        list_sweeps()
        return 0
    from metricrl.experiments import launch as launch_mod

    try:
        sweep, runs, settings = resolve_runs(argv)
        dry_run = _bool_setting(settings, "dry_run", False)
        progress = _bool_setting(settings, "progress", True)
        max_runs = _int_setting(settings, "max_runs", 0)
        retry_diverged = _bool_setting(settings, "retry_diverged", False)
        threads = _int_setting(settings, "threads", 1) or 1
        jobs = settings.get("jobs", "auto")
        if str(jobs) != "auto":
            jobs = _int_setting(settings, "jobs", 1)
        timeout = _float(settings["timeout"]) if "timeout" in settings else None
        if timeout is not None and not timeout > 0:
            raise SweepError(f"timeout={settings['timeout']!r}: expected a number of seconds > 0")
        if not str(settings.get("root", "runs")).strip():  # root= (empty) put every run in the working folder
            raise SweepError("root= is empty: pass the folder for the sweep's runs (default: runs)")
        root = Path(settings.get("root", "runs")).expanduser()
        train_cmd = shlex.split(settings["train_cmd"]) if "train_cmd" in settings else None
        launcher = settings.get("launcher", "local")
        if launcher not in launch_mod.LAUNCHERS:
            raise SweepError(f"launcher={launcher!r}; choose one of {', '.join(launch_mod.LAUNCHERS)}")
        sub = {k.split(".", 1)[1]: canon(v) for k, v in settings.items() if k.startswith(launcher + ".")}
        other = sorted(k for k in settings if "." in k and k.split(".", 1)[0] in launch_mod.LAUNCHERS
                       and not k.startswith(launcher + "."))
        if other:  # slurm.time= with launcher=local: a forgotten launcher=slurm, or a sweep-wide default
            print(f"metricrl sweep: warning: {', '.join(other)} ignored with launcher={launcher}", file=sys.stderr)
        try:  # what the launch would refuse (a bad slurm.time, an unknown ray.* key), a dry run refuses too
            launch_mod.check_launcher_options(launcher, sub, threads, runs)
        except launch_mod.LaunchError as e:
            raise SweepError(str(e)) from None
        _check_root(root)
        fixed = sorted({k for r in runs for k in r.overrides if k in _SWEEP_OWNED})
        if fixed:  # the launcher sets them for every run: a sweep file's out: / threads: was dropped silently
            it = "it" if len(fixed) == 1 else "them"
            raise SweepError(f"{', '.join(fixed)} in the sweep's runs: the sweep sets {it} for every run "
                             f"({_SWEEP_OWNED_WHY}); remove {it} from the sweep file or the command line")
        # whether the runs train on this machine (a local pool, a local Ray cluster, submitit's local / debug)
        here_runs = (launcher == "local" or (launcher == "ray" and not sub.get("address"))
                     or (launcher == "slurm" and sub.get("cluster") in ("local", "debug")))
        cmd = train_cmd if train_cmd is not None else launch_mod.default_train_cmd()
        if not cmd:
            raise SweepError("train_cmd is empty: pass the command that trains one run (default: metricrl train), "
                             "or leave train_cmd= out")
        runnable = os.path.isfile(cmd[0]) and os.access(cmd[0], os.X_OK) or shutil.which(cmd[0]) is not None
        if here_runs and not runnable:   # every run failed with 'the task or job was lost'
            raise SweepError(f"train_cmd: {cmd[0]!r} is not a program found on PATH (nor an executable file); "
                             "pass its full path, or leave train_cmd= (and METRICRL_TRAIN_CMD) unset for "
                             "metricrl train")
        if train_cmd is None and launch_mod.default_train_cmd() == list(launch_mod.DEFAULT_TRAIN_CMD):
            # the default `metricrl train` (no METRICRL_TRAIN_CMD): its config rules are known here
            # device=cuda from a login node without a GPU is fine when the runs train on the cluster's nodes
            validate_runs(runs, here=here_runs)
    except (SweepError, ValueError) as e:
        print(f"metricrl sweep: {e}", file=sys.stderr)
        return 2
    if warn := offline_media_warning(runs):
        print(f"metricrl sweep: warning: {warn}", file=sys.stderr)

    if dry_run:
        from collections import Counter

        status = launch_mod.run_status(runs)
        pending = launch_mod.pending_runs(runs, max_runs, status, retry_diverged)
        pend = {r.run_dir for r in pending}
        for r, state, busy in status:
            mark = "launch" if r.run_dir in pend else ("skip" if state in ("finished", "diverged") and not busy
                                                       else "busy" if busy else "hold")
            added = [f"{k}={v}" for k, v in launch_mod.SWEEP_RUN_DEFAULTS.items() if k not in r.overrides]
            print(f"[{state:8s}|{mark:6s}] {r.run_dir}  {' '.join(r.args() + added)}")
        states = Counter(state for _, state, _ in status)
        n_fin = states.get("finished", 0)
        others = ", ".join(f"{n} {k}" for k, n in sorted(states.items()) if k != "finished")
        print(f"{len(runs)} runs in sweep {sweep.name!r} ({n_fin} finished{'; ' + others if others else ''}); "
              f"would launch {len(pending)} with launcher={launcher}")
        if launcher == "slurm" and pending and launch_mod.no_slurm_here(sub.get("cluster")):
            print(f"metricrl sweep: warning: {launch_mod.NO_SLURM}: the launch would be refused here; launch "
                  "from a Slurm login node, or pass slurm.cluster=local to run the jobs through submitit on this "
                  "machine", file=sys.stderr)
        return 0
    try:
        with _signals_as_ctrl_c():
            summary = launch_mod.launch_sweep(
                runs, sweep=sweep.name, root=root, launcher=launcher, train_cmd=train_cmd, threads=threads,
                jobs=jobs, timeout=timeout, max_runs=max_runs, progress=progress, options=sub,
                retry_diverged=retry_diverged)
    except launch_mod.LaunchError as e:
        print(f"metricrl sweep: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        with contextlib.suppress(OSError):  # a SIGHUP: no terminal to write to
            print("metricrl sweep: interrupted; rerun the same command to resume (finished runs are skipped, "
                  "stopped ones resume from their checkpoints)", file=sys.stderr)
        return 130
    return 1 if summary["failed"] else 0


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - `python -m` convenience
    return main_sweep(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


__all__ = [
    "Sweep", "Run", "SweepError", "load_sweep", "named_sweeps", "run_dir", "config_hash", "parse_seeds",
    "parse_filter", "matches", "main_sweep", "validate_runs", "STATE_TASKS", "PIXEL_TASKS", "CASE_STUDY_TASKS", "METHODS",
    "METHODS_LN", "NAMED_LISTS",
]
