"""The report's figures (matplotlib, PNG): bars, learning curves, sensitivity, intervals, PoI, LayerNorm,
gaps."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pandas as pd
from metricrl.experiments import paper_numbers as paper
from metricrl.experiments.report.stats import t_bands, _METRIC_RANGE
from metricrl.experiments.report.runs import _fmt_num
from metricrl.experiments.report.groups import isolated_parts, _order_methods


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
