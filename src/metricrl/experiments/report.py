"""Reports: scores, 95% CIs, tables (Markdown, CSV, LaTeX) and figures (PNG) from run directories.

Scoring (documented in docs/experiments.md):

* run score = mean of the eval points with ``lo <= step <= hi`` (the reporting window). Window: the
  ``--window`` given; else the paper's [1.95M, 2.05M] if the run's budget >= 2.05M; else the last 5% of
  the budget, [0.95 * budget, budget]. No eval point inside -> the last eval point (flagged).
* per task x setting x method: mean over seeds, 95% CI = Student-t interval over seeds
  (mean +- t_{0.975, n-1} * sd / sqrt(n), sd with ddof=1); one seed -> CI NaN (flagged).
* across tasks (per setting x method), with rliable: the mean over tasks of the per-task means and the IQM
  of all run scores, 95% CIs by rliable's stratified bootstrap (``rly.get_interval_estimates``; seeds
  resampled within each task, percentile interval) or, for the mean with ``--agg-ci seed-t``, a
  t-interval over seeds of the per-seed average over tasks; and rliable's probability of improvement
  over a baseline method. Without rliable: point estimates only, with a warning.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import sys
import textwrap
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import pandas as pd
from metricrl import yamlio
from metricrl.experiments import paper_numbers as paper
from metricrl.envs.distractions import MEDIA_DISTRACTIONS, uses_offline_media

METRICS = ("return_id", "return_ood", "df_id", "df_ood")
PAPER_WINDOW = paper.REPORT_WINDOW
CI_LEVEL = 0.95


# Possible values: DMC episode returns lie in [0, 1000]; DF = (neg - pos)/(neg + pos) in [-1, 1].
_METRIC_RANGE = {"return": (0.0, 1000.0), "df": (-1.0, 1.0), "gap": (-1000.0, 1000.0)}


# ----------------------------------------------------------------------------- statistics

def t_interval(values: Iterable[float], level: float = CI_LEVEL) -> tuple[float, float, int]:
    """(mean, half-width, n) of the Student-t interval; half-width NaN with fewer than 2 values."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    n = len(x)
    if n == 0:
        return math.nan, math.nan, 0
    if n == 1:
        return float(x[0]), math.nan, 1
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return float(x.mean()), half, n


