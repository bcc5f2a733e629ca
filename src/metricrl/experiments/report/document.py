"""report.md: the written report (tables per setting, flags, figures, why a metric is not reported)."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd
from metricrl.envs.distractions import MEDIA_DISTRACTIONS
from metricrl.experiments.report.stats import rliable_error
from metricrl.experiments.report.runs import RunRecord, setting_key, _DUPLICATE_OF, _fmt_num
from metricrl.experiments.report.groups import figure_groups, _order_methods, _slug
from metricrl.experiments.report.tables import OFFLINE_MEDIA, with_pixel_ref
from metricrl.experiments.report.markup import markdown_table, _pm
from metricrl.experiments.report.views import OWN_TASKS_ONLY, _own_methods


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
    return re.sub(r"\n{3,}", "\n\n", "\n".join(md))   # one blank line between blocks (sections may end empty)
