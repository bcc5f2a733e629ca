"""The report's tables (pandas): per task, across tasks with CIs, probability of improvement, task levels,
LayerNorm, update times."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import pandas as pd
from metricrl.experiments import paper_numbers as paper
from metricrl.experiments.report.stats import (ragged_mean_ci, rliable_aggregate, rliable_modules,
    rliable_poi, score_matrix, seed_t_aggregate, t_interval)
from metricrl.experiments.report.runs import RunRecord, setting_key, _fmt_num
from metricrl.experiments.report.groups import figure_groups, _order_methods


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