def t_bands(values: np.ndarray, level: float = CI_LEVEL) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`t_interval` of every column of a (runs x points) array at once: (mean, half-width, n) arrays over
    each column's finite values (NaN / inf left out); mean NaN with none, half-width NaN with fewer than 2.
    One vectorised t quantile over the distinct n (the curves' per-point t_interval was most of a figure)."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    n = ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(ok, v, 0.0).sum(axis=0) / n
        sd = np.sqrt((np.where(ok, v - mean, 0.0) ** 2).sum(axis=0) / (n - 1))
    half = np.full(n.shape, math.nan)
    many = n >= 2
    if many.any():
        ns, inv = np.unique(n[many], return_inverse=True)
        half[many] = stats.t.ppf(0.5 + level / 2, ns - 1)[inv] * sd[many] / np.sqrt(n[many])
    return mean, half, n


def iqm(x: np.ndarray) -> float:
    from scipy import stats

    return float(stats.trim_mean(np.asarray(x, float), 0.25)) if len(x) else math.nan


_RLIABLE: dict[str, Any] = {}


def rliable_modules() -> tuple[Any, Any] | None:
    """(rliable.library, rliable.metrics), or None (with a warning, once) if rliable does not import."""
    if "mods" not in _RLIABLE:
        try:
            import rliable.library as rly
            from rliable import metrics as rmetrics

            _RLIABLE["mods"], _RLIABLE["error"] = (rly, rmetrics), ""
        except Exception as e:  # noqa: BLE001 - any import failure (e.g. arch vs pandas) degrades the report
            _RLIABLE["mods"], _RLIABLE["error"] = None, f"{type(e).__name__}: {e}"
            warnings.warn(f"rliable does not import ({_RLIABLE['error']}): aggregates have no bootstrap CIs "
                          "and no probability of improvement", RuntimeWarning, stacklevel=2)
    return _RLIABLE["mods"]


def rliable_error() -> str:
    rliable_modules()
    return _RLIABLE["error"]


def score_matrix(per_task: dict[str, dict[int, float]]) -> tuple[np.ndarray, list[str], int]:
    """rliable's (runs x tasks) matrix from task -> {seed: score}: n = the smallest seed count of a task, and per
    task n of its seeds, the seeds present in every task first (then the lowest others). With the same seeds in
    every task that is all of them. rliable's stratified bootstrap and probability of improvement resample each
    task on its own, so which seed shares a row does not matter. Returns the matrix, its task order and the
    number of runs left out."""
    tasks = sorted(per_task)
    if not tasks:
        return np.zeros((0, 0)), tasks, 0
    common = set.intersection(*(set(per_task[t]) for t in tasks))
    n = min(len(per_task[t]) for t in tasks)
    cols = [[per_task[t][s] for s in sorted(per_task[t], key=lambda s: (s not in common, s))[:n]] for t in tasks]
    mat = np.array(cols, float).T.reshape(-1, len(tasks))
    return mat, tasks, int(sum(len(per_task[t]) for t in tasks) - mat.size)


def rliable_aggregate(mat: np.ndarray, reps: int = 2000, level: float = CI_LEVEL, seed: int = 0
                      ) -> dict[str, float]:
    """Mean (over tasks of per-task means) and IQM of a (runs x tasks) matrix with rliable's
    stratified-bootstrap percentile CIs (runs resampled within each task). CIs are NaN with one run per
    task, reps <= 0, or without rliable.

    Computed with numpy, as rliable 1.2 does it (``rly.get_interval_estimates`` with ``aggregate_mean`` and
    ``aggregate_iqm``: a Python loop of arch resamples, ~0.4 s per call): per resample one
    ``choice(runs, (runs, tasks))`` run index per cell, in rliable's order, from ``RandomState(seed)`` (rliable
    draws them from the global np.random whatever random_state says, so its CIs changed between reports); the
    mean of task means and scipy's 25 % trimmed mean of each resample; arch's percentile interval. Equal to
    rliable's after ``np.random.seed(seed)``, up to float rounding (tested)."""
    mat = np.asarray(mat, float)
    out = dict(mean=float(np.mean(mat.mean(axis=0))) if mat.size else math.nan,
               iqm=iqm(mat.ravel()), lo=math.nan, hi=math.nan, iqm_lo=math.nan, iqm_hi=math.nan)
    if rliable_modules() is None or mat.ndim != 2 or mat.shape[0] < 2 or reps <= 0:
        return out
    n_runs, n_tasks = mat.shape
    cells = n_runs * n_tasks
    cut = int(0.25 * cells)  # scipy.stats.trim_mean(x, 0.25) keeps the sorted values [cut, cells - cut)
    rs = np.random.RandomState(seed)
    chunk = max(1, min(reps, _POI_CHUNK // cells))
    means, iqms = np.empty(reps), np.empty(reps)
    tasks = np.arange(n_tasks)
    for start in range(0, reps, chunk):
        c = min(chunk, reps - start)
        # one call draws what c successive (runs, tasks) calls would: legacy RandomState streams are fixed
        idx = rs.choice(n_runs, (c, n_runs, n_tasks))
        x = mat[idx, tasks]                                         # (resample, run, task)
        means[start:start + c] = x.mean(axis=1).mean(axis=1)
        flat = np.partition(x.reshape(c, cells), (cut, cells - cut - 1), axis=1)
        iqms[start:start + c] = flat[:, cut:cells - cut].mean(axis=1)
    alpha = (1.0 - level) / 2  # arch's percentile interval, as rliable calls it
    q = [100 * alpha, 100 * (1.0 - alpha)]
    out["lo"], out["hi"] = (float(v) for v in np.percentile(means, q))
    out["iqm_lo"], out["iqm_hi"] = (float(v) for v in np.percentile(iqms, q))
    return out


def ragged_mean_ci(per_task: Sequence[Sequence[float]], reps: int = 2000, level: float = CI_LEVEL, seed: int = 0
                   ) -> tuple[float, float]:
    """Stratified-bootstrap percentile CI of the mean of task means when tasks have unequal run counts: each
    resample draws, per task, as many of its own runs (with replacement) as it has. With equal counts this is
    the same estimator as :func:`rliable_aggregate`'s (another random stream). (NaN, NaN) without a task of
    two or more runs, or for reps <= 0."""
    xs = [np.asarray(x, float) for x in per_task if len(x)]
    if not xs or max(len(x) for x in xs) < 2 or reps <= 0:
        return math.nan, math.nan
    rs = np.random.RandomState(seed)
    total = np.zeros(reps)
    for x in xs:
        total += x[rs.randint(len(x), size=(reps, len(x)))].mean(axis=1)
    alpha = (1.0 - level) / 2
    lo, hi = np.percentile(total / len(xs), [100 * alpha, 100 * (1.0 - alpha)])
    return float(lo), float(hi)


_POI_CHUNK = 2 ** 20  # rliable_poi: bootstrap draws per chunk of resamples (~25 MB of intermediates)


def rliable_poi(x: np.ndarray, y: np.ndarray, reps: int = 2000, level: float = CI_LEVEL, seed: int = 0
                ) -> tuple[float, float, float]:
    """rliable's probability of improvement P(X > Y) (Mann-Whitney per task, averaged over tasks) of two
    (runs x tasks) matrices over the same tasks, with its stratified independent bootstrap percentile CI.

    Computed with numpy, as rliable 1.2 defines it (``metrics.probability_of_improvement`` in
    ``rly.get_interval_estimates``, which cost a scipy Mann-Whitney test per task per resample): per task
    U / (n_x n_y) = P(X > Y) + P(X = Y) / 2 over all run pairs, averaged over tasks; per resample each task's
    x runs and y runs are drawn with replacement, independently, in rliable's order (x's then y's index
    matrix, ``choice``), but from ``RandomState(seed)``: rliable draws from the global np.random whatever
    random_state says, so its CIs changed between reports. The point estimate and the CI equal rliable's
    (the latter after ``np.random.seed(seed)``). Resamples are evaluated in chunks (bounded memory)."""
    if rliable_modules() is None:  # as before: without rliable the report has no probability of improvement
        return math.nan, math.nan, math.nan
    x, y = np.asarray(x, float), np.asarray(y, float)
    nx, ny, n_tasks = x.shape[0], y.shape[0], x.shape[1]
    # g[t, i, j] = 1 if x_i > y_j on task t, 0.5 if equal, else 0: U of a resample = sum_ij cx_i g_ij cy_j
    # (cx, cy: how often each run was drawn), all sums of halves, so exact in float64 in any order
    xt, yt = x.T[:, :, None], y.T[:, None, :]
    g = (xt > yt) + 0.5 * (xt == yt)
    point = float(np.mean(g.sum(axis=(1, 2)) / (nx * ny)))
    if reps <= 0 or (nx < 2 and ny < 2):
        return point, math.nan, math.nan
    rs = np.random.RandomState(seed)
    chunk = max(1, min(reps, _POI_CHUNK // max(1, n_tasks * (nx + ny))))
    boot = np.empty(reps)
    cells = np.arange(chunk * n_tasks).reshape(chunk, 1, n_tasks)  # (resample, task) cell of each draw
    for start in range(0, reps, chunk):
        c = min(chunk, reps - start)
        ix, iy = np.empty((c, nx, n_tasks), np.intp), np.empty((c, ny, n_tasks), np.intp)
        for r in range(c):
            ix[r], iy[r] = rs.choice(nx, (nx, n_tasks)), rs.choice(ny, (ny, n_tasks))
        cx = np.bincount((cells[:c] * nx + ix).ravel(), minlength=c * n_tasks * nx).reshape(c, n_tasks, nx)
        cy = np.bincount((cells[:c] * ny + iy).ravel(), minlength=c * n_tasks * ny).reshape(c, n_tasks, ny)
        # (task, resample, y run) = sum_i cx g, then sum_j with cy: U per (task, resample)
        u = (np.matmul(cx.transpose(1, 0, 2).astype(float), g) * cy.transpose(1, 0, 2)).sum(axis=2)
        boot[start:start + c] = np.mean(np.ascontiguousarray(u.T) / (nx * ny), axis=1)
    alpha = (1.0 - level) / 2  # arch's percentile interval, as rliable calls it
    lo, hi = np.percentile(boot, [100 * alpha, 100 * (1.0 - alpha)])
    return point, float(lo), float(hi)


def seed_t_aggregate(per_task_by_seed: Sequence[dict[int, float]], level: float = CI_LEVEL) -> dict[str, float]:
    """Per-seed average over tasks (seeds present in every task), then a t-interval over seeds."""
    common = set.intersection(*(set(d) for d in per_task_by_seed)) if per_task_by_seed else set()
    avgs = [float(np.mean([d[s] for d in per_task_by_seed])) for s in sorted(common)]
    mean, half, n = t_interval(avgs, level)
    return dict(mean=mean, lo=mean - half, hi=mean + half, n_seeds=n)


# ----------------------------------------------------------------------------- runs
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


# ----------------------------------------------------------------------------- tables
def per_task_table(records: list[RunRecord], metrics: Sequence[str]) -> pd.DataFrame:
    rows = []
    groups: dict[tuple, list[RunRecord]] = {}
    for r in records:
        groups.setdefault((r.setting, r.task, r.method), []).append(r)
    for (setting, task, method), rs in sorted(groups.items(), key=lambda kv: (
            setting_key(kv[0][0], kv[1][0].params), paper.task_rank(kv[0][1], kv[1][0].obs), kv[0][2])):
        for m in metrics:
            vals = [r.scores.get(m, math.nan) for r in rs]
            if not any(np.isfinite(v) for v in vals):
                continue
            mean, half, n = t_interval(vals)
            scored = [r for r, v in zip(rs, vals) if np.isfinite(v)]   # the runs behind the cell's numbers
            flags = []
            if n == 1:
                flags.append("one seed: no CI")
            if any(r.status != "finished" for r in scored):   # as aggregate_table: a run without a score is not in it
                flags.append("includes unfinished runs")
            if any(r.fallback for r in scored):
                flags.append("some runs: last point, not window")
            if any(r.offline_media for r in rs):
                flags.append(OFFLINE_MEDIA)
            wins = {tuple(r.window) for r in rs if np.isfinite(r.scores.get(m, math.nan))}
            if len(wins) > 1:
                flags.append(_mixed_windows(wins))
            if _trivial_df(m, rs[0].distraction):
                flags.append(_TRIVIAL_DF)
            rows.append(dict(setting=setting, obs=rs[0].obs, distraction=rs[0].distraction, task=task,
                             method=method, metric=m, n_seeds=n, mean=mean, ci=half, ci_lo=mean - half,
                             ci_hi=mean + half, seeds=",".join(str(r.seed) for r in sorted(rs, key=lambda r: r.seed)
                                                              if np.isfinite(r.scores.get(m, math.nan))),
                             flags="; ".join(flags)))
    return pd.DataFrame(rows, columns=["setting", "obs", "distraction", "task", "method", "metric", "n_seeds",
                                       "mean", "ci", "ci_lo", "ci_hi", "seeds", "flags"])


#: a fixed image in the ID env makes every positive equal its anchor (pos = 0, decisions #12): see docs
OFFLINE_MEDIA = "offline media (no media_dir / media_eval_dir: the bundled clips, not the paper's Kinetics)"
_TRIVIAL_DF = "ID DF = 1 by construction (one fixed image: positives equal their anchors; use df_ood)"


def _trivial_df(metric: str, distraction: str) -> bool:
    return metric == "df_id" and distraction in ("images", "images_gray")


def _mixed_windows(wins: Iterable[tuple[float, float]]) -> str:
    """Flag for a cell whose runs were scored in different windows (e.g. a short pilot next to full runs)."""
    return "mixed reporting windows: " + ", ".join(f"[{_fmt_num(a)}, {_fmt_num(b)}]" for a, b in sorted(wins))


def _bar(total: int, desc: str, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not progress or total == 0, file=sys.stderr, leave=False,
                dynamic_ncols=True)


def aggregate_table(records: list[RunRecord], metrics: Sequence[str], method: str = "bootstrap",
                    reps: int = 2000, progress: bool = False) -> pd.DataFrame:
    rows = []
    groups: dict[tuple, dict[str, list[RunRecord]]] = {}
    for r in records:
        groups.setdefault((r.setting, r.method), {}).setdefault(r.task, []).append(r)
    all_tasks: dict[str, set] = {}
    for (setting, _), by_task in groups.items():
        all_tasks.setdefault(setting, set()).update(by_task)
    bar = _bar(len(groups) * len(metrics), f"bootstrap CIs ({reps} resamples)", progress)
    params = {r.setting: r.params for r in records}
    for (setting, meth), by_task in sorted(groups.items(), key=lambda kv: (setting_key(kv[0][0], params[kv[0][0]]),
                                                                           kv[0][1])):
        for m in metrics:
            bar.update(1)
            per_task = {t: {r.seed: r.scores.get(m, math.nan) for r in rs} for t, rs in by_task.items()}
            per_task = {t: {s: v for s, v in d.items() if np.isfinite(v)} for t, d in per_task.items()}
            per_task = {t: d for t, d in per_task.items() if d}
            if not per_task:
                continue
            mat, _, dropped = score_matrix(per_task)
            boot = rliable_aggregate(mat, reps=reps)
            n_runs = int(sum(len(d) for d in per_task.values()))
            if dropped:
                # the mean of task means over every run, and its CI by resampling each task's own runs (the
                # matrix's CI would describe another subset: a mean outside its own interval); IQM from the matrix
                boot["mean"] = float(np.mean([np.mean(list(d.values())) for d in per_task.values()]))
                if rliable_modules() is not None:
                    boot["lo"], boot["hi"] = ragged_mean_ci([list(d.values()) for d in per_task.values()], reps)
            mean = boot["mean"]
            if method == "seed-t":  # mean and interval over the seeds present in every task
                st = seed_t_aggregate(list(per_task.values()))
                lo, hi = st["lo"], st["hi"]
                if dropped:
                    mean = st["mean"]
            else:
                lo, hi = boot["lo"], boot["hi"]
            missing = sorted(all_tasks[setting] - set(per_task))
            flags = []
            if missing:
                flags.append("missing tasks: " + ",".join(missing))
            if dropped and method == "seed-t":
                flags.append(f"unequal seeds across tasks: mean and seed-t CI over the {st['n_seeds']} seed(s) "
                             f"present in every task, IQM over {mat.shape[0]} seed(s) per task ({dropped} run(s) "
                             "left out of the IQM)")
            elif dropped:
                flags.append(f"unequal seeds across tasks: mean and its CI over every run (each task resampled "
                             f"on its own); IQM and its CI over {mat.shape[0]} seed(s) per task ({dropped} run(s) "
                             "left out of the IQM)")
            if mat.shape[0] < 2:
                flags.append("a task with one seed: no CI" if n_runs > len(per_task) else "one seed per task: no CI")
            scored = [r for rs in by_task.values() for r in rs if np.isfinite(r.scores.get(m, math.nan))]
            if any(r.status != "finished" for r in scored):
                flags.append("includes unfinished runs")
            if any(r.fallback for r in scored):
                flags.append("some runs: last point, not window")
            wins = {tuple(r.window) for r in scored}
            if len(wins) > 1:
                flags.append(_mixed_windows(wins))
            if _trivial_df(m, next(iter(by_task.values()))[0].distraction):
                flags.append(_TRIVIAL_DF)
            rows.append(dict(setting=setting, method=meth, metric=m, n_tasks=len(per_task),
                             n_runs=n_runs, mean=mean, ci_lo=lo, ci_hi=hi,
                             ci_method=method, iqm=boot["iqm"], iqm_lo=boot["iqm_lo"], iqm_hi=boot["iqm_hi"],
                             flags="; ".join(flags)))
    bar.close()
    return pd.DataFrame(rows, columns=["setting", "method", "metric", "n_tasks", "n_runs", "mean", "ci_lo",
                                       "ci_hi", "ci_method", "iqm", "iqm_lo", "iqm_hi", "flags"])


def _task_seed_scores(records: list[RunRecord], metric: str) -> dict[tuple, dict[str, dict[int, float]]]:
    """(setting, method) -> task -> {seed: finite score}."""
    out: dict[tuple, dict[str, dict[int, float]]] = {}
    for r in records:
        v = r.scores.get(metric, math.nan)
        if np.isfinite(v):
            out.setdefault((r.setting, r.method), {}).setdefault(r.task, {})[r.seed] = v
    return out


def pick_baseline(methods: Iterable[str], baseline: str = "sac") -> str | None:
    ms = _order_methods(methods)
    return baseline if baseline in ms else (ms[0] if ms else None)


def group_baseline(group: str, members: Sequence[str], baseline: str = "sac") -> str | None:
    """The comparison point of a figure group: ``baseline`` for the 7 methods, its -ln for the -ln group, the
    method the variants vary (DBC-normed with LN, SimSR), the acting agent's own encoder for the isolated rows
    (sac-ln, or sac for -nobaseln and on pixels, whose sac already has LN); the first method in the paper's
    order when that one did not run."""
    stem = baseline.removesuffix("-ln")  # --baseline simsr or simsr-ln: simsr among the 7, simsr-ln among -ln
    want = {"": stem, "ln": stem + "-ln", "dbc-normed-variants": "dbc-normed-ln",
            "simsr-variants": "simsr"}.get(group)
    if group.startswith("isolated"):
        want = "sac" if group.endswith("-nobaseln") or "sac-ln" not in members else "sac-ln"
    return pick_baseline(members, want or baseline)


def with_pixel_ref(group: str, members: list[str], obs: str, methods: Iterable[str]) -> list[str]:
    """``members`` of a figure group in a setting of ``obs``: on pixels the encoders end in LayerNorm already,
    so plain ``sac`` is the isolated rows' acting agent there (the isolated_pixels sweep runs ``sac``)."""
    if obs == "pixels" and group.startswith("isolated") and not group.endswith("-nobaseln"):
        return list(dict.fromkeys(members + [m for m in methods if m.split("[")[0] == "sac"]))
    return members


def poi_table(records: list[RunRecord], metrics: Sequence[str], baseline: str = "sac", reps: int = 2000,
              progress: bool = False) -> pd.DataFrame:
    """Per method group (:func:`figure_groups`) x setting x metric: rliable's probability of improvement
    P(method > the group's baseline) over the tasks both have, with a 95% stratified bootstrap CI. Baselines:
    :func:`group_baseline` (``baseline`` for the paper's 7 methods)."""
    rows = []
    scores_by_metric = {m: _task_seed_scores(records, m) for m in metrics}
    groups = figure_groups(r.method for r in records)
    methods = list(dict.fromkeys(r.method for r in records))
    obs_of = {r.setting: r.params.get("obs", "state") for r in records}
    jobs = []
    for m in metrics:
        scores = scores_by_metric[m]
        for setting in sorted({k[0] for k in scores}):
            present = {k[1] for k in scores if k[0] == setting}
            for group, members in groups.items():
                ms = [x for x in with_pixel_ref(group, members, obs_of[setting], methods) if x in present]
                base = group_baseline(group, ms, baseline)
                jobs += [(m, setting, group, meth, base) for meth in _order_methods(ms) if meth != base]
    bar = _bar(len(jobs), f"probability of improvement ({reps} resamples)", progress)
    for m, setting, group, meth, base in jobs:
        bar.update(1)
        scores = scores_by_metric[m]
        x, y = scores[(setting, meth)], scores[(setting, base)]
        tasks = sorted(set(x) & set(y))
        if not tasks:
            continue
        mx, _, dx = score_matrix({t: x[t] for t in tasks})
        my, _, dy = score_matrix({t: y[t] for t in tasks})
        p, lo, hi = rliable_poi(mx, my, reps=reps)
        flags = []
        if set(x) != set(y):
            flags.append(f"tasks in common only ({len(tasks)})")
        if dx or dy:
            flags.append(f"unequal seeds across tasks: {dx + dy} run(s) left out")
        if mx.shape[0] == 1 and my.shape[0] == 1:  # Mann-Whitney of one run against one: P is 0, 0.5 or 1
            flags.append("one run per task: P is 0, 0.5 or 1 per task, no CI")
        elif mx.shape[0] == 1 or my.shape[0] == 1:   # the CI resamples the other side only
            flags.append(f"one run per task of {meth if mx.shape[0] == 1 else base}: the CI resamples "
                         f"{base if mx.shape[0] == 1 else meth}'s runs only")
        rows.append(dict(setting=setting, metric=m, group=group, method=meth, baseline=base, n_tasks=len(tasks),
                         n_runs=mx.size, n_runs_baseline=my.size, poi=p, poi_lo=lo, poi_hi=hi,
                         flags="; ".join(flags)))
    bar.close()
    return pd.DataFrame(rows, columns=["setting", "metric", "group", "method", "baseline", "n_tasks", "n_runs",
                                       "n_runs_baseline", "poi", "poi_lo", "poi_hi", "flags"])


def gap_records(records: list[RunRecord]) -> list[RunRecord]:
    """Copies of runs with both ID and OOD returns, scored by the ID - OOD reward gap."""
    out = []
    for r in records:
        a, b = r.scores.get("return_id", math.nan), r.scores.get("return_ood", math.nan)
        if np.isfinite(a) and np.isfinite(b):
            c = RunRecord(**{**r.__dict__, "scores": {"gap_id_ood": a - b}, "flags": list(r.flags)})
            out.append(c)
    return out


def task_levels_table(per_task: pd.DataFrame) -> pd.DataFrame:
    """Reproduction of tab:state_levels / tab:pixel_levels: per task, Avg over (settings x methods) of the
    return_id task means, Max / Min over methods of their average over settings, with the paper's. Methods: the
    paper's 7 compared methods (tab:cand_summary) where any of them ran, so that the ablation, -ln and isolated
    runs of the same folder do not count; else every method."""
    rows = []
    pt = per_task[per_task.metric == "return_id"]
    base = pt.method.str.split("[").str[0]
    if base.isin(paper.METHODS).any():
        pt = pt[base.isin(paper.METHODS)]
    for obs, df in pt.groupby("obs"):
        if obs == "state":
            df = df[df.distraction == "gaussian"]
        for task, d in df.groupby("task"):
            by_method = d.groupby("method")["mean"].mean()
            ref = paper.task_level(task, obs) or {}
            hi, lo = float(by_method.max()), float(by_method.min())
            rows.append(dict(obs=obs, task=task, avg=float(d["mean"].mean()), max=hi, min=lo,
                             # how well the task tells agents apart (the paper's Max/Min column)
                             max_min=hi / lo if lo > 0 else math.nan, n_settings=d.setting.nunique(),
                             n_methods=len(by_method), paper_avg=ref.get("avg", math.nan),
                             paper_max=ref.get("max", math.nan), paper_min=ref.get("min", math.nan),
                             paper_max_min=ref.get("ratio", math.nan), paper_level=ref.get("level", "")))
    out = pd.DataFrame(rows, columns=["obs", "task", "avg", "paper_avg", "max", "paper_max", "min", "paper_min",
                                      "max_min", "paper_max_min", "paper_level", "n_settings", "n_methods"])
    # state first, as the paper (tab:state_levels, then tab:pixel_levels); "pixels" sorts before "state" as text
    return out.sort_values(["obs", "paper_avg"], ascending=[False, False], na_position="last")


def ln_table(per_task: pd.DataFrame) -> pd.DataFrame:
    """tab:5.2ln: per setting x task x method, R (method) and R' (method-ln), with the paper's."""
    pt = per_task[per_task.metric == "return_id"].set_index(["setting", "task", "method"])
    rows = []
    none = (math.nan, math.nan)
    for (setting, task, meth), row in pt.iterrows():
        # isolated-<m>-ln puts LayerNorm on phi~, not on the acting agent's representation: not an R / R' pair
        if meth.endswith("-ln") or meth.startswith("isolated-") or (setting, task, meth + "-ln") not in pt.index:
            continue
        ln = pt.loc[(setting, task, meth + "-ln")]
        # the paper's table is of state tasks with IID Gaussian noise: no paper numbers beside other settings
        paper_setting = row["obs"] == "state" and row["distraction"] == "gaussian"
        pr = (paper.ln_paper(task, meth, False) if paper_setting else None) or none
        pl = (paper.ln_paper(task, meth, True) if paper_setting else None) or none
        rows.append(dict(setting=setting, task=task, method=meth, R=row["mean"], R_ci=row["ci"],
                         R_ln=ln["mean"], R_ln_ci=ln["ci"], diff=ln["mean"] - row["mean"],
                         paper_R=pr[0], paper_R_ci=pr[1], paper_R_ln=pl[0], paper_R_ln_ci=pl[1],
                         paper_diff=pl[0] - pr[0]))
    out = pd.DataFrame(rows, columns=["setting", "task", "method", "R", "R_ci", "R_ln", "R_ln_ci", "diff",
                                      "paper_R", "paper_R_ci", "paper_R_ln", "paper_R_ln_ci", "paper_diff"])
    rank = {m: i for i, m in enumerate(_order_methods(out.method.unique()))}   # the paper's method order
    obs = dict(zip(pt.index.get_level_values("setting"), pt["obs"]))
    order = sorted(range(len(out)), key=lambda i: (list(dict.fromkeys(out.setting)).index(out.setting.iat[i]),
                                                   paper.task_rank(out.task.iat[i], obs[out.setting.iat[i]]),
                                                   rank[out.method.iat[i]]))
    return out.iloc[order].reset_index(drop=True)


MAX_REPS = 1_000_000


def update_time_table(path: str | Path) -> pd.DataFrame:
    """From a CSV with columns method, obs, ms (ms per model update; repeats are averaged): the multiple of
    SAC's time per obs, with the paper's tab:model_update_time ratio."""
    try:
        df = pd.read_csv(path)
    except (pd.errors.EmptyDataError, pd.errors.ParserError, UnicodeDecodeError) as e:
        raise ValueError(f"--update-times {path}: not a CSV with columns method, obs, ms ({e})") from None
    missing = {"method", "obs", "ms"} - set(df.columns)
    if missing:
        raise ValueError(f"{path}: update-time CSV needs columns method, obs, ms (missing {sorted(missing)})")
    df["obs"] = df["obs"].replace({"pixel": "pixels"})
    ms = pd.to_numeric(df["ms"], errors="coerce")
    bad = df[~(np.isfinite(ms) & (ms > 0)) | ~df["obs"].isin(["state", "pixels"])]
    if len(bad):  # text ms was a pandas traceback; -2 / 0 / nan / inf and obs=stat gave wrong or blank ratios
        r = bad.iloc[0]
        why = (f"has obs {r['obs']!r}, not state or pixels" if r["obs"] not in ("state", "pixels")
               else "needs ms, a finite number > 0")
        more = f" ({len(bad)} such rows)" if len(bad) > 1 else ""
        raise ValueError(f"--update-times {path}: line {int(bad.index[0]) + 2} ({r['method']}, {r['obs']}, "
                         f"{r['ms']}) {why}{more}")
    df["ms"] = ms
    if "precision" in df and (df["precision"] == "fp32").any():
        df = df[df["precision"] == "fp32"]    # the paper's numerics (bench_update.py --csv also writes bf16 rows)
    g = df.groupby(["obs", "method"], as_index=False)["ms"].mean()
    rows = []
    for obs, d in g.groupby("obs"):
        sac = d[d.method == "sac"]["ms"]
        base = float(sac.iloc[0]) if len(sac) else math.nan
        for _, r in d.iterrows():
            rows.append(dict(obs=obs, method=r.method, ms=r.ms, ratio=r.ms / base if base else math.nan,
                             paper_ratio=paper.UPDATE_TIME_RATIO.get(obs, {}).get(r.method, math.nan)))
    return pd.DataFrame(rows, columns=["obs", "method", "ms", "ratio", "paper_ratio"])


# ----------------------------------------------------------------------------- text output
def _cell(v: Any, digits: int = 1) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.{digits}f}"
    return str(v)


def _pm(mean: float, ci: float, digits: int = 1) -> str:
    if not np.isfinite(mean):
        return ""
    return f"{mean:.{digits}f} ± {ci:.{digits}f}" if np.isfinite(ci) else f"{mean:.{digits}f} (1 seed)"


def markdown_table(df: pd.DataFrame, digits: int = 1) -> str:
    if df.empty:
        return "_(none)_\n"
    cols = list(df.columns)
    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        # a cell is one line (a YAML error message spans several, which ends the table)
        lines.append("| " + " | ".join(" ".join(_cell(row[c], digits).split()).replace("|", "\\|")
                                       for c in cols) + " |")
    return "\n".join(lines) + "\n"


def _tex(s: str) -> str:
    return str(s).replace("\\", "/").replace("_", r"\_").replace("%", r"\%").replace("&", r"\&").replace("#", r"\#")


def _tex_pm(mean: float, ci: float, digits: int = 1) -> str:
    if not np.isfinite(mean):
        return "--"
    return (f"{mean:.{digits}f}{{\\footnotesize $\\pm${ci:.{digits}f}}}" if np.isfinite(ci)
            else f"{mean:.{digits}f}")


def latex_per_task(per_task: pd.DataFrame, setting: str, metric: str) -> str:
    d = per_task[(per_task.setting == setting) & (per_task.metric == metric)]
    methods = _order_methods(d.method.unique())
    tasks = list(dict.fromkeys(d.task))
    lines = [r"\begin{table}[htbp]", r"\centering",
             f"\\caption{{{_tex(metric)} per task, setting {_tex(setting)} (mean $\\pm$ 95\\% CI over seeds).}}",
             f"\\label{{tab:{_slug(setting)}_{metric}}}",
             r"\begin{adjustbox}{max width=\linewidth}", r"\begin{tabular}{l" + "c" * len(methods) + "}",
             r"\toprule", "Task & " + " & ".join(_tex(m) for m in methods) + r" \\", r"\midrule"]
    idx = d.set_index(["task", "method"])
    for t in tasks:
        cells = [(_tex_pm(idx.loc[(t, m), "mean"], idx.loc[(t, m), "ci"], 3 if metric.startswith(("df", "pos", "neg"))
                          else 1) if (t, m) in idx.index else "--")
                 for m in methods]
        lines.append(_tex(t) + " & " + " & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{adjustbox}", r"\end{table}", ""]
    return "\n".join(lines)


def _shade(diff: float, scale: float = 600.0) -> str:
    """\\cellcolor for R' - R: red if positive, blue if negative, darker for larger |diff| (2..60)."""
    if not np.isfinite(diff) or diff == 0:
        return ""
    level = int(min(60, max(2, round(abs(diff) / scale * 60))))
    return f"\\cellcolor{{{'red' if diff > 0 else 'blue'}!{level}}} "


def latex_ln_table(ln: pd.DataFrame, setting: str, paper_rows: bool = True) -> str:
    d = ln[ln.setting == setting]
    methods = _order_methods(d.method.unique())
    tasks = list(dict.fromkeys(d.task))
    idx = d.set_index(["task", "method"])
    lines = [r"% needs \usepackage{booktabs,multirow,adjustbox,colortbl} and \usepackage[table]{xcolor}",
             r"\begin{table}[t]", r"\centering",
             f"\\caption{{Reward without ($R$) and with LayerNorm ($R'$), setting {_tex(setting)}. "
             r"$R'$ cells: \colorbox{red!20}{red} if $R'-R>0$, \colorbox{blue!20}{blue} if $R'-R<0$, darker for "
             r"larger magnitude." + (r" Rows marked (paper) are the published tab:5.2ln values, shaded by the "
                                    r"same rule as ours (not the paper's own shades)." if paper_rows else "")
             + "}", f"\\label{{tab:ln_{_slug(setting)}}}", r"\begin{adjustbox}{max width=\linewidth}",
             r"\begin{tabular}{ll" + "c" * len(methods) + "}", r"\toprule",
             r"\textbf{Task} & & " + " & ".join(r"\textbf{" + _tex(paper.METHOD_LABELS.get(m, m)) + "}"
                                                for m in methods) + r" \\", r"\midrule"]
    for t in tasks:
        nrows = 4 if paper_rows and t in paper.LN_TABLE_R else 2
        r_cells, l_cells, pr_cells, pl_cells = [], [], [], []
        for m in methods:
            if (t, m) not in idx.index:
                r_cells.append("--"), l_cells.append("--"), pr_cells.append("--"), pl_cells.append("--")
                continue
            row = idx.loc[(t, m)]
            r_cells.append(_tex_pm(row.R, row.R_ci))
            l_cells.append(_shade(row["diff"]) + _tex_pm(row.R_ln, row.R_ln_ci))
            pr_cells.append(_tex_pm(row.paper_R, row.paper_R_ci))
            pl_cells.append(_shade(row.paper_diff) + _tex_pm(row.paper_R_ln, row.paper_R_ln_ci))
        lines.append(f"\\multirow{{{nrows}}}{{*}}{{\\textbf{{{_tex(t)}}}}} & $R$ & " + " & ".join(r_cells) + r" \\")
        lines.append(" & $R'$ & " + " & ".join(l_cells) + r" \\")
        if nrows == 4:
            lines.append(" & $R$ (paper) & " + " & ".join(pr_cells) + r" \\")
            lines.append(" & $R'$ (paper) & " + " & ".join(pl_cells) + r" \\")
        lines.append(r"\midrule")
    lines[-1] = r"\bottomrule"
    lines += [r"\end{tabular}", r"\end{adjustbox}", r"\end{table}", ""]
    return "\n".join(lines)


def latex_update_time(ut: pd.DataFrame) -> str:
    methods = _order_methods(ut.method.unique())
    lines = [r"\begin{table}[t]", r"\centering",
             r"\caption{Relative model-update time (multiple of SAC); (paper): tab:model\_update\_time.}",
             r"\begin{tabular}{l" + "c" * len(methods) + "}", r"\toprule",
             " & " + " & ".join(_tex(paper.METHOD_LABELS.get(m, m)) for m in methods) + r" \\", r"\midrule"]
    for obs, d in ut.groupby("obs"):
        idx = d.set_index("method")
        lines.append(_tex(obs) + " & " + " & ".join(
            f"{idx.loc[m, 'ratio']:.2f}" if m in idx.index and np.isfinite(idx.loc[m, "ratio"]) else "--"
            for m in methods) + r" \\")
        lines.append(_tex(obs) + " (paper) & " + " & ".join(
            f"{paper.UPDATE_TIME_RATIO.get(obs, {}).get(m, math.nan):.2f}"
            if m in paper.UPDATE_TIME_RATIO.get(obs, {}) else "--" for m in methods) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}", ""]
    return "\n".join(lines)


def _order_methods(methods: Iterable[str]) -> list[str]:
    order = {m: i for i, m in enumerate(paper.METHODS)}

    def key(m: str):
        base = m.split("[")[0]
        stem = base.removesuffix("-ln")
        return (order.get(stem, len(order)), stem, base.endswith("-ln"), m)

    return sorted(set(methods), key=key)


def isolated_parts(name: str) -> tuple[str, str]:
    """``isolated-<objective>[-zp][-ln][-nobaseln]`` -> (objective, suffix), e.g. ("dbc", "-zp-ln")."""
    rest, suffix = name[len("isolated-"):], ""
    for tok in ("-nobaseln", "-ln", "-zp"):
        if rest.endswith(tok) and rest != tok[1:]:
            rest, suffix = rest[: -len(tok)], tok + suffix
    return rest, suffix


def figure_groups(methods: Iterable[str]) -> dict[str, list[str]]:
    """Which methods share a figure, so that one folder with every sweep's runs still draws the paper's figures:
    ``""`` the paper's 7 methods and any other method (a user's), ``"ln"`` their ``-ln`` variants (Fig. 5.2RP),
    ``"dbc-normed-variants"`` / ``"simsr-variants"`` the ablations with the method they vary (Fig. 5.2DBC-normed,
    5.2simsr), ``"isolated[-zp][-ln][-nobaseln]"`` one row of Fig. 5.3compared each, with the acting agent
    (``sac-ln``, or ``sac`` for ``-nobaseln``) whose own encoder is "phi~ trained by the Q loss"."""
    methods = list(dict.fromkeys(methods))
    base = {m: m.split("[")[0] for m in methods}
    groups: dict[str, list[str]] = {}
    refs: dict[str, tuple[str, ...]] = {}
    for m in methods:
        b = base[m]
        if b.startswith("isolated-"):
            suffix = isolated_parts(b)[1]
            g = "isolated" + suffix
            refs[g] = ("sac",) if suffix.endswith("-nobaseln") else ("sac-ln",)
        else:
            stem = b.removesuffix("-ln")
            ln = "-ln" if b.endswith("-ln") else ""
            if b in paper.METHODS:
                g = ""
            elif stem in paper.METHODS:
                g = "ln"
            elif stem.startswith("dbc-normed-") or stem.startswith("simsr-"):
                g = stem.split("-")[0] + ("-normed" if stem.startswith("dbc-normed-") else "") + "-variants"
                refs[g] = refs.get(g, ()) + (g.removesuffix("-variants") + ln,)
            else:
                g = ""
        groups.setdefault(g, []).append(m)
    for g, rs in refs.items():
        groups[g] = list(dict.fromkeys(groups[g] + [m for m in methods if base[m] in rs]))
    order = {"": 0, "ln": 1}
    return {g: _order_methods(ms) for g, ms in sorted(groups.items(), key=lambda kv: (order.get(kv[0], 2), kv[0]))}


def _group_refs(group: str) -> tuple[str, ...]:
    """The methods :func:`figure_groups` adds to ``group`` as its reference (drawn only beside the group's own)."""
    if group.startswith("isolated"):
        return ("sac",) if group.endswith("-nobaseln") else ("sac-ln",)
    if group.endswith("-variants"):
        stem = group.removesuffix("-variants")
        return (stem, stem + "-ln")
    return ()


def _param_sweeps(settings: list[str], params: dict[str, dict], param: str) -> dict[tuple, list[str]]:
    """The settings that vary ``param`` (sigma or m) with everything else fixed: fixed (the other noise
    parameters) -> those settings sorted by ``param``, only where it takes at least two values."""
    groups: dict[tuple, list[str]] = {}
    for s in settings:
        if param in params[s]:
            fixed = tuple(sorted((k, v) for k, v in params[s].items() if k not in (param, "obs", "distraction")))
            groups.setdefault(fixed, []).append(s)
    return {f: sorted(ss, key=lambda s: params[s][param]) for f, ss in groups.items()
            if len({params[s][param] for s in ss}) > 1}


def _setting_rows(settings: list[str], params: dict[str, dict]) -> list[list[str]]:
    """Fig. 5.1's rows: the settings that vary sigma at a fixed m (sorted by sigma), those that vary m at a fixed
    sigma, and one last row of the rest; a setting can sit in two rows (sigma = 1, m = 32 is in both sweeps)."""
    rows = [ss for param in ("noise_std", "noise_dim") for ss in _param_sweeps(settings, params, param).values()]
    placed = {s for ss in rows for s in ss}
    rest = [s for s in settings if s not in placed]
    return rows + [rest] if rest else rows or [settings]


# ----------------------------------------------------------------------------- figures
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


#: the paper's 7 methods (paper.METHODS order) in the Okabe-Ito colour-blind-safe palette; tab20's pairs made
#: dbc / dbc-normed a red / green pair, which a red-green colour-blind reader (1 man in 12) cannot tell apart
METHOD_COLORS = ("#555555", "#E69F00", "#0072B2", "#009E73", "#CC79A7", "#D55E00", "#56B4E9")


def _tint(rgba, amount: float = 0.55):
    """A lighter shade of a colour (its -ln variant): mixed with white."""
    return tuple(c + (1.0 - c) * amount for c in rgba[:3]) + (1.0,)


def _colors(methods: Sequence[str]) -> dict[str, Any]:
    """The same colour for a method in every figure: the paper's 7 methods a fixed colour-blind-safe pair each
    (dark: the method, light: its -ln variant); an isolated phi_tilde objective its metric's colour (isolated-dbc-zp-ln as
    dbc in each row of Fig. 5.3compared; isolated-zp as DeepMDP's light shade); any other method a colour picked
    by its name (the next free one where two names meet)."""
    import zlib

    from matplotlib.colors import to_rgba

    plt = _plt()
    extra = plt.get_cmap("tab20b")
    fixed = {m: to_rgba(c) for m, c in zip(paper.METHODS, METHOD_COLORS)}
    fixed.update({m + "-ln": _tint(fixed[m]) for m in paper.METHODS})
    fixed["zp"] = fixed["deepmdp-ln"]
    spare = [extra(i) for i in range(extra.N)]
    out, used = {}, set()
    for m in methods:
        base = m    # dbc[lambda_M=0.3] next to dbc[lambda_M=0.5]: two colours of their own, not dbc's
        if base.startswith("isolated-") and "[" not in base:
            base = isolated_parts(base)[0]
        if m in fixed or base in fixed:
            out[m] = fixed[m] if m in fixed else fixed[base]
            continue
        k = zlib.crc32(m.encode()) % len(spare)
        for _ in range(len(spare)):
            if k not in used:
                break
            k = (k + 1) % len(spare)
        used.add(k)
        out[m] = spare[k]
    return out


METRIC_LABELS = {"return_id": "episodic return (ID)", "return_ood": "episodic return (OOD)",
                 "df_id": "denoising factor (ID)", "df_ood": "denoising factor (OOD)",
                 "gap_id_ood": "return gap ID - OOD"}


def _set_title(ax, text: str, fontsize: float = 8) -> None:
    """A panel title wrapped onto lines that fit the panel's width (about 0.6 em a character), so that the long
    labels of settings with extra keys (``gaussian std=1 dim=32 init_updates=100 num_envs=2``) do not run into
    their neighbours'."""
    fig = ax.get_figure()
    width_in = ax.get_position().width * fig.get_figwidth()
    longest = max((len(w) for w in text.split()), default=1)
    # a word is never cut (``init_upd`` / ``ates=100``): a narrow panel gets a smaller font instead, down to 5 pt
    fontsize = max(5.0, min(fontsize, width_in * 72 / (0.6 * longest)))
    chars = max(10, int(width_in * 72 / (0.6 * fontsize)))
    ax.set_title("\n".join(textwrap.wrap(text, chars, break_on_hyphens=False, break_long_words=False)) or text,
                 fontsize=fontsize)


def _label(metric: str) -> str:
    """An axis label for an eval.csv column."""
    return METRIC_LABELS.get(metric, metric)


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in s).strip("_")


def _steps_formatter():
    from matplotlib.ticker import FuncFormatter

    def f(x, _pos):
        if abs(x) >= 1e6:
            return f"{x / 1e6:g}M"
        return f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"

    return FuncFormatter(f)


def fig_bars(agg: pd.DataFrame, metric: str, family: str, settings: list[str], path: Path,
             rows: list[list[str]] | None = None, title_metric: bool = True) -> None:
    """Fig. 5.1 style: one panel per setting, one bar per method (aggregated over tasks, 95% CI); ``rows`` puts the
    settings on rows of panels (default: one row of ``settings``)."""
    plt = _plt()
    d = agg[(agg.metric == metric) & agg.setting.isin(settings)]
    # a panel only where the metric exists (e.g. no OOD for none / noise backgrounds)
    rows = [[s for s in r if (d.setting == s).any()] for r in (rows or [settings])]
    rows = [r for r in rows if r]
    methods = _order_methods(d.method.unique())
    colors = _colors(methods)
    per_bar, told = _run_counts(d[d.setting.isin([s for r in rows for s in r])], "bar")
    ncol = max(len(r) for r in rows)
    fig, axes = plt.subplots(len(rows), ncol, figsize=(max(5.0, (0.6 + 0.28 * len(methods)) * ncol), 3.2 * len(rows)),
                             squeeze=False, sharey=True)
    for i, row in enumerate(rows):
        for j in range(len(row), ncol):
            axes[i][j].axis("off")
        for ax, s in zip(axes[i], row):
            ds = d[d.setting == s].set_index("method")
            xs = np.arange(len(methods))
            means = [ds.loc[m, "mean"] if m in ds.index else np.nan for m in methods]
            lo = [ds.loc[m, "mean"] - ds.loc[m, "ci_lo"] if m in ds.index else np.nan for m in methods]
            hi = [ds.loc[m, "ci_hi"] - ds.loc[m, "mean"] if m in ds.index else np.nan for m in methods]
            err = np.array([lo, hi], float)
            # matplotlib refuses a negative whisker; a bootstrap interval can (rarely) miss its point estimate
            err = np.where(np.isfinite(err), np.maximum(err, 0.0), err)
            ax.bar(xs, np.nan_to_num(means), color=[colors[m] for m in methods])
            has_ci = np.isfinite(err).all(axis=0)  # one seed: no CI, so no (zero-length) error bar either
            if has_ci.any():
                ax.errorbar(xs[has_ci], np.asarray(means, float)[has_ci], yerr=err[:, has_ci], fmt="none",
                            ecolor="black", elinewidth=1, capsize=2)
            for x, v, ci in zip(xs, means, has_ci):
                if not np.isfinite(v):
                    ax.text(x, 0.03, "n/a", ha="center", va="bottom", fontsize=7, color="gray", rotation=90,
                            transform=ax.get_xaxis_transform())
                elif not ci:   # without a mark a missing whisker reads as a tiny CI
                    ax.text(x, 0.03, "no CI", ha="center", va="bottom", fontsize=6, color="black", rotation=90,
                            transform=ax.get_xaxis_transform(),   # on a white patch: readable on a dark bar
                            bbox=dict(facecolor="white", alpha=0.75, lw=0, pad=1))
            ax.set_xticks(xs, _counted(methods, ds, per_bar), rotation=60, ha="right", fontsize=7)
            _set_title(ax, s.split("/", 1)[-1])
            ax.grid(axis="y", alpha=0.3)
        axes[i][0].set_ylabel(_label(metric))
    fig.suptitle(f"{family}{f': {metric}' if title_metric else ''}, mean over tasks (95% CI){told}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _count(row) -> tuple[int, int] | None:
    """(tasks, runs) behind one aggregate row, None where the table does not say."""
    try:
        return int(row["n_tasks"]), int(row["n_runs"])
    except (KeyError, TypeError, ValueError):
        return None


def _run_counts(shown: pd.DataFrame, what: str) -> tuple[bool, str]:
    """How many runs a bar (interval) of a figure stands for: (per_bar, title text). One count for the whole
    figure goes into its title; where they differ (mid-sweep) each method's label gets its own ``[n]``."""
    counts = sorted({_count(r) for _, r in shown.iterrows()} - {None})
    if len(counts) > 1:
        return True, f"; [n]: runs per {what}"
    if counts:
        tasks, runs = counts[0]
        return False, (f"; {runs} run{'s' if runs != 1 else ''} over {tasks} task{'s' if tasks != 1 else ''} "
                       f"per {what}")
    return False, ""


def _counted(methods: Sequence[str], ds: pd.DataFrame, per_bar: bool) -> list[str]:
    """Method labels, with each one's run count ``[n]`` where the figure's counts differ."""
    if not per_bar:
        return list(methods)
    runs = {m: c for m in methods if m in ds.index and (c := _count(ds.loc[m])) is not None}
    return [f"{m} [{runs[m][1]}]" if m in runs else m for m in methods]


def _align_curves(runs: Sequence[pd.DataFrame], metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, runs x steps values): every run's curve on the union of the runs' eval steps, linearly interpolated
    between its own eval points and NaN outside its own range, so that seeds evaluated at different steps (another
    eval cadence, a resumed run) are averaged at the same steps instead of alternating between subsets of seeds."""
    curves = []
    for r in runs:
        if metric not in r or "step" not in r:
            continue
        c = r[["step", metric]].dropna().groupby("step")[metric].mean()
        if len(c):
            curves.append((c.index.to_numpy(float), c.to_numpy(float)))
    if not curves:
        return np.array([]), np.zeros((0, 0))
    steps = np.unique(np.concatenate([x for x, _ in curves]))
    vals = np.full((len(curves), len(steps)), np.nan)
    for i, (x, y) in enumerate(curves):
        inside = (steps >= x[0]) & (steps <= x[-1])
        vals[i, inside] = np.interp(steps[inside], x, y)
    return steps, vals


def fig_curves(curves: dict[tuple[str, str, str], list[pd.DataFrame]], setting: str, metric: str,
               path: Path, group: str = "") -> bool:
    """Per-task learning curves of ``metric``: mean over seeds with a 95% t-band."""
    plt = _plt()
    keys = [k for k in curves if k[0] == setting]
    if not keys:
        return False
    obs = "pixels" if setting.startswith("pixels") else "state"
    tasks = sorted(dict.fromkeys(k[1] for k in keys), key=lambda t: paper.task_rank(t, obs))
    methods = _order_methods({k[2] for k in keys})
    colors = _colors(methods)
    ncol = min(5, len(tasks))
    nrow = math.ceil(len(tasks) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.5 * nrow), squeeze=False)
    drew = False
    seeds: dict[str, set[int]] = {}   # per method: the seed counts of its panels (told in the legend)
    band_alpha = 0.2 if len(methods) <= 4 else 0.1   # seven overlapping bands at 0.2 blend into one grey area
    for ax, task in zip(axes.flat, tasks):
        for m in methods:
            runs = curves.get((setting, task, m))
            if not runs:
                continue
            steps, per_run = _align_curves(runs, metric)
            if not len(steps):
                continue
            seeds.setdefault(m, set()).add(len(per_run))
            mean, half, _ = t_bands(per_run)  # t_interval per step, vectorised
            half = np.nan_to_num(half)
            ax.plot(steps, mean, color=colors[m], label=m, lw=1.2, marker="o" if len(steps) <= 12 else None, ms=2.5)
            lo, hi = _METRIC_RANGE.get(metric.split("_")[0], (-np.inf, np.inf))
            # a t-band over few seeds can be wide: clip it to the metric's possible range
            ax.fill_between(steps, np.clip(mean - half, lo, hi), np.clip(mean + half, lo, hi), color=colors[m],
                            alpha=band_alpha, lw=0)
            drew = True
        ax.set_title(task, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.ticklabel_format(axis="y", useOffset=False)   # a narrow range printed '1e-10+5e1' over the title
        ax.xaxis.set_major_formatter(_steps_formatter())
        ax.grid(alpha=0.3)
    for i, ax in enumerate(axes.flat):
        if i >= len(tasks):
            ax.axis("off")
            continue
        if i % ncol == 0:
            ax.set_ylabel(_label(metric), fontsize=7)
        if i >= len(tasks) - ncol:
            ax.set_xlabel("env steps", fontsize=7)
    if not drew:
        plt.close(fig)
        return False
    handles = {}
    for ax in axes.flat:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    order = [m for m in methods if m in handles]
    fig.suptitle(f"{setting}{f' ({group})' if group else ''}: {metric} (mean over seeds, 95% t-band)", fontsize=9)
    fig.tight_layout()
    fig.legend([handles[m] for m in order], [f"{m} ({_seed_range(seeds[m])})" for m in order], loc="center left",
               bbox_to_anchor=(1.0, 0.5), fontsize=7, frameon=False)
    fig.savefig(path, dpi=150, bbox_inches="tight")   # wide figures: readable once scaled to a page width
    plt.close(fig)
    return True


def _seed_range(counts: set[int]) -> str:
    """'5 seeds', or '3-5 seeds' where a method's panels have different seed counts (a sweep half done)."""
    lo, hi = min(counts), max(counts)
    return f"{lo} seed{'s' if hi > 1 else ''}" if lo == hi else f"{lo}-{hi} seeds"


def fig_sensitivity(agg: pd.DataFrame, params: dict[str, dict], metric: str, family: str, param: str,
                    fixed: tuple, settings: list[str], path: Path) -> None:
    """Aggregated ``metric`` against a noise parameter (sigma or m), one line + CI band per method."""
    plt = _plt()
    d = agg[(agg.metric == metric) & agg.setting.isin(settings)].copy()
    d["x"] = [params[s][param] for s in d.setting]
    methods = _order_methods(d.method.unique())
    colors = _colors(methods)
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    for m in methods:
        dm = d[d.method == m].sort_values("x")
        ax.plot(dm.x, dm["mean"], "o-", color=colors[m], label=m, ms=3)
        ax.fill_between(dm.x, dm.ci_lo.fillna(dm["mean"]), dm.ci_hi.fillna(dm["mean"]), color=colors[m],
                        alpha=0.15, lw=0)
    ax.set_xscale("log", base=2)
    xs = sorted(set(d.x))
    ax.set_xticks(xs, [_fmt_num(x) for x in xs])
    ax.minorticks_off()
    ax.set_xlabel({"noise_std": "noise std σ", "noise_dim": "noise dim m"}.get(param, param))
    ax.set_ylabel(_label(metric))
    ax.set_title(f"{family}: {metric} vs {param} ({', '.join(f'{k}={_fmt_num(v)}' for k, v in fixed)}), "
                 "mean over tasks, 95% CI", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def fig_intervals(agg: pd.DataFrame, metric: str, family: str, settings: list[str], path: Path) -> None:
    """rliable-style interval estimates: one row of panels per setting, columns IQM and mean over tasks, a
    horizontal 95% stratified-bootstrap CI bar per method with its point estimate."""
    plt = _plt()
    d = agg[(agg.metric == metric) & agg.setting.isin(settings)]
    methods = _order_methods(d.method.unique())
    colors = _colors(methods)
    settings = [s for s in settings if (d.setting == s).any()]
    per_bar, told = _run_counts(d, "interval")
    fig, axes = plt.subplots(len(settings), 2, figsize=(8.0, 0.8 + (0.22 * len(methods) + 0.55) * len(settings)),
                             squeeze=False, sharex="col", layout="constrained")
    for i, s in enumerate(settings):
        ds = d[d.setting == s].set_index("method")
        for j, (col, lo, hi, name) in enumerate((("iqm", "iqm_lo", "iqm_hi", "IQM"),
                                                  ("mean", "ci_lo", "ci_hi", "Mean"))):
            ax = axes[i][j]
            for k, m in enumerate(methods):
                if m not in ds.index or not np.isfinite(ds.loc[m, col]):
                    ax.text(0.01, k, "n/a", transform=ax.get_yaxis_transform(), va="center", fontsize=6,
                            color="gray")
                    continue
                a, b = ds.loc[m, lo], ds.loc[m, hi]
                if np.isfinite(a) and np.isfinite(b):
                    ax.barh(k, b - a, left=a, height=0.6, color=colors[m], alpha=0.75)
                ax.plot([ds.loc[m, col]] * 2, [k - 0.3, k + 0.3], color="black", lw=1.2)
            ax.set_yticks(range(len(methods)), _counted(methods, ds, per_bar), fontsize=7)
            if j:
                ax.tick_params(labelleft=False)
            ax.set_ylim(len(methods) - 0.5, -0.5)
            ax.tick_params(axis="x", labelsize=7)
            ax.grid(axis="x", alpha=0.3)
            _set_title(ax, f"{name}, {s}")
        axes[-1][0].set_xlabel(_label(metric), fontsize=8)
        axes[-1][1].set_xlabel(_label(metric), fontsize=8)
    fig.suptitle(f"{family}: {metric} over tasks\n(rliable 95% stratified-bootstrap CIs; black: point estimate"
                 f"{told})", fontsize=9)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def fig_poi(poi: pd.DataFrame, metric: str, family: str, settings: list[str], path: Path) -> None:
    """rliable's probability of improvement P(method > baseline), one panel per setting, 95% CI bars."""
    plt = _plt()
    d = poi[(poi.metric == metric) & poi.setting.isin(settings)]
    settings = [s for s in settings if (d.setting == s).any()]
    methods = _order_methods(d.method.unique())
    colors = _colors(_order_methods(set(methods) | set(d.baseline)))
    ncol = min(3, len(settings))
    nrow = math.ceil(len(settings) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(max(6.0, 3.3 * ncol), 0.9 + (0.24 * len(methods) + 0.6) * nrow),
                             squeeze=False, sharex=True, layout="constrained")
    for i, ax in enumerate(axes.flat):
        if i >= len(settings):
            ax.axis("off")
            continue
        s = settings[i]
        ds = d[d.setting == s].set_index("method")
        for k, m in enumerate(methods):
            if m not in ds.index:
                ax.text(0.02, k, "n/a", va="center", fontsize=6, color="gray")
                continue
            a, b, p = ds.loc[m, "poi_lo"], ds.loc[m, "poi_hi"], ds.loc[m, "poi"]
            if np.isfinite(a) and np.isfinite(b):
                # a CI of [1, 1] (every run better) is a bar of zero width: drawn as a short tick, not nothing
                ax.barh(k, max(b - a, 0.012), left=min(a, 1.0 - 0.012), height=0.6, color=colors[m], alpha=0.75)
            ax.plot([p], [k], "o", color="black", ms=3, clip_on=False, zorder=3)
        ax.axvline(0.5, color="gray", ls="--", lw=0.8)
        ax.set_xlim(-0.03, 1.03)        # a dot at 0 or 1 is not cut in half by the frame
        ax.set_yticks(range(len(methods)), methods, fontsize=7)
        if i % ncol:
            ax.tick_params(labelleft=False)
        ax.set_ylim(len(methods) - 0.5, -0.5)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="x", alpha=0.3)
        base = ", ".join(sorted(set(ds.baseline)))
        _set_title(ax, s)
        if i >= len(settings) - ncol:    # the last panel of its column: sharex hid its tick labels if a row follows
            ax.set_xlabel(f"P(method > {base})", fontsize=8)
            ax.tick_params(axis="x", labelbottom=True)
    fig.suptitle(f"{family}: probability of improvement on {metric}\n(rliable; dot: estimate, bar: 95% CI; "
                 "0.5 = no difference)", fontsize=9)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def fig_ln_heatmap(ln: pd.DataFrame, setting: str, path: Path) -> None:
    """tab:5.2ln as a heatmap of R' - R (red: LN helps, blue: LN hurts), with the paper's alongside."""
    plt = _plt()
    d = ln[ln.setting == setting]
    methods = _order_methods(d.method.unique())
    tasks = list(dict.fromkeys(d.task))
    mat = np.full((len(tasks), len(methods)), np.nan)
    pmat = np.full_like(mat, np.nan)
    idx = d.set_index(["task", "method"])
    for i, t in enumerate(tasks):
        for j, m in enumerate(methods):
            if (t, m) in idx.index:
                mat[i, j] = idx.loc[(t, m), "diff"]
                pmat[i, j] = idx.loc[(t, m), "paper_diff"]
    has_paper = np.isfinite(pmat).any()
    panels = [("reproduction", mat)] + ([("paper", pmat)] if has_paper else [])
    vmax = np.nanmax(np.abs(np.concatenate([p.ravel() for _, p in panels]))) if np.isfinite(mat).any() else 1.0
    vmax = vmax if np.isfinite(vmax) and vmax > 0 else 1.0
    fig, axes = plt.subplots(1, len(panels), figsize=(0.9 * len(methods) * len(panels) + 3, 0.45 * len(tasks) + 1.8),
                             squeeze=False, sharey=True, layout="constrained")
    cmap = plt.get_cmap("bwr").with_extremes(bad="#dddddd")
    for k, (ax, (name, m)) in enumerate(zip(axes[0], panels)):
        im = ax.imshow(np.ma.masked_invalid(m), cmap=cmap, vmin=-vmax, vmax=vmax, aspect="auto")
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                dark = np.isfinite(m[i, j]) and abs(m[i, j]) > 0.6 * vmax    # saturated red / blue
                ax.text(j, i, f"{m[i, j]:+.0f}" if np.isfinite(m[i, j]) else "n/a", ha="center", va="center",
                        fontsize=7, color=("white" if dark else "black") if np.isfinite(m[i, j]) else "gray")
        ax.set_xticks(range(len(methods)), methods, rotation=45, ha="right", fontsize=7)
        if k == 0:
            ax.set_yticks(range(len(tasks)), tasks, fontsize=7)
        else:
            ax.tick_params(labelleft=False)
        ax.set_title(f"R' - R ({name})", fontsize=8)
    fig.colorbar(im, ax=list(axes[0]), shrink=0.8, label="R' - R (red: LN helps)")
    fig.suptitle(f"LayerNorm effect, {setting} (grey: no number)", fontsize=9)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def ln_pairs(agg: pd.DataFrame, metric: str) -> tuple[list[str], list[str]]:
    """(settings, base methods) of ``agg`` where a method and its -ln variant both have ``metric``."""
    d = agg[agg.metric == metric]
    have = set(zip(d.setting, d.method))
    bases = _order_methods({m for s_, m in have if (s_, m + "-ln") in have})
    settings = [st for st in dict.fromkeys(d.setting) if any((st, b) in have and (st, b + "-ln") in have
                                                              for b in bases)]
    return settings, bases


def fig_ln_pairs(agg: pd.DataFrame, metric: str, path: Path) -> bool:
    """R vs R' (tab:5.2ln, aggregated): each method without LN (dark) next to its -ln variant (light), one panel
    per setting, mean over tasks with 95% CI."""
    settings, bases = ln_pairs(agg, metric)
    if not settings:
        return False
    plt = _plt()
    d = agg[agg.metric == metric].set_index(["setting", "method"])
    colors = _colors(bases + [b + "-ln" for b in bases])
    fig, axes = plt.subplots(1, len(settings), figsize=(max(5.0, (0.8 + 0.55 * len(bases)) * len(settings)), 3.2),
                             squeeze=False, sharey=True)
    for ax, st in zip(axes[0], settings):
        for k, b in enumerate(bases):
            for dx, m, hatch in ((-0.2, b, None), (0.2, b + "-ln", "//")):
                if (st, m) not in d.index:
                    continue
                row = d.loc[(st, m)]
                ax.bar(k + dx, row["mean"], width=0.4, color=colors[m], hatch=hatch, edgecolor="white", lw=0)
                if np.isfinite(row.ci_lo) and np.isfinite(row.ci_hi):
                    err = [[max(row["mean"] - row.ci_lo, 0.0)], [max(row.ci_hi - row["mean"], 0.0)]]
                    ax.errorbar(k + dx, row["mean"], yerr=err, fmt="none", ecolor="black", elinewidth=1, capsize=2)
        ax.set_xticks(range(len(bases)), bases, rotation=45, ha="right", fontsize=7)
        ax.tick_params(axis="y", labelsize=7)
        ax.grid(axis="y", alpha=0.3)
        _set_title(ax, st)
    axes[0][0].set_ylabel(_label(metric), fontsize=8)
    fig.suptitle(f"LayerNorm: each method without (plain) and with LN (light, hatched): {metric}, mean over tasks "
                 "(95% CI)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return True


def fig_gap(agg_gap: pd.DataFrame, path: Path, tag: str = "") -> None:
    """Fig. gen_gap: ID - OOD reward gap per method, one panel per setting with held-out media."""
    settings = list(dict.fromkeys(agg_gap.setting))
    fig_bars(agg_gap, "gap_id_ood", "ID - OOD reward gap" + tag, settings, path, title_metric=False)


# ----------------------------------------------------------------------------- the report
@dataclass
class Report:
    records: list[RunRecord]
    per_task: pd.DataFrame
    aggregate: pd.DataFrame
    files: list[Path]
    unreadable: list[tuple[str, str]] = field(default_factory=list)  # (run dir, why)
    not_reported: list[str] = field(default_factory=list)  # "df_ood: no run logs it (...)", one per metric


def _why_missing(path: str | Path) -> str:
    """What a sweep run without a readable run folder has instead: nothing, the run.log of a trainer that never
    started (a bad train_cmd, a crash at start-up), or a run folder outside the ones read."""
    d = Path(path)
    if (d / "config.yaml").exists():
        return "expected by the sweep; its run dir is outside the folders read"
    if (d / "run.log").exists():
        return "expected by the sweep; the trainer never started (no config.yaml): see its run.log"
    return "expected by the sweep, no run dir"


def why_not_reported(metric: str, used: Sequence[RunRecord], logged: bool) -> str:
    """Why no used run has a score for ``metric`` (``logged``: some used run's eval.csv has a value of it)."""
    if not used:
        return f"{metric}: no run is scored (all unfinished with --finished-only, or none read)"
    if logged:
        return f"{metric}: no run has a finite value of it in its reporting window (see runs.csv's flags)"
    why = ""
    if metric.endswith("_ood") and not any(r.obs == "pixels" and r.distraction in MEDIA_DISTRACTIONS
                                           for r in used):
        why = (" (state runs have no OOD evaluation)" if all(r.obs == "state" for r in used) else
               " (only pixel runs with image / video backgrounds have an OOD evaluation, on held-out media)")
    elif metric.startswith("df") and all(r.distraction == "none" for r in used):
        why = " (the DF needs a distraction; these runs have none)"
    return f"{metric}: no run logs it{why}"


def build_report(dirs: Sequence[str | Path], out: str | Path, window: tuple[float, float] | None = None,
                 metrics: Sequence[str] | None = None, update_times: str | Path | None = None,
                 agg_ci: str = "bootstrap", reps: int = 2000, figures: bool = True,
                 finished_only: bool = False, expected: Sequence[str | Path] = (), baseline: str | None = None,
                 poi_reps: int = 500, progress: bool = False, methods: Sequence[str] | None = None) -> Report:
    """Read every run under ``dirs`` and write the report files into ``out``. ``methods``: glob patterns
    (``sac``, ``dbc-normed*``); only the runs whose method (or agent preset) matches one are reported.
    ``baseline``: the probability of improvement's baseline method, which must be one of the methods reported (a
    setting without it falls back to the first method there); None: ``sac``, else the first method."""
    out = Path(out)
    requested = bool(metrics)  # --metric: say on stderr why one has nothing to report
    metrics = list(metrics or METRICS)
    unknown = set(metrics) - set(METRICS)
    if unknown:
        raise ValueError(f"unknown metric(s) {sorted(unknown)}; choose from {', '.join(METRICS)}")
    if agg_ci not in ("bootstrap", "seed-t"):
        raise ValueError(f"agg_ci={agg_ci!r}; choose bootstrap or seed-t")
    for name, v in (("reps", reps), ("poi_reps", poi_reps)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"--{name.replace('_', '-')} {v}: the number of bootstrap resamples must be an "
                             "integer >= 0 (0: no CI)")
        if v > MAX_REPS:  # 1e11 ran out of memory (745 GiB) after every run was read
            raise ValueError(f"--{name.replace('_', '-')} {v}: more than {MAX_REPS:,} bootstrap resamples (the "
                             "defaults, 2000 / 500, give CI ends to about 1 %); pass fewer")
    if window is not None and not all(math.isfinite(float(x)) for x in window):
        raise ValueError(f"window {tuple(window)}: LO and HI must be finite numbers of steps")
    # checked before any file is written: a bad CSV would otherwise leave a report without report.md
    ut = update_time_table(update_times) if update_times else pd.DataFrame()
    if (out / "config.yaml").is_file():  # its report.md, CSVs and figures/ would mix with the run's own files
        raise ValueError(f"--out {out} is a run folder (it holds config.yaml); pass another folder, e.g. "
                         f"--out {out / 'report'}")
    (out / "figures").mkdir(parents=True, exist_ok=True)
    records: list[RunRecord] = []
    curves_src: list[tuple[RunRecord, pd.DataFrame]] = []
    bad: list[tuple[str, str]] = []
    not_runs: list[Path] = []
    run_dirs = find_run_dirs(dirs, not_runs)
    bad += [(str(d), "not a metricrl run (its config.yaml has no top-level task: and agent:): skipped; the "
                     "folders below it were searched") for d in not_runs]
    bar = _bar(len(run_dirs), "reading runs", progress)
    for d in run_dirs:
        bar.update(1)
        try:
            rec, ev = load_run(d, window, metrics)
        except Exception as e:  # noqa: BLE001 - a broken run dir is reported, not fatal
            bad.append((str(d), f"unreadable: {e}"))
            continue
        records.append(rec)
        curves_src.append((rec, ev))
    bar.close()
    found = {Path(r.path).resolve() for r in records} | {Path(p).resolve() for p, _ in bad}
    missing = [str(p) for p in expected if Path(p).resolve() not in found]
    _label_settings(records)
    inert = _label_methods(records)
    left_out = 0
    if methods:
        from fnmatch import fnmatchcase

        def hit(r: RunRecord, p: str) -> bool:   # the exact name first: 'dbc[lambda_M=0.3]' is a glob class
            return p in (r.method, r.agent) or fnmatchcase(r.method, p) or fnmatchcase(r.agent, p)

        keep = [r for r in records if any(hit(r, p) for p in methods)]
        unmatched = [p for p in methods if not any(hit(r, p) for r in records)]
        if unmatched and records:
            raise ValueError(f"--methods {' '.join(unmatched)} matches no run's method; the methods found: "
                             + ", ".join(_order_methods({r.method for r in records})))
        left_out, records = len(records) - len(keep), keep
        kept = {Path(r.path).resolve() for r in records}
        curves_src = [(r, ev) for r, ev in curves_src if Path(r.path).resolve() in kept]
    stem = None if baseline is None else baseline.removesuffix("-ln")
    if baseline is not None and records and not {stem, stem + "-ln"} & {r.method for r in records}:  # sacc
        raise ValueError(f"--baseline {baseline} is not a method of this report; the methods found: "
                         + ", ".join(_order_methods({r.method for r in records})))
    baseline = "sac" if baseline is None else baseline
    _mark_duplicates(records)
    used = [r for r in records if (r.status == "finished" or not finished_only) and not r.duplicate_of]
    present = [m for m in metrics if any(np.isfinite(r.scores.get(m, math.nan)) for r in used)]
    used_ids = {id(r) for r in used}  # identity: `r in used` compared whole records, O(runs²)
    used_evs = [ev for r, ev in curves_src if id(r) in used_ids]
    not_reported = [why_not_reported(m, used, any(m in ev and ev[m].notna().any() for ev in used_evs))
                    for m in metrics if m not in present]
    per_task = per_task_table(used, present)
    agg = aggregate_table(used, present, agg_ci, reps, progress)
    gaps = gap_records(used)
    agg_gap = aggregate_table(gaps, ["gap_id_ood"], agg_ci, reps, progress) if gaps else pd.DataFrame()
    poi = (poi_table(used, present, baseline, poi_reps, progress) if rliable_modules() is not None
           else pd.DataFrame())
    files: list[Path] = []

    def write(name: str, text: str) -> Path:
        p = out / name
        p.write_text(text)
        files.append(p)
        return p

    # runs table (every run, with its status and window)
    runs_df = pd.DataFrame([dict(path=r.path, task=r.task, setting=r.setting, method=r.method, seed=r.seed,
                                 status=r.status, budget=r.budget, last_step=r.last_step, window_lo=r.window[0],
                                 window_hi=r.window[1], window_source=r.window_source, n_points=r.n_points,
                                 used_last_point=r.fallback, used=(id(r) in used_ids),
                                 **{m: r.scores.get(m, math.nan) for m in metrics}, flags="; ".join(r.flags))
                            for r in records]
                           + [dict(path=p, status="unreadable", flags=why, used=False) for p, why in bad]
                           + [dict(path=p, status="missing", flags=_why_missing(p), used=False) for p in missing])
    runs_df.to_csv(out / "runs.csv", index=False)
    files.append(out / "runs.csv")
    per_task.to_csv(out / "per_task.csv", index=False)
    agg.to_csv(out / "aggregate.csv", index=False)
    files += [out / "per_task.csv", out / "aggregate.csv"]
    if not poi.empty:
        poi.to_csv(out / "poi.csv", index=False)
        files.append(out / "poi.csv")
    if not agg_gap.empty:
        agg_gap.to_csv(out / "gap_id_ood.csv", index=False)
        files.append(out / "gap_id_ood.csv")
    levels = task_levels_table(per_task) if not per_task.empty else pd.DataFrame()
    if not levels.empty:
        levels.to_csv(out / "task_levels.csv", index=False)
        files.append(out / "task_levels.csv")
    ln = ln_table(per_task) if not per_task.empty else pd.DataFrame()
    if not ln.empty:
        ln.to_csv(out / "ln_table.csv", index=False)
        files.append(out / "ln_table.csv")
    if not ut.empty:
        ut.to_csv(out / "update_time.csv", index=False)
        files.append(out / "update_time.csv")

    # LaTeX
    tex = ["% metricrl report tables; needs booktabs, adjustbox, multirow, colortbl, xcolor[table]\n"]
    for setting in dict.fromkeys(per_task.setting):
        for m in present:
            if ((per_task.setting == setting) & (per_task.metric == m)).any():
                tex.append(latex_per_task(per_task, setting, m))
    ln_tex = [latex_ln_table(ln, s) for s in dict.fromkeys(ln.setting)] if not ln.empty else []
    if ln_tex:
        write("ln_table.tex", "\n".join(ln_tex))
        tex += ln_tex
    if not ut.empty:
        tex.append(latex_update_time(ut))
    write("tables.tex", "\n".join(tex))

    # figures (a group's reference methods re-aggregated over the group's own tasks)
    agg_fn = lambda recs, ms: aggregate_table(recs, ms, agg_ci, reps)  # noqa: E731
    views = group_views(agg, used, present, agg_fn) if not agg.empty else None  # figures and tables share them
    gap_view = gap_views(agg_gap, gaps, used, agg_fn)
    figs: list[Path] = []
    fig_error = ""
    if figures and records:
        if progress:
            print("writing figures ...", file=sys.stderr, flush=True)
        try:
            figs = _figures(agg, agg_gap, ln, curves_src, used, present, out / "figures", poi, progress,
                            agg_fn=agg_fn, gaps=gaps, views=views, gap_view=gap_view)
        except Exception as e:  # noqa: BLE001 - a figure bug must not lose the tables and report.md
            warnings.warn(f"figures failed: {type(e).__name__}: {e}", RuntimeWarning, stacklevel=2)
            fig_error = f"{type(e).__name__}: {e}"
        files += figs

    # markdown: a method group's tables show what its figures show (views)
    write("report.md", _markdown(records, runs_df, per_task, agg, agg_gap, levels, ln, ut, figs, out,
                                 window, agg_ci, bad, missing, finished_only, poi, fig_error, files, dirs,
                                 (methods, left_out) if methods else None,
                                 {a: f for a, f in inert.items() if any(r.agent == a for r in records)},
                                 not_reported, views, gap_view, reps))
    _remove_stale(out, files)
    return Report(records, per_task, agg, files, bad, not_reported if (requested or not present) else [])


_MANIFEST = ".metricrl-report-files"


def _remove_stale(out: Path, files: Sequence[Path]) -> None:
    """Delete what an earlier report into ``out`` wrote and this one did not (another --methods, fewer
    settings): a poi.csv or figure left from it would read as this report's. Only files listed in the earlier
    report's manifest go; nothing else in the folder is touched."""
    now = {Path(f).resolve().relative_to(out.resolve()).as_posix() for f in files}
    manifest = out / _MANIFEST
    try:
        before = set(manifest.read_text().split("\n")) - {""}
    except OSError:
        before = set()
    for rel in sorted(before - now):
        p = out / rel
        if ".." not in Path(rel).parts and p.is_file():
            p.unlink()
    manifest.write_text("\n".join(sorted(now)) + "\n")


def _own_methods(groups: dict[str, list[str]]) -> dict[str, list[str]]:
    """Each group's methods less the references :func:`figure_groups` added to it."""
    own = {g: [m for m in ms if m.split("[")[0] not in _group_refs(g)] for g, ms in groups.items()}
    if "ln" in own and any(g.startswith("isolated") for g in groups):
        # sac-ln as the isolated rows' acting agent: no "ln" figure or table of sac-ln alone besides
        own["ln"] = [m for m in own["ln"] if m.split("[")[0] != "sac-ln"]
    return own


def gap_views(agg_gap: pd.DataFrame, gaps, used, agg_fn) -> dict[str, pd.DataFrame]:
    """Per method group with a method of its own in ``agg_gap``: the ID - OOD gap rows its figure and table
    show (its references on its own tasks, as :func:`group_views`)."""
    if agg_gap is None or agg_gap.empty:
        return {}
    groups, own, own_tasks = _group_layout(used)
    methods = list(dict.fromkeys(r.method for r in used))
    out = {}
    for group, members_ in groups.items():
        members = with_pixel_ref(group, members_, "pixels", methods)
        g_gap = _refs_on_own_tasks(group, members, own[group], agg_gap, gaps, ["gap_id_ood"], agg_fn,
                                   own_tasks.get(group, {}))
        if g_gap.method.isin(own[group]).any():
            out[group] = g_gap[g_gap.setting.isin(g_gap.setting[g_gap.method.isin(own[group])])]
    return out


def _group_layout(used) -> tuple[dict[str, list[str]], dict[str, list[str]], dict[str, dict[str, set]]]:
    """(groups: :func:`figure_groups`, own: each group's methods less its references, own_tasks: group ->
    setting -> the tasks its own methods ran)."""
    groups = figure_groups(r.method for r in used)
    own = _own_methods(groups)
    own_tasks: dict[str, dict[str, set]] = {}
    for g, ms in own.items():
        mine = set(ms)
        for r in used:
            if r.method in mine:
                own_tasks.setdefault(g, {}).setdefault(r.setting, set()).add(r.task)
    return groups, own, own_tasks


def group_views(agg: pd.DataFrame, used, metrics: Sequence[str], agg_fn) -> dict[str, pd.DataFrame]:
    """Per method group, the rows of ``agg`` its figures show: its methods with their references (plain ``sac``
    on pixels for the isolated rows), a reference aggregated over the group's own tasks (see
    :func:`_refs_on_own_tasks`); for report.md's tables, so that they agree with the figures."""
    groups, own, own_tasks = _group_layout(used)
    methods = list(dict.fromkeys(r.method for r in used))
    obs = {r.setting: r.obs for r in used}
    out = {}
    for g, members in groups.items():
        parts = []
        for o in ("state", "pixels"):
            settings = {st for st, ob in obs.items() if ob == o}
            ms = with_pixel_ref(g, members, o, methods)
            view = _refs_on_own_tasks(g, ms, own[g], agg[agg.setting.isin(settings)],
                                      [r for r in used if r.setting in settings], metrics, agg_fn,
                                      own_tasks.get(g, {}))
            parts.append(view)
        out[g] = pd.concat(parts, ignore_index=True)
    return out


#: the flag of a group's reference aggregated again over the group's own tasks (report.md lists it in the Notes)
OWN_TASKS_ONLY = "group's own methods only"


def _refs_on_own_tasks(group: str, members: list[str], own: list[str], base: pd.DataFrame, records,
                       metrics: Sequence[str], agg_fn, own_tasks: dict[str, set]) -> pd.DataFrame:
    """``base``'s rows of ``members``, where a reference method (one not in ``own``: the method the variants
    vary, the isolated rows' acting agent) ran on more tasks of a setting than the group's own methods did, its
    rows aggregated again over those tasks only: the bars compare like with like (simsr on the 6 tasks of its
    variants, not on all 20 of the main sweep)."""
    rows = base[base.method.isin(members)]
    refs = [m for m in members if m not in own]
    wider = [r for r in records if r.method in refs and r.setting in own_tasks and r.task not in own_tasks[r.setting]]
    if not refs or not wider or agg_fn is None:
        return rows
    narrowed = {(r.setting, r.method) for r in wider}
    keep = [r for r in records if r.method in refs and (r.setting, r.method) in narrowed
            and r.task in own_tasks[r.setting]]
    sub = agg_fn(keep, metrics) if keep else base.iloc[:0]
    if not sub.empty:
        note = [f"tasks of the {group} {OWN_TASKS_ONLY} ({len(own_tasks[st])})" for st in sub.setting]
        sub = sub.assign(flags=[f"{f}; {n}" if f else n for f, n in zip(sub["flags"], note)])
    drop = pd.Series([(st, m) in narrowed for st, m in zip(rows.setting, rows.method)], index=rows.index,
                     dtype=bool)
    return pd.concat([rows[~drop], sub], ignore_index=True)


def _figures(agg, agg_gap, ln, curves_src, used, metrics, fdir: Path, poi=None, progress: bool = False,
             agg_fn=None, gaps=(), views=None, gap_view=None) -> list[Path]:
    """``agg_fn(records, metrics)``: the aggregation of ``agg`` (its CI method and resamples), for the reference
    methods of a group on the group's own tasks; ``gaps``: the gap records of ``agg_gap``; ``views`` /
    ``gap_view``: :func:`group_views` of ``agg`` / :func:`gap_views` of ``agg_gap`` (computed here when not
    given)."""
    figs: list[Path] = []
    params = {r.setting: r.params for r in used}
    fams: dict[str, list[str]] = {}
    for s in dict.fromkeys(agg.setting):
        p = params[s]
        fams.setdefault(f"{p['obs']}-{p['distraction'] if p['distraction'] in ('gaussian', 'random_projection') else 'backgrounds'}",
                        []).append(s)
    groups, own, own_tasks = _group_layout(used)
    methods = list(dict.fromkeys(r.method for r in used))
    if views is None:
        views = group_views(agg, used, metrics, agg_fn)
    if gap_view is None:
        gap_view = gap_views(agg_gap, gaps, used, agg_fn)
    # per-task learning curves, one figure per setting and method group; with ID and OOD returns also the
    # ID - OOD reward gap over training (Fig. gengap_*)
    curves: dict[tuple, list[pd.DataFrame]] = {}
    used_paths = {r.path for r in used}
    for rec, ev in curves_src:
        if rec.path in used_paths and not ev.empty:
            if {"return_id", "return_ood"} <= set(ev.columns) and ev["return_ood"].notna().any():
                ev = ev.assign(gap_id_ood=ev["return_id"] - ev["return_ood"])
            curves.setdefault((rec.setting, rec.task, rec.method), []).append(ev)
    curve_metrics = list(metrics) + (["gap_id_ood"] if {"return_id", "return_ood"} <= set(metrics) else [])
    curve_settings = list(dict.fromkeys(k[0] for k in curves))
    # steps: each group x family's summary figures, each (setting, group, metric) curve figure, gap + heatmaps
    bar = _bar(len(groups) * (len(fams) + len(curve_settings) * len(curve_metrics)) + 1, "figures", progress)
    for group, members_ in groups.items():
        tag = f"_{group}" if group else ""     # the main group keeps the plain file names
        g_poi = poi[poi.group == group] if poi is not None and not poi.empty else None
        for fam, settings in fams.items():
            bar.update(1)
            members = with_pixel_ref(group, members_, fam.split("-")[0], methods)
            g_agg = views[group]
            # a setting where only the group's reference ran (sac-ln of another sweep) is not this group's figure
            settings = [s for s in settings if ((g_agg.setting == s) & g_agg.method.isin(own[group])).any()]
            if not settings:
                continue
            settings = sorted(settings, key=lambda s: setting_key(s, params[s]))
            note = ""
            if group.startswith("isolated"):   # the paper's name for the acting agent's own encoder
                refs = [m for m in members if m.split("[")[0] in ("sac", "sac-ln")   # the ones drawn here
                        and (g_agg.setting.isin(settings) & (g_agg.method == m)).any()]
                note = f"; {'/'.join(refs)} = phi~ by the Q loss" if refs else ""   # only one that is drawn
            title = fam + (f" ({group}{note})" if group else "")
            name = _slug(fam) + tag
            for m in metrics:
                if (g_agg.setting.isin(settings) & (g_agg.metric == m)).any():
                    p = fdir / f"bars_{name}_{m}.png"
                    fig_bars(g_agg, m, title, settings, p, rows=_setting_rows(settings, params))
                    figs.append(p)
                    if g_agg[g_agg.setting.isin(settings) & (g_agg.metric == m)].iqm.notna().any():
                        p = fdir / f"intervals_{name}_{m}.png"
                        fig_intervals(g_agg, m, title, settings, p)
                        figs.append(p)
                if g_poi is not None and not g_poi.empty and (g_poi.setting.isin(settings) & (g_poi.metric == m)).any():
                    p = fdir / f"poi_{name}_{m}.png"
                    fig_poi(g_poi, m, title, settings, p)
                    figs.append(p)
            # sensitivity to sigma / m with the other parameter fixed
            for param in ("noise_std", "noise_dim"):
                for fixed, ss in _param_sweeps(settings, params, param).items():
                    for m in metrics:
                        if not (g_agg.setting.isin(ss) & (g_agg.metric == m)).any():
                            continue
                        ftag = "_".join(f"{k}={_fmt_num(v)}" for k, v in fixed)
                        p = fdir / f"sensitivity_{name}_{param}_{_slug(ftag)}_{m}.png"
                        fig_sensitivity(g_agg, params, m, title, param, fixed, ss, p)
                        figs.append(p)
    for s in curve_settings:
        for group, members in groups.items():
            if not any(k[0] == s and k[2] in own[group] for k in curves):
                bar.update(len(curve_metrics))
                continue
            members = with_pixel_ref(group, members, params[s]["obs"], methods)
            mine = own_tasks.get(group, {}).get(s, set())
            # a reference method's panels only on the tasks the group's own methods ran
            sub = {k: v for k, v in curves.items() if k[2] in members and (k[2] in own[group] or k[1] in mine)}
            for m in curve_metrics:
                bar.update(1)
                p = fdir / f"curves_{_slug(s)}{f'_{group}' if group else ''}_{m}.png"
                if fig_curves(sub, s, m, p, group):
                    figs.append(p)
    for group, g_gap in gap_view.items():   # one per method group, as every other figure
        p = fdir / f"gap_id_ood{f'_{group}' if group else ''}.png"
        fig_gap(g_gap, p, f" ({group})" if group else "")
        figs.append(p)
    if ln is not None and not ln.empty:
        for s in dict.fromkeys(ln.setting):
            p = fdir / f"ln_heatmap_{_slug(s)}.png"
            fig_ln_heatmap(ln, s, p)
            figs.append(p)
    for m in metrics:
        p = fdir / f"ln_pairs_{m}.png"
        if fig_ln_pairs(agg, m, p):
            figs.append(p)
    bar.update(1)
    bar.close()
    return figs


def _agg_cells(d: pd.DataFrame, m: str, stat: str) -> pd.DataFrame:
    """Aggregate rows of metric ``m`` with a ``cell``: the mean or IQM with its 95% CI."""
    dg = 3 if m.startswith("df") else 1
    lo_c, hi_c = ("ci_lo", "ci_hi") if stat == "mean" else ("iqm_lo", "iqm_hi")
    return d.assign(cell=[(f"{a:.{dg}f} [{lo:.{dg}f}, {h:.{dg}f}]" if np.isfinite(lo) else _pm(a, math.nan, dg))
                          for a, lo, h in zip(d[stat], d[lo_c], d[hi_c])])


def _table_groups(cells: pd.DataFrame, index: str, views: dict | None = None, metric: str = "",
                  stat: str = "mean", obs: str = "state") -> list[tuple[str, pd.DataFrame]]:
    """``cells`` (index, method, cell) as markdown-ready tables, rows in the order given (the paper's task order),
    one per method group of :func:`figure_groups` when there are several (a folder of every sweep has 40
    methods: one table of 40 columns is unreadable), each with the rows its own methods have. ``views``
    (:func:`group_views`): a group's aggregate cells from its view (its references on its own tasks, as in its
    figures); without them, ``obs`` (the setting's) adds plain sac to the isolated rows on pixels."""
    order = list(dict.fromkeys(cells[index]))
    methods = list(cells.method.unique())
    groups = figure_groups(methods)
    owns = _own_methods(groups)
    out = []
    for group, members in groups.items():
        label = group if len(groups) > 1 else ""   # one group: one table, no group label
        own = owns[group]
        members = with_pixel_ref(group, members, obs, methods)
        rows = [i for i in order if ((cells[index] == i) & cells.method.isin(own)).any()]
        src = cells
        if views is not None and group in views:
            v = views[group]
            src = _agg_cells(v[v.metric == metric], metric, stat)
            members = list(dict.fromkeys(src.method))
        sub = src[src.method.isin(members) & src[index].isin(rows)]
        if sub.empty:
            continue
        table = sub.pivot(index=index, columns="method", values="cell").reindex(
            index=rows, columns=_order_methods(sub.method.unique())).fillna("").reset_index()
        out.append((label, table))
    return out


def _n(k: int, word: str) -> str:
    return f"{k} {word}{'' if k == 1 else 's'}"


def _common_root(paths: Sequence[str]) -> str:
    """The folder above every path: relative to the working directory when it lies inside it (as the run folders
    were given), else absolute. Relative run folders next to absolute ones (``report sw --root /abs/sw --sweep``)
    share it: commonpath of a mix raises, so the paths are made absolute first."""
    if not paths:
        return ""
    try:
        root = os.path.commonpath([os.path.abspath(os.path.dirname(os.path.normpath(str(p)))) for p in paths])
    except ValueError:  # Windows: paths on different drives
        return ""
    rel = os.path.relpath(root)
    return root if rel == os.pardir or rel.startswith(os.pardir + os.sep) else rel


def _markdown(records, runs_df, per_task, agg, agg_gap, levels, ln, ut, figs, out, window, agg_ci, bad,
              missing, finished_only, poi=None, fig_error="", files=(), dirs=(), method_filter=None,
              inert=None, not_reported=(), views=None, gap_view=None, reps: int = 2000) -> str:
    md = ["# metricrl report\n"]
    n_fin = sum(r.status == "finished" for r in records)
    root = _common_root([r.path for r in records] + [p for p, _ in bad] + list(missing))
    md.append("## Overview\n")
    if not records:
        absent = [str(d) for d in dirs if not Path(d).exists()]
        md.append("- **No runs found**: no folder with a `config.yaml` under "
                  + ", ".join(f"`{d}`" for d in dirs) + (f" (does not exist: {', '.join(absent)})" if absent else "")
                  + ".")
    md.append(f"- **Runs found**: {len(records)} under `{root or '.'}`: {n_fin} finished, "
              f"{len(records) - n_fin} unfinished"
              + (f", {len(bad)} unreadable" if bad else "") + (f", {len(missing)} missing (expected by the sweep)"
                                                                if missing else "")
              + (" (unfinished runs excluded from scores: --finished-only)" if finished_only else
                 " (unfinished runs are included in scores and flagged)") + ".")
    if method_filter:
        md.append(f"- **Methods**: only those matching `{' '.join(method_filter[0])}` (--methods); "
                  f"{_n(method_filter[1], 'run')} of other methods left out.")
    if records:
        md.append(f"- **Coverage**: {_n(len({r.task for r in records}), 'task')}, "
                  f"{_n(len({r.setting for r in records}), 'setting')}, {_n(len({r.method for r in records}), 'method')} "
                  f"({', '.join(_order_methods({r.method for r in records}))}), seeds "
                  f"{', '.join(map(str, sorted({r.seed for r in records})))}.")
        params_of = {r.setting: r.params for r in records}
        for setting in sorted(params_of, key=lambda st: setting_key(st, params_of[st])):   # the sweep's order
            rs = [r for r in records if r.setting == setting]
            md.append(f"  - `{setting}`: {_n(len({r.task for r in rs}), 'task')} × "
                      f"{_n(len({r.method for r in rs}), 'method')}, {_n(len(rs), 'run')}")
        split = sorted({r.method for r in records if "[" in r.method})
        if split:
            md.append("- **Methods split by agent fields** that differ between runs of one preset on the same task "
                      "and setting (check this is intended, e.g. not code changed between seeds): "
                      + ", ".join(f"`{m}`" for m in split) + ".")
        if inert:
            md.append("- **Agent fields with no effect** differ between runs of one preset and do not split its "
                      "method (the trainer warned about them): " + "; ".join(
                          f"`{a}`: " + ", ".join(f"{k} ({why})" for k, why in sorted(f.items()))
                          for a, f in sorted(inert.items())) + ".")
    if records and not_reported:
        md.append("- **Metrics not reported**: " + "; ".join(not_reported) + ".")
    wins = runs_df.dropna(subset=["window_lo"]) if "window_lo" in runs_df else runs_df.iloc[0:0]
    if not wins.empty:
        md.append("- **Reporting windows**: " + "; ".join(
            f"[{_fmt_num(lo)}, {_fmt_num(hi)}] steps ({src}, {len(g)} runs)"
            for (lo, hi, src), g in wins.groupby(["window_lo", "window_hi", "window_source"])) + ".")
    # --finished-only: an unfinished run is scored by nothing, so its last-point fallback is not counted
    n_partial = int(sum(r.fallback for r in records if r.status == "finished" or not finished_only))
    n_dup = sum(bool(r.duplicate_of) for r in records)
    md.append(f"- **Partial / missing**: {len(records) - n_fin} unfinished"
              + (" (not scored)" if finished_only else "")
              + f", {n_partial} scored from their last "
              f"eval point (none inside the window), {len(bad)} unreadable, {len(missing)} missing"
              + (f", {n_dup} duplicate(s) of another run's setting, task, method and seed (not used)" if n_dup else "")
              + "; see "
              "[Runs needing attention](#runs-needing-attention).")
    err = rliable_error()
    md.append("- **Statistics**: run score = mean of the eval points inside the window; per task: mean over seeds, "
              "95% Student-t CI; across tasks: mean of task means and IQM, "
              + ("no CI (--reps 0)" if reps == 0 and agg_ci == "bootstrap" else
                 "95% CI by rliable's stratified bootstrap (seeds resampled within each task)"
                 if agg_ci == "bootstrap" else
                 "95% CI by a t-interval over per-seed task averages (IQM CIs: rliable's stratified bootstrap)")
              + ("; probability of improvement over the baseline with rliable" if poi is not None and not poi.empty
                 else "") + ".")
    if err:
        md.append(f"- **Warning**: rliable does not import (`{err}`): aggregates have point estimates only "
                  "(no bootstrap CIs) and there is no probability of improvement.")
    if fig_error:
        md.append(f"- **Warning**: figures failed (`{fig_error}`); the tables are complete.")
    if figs:
        md.append("- **Figures**: " + ", ".join(f"[{p.stem}]({p.relative_to(out).as_posix()})" for p in figs) + ".")
    md.append("- **Files**: " + ", ".join(f"`{Path(f).relative_to(out).as_posix()}`" for f in files
                                         if Path(f).suffix != ".png") + ", `report.md`.\n")
    flagged = runs_df[(runs_df.get("flags", "").astype(str) != "")] if "flags" in runs_df else runs_df.iloc[0:0]
    md.append("## Runs needing attention\n")
    if not flagged.empty:
        shown = flagged.assign(run=[os.path.relpath(p, root) if root else p for p in flagged.path])
        if root and "flags" in shown:   # "duplicate of <path> (same ..." inside a flag: relative like the run column
            shown = shown.assign(flags=[_DUPLICATE_OF.sub(
                lambda mt: f"duplicate of {os.path.relpath(os.path.abspath(mt[1]), root)} (same setting", str(f))
                for f in shown["flags"]])
        md.append((f"Paths relative to `{root}`.\n\n" if root else "")
                  + markdown_table(shown[[c for c in ("run", "status", "last_step", "n_points", "flags")
                                          if c in shown]], digits=0))
    else:
        md.append("All runs finished and scored inside their window.\n")
    md.append("\nAll runs with status and window: `runs.csv`.\n")
    if n_off := sum(r.offline_media for r in records):
        md.append(f"\n**{_n(n_off, 'run')} with image / video backgrounds used the bundled offline media** (no "
                  "`media_dir` / `media_eval_dir`), not the paper's Kinetics-400 clips: their cells are flagged "
                  f"\"{OFFLINE_MEDIA}\".\n")

    def figlinks(prefix: str, metric: str | None = None) -> None:
        sel = [p for p in figs if p.name.startswith(prefix) and (metric is None or p.stem.endswith("_" + metric))]
        for p in sel:
            md.append(f"![{p.stem}]({p.relative_to(out).as_posix()})\n")

    md.append("## Aggregates over tasks\n")
    if agg.empty and not_reported:
        md.append("Nothing to aggregate: " + "; ".join(not_reported) + ".\n")
    for m in dict.fromkeys(agg.metric):
        d = agg[agg.metric == m]
        dg = 3 if m.startswith("df") else 1
        piv = d.assign(cell=[(f"{a:.{dg}f} [{lo:.{dg}f}, {h:.{dg}f}]" if np.isfinite(lo) else _pm(a, math.nan, dg))
                             for a, lo, h in zip(d["mean"], d.ci_lo, d.ci_hi)])
        iqm_cells = [(f"{a:.{dg}f} [{lo:.{dg}f}, {h:.{dg}f}]" if np.isfinite(lo) else _pm(a, math.nan, dg))
                     for a, lo, h in zip(d["iqm"], d.iqm_lo, d.iqm_hi)]
        md.append(f"### {m}\n")
        for label, cells in (("Mean over tasks [95% CI]", piv), ("IQM [95% CI]", d.assign(cell=iqm_cells))):
            for group, cols in _table_groups(cells, "setting", views, m, "iqm" if label.startswith("IQM") else "mean"):
                md.append(f"{label}{f', group `{group}`' if group else ''}:\n")
                md.append(markdown_table(cols))
                md.append("\n")
        # a group's reference re-aggregated on the group's own tasks carries its own flags (in the view only)
        flagged_rows = [(f"{meth} on `{st}`", fl) for meth, st, fl in zip(d.method, d.setting, d["flags"])]
        for group, v in (views or {}).items():
            v = v[v.metric == m]
            flagged_rows += [(f"{meth} on `{st}`, group `{group}`", fl) for meth, st, fl
                             in zip(v.method, v.setting, v["flags"]) if OWN_TASKS_ONLY in str(fl)]
        notes = [f"{who}: {fl}" for who, fl in dict.fromkeys(flagged_rows) if isinstance(fl, str) and fl]
        if notes:
            md.append("\nNotes: " + "; ".join(notes) + ".\n")
        md.append("\n")
        figlinks("bars_", m)
        figlinks("intervals_", m)
        figlinks("sensitivity_", m)
    if poi is not None and not poi.empty:
        md.append("## Probability of improvement over the baseline (rliable)\n")
        md.append("P(method > baseline) averaged over the tasks both ran (0.5 = no difference), 95% stratified "
                  "bootstrap CI. `poi.csv`.\n")
        for m in dict.fromkeys(poi.metric):
            md.append(f"### {m}\n")
            for group in dict.fromkeys(poi.group):
                d = poi[(poi.metric == m) & (poi.group == group)]
                if d.empty:
                    continue
                # settings in the aggregates' (sweep) order, not pivot's alphabetical one
                known = list(dict.fromkeys(agg.setting)) if agg is not None and not agg.empty else []
                rows = [x for x in known if (d.setting == x).any()] + sorted(set(d.setting) - set(known))
                table = d.assign(cell=[f"{p:.2f} [{a:.2f}, {b:.2f}]" if np.isfinite(a) else f"{p:.2f}"
                                       for p, a, b in zip(d.poi, d.poi_lo, d.poi_hi)]).pivot(
                    index="setting", columns="method", values="cell").reindex(
                    index=rows, columns=_order_methods(d.method.unique())).fillna("").reset_index()
                table.insert(1, "baseline", [", ".join(sorted(set(d[d.setting == s].baseline)))
                                             for s in table.setting])
                if group:
                    md.append(f"Group `{group}`:\n")
                md.append(markdown_table(table))
                md.append("\n")
            figlinks("poi_", m)
    if agg_gap is not None and not agg_gap.empty:
        md.append("## ID - OOD reward gap (Fig. gen_gap)\n")
        cols = ["setting", "method", "n_tasks", "mean", "ci_lo", "ci_hi", "flags"]
        s_rank = {st: i for i, st in enumerate(dict.fromkeys(agg_gap.setting))}   # the settings' order
        for group, g_gap in (gap_view or {"": agg_gap}).items():
            if group:
                md.append(f"Group `{group}`:\n")
            g_gap = g_gap.assign(flags=g_gap["flags"].fillna(""))
            m_rank = {m: i for i, m in enumerate(_order_methods(g_gap.method))}          # the paper's methods'
            rows = sorted(range(len(g_gap)), key=lambda i: (s_rank[g_gap.setting.iat[i]],
                                                            m_rank[g_gap.method.iat[i]]))
            md.append(markdown_table(g_gap.iloc[rows][cols]))
            md.append("\n")
        figlinks("gap_")
        figlinks("curves_", "gap_id_ood")
    if ln is not None and not ln.empty:
        md.append("## LayerNorm table (tab:5.2ln): R, R' and the paper's\n")
        md.append("The paper does not say which IID-Gaussian setting its table is of: its numbers stand beside "
                  "every such state setting, as an indication only.\n")
        show = ln.assign(R=[_pm(a, b) for a, b in zip(ln.R, ln.R_ci)],
                         R_ln=[_pm(a, b) for a, b in zip(ln.R_ln, ln.R_ln_ci)],
                         paper_R=[_pm(a, b) for a, b in zip(ln.paper_R, ln.paper_R_ci)],
                         paper_R_ln=[_pm(a, b) for a, b in zip(ln.paper_R_ln, ln.paper_R_ln_ci)])
        md.append(markdown_table(show[["setting", "task", "method", "R", "R_ln", "diff", "paper_R", "paper_R_ln",
                                       "paper_diff"]]))
        md.append("\nLaTeX with \\cellcolor shading: `ln_table.tex`.\n")
        figlinks("ln_heatmap_")
        figlinks("ln_pairs_")
    if levels is not None and not levels.empty:
        md.append("## Task difficulty (tab:state_levels / tab:pixel_levels) vs the paper\n")
        md.append(markdown_table(levels))
    if ut is not None and not ut.empty:
        md.append("## Relative model-update time (tab:model_update_time)\n")
        md.append(markdown_table(ut, digits=2))
    md.append("## Per task (mean ± 95% CI over seeds)\n")
    if per_task.empty and not_reported:
        md.append("Nothing to show: " + "; ".join(not_reported) + ".\n")
    group_tags = list(figure_groups(r.method for r in records))
    for m in dict.fromkeys(per_task.metric):
        for s in dict.fromkeys(per_task.setting):
            d = per_task[(per_task.metric == m) & (per_task.setting == s)]
            if d.empty:
                continue
            piv = d.assign(cell=[_pm(a, b, 3 if m.startswith("df") else 1) for a, b in zip(d["mean"], d.ci)])
            md.append(f"### {m}, {s}\n")
            for group, table in _table_groups(piv, "task", obs=d["obs"].iat[0]):
                if group:
                    md.append(f"Group `{group}`:\n")
                md.append(markdown_table(table))
                md.append("\n")
            # exactly this setting's curves (a prefix would also take pixels/video_gray's under pixels/video)
            stems = {f"curves_{_slug(s)}{f'_{g}' if g else ''}_{m}" for g in group_tags}
            for p in figs:
                if p.stem in stems:
                    md.append(f"![{p.stem}]({p.relative_to(out).as_posix()})\n")
    return "\n".join(md)


# ----------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="metricrl report", description=(
        "Aggregate run directories (any mix of sweeps: every folder with config.yaml) into Markdown, CSV, "
        "LaTeX and PNG."))
    p.add_argument("dirs", nargs="+", help="run directories or folders containing them (searched recursively)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--window", nargs=2, type=float, metavar=("LO", "HI"),
                   help="reporting window in steps (default: [1.95M, 2.05M] if the budget reaches 2.05M, "
                        "else the last 5%% of the budget)")
    p.add_argument("--metric", nargs="+", choices=METRICS, help="metrics to report (default: all present)")
    p.add_argument("--update-times", help="CSV with columns method, obs, ms (ms per model update)")
    p.add_argument("--agg-ci", choices=("bootstrap", "seed-t"), default="bootstrap",
                   help="CI across tasks: stratified bootstrap (default) or t over per-seed task averages")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--baseline",
                   help="baseline method of the probability of improvement; must be a method found (default: "
                        "sac, else the first method); a setting without it uses its first method")
    p.add_argument("--poi-reps", type=int, default=500,
                   help="bootstrap resamples of the probability of improvement (default 500; 0: no CI)")
    p.add_argument("--methods", nargs="+", metavar="PATTERN",
                   help="report only these methods (glob patterns on the method or agent preset name, e.g. "
                        "--methods sac simsr 'dbc-normed*'); default: every method found")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bars (cluster logs)")
    p.add_argument("--finished-only", action="store_true", help="score only finished runs (others still listed)")
    p.add_argument("--sweep", nargs="+", metavar="SWEEP [KEY=VALUE]",
                   help="a sweep name or file, with the overrides / seeds= / filter= it was launched with "
                        "(e.g. --sweep state_noise_std steps=100000): its runs missing under --root are "
                        "listed as 'missing'")
    p.add_argument("--root", default="runs", help="root of --sweep's run dirs (default: runs)")
    return p


def main_report(argv: list[str]) -> int:
    """``metricrl report ...``; returns the exit status."""
    args = _parser().parse_args(list(argv))
    if args.window and args.window[0] > args.window[1]:
        print(f"metricrl report: --window LO HI needs LO <= HI, got {args.window[0]:g} {args.window[1]:g}",
              file=sys.stderr)
        return 2
    missing = [d for d in args.dirs if not Path(d).exists()]
    if missing:  # a typo in a path is not an empty study
        print(f"metricrl report: no such folder: {', '.join(missing)}", file=sys.stderr)
        return 2
    if not args.out.strip():  # --out '' wrote the report into the working folder
        print("metricrl report: --out is empty; pass the folder to write the report into, e.g. --out report/",
              file=sys.stderr)
        return 2

    expected: list[str] = []
    try:
        if args.sweep:
            from metricrl.experiments.sweeps import resolve_runs

            sweep_runs = resolve_runs(args.sweep, args.root)[1]
            if sweep_runs:  # a mistyped override (bogus=1) listed every run as missing
                from metricrl.training import ConfigError, build_config, parse_overrides

                try:
                    build_config(parse_overrides([a for a in sweep_runs[0].args() if not a.startswith("seed=")]))
                except ConfigError as e:
                    raise ValueError(f"--sweep {' '.join(args.sweep)}: its runs have an invalid config ({e})") from None
            if not Path(args.root).expanduser().is_dir():  # every run 'missing': a typo in --root
                raise ValueError(f"--root {args.root} is not a folder; pass the root= the sweep was launched with")
            expected = [str(r.run_dir) for r in sweep_runs]
        if not expected and not find_run_dirs(args.dirs):  # nothing to report: say so, write no empty report
            print(f"metricrl report: no run directories (folders with config.yaml) under {' '.join(args.dirs)}; "
                  "pass the folder your runs were written to (train's out=, sweep's root=)", file=sys.stderr)
            return 2   # bad input, like every other refused argument (it was 1, as for a failed run)
        rep = build_report(args.dirs, args.out, tuple(args.window) if args.window else None, args.metric,
                           args.update_times, args.agg_ci, args.reps, not args.no_figures, args.finished_only,
                           expected, args.baseline, args.poi_reps, progress=not args.quiet,
                           methods=args.methods)
    except (ValueError, OSError) as e:
        print(f"metricrl report: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nmetricrl report: interrupted; {args.out} may hold a partial report (rerun to rewrite it; "
              "--reps / --poi-reps / --no-figures make it faster)", file=sys.stderr)
        return 130
    n_unf = sum(r.status != "finished" for r in rep.records)
    for path, why in rep.unreadable[:5]:
        print(f"metricrl report: skipped {path}: {why.splitlines()[0]}", file=sys.stderr)
    if len(rep.unreadable) > 5:
        print(f"metricrl report: ... and {len(rep.unreadable) - 5} more unreadable runs (runs.csv lists them)",
              file=sys.stderr)
    for note in rep.not_reported:
        print(f"metricrl report: not reported: {note}", file=sys.stderr)
    bad = f", {len(rep.unreadable)} unreadable" if rep.unreadable else ""
    print(f"report: {len(rep.records)} run{'s' * (len(rep.records) != 1)} ({n_unf} unfinished{bad}) -> "
          f"{Path(args.out) / 'report.md'} "
          f"({len(rep.files)} files)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main_report(sys.argv[1:]))


__all__ = [
    "build_report", "main_report", "load_run", "find_run_dirs", "score_run", "window_for", "t_interval",
    "rliable_aggregate", "rliable_poi", "score_matrix", "poi_table", "figure_groups", "group_baseline", "seed_t_aggregate", "per_task_table", "aggregate_table", "ln_table",
    "task_levels_table", "update_time_table", "RunRecord", "Report", "METRICS",
]
