"""Run folders -> scored records: finding runs, reading eval.csv, the reporting window, setting and
method labels."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pandas as pd
from metricrl import yamlio
from metricrl.envs.distractions import uses_offline_media
from metricrl.experiments import paper_numbers as paper
from metricrl.experiments.report.stats import METRICS, PAPER_WINDOW


@dataclass
class RunRecord:
    path: str
    task: str
    obs: str
    distraction: str
    setting: str
    params: dict
    agent: str
    agent_fields: dict
    seed: int
    status: str
    budget: int
    last_step: float
    window: tuple[float, float]
    window_source: str
    n_points: int
    fallback: bool
    scores: dict[str, float]
    method: str = ""
    flags: list[str] = field(default_factory=list)
    duplicate_of: str = ""   # another run dir with the same setting, task, method and seed (this one is not used)
    config_keys: dict = field(default_factory=dict)  # the experiment's other trainer keys (_label_settings)

    @property
    def offline_media(self) -> bool:
        """An image / video background run without media folders: the bundled clips, not the paper's."""
        return uses_offline_media(self.obs, self.distraction,
                                  *(json.loads(self.config_keys.get(k, "null")) for k in ("media_dir", "media_eval_dir")))


_RUN_KEYS = re.compile(r"^(task|agent):", re.M)


_RUN_FILES = ("eval.csv", "summary.json", "resolved.yaml", "train.csv", "checkpoint")


def is_run_dir(folder: Path) -> bool:
    """Whether a folder with a config.yaml is a metricrl run: the config has top-level ``task:`` and ``agent:``, or
    the folder holds a run's other files (a run whose config.yaml was damaged: load_run says why). Another tool's
    config.yaml (Hydra, a sweep file) would otherwise hide the runs below it. A text check, no YAML parse."""
    try:
        if len(set(_RUN_KEYS.findall((folder / "config.yaml").read_text(errors="replace")))) == 2:
            return True
    except OSError:
        return True   # unreadable: load_run says why
    return any((folder / f).exists() for f in _RUN_FILES)


def find_run_dirs(dirs: Iterable[str | Path], not_runs: list[Path] | None = None) -> list[Path]:
    """Every folder under ``dirs`` (recursively, following symlinks, e.g. a selection of runs linked into one
    folder; each real folder visited once, so a link loop ends) holding a metricrl run's config.yaml; folders
    whose config.yaml is something else are appended to ``not_runs`` and searched further."""
    found: list[Path] = []
    visited: set[str] = set()
    for d in dirs:
        d = Path(d)
        if (d / "config.yaml").is_file() and is_run_dir(d):
            found.append(d)
            continue
        for root, subdirs, files in os.walk(d, followlinks=True):
            visited.add(os.path.realpath(root))
            subdirs[:] = sorted(s for s in subdirs if s not in {"checkpoint", "tb", ".submitit"}
                                and os.path.realpath(os.path.join(root, s)) not in visited)
            if "config.yaml" in files:
                if is_run_dir(Path(root)):
                    found.append(Path(root))
                    subdirs[:] = []
                elif not_runs is not None:
                    not_runs.append(Path(root))
    # one folder reached twice (`report runs runs/x`, a relative and an absolute spelling, a symlinked root) is
    # one run: keep its first spelling
    seen: dict[Path, Path] = {}
    for f in found:
        seen.setdefault(f.resolve(), f)
    return sorted(seen.values())


def _num(v: Any, default: float = math.nan) -> float:
    try:
        f = float(v)
        return f
    except (TypeError, ValueError):
        return default


def _fmt_num(v: Any) -> str:
    f = _num(v)
    if math.isnan(f):
        return str(v)
    return str(int(f)) if f.is_integer() else f"{f:g}"


# trainer keys that do not make another experiment: the budget (a short pilot next to the full run is a duplicate,
# see _mark_duplicates), the evaluation cadence and amount, the runtime, and what the setting / method already say
_NOT_SETTING_KEYS = frozenset({
    "seed", "steps", "window", "agent", "task", "obs", "distraction", "noise_std", "noise_dim", "noise_mean",
    "proj_std", "pixel_noise_std", "eval_every", "eval_episodes", "eval_at_start", "df", "df_k", "df_max_anchors",
    "log_every", "checkpoint_minutes"})


