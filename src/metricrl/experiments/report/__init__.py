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

One module a concept, each importing only those before it: ``stats`` (CIs, bootstrap, PoI), ``runs`` (run
folders -> scored records), ``groups`` (which methods and settings go together), ``tables``, ``markup``
(Markdown, LaTeX), ``figures``, ``views`` (per-group tables), ``document`` (report.md), ``build``
(``build_report``), ``cli`` (``metricrl report``). This module re-exports their public names.
"""

from __future__ import annotations

from metricrl.experiments.report.stats import (CI_LEVEL, METRICS, PAPER_WINDOW, iqm, ragged_mean_ci,
    rliable_aggregate, rliable_error, rliable_modules, rliable_poi, score_matrix, seed_t_aggregate, t_bands,
    t_interval)
from metricrl.experiments.report.runs import (RunRecord, find_run_dirs, inert_agent_fields, is_run_dir,
    load_run, read_eval, score_run, setting_key, setting_of, window_for)
from metricrl.experiments.report.groups import figure_groups, isolated_parts
from metricrl.experiments.report.tables import (MAX_REPS, OFFLINE_MEDIA, aggregate_table, gap_records,
    group_baseline, ln_table, per_task_table, pick_baseline, poi_table, task_levels_table, update_time_table,
    with_pixel_ref)
from metricrl.experiments.report.markup import (latex_ln_table, latex_per_task, latex_update_time,
    markdown_table)
from metricrl.experiments.report.figures import (METHOD_COLORS, METRIC_LABELS, fig_bars, fig_curves, fig_gap,
    fig_intervals, fig_ln_heatmap, fig_ln_pairs, fig_poi, fig_sensitivity, ln_pairs)
from metricrl.experiments.report.views import OWN_TASKS_ONLY, gap_views, group_views
from metricrl.experiments.report.document import why_not_reported
from metricrl.experiments.report.build import Report, build_report
from metricrl.experiments.report.cli import main_report

__all__ = [
    "CI_LEVEL", "METRICS", "PAPER_WINDOW", "iqm", "ragged_mean_ci", "rliable_aggregate", "rliable_error",
    "rliable_modules", "rliable_poi", "score_matrix", "seed_t_aggregate", "t_bands", "t_interval",
    "RunRecord", "find_run_dirs", "inert_agent_fields", "is_run_dir", "load_run", "read_eval", "score_run",
    "setting_key", "setting_of", "window_for", "figure_groups", "isolated_parts", "MAX_REPS",
    "OFFLINE_MEDIA", "aggregate_table", "gap_records", "group_baseline", "ln_table", "per_task_table",
    "pick_baseline", "poi_table", "task_levels_table", "update_time_table", "with_pixel_ref",
    "latex_ln_table", "latex_per_task", "latex_update_time", "markdown_table", "METHOD_COLORS",
    "METRIC_LABELS", "fig_bars", "fig_curves", "fig_gap", "fig_intervals", "fig_ln_heatmap", "fig_ln_pairs",
    "fig_poi", "fig_sensitivity", "ln_pairs", "OWN_TASKS_ONLY", "gap_views", "group_views",
    "why_not_reported", "Report", "build_report", "main_report",
]
