"""Distances by name (reference-facts §6): d_Psi (representation), d_R (reward), d_T (transition).

Three registries, one per kind. Add a distance with ``@register_distance("psi", "my_name")``; every
function returns one value per row.

* psi:        fn(x, y, *, beta, half_norm) -> (B,)
* reward:     fn(r1, r2, *, var1, var2) -> (B,)         (var only used by RAP's forms)
* transition: fn(mu1, mu2, s1, s2) -> (B,)             closed forms between diagonal Gaussians; the caller
              clamps to [0, C] with ``transition_distance``. ``s1``/``s2`` may be None (deterministic model:
              the std terms vanish).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import torch
import torch.nn.functional as F

log = logging.getLogger("metricrl")
_REGISTRIES: dict[str, dict[str, Callable]] = {"psi": {}, "reward": {}, "transition": {}}


SIGNATURES = {"psi": "fn(x, y, *, beta, half_norm) -> (B,)", "reward": "fn(r1, r2, *, var1, var2) -> (B,)",
              "transition": "fn(mu1, mu2, s1, s2) -> (B,)"}
_BUILTIN: dict[str, frozenset] = {}   # filled at the end of this module


def register_distance(kind: str, name: str, overwrite: bool = False) -> Callable[[Callable], Callable]:
    """Decorator: add ``fn`` as the ``kind`` distance ``name`` (signatures: ``SIGNATURES``, the module docstring).

    A built-in name (the paper's presets use them) is refused unless ``overwrite=True``, which also warns: runs
    would still record the built-in's name. One of your own names is replaced, silently when the function is the
    same one defined again (a notebook cell run twice), else with a warning."""
    if kind not in _REGISTRIES:
        raise ValueError(f"unknown distance kind {kind!r}; valid kinds: {sorted(_REGISTRIES)}")
    if not isinstance(name, str) or not name.strip() or name != name.strip():
        raise ValueError(f"distance name {name!r}: a non-empty name without surrounding spaces (a spec field "
                         "value, e.g. agent.d_psi=<name>)")

    def deco(fn: Callable) -> Callable:
        if not callable(fn):   # a wrong decorator use failed only at the first update
            raise TypeError(f"register_distance({kind!r}, {name!r}) decorates a function fn(x, y, **kw), got "
                            f"{type(fn).__name__}")
        old = _REGISTRIES[kind].get(name)
        if old is not None and old is not fn:
            if name in _BUILTIN.get(kind, ()):
                if not overwrite:
                    raise ValueError(f"{kind} distance {name!r} is built in (the paper's presets use it): register "
                                     "yours under a new name (overwrite=True replaces it for every preset)")
                log.warning(
                    "register_distance(%r, %r, overwrite=True) replaces a built-in distance: every preset that "
                    "uses it (and every run, whose config still names %r) now computes yours", kind, name, name)
            elif not overwrite and (getattr(old, "__module__", None), getattr(old, "__qualname__", None)) != (
                    getattr(fn, "__module__", None), getattr(fn, "__qualname__", None)):
                log.warning(
                    "%s distance %r is registered twice (%s.%s, then %s.%s): the second one is used", kind, name,
                    old.__module__, old.__qualname__, fn.__module__, fn.__qualname__)
        _REGISTRIES[kind][name] = fn
        for k in [k for k in _PROBED if k[:2] == (kind, name)]:
            _PROBED.discard(k)
        return fn

    return deco


_PROBED: set[tuple[str, str, bool]] = set()


def check_distance(kind: str, name: str, with_var: bool = True, with_std: bool = True) -> None:
    """Call a registered distance once on a tiny batch (B = 4), the way the metric loss will (``with_var``: RAP's
    reward variances, else None; ``with_std``: the model's stds, else None, as for a deterministic model), and
    refuse a wrong signature, a result that is not one finite value per row, or a failure, naming the distance:
    broadcasting would otherwise turn a (B, 1) result into a (B, B) loss and train on to the end. Once per
    distance, way of calling and process."""
    key = (kind, name, with_var if kind == "reward" else with_std if kind == "transition" else True)
    if key in _PROBED:
        return
    fn = get_distance(kind, name)
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(4, 3, generator=g), torch.randn(4, 3, generator=g)
    sd = torch.rand(4, 3, generator=g) + 0.1
    r1, r2 = torch.rand(4, generator=g), torch.rand(4, generator=g)
    how = ""
    try:
        if kind == "psi":
            out = fn(x, y, beta=0.1, half_norm=False)
        elif kind == "reward":
            how = "" if with_var else " with var1 = var2 = None (this preset has no reward variance model)"
            out = fn(r1, r2, var1=r1 + 0.1, var2=r2 + 0.1) if with_var else fn(r1, r2, var1=None, var2=None)
        else:
            how = "" if with_std else " with s1 = s2 = None (this preset's next latents have no std)"
            out = fn(x, y, sd, sd.flip(0)) if with_std else fn(x, y, None, None)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"{kind} distance {name!r} fails on a test batch of 4 rows{how} ({type(e).__name__}: {e}); "
                         f"it is called as {SIGNATURES[kind]} (accept unused keywords with **_)") from e
    if not isinstance(out, torch.Tensor) or tuple(out.shape) != (4,):
        got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ValueError(f"{kind} distance {name!r} returned {got} for a batch of 4 rows; it must return one value "
                         f"per row, shape (B,) = (4,) ({SIGNATURES[kind]}; e.g. reduce the feature axis with "
                         ".sum(-1) or .mean(-1), without keepdim)")
    if not bool(torch.isfinite(out).all()):
        raise ValueError(f"{kind} distance {name!r} returned a non-finite value on a test batch of 4 finite rows "
                         f"({out.tolist()}): check its arithmetic (e.g. sqrt or division at 0)")
    _PROBED.add(key)


def list_distances(kind: str) -> list[str]:
    if kind not in _REGISTRIES:
        raise ValueError(f"unknown distance kind {kind!r}; valid kinds: {sorted(_REGISTRIES)}")
    return sorted(_REGISTRIES[kind])


def get_distance(kind: str, name: str) -> Callable:
    reg = _REGISTRIES.get(kind)
    if reg is None:
        raise ValueError(f"unknown distance kind {kind!r}; valid kinds: {sorted(_REGISTRIES)}")
    if name not in reg:
        raise ValueError(f"unknown {kind} distance {name!r}; valid {kind} distances: {sorted(reg)}")
    return reg[name]


def huber(d: torch.Tensor) -> torch.Tensor:
    """Elementwise Huber (smooth_l1, beta = 1): 0.5 d^2 if |d| < 1 else |d| - 0.5."""
    a = d.abs()
    return torch.where(a < 1.0, 0.5 * d * d, a - 0.5)


# ----------------------------------------------------------------------------------------------- d_Psi
@register_distance("psi", "L1")
def psi_l1(x, y, **_):
    return (x - y).abs().sum(-1)


@register_distance("psi", "L1_mean")
def psi_l1_mean(x, y, **_):
    return (x - y).abs().mean(-1)


@register_distance("psi", "L2")
def psi_l2(x, y, **_):
    return torch.linalg.vector_norm(x - y, dim=-1)


@register_distance("psi", "L2_mean")
def psi_l2_mean(x, y, **_):
    return torch.linalg.vector_norm(x - y, dim=-1) / x.shape[-1]


@register_distance("psi", "huber")
def psi_huber(x, y, **_):
    return huber(x - y).sum(-1)


@register_distance("psi", "huber_mean")
def psi_huber_mean(x, y, **_):
    """The paper's scaled Huber distance (1/k) sum_d h(x_d - y_d)."""
    return huber(x - y).mean(-1)


def angle(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """theta = atan2(sqrt(max(1 - cos^2, 1e-9)), cos): finite value and gradient also at cos = +-1."""
    cos = F.cosine_similarity(x, y, dim=-1, eps=1e-9)
    sin = torch.sqrt(torch.clamp(1.0 - cos * cos, min=1e-9))
    return torch.atan2(sin, cos)


@register_distance("psi", "mico")
def psi_mico(x, y, *, beta: float = 0.1, half_norm: bool = False, **_):
    """||x||^2 + ||y||^2 + beta * theta(x, y) (reference code); half_norm=True gives the 1/2 of original MICo."""
    norms = x.pow(2).sum(-1) + y.pow(2).sum(-1)
    if half_norm:
        norms = 0.5 * norms
    return norms + beta * angle(x, y)


@register_distance("psi", "simsr")
def psi_simsr(x, y, **_):
    """1 - cos(x, y)."""
    return 1.0 - F.cosine_similarity(x, y, dim=-1, eps=1e-9)


# ----------------------------------------------------------------------------------------------- d_R
@register_distance("reward", "abs")
def r_abs(r1, r2, **_):
    return (r1 - r2).abs()


@register_distance("reward", "huber")
def r_huber(r1, r2, **_):
    return huber(r1 - r2)


@register_distance("reward", "squared")
def r_squared(r1, r2, **_):
    return (r1 - r2).pow(2)


@register_distance("reward", "rap")
def r_rap(r1, r2, *, var1=None, var2=None, **_):
    """RAP: (r1 - r2)^2 - var1 - var2 (not clipped)."""
    if var1 is None or var2 is None:
        raise ValueError("the 'rap' reward distance needs reward variances (reward_variance=True)")
    return (r1 - r2).pow(2) - var1 - var2


@register_distance("reward", "rap_sqrt")
def r_rap_sqrt(r1, r2, *, var1=None, var2=None, **_):
    return torch.sqrt(torch.relu(r_rap(r1, r2, var1=var1, var2=var2)))


# ----------------------------------------------------------------------------------------------- d_T
def _zero_std(s1, mu):
    return torch.zeros_like(mu) if s1 is None else s1


@register_distance("transition", "L2_mean")
def t_l2_mean(mu1, mu2, s1, s2):
    """(1/k) sum_d sqrt((mu1_d - mu2_d)^2 + (s1_d - s2_d)^2)  (DBC, RAP)."""
    ds = _zero_std(s1, mu1) - _zero_std(s2, mu2)
    return torch.sqrt((mu1 - mu2).pow(2) + ds.pow(2)).mean(-1)


@register_distance("transition", "huber_mean")
def t_huber_mean(mu1, mu2, s1, s2):
    """(1/k) sum h(mu1 - mu2) + (1/k) sum h(s1 - s2)  (DBC-normed)."""
    out = huber(mu1 - mu2).mean(-1)
    return out if s1 is None else out + huber(s1 - s2).mean(-1)


@register_distance("transition", "huber")
def t_huber(mu1, mu2, s1, s2):
    out = huber(mu1 - mu2).sum(-1)
    return out if s1 is None else out + huber(s1 - s2).sum(-1)


@register_distance("transition", "L2")
def t_l2(mu1, mu2, s1, s2):
    ds = _zero_std(s1, mu1) - _zero_std(s2, mu2)
    return torch.sqrt((mu1 - mu2).pow(2).sum(-1) + ds.pow(2).sum(-1))


@register_distance("transition", "L1")
def t_l1(mu1, mu2, s1, s2):
    ds = _zero_std(s1, mu1) - _zero_std(s2, mu2)
    return torch.sqrt((mu1 - mu2).abs().sum(-1).pow(2) + ds.abs().sum(-1).pow(2))


for _name in ("L2_mean", "huber_mean", "huber", "L2", "L1"):
    def _nostd(mu1, mu2, s1, s2, _f=_REGISTRIES["transition"][_name]):
        return _f(mu1, mu2, None, None)

    _nostd.__doc__ = f"{_name} without the std term."
    register_distance("transition", f"{_name}_nostd")(_nostd)


@register_distance("transition", "zero")
def t_zero(mu1, mu2, s1, s2):
    return torch.zeros(mu1.shape[:-1], dtype=mu1.dtype, device=mu1.device)


def metric_bound(c_R: float, c_T: float, r_min: float, r_max: float) -> float:
    """C = c_R (max r - min r) / (1 - c_T): the largest value the metric can take."""
    if not c_T < 1.0:
        raise ValueError(f"the metric bound C = c_R (r_max - r_min)/(1 - c_T) needs c_T < 1, got c_T={c_T}")
    return c_R * (r_max - r_min) / (1.0 - c_T)


def transition_distance(name: str, mu1, mu2, s1, s2, bound: float) -> torch.Tensor:
    """Closed-form d_T by name, clamped to [0, bound] (reference; decisions #8)."""
    return get_distance("transition", name)(mu1, mu2, s1, s2).clamp(0.0, bound)


_BUILTIN.update({k: frozenset(v) for k, v in _REGISTRIES.items()})