def _config_keys(cfg: dict, run_dir: Path) -> dict[str, str]:
    """The run's other trainer keys (defaults filled in, so that a config.yaml from a version without a key
    compares equal), media folders as the absolute paths the trainer recorded in resolved.yaml."""
    from metricrl.training.config import MEDIA_KEYS, RUNTIME_KEYS, TrainConfig, recorded_media

    out = {}
    for f in dataclasses.fields(TrainConfig):
        if f.name in _NOT_SETTING_KEYS or f.name in RUNTIME_KEYS:
            continue
        out[f.name] = cfg.get(f.name, getattr(TrainConfig(), f.name))
    if any(out.get(k) for k in MEDIA_KEYS):
        recorded = recorded_media(run_dir)
        for k in MEDIA_KEYS:
            if out.get(k):
                out[k] = recorded.get(k) or os.path.abspath(os.path.expanduser(str(out[k])))
    return {k: json.dumps(v, sort_keys=True, default=str) for k, v in out.items()}


def _show_key(key: str, value: str) -> str:
    v = json.loads(value)
    if key.endswith("_dir") and isinstance(v, str):  # a folder: its last two names (kinetics/driving_car/train)
        v = "/".join(Path(v).parts[-2:])
    return f"{key}={_fmt_num(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v}"


def _label_settings(records: list["RunRecord"]) -> None:
    """A setting's label and parameters get every other trainer key that differs between its runs (media
    folders, num_frames, batch_size, ...): runs of different experiments are never pooled, nor one taken for a
    duplicate of the other."""
    by_setting: dict[str, list[RunRecord]] = {}
    for r in records:
        by_setting.setdefault(r.setting, []).append(r)
    for rs in by_setting.values():
        keys = sorted({k for r in rs for k in r.config_keys})
        varying = [k for k in keys if len({r.config_keys.get(k) for r in rs}) > 1]
        for r in rs:
            for k in varying:
                shown = _show_key(k, r.config_keys.get(k, "null"))
                r.setting += f" {shown}"
                r.params = {**r.params, k: shown.split("=", 1)[1]}


def setting_of(cfg: dict) -> tuple[str, dict]:
    """A setting label and its parameters: obs, distraction and the noise parameters that apply (state: noise_std,
    noise_dim, a non-zero noise_mean, a non-default proj_std; pixel noise: a non-default pixel_noise_std)."""
    obs = str(cfg.get("obs", "state"))
    dist = str(cfg.get("distraction", "none"))
    params: dict[str, Any] = {"obs": obs, "distraction": dist}
    label = f"{obs}/{dist}"

    def add(key: str, short: str) -> None:
        nonlocal label
        params[key] = _num(cfg[key])
        label += f" {short}={_fmt_num(cfg[key])}"

    if dist in ("gaussian", "random_projection"):
        for key, short in (("noise_std", "std"), ("noise_dim", "dim")):
            if key in cfg and cfg[key] is not None:
                add(key, short)
        if cfg.get("noise_mean") not in (None, 0, 0.0):
            add("noise_mean", "mean")
        if dist == "random_projection" and cfg.get("proj_std") not in (None, 1, 1.0):
            add("proj_std", "proj_std")
    elif dist == "noise" and obs == "pixels" and cfg.get("pixel_noise_std") not in (None, 1, 1.0):
        add("pixel_noise_std", "std")
    return label, params


_DIST_ORDER = ("gaussian", "random_projection", "none", "images_gray", "images", "video_gray", "video", "noise")


def setting_key(setting: str, params: dict) -> tuple:
    """The paper's order of settings: state before pixels; IID Gaussian, then random projection; the sigma sweep
    (m = 32, by sigma) before the m sweep (by m); pixel backgrounds none, images_gray, images, video_gray, video,
    noise; anything else by its label."""
    d = str(params.get("distraction", ""))
    dim, std = _num(params.get("noise_dim", 32), 32.0), _num(params.get("noise_std", 0), 0.0)
    return (params.get("obs") != "state", _DIST_ORDER.index(d) if d in _DIST_ORDER else len(_DIST_ORDER),
            dim != 32, dim, std, setting)


def window_for(budget: float, window: tuple[float, float] | None, num_envs: int = 1
               ) -> tuple[tuple[float, float], str]:
    """The trainer's reporting window (``config.default_window``) and where it comes from."""
    from metricrl.training.config import default_window

    if window is not None:
        return (float(window[0]), float(window[1])), "given"
    source = "paper [1.95M, 2.05M]" if budget >= PAPER_WINDOW[1] else "last 5% of budget"
    return default_window(budget, max(1, int(num_envs))), source


def score_run(ev: pd.DataFrame, window: tuple[float, float], metrics: Sequence[str] = METRICS
              ) -> tuple[dict[str, float], int, bool]:
    """(metric -> mean over the window's eval points, number of points, fell back to the last point)."""
    if ev is None or ev.empty or "step" not in ev:
        return {m: math.nan for m in metrics}, 0, False
    ev = ev.sort_values("step")
    inside = ev[(ev["step"] >= window[0]) & (ev["step"] <= window[1])]
    fallback = inside.empty
    rows = ev.iloc[[-1]] if fallback else inside
    scores = {}
    for m in metrics:
        col = pd.to_numeric(rows[m], errors="coerce") if m in rows else pd.Series(dtype=float)
        scores[m] = float(col.mean()) if col.notna().any() else math.nan
    return scores, len(rows), fallback


