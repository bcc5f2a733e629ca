"""One report: reads the runs, builds every table and figure, writes report.md and the CSV, LaTeX and PNG
files."""

from __future__ import annotations

import math
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
from metricrl.experiments.report.stats import METRICS, rliable_modules
from metricrl.experiments.report.runs import (RunRecord, find_run_dirs, load_run, setting_key, _fmt_num,
    _label_methods, _label_settings, _mark_duplicates)
from metricrl.experiments.report.groups import _order_methods, _param_sweeps, _setting_rows, _slug
from metricrl.experiments.report.tables import (MAX_REPS, aggregate_table, gap_records, ln_table,
    per_task_table, poi_table, task_levels_table, update_time_table, with_pixel_ref, _bar)
from metricrl.experiments.report.markup import latex_ln_table, latex_per_task, latex_update_time
from metricrl.experiments.report.figures import (fig_bars, fig_curves, fig_gap, fig_intervals,
    fig_ln_heatmap, fig_ln_pairs, fig_poi, fig_sensitivity)
from metricrl.experiments.report.views import gap_views, group_views, _group_layout
from metricrl.experiments.report.document import why_not_reported, _markdown, _why_missing


@dataclass
class Report:
    records: list[RunRecord]
    per_task: pd.DataFrame
    aggregate: pd.DataFrame
    files: list[Path]
    unreadable: list[tuple[str, str]] = field(default_factory=list)  # (run dir, why)
    not_reported: list[str] = field(default_factory=list)  # "df_ood: no run logs it (...)", one per metric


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
    levels = task_levels_table(per_task) if not per_task.empty else pd.DataFrame()
    ln = ln_table(per_task) if not per_task.empty else pd.DataFrame()
    for name, df, always in (("runs.csv", runs_df, True), ("per_task.csv", per_task, True),
                             ("aggregate.csv", agg, True), ("poi.csv", poi, False), ("gap_id_ood.csv", agg_gap, False),
                             ("task_levels.csv", levels, False), ("ln_table.csv", ln, False),
                             ("update_time.csv", ut, False)):
        if always or not df.empty:   # an empty optional table (no PoI, no OOD gap, ...) writes no file
            df.to_csv(out / name, index=False)
            files.append(out / name)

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
