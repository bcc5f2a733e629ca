"""The across-task table as each figure group shows it: the group's own methods, its reference methods,
the gap views."""

from __future__ import annotations

from typing import Sequence

import pandas as pd
from metricrl.experiments.report.groups import figure_groups, _group_refs
from metricrl.experiments.report.tables import with_pixel_ref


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
