"""Which methods and settings go together: the paper's order, figure groups and their reference methods,
parameter sweeps."""

from __future__ import annotations

from typing import Iterable

from metricrl.experiments import paper_numbers as paper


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


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in s).strip("_")