def read_eval(path: Path) -> pd.DataFrame:
    try:
        df = pd.read_csv(path)
    except (OSError, pd.errors.EmptyDataError, pd.errors.ParserError):
        return pd.DataFrame()
    for c in df.columns:
        if not pd.api.types.is_numeric_dtype(df[c]):  # a stray text cell: that value is not a number
            df[c] = pd.to_numeric(df[c], errors="coerce")
    if np.isinf(df.to_numpy(float)).any():
        df = df.replace([np.inf, -np.inf], np.nan)
    return df


def load_run(path: str | Path, window: tuple[float, float] | None = None,
             metrics: Sequence[str] = METRICS) -> tuple[RunRecord, pd.DataFrame]:
    """One run folder -> (its record: setting, method, ``scores`` over the reporting window, flags; its eval.csv)."""
    path = Path(path)
    cfg = yamlio.load((path / "config.yaml").read_text()) or {}
    agent = cfg.get("agent", "?")
    fields = {}
    if isinstance(agent, dict):
        fields = {k: v for k, v in agent.items() if k != "name"}
        agent = agent.get("name", "?")
    try:
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError):
        # a damaged summary (a copy cut short) is not a missing one: say which
        summary = {"status": "summary.json unreadable"} if (path / "summary.json").exists() else {}
    if not isinstance(summary, dict):
        summary = {"status": "summary.json unreadable"}
    ev = read_eval(path / "eval.csv") if (path / "eval.csv").is_file() else pd.DataFrame()
    dups = 0
    if not ev.empty and "step" in ev:  # the trainer writes each step once; concatenated files may not
        repeat = ev["step"].notna() & ev.duplicated("step", keep="last")  # rows without a step are not repeats
        dups = int(repeat.sum())
        ev = ev[~repeat].reset_index(drop=True)
    budget = int(_num(summary.get("budget", cfg.get("steps", paper.DEFAULT_BUDGET)), paper.DEFAULT_BUDGET))
    own = cfg.get("window")  # the run's own `window=` (its summary.json's): used unless --window is given
    if window is None and isinstance(own, (list, tuple)) and len(own) == 2 and all(
            np.isfinite(_num(v)) for v in own):
        win, source = (_num(own[0]), _num(own[1])), "the run's window="
    else:
        n_envs = _num(cfg.get("num_envs", 10), 10.0)
        win, source = window_for(budget, window, int(n_envs) if np.isfinite(n_envs) and n_envs >= 1 else 1)
    scores, npts, fallback = score_run(ev, win, metrics)
    setting, params = setting_of(cfg)
    last = float(ev["step"].max()) if not ev.empty and "step" in ev else math.nan
    status = str(summary.get("status", "no summary"))
    flags = []
    if status != "finished":
        flags.append(f"unfinished ({status})")
    if dups:
        flags.append(f"eval.csv repeats {dups} step(s); the last row of each is scored")
    if ev.empty:
        flags.append("no eval points")
    elif fallback:
        flags.append(f"no eval point in window, used last point (step {_fmt_num(last)})")
    if not ev.empty and "step" in ev:
        rows = ev[(ev["step"] >= win[0]) & (ev["step"] <= win[1])] if not fallback else ev.sort_values("step").iloc[[-1]]
        for m in metrics:
            if m not in ev or not ev[m].notna().any():
                continue  # a metric this run does not log (no OOD, no DF): not a problem
            bad = int(rows[m].isna().sum())
            if bad == len(rows):
                flags.append(f"{m}: no finite value in the window (NaN/inf), not scored")
            elif bad:
                flags.append(f"{m}: {bad} of {len(rows)} window points NaN/inf, left out")
    seed = _num(cfg.get("seed", 0))
    if not (math.isfinite(seed) and seed == int(seed) and seed >= 0) or isinstance(cfg.get("seed"), bool):
        # seed 0 in its place would merge it with another run's seed 0
        raise ValueError(f"its config.yaml's seed {cfg.get('seed')!r} is not an integer >= 0")
    rec = RunRecord(str(path), str(cfg.get("task", "?")), params["obs"], params["distraction"], setting,
                    params, str(agent), fields, int(seed), status, budget, last,
                    win, source, npts, fallback, scores, flags=flags, config_keys=_config_keys(cfg, path))
    return rec, ev


