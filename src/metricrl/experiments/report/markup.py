"""Markdown and LaTeX renderings of the report's tables."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd
from metricrl.experiments import paper_numbers as paper
from metricrl.experiments.report.groups import _order_methods, _slug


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
