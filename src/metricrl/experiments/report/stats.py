"""Statistics of a report: Student-t intervals over seeds, IQM, rliable's stratified bootstrap and
probability of improvement."""

from __future__ import annotations

import math
import warnings
from typing import Any, Iterable, Sequence

import numpy as np
from metricrl.experiments import paper_numbers as paper


METRICS = ("return_id", "return_ood", "df_id", "df_ood")


PAPER_WINDOW = paper.REPORT_WINDOW


CI_LEVEL = 0.95


# Possible values: DMC episode returns lie in [0, 1000]; DF = (neg - pos)/(neg + pos) in [-1, 1].
_METRIC_RANGE = {"return": (0.0, 1000.0), "df": (-1.0, 1.0), "gap": (-1000.0, 1000.0)}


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