def _mark_duplicates(records: list[RunRecord]) -> None:
    """Runs with the same setting, task, method and seed (a run folder copied elsewhere, two roots that overlap,
    a short pilot next to the full run): one is used (the largest budget, then finished, then the longest, then
    the first path; a copy with a score before one without), the others are flagged and not scored, so that a
    seed is never counted twice."""
    groups: dict[tuple, list[RunRecord]] = {}
    for r in records:
        groups.setdefault((r.setting, r.task, r.method, r.seed), []).append(r)
    for rs in groups.values():
        if len(rs) < 2:
            continue
        last = lambda r: r.last_step if np.isfinite(r.last_step) else -1.0  # noqa: E731
        unscored = lambda r: not any(np.isfinite(v) for v in r.scores.values())  # noqa: E731 - empty eval.csv
        keep = sorted(rs, key=lambda r: (-r.budget, unscored(r), r.status != "finished", -last(r), -r.n_points,
                                         r.path))[0]
        for r in rs:
            if r is not keep:
                r.duplicate_of = keep.path
                other = f"; budget {r.budget:,} vs {keep.budget:,}" if r.budget != keep.budget else ""
                inert = [k for k in sorted(set(r.agent_fields) | set(keep.agent_fields))
                         if _agent_json(r.agent_fields.get(k)) != _agent_json(keep.agent_fields.get(k))]
                if inert:  # the method label leaves them out (_label_methods): say they differ
                    other += ("; agent fields with no effect for this method differ: " + ", ".join(
                        f"{k}={r.agent_fields.get(k)} vs {keep.agent_fields.get(k)}" for k in inert))
                r.flags.append(f"duplicate of {keep.path} (same setting, task, method and seed{other}): not used")


_DUPLICATE_OF = re.compile(r"duplicate of (.+?) \(same setting")   # the flag of dedupe(), for report.md


def _agent_json(v: Any) -> str:
    return json.dumps(v, sort_keys=True, default=str)


_INERT_CACHE: dict[tuple[str, str], dict[str, str]] = {}


def inert_agent_fields(agent: str, fields: dict) -> dict[str, str]:
    """The agent fields of a run that cannot change what it trains (``lambda_M`` on SAC), with the reason: the
    spec's own :meth:`MethodSpec.inert_fields` of the preset with the recorded fields applied. Empty when the
    preset or a field is unknown here (a plugin not loaded, a config.yaml of another version)."""
    key = (agent, _agent_json(fields))
    if key not in _INERT_CACHE:
        from metricrl.agents.presets import get_preset
        from metricrl.agents.spec import MethodSpec

        try:
            known = set(MethodSpec.field_names()) - {"name"}
            spec = get_preset(agent).replace(**{k: v for k, v in fields.items() if k in known})
            _INERT_CACHE[key] = spec.inert_fields()
        except Exception:  # noqa: BLE001 - no spec to ask: every field counts
            _INERT_CACHE[key] = {}
    return _INERT_CACHE[key]


def _label_methods(records: list[RunRecord]) -> dict[str, dict[str, str]]:
    """Method = agent preset name, plus the agent fields that differ between runs of that preset on the same
    task and setting (fields resolved per task, e.g. from the action repeat, do not split a method), leaving out
    a run's fields that have no effect for its spec (:func:`inert_agent_fields`: ``agent.lambda_M=0.3`` on SAC
    is still ``sac``). Returns preset -> {field: why} for the fields that differ but were not shown for that."""
    by_agent: dict[str, list[RunRecord]] = {}
    for r in records:
        by_agent.setdefault(r.agent, []).append(r)
    ignored: dict[str, dict[str, str]] = {}
    for agent, rs in by_agent.items():
        inert = {id(r): inert_agent_fields(agent, r.agent_fields) for r in rs}
        # the description is prose, not behaviour: an edited one must not split a method (nor fill its label)
        keys = sorted({k for r in rs for k in r.agent_fields} - {"name", "description"})
        cells: dict[tuple, list[RunRecord]] = {}
        for r in rs:
            cells.setdefault((r.task, r.setting), []).append(r)
        if len({str(r.agent_fields.get("description")) for r in rs}) > 1:
            ignored.setdefault(agent, {})["description"] = "a label, not behaviour"
        varying = [k for k in keys if any(
            len({_agent_json(r.agent_fields.get(k)) for r in c if k not in inert[id(r)]}) > 1
            for c in cells.values())]
        for k in keys:
            if k in varying:
                continue
            for c in cells.values():
                why = [inert[id(r)][k] for r in c if k in inert[id(r)]]
                if why and len({_agent_json(r.agent_fields.get(k)) for r in c}) > 1:
                    ignored.setdefault(agent, {})[k] = why[0]
                    break
        for r in rs:
            extra = ",".join(f"{k}={r.agent_fields.get(k)}" for k in varying if k not in inert[id(r)])
            r.method = f"{agent}[{extra}]" if extra else agent
    return ignored
