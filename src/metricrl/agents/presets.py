"""Registry of presets: name -> MethodSpec (reference-facts §7, §14.6; decisions #3, #6, #11, #18, #19)."""

from __future__ import annotations

import difflib
import logging
import re

from metricrl.agents.spec import MethodSpec
from metricrl.plugins import PLUGIN_ENV, PLUGIN_GROUP, load_plugins  # noqa: F401 - re-exported

_PRESETS: dict[str, MethodSpec] = {}
_BUILTIN: dict[str, MethodSpec] = {}   # the presets defined here (filled at the end of the module)
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+-]*")


def register_preset(spec: MethodSpec, overwrite: bool = False) -> MethodSpec:
    """Add a preset under ``spec.name`` (its ``description`` is what ``list_presets`` shows)."""
    if not isinstance(spec, MethodSpec):
        raise TypeError(f"register_preset needs a MethodSpec (e.g. get_preset('dbc').replace(name='my-dbc', ...)), "
                        f"got {type(spec).__name__}")
    if not isinstance(spec.name, str) or not _NAME.fullmatch(spec.name):
        # agent=<name> on the command line, sweep folders and report labels (method[field=value]) all carry it
        raise ValueError(f"preset name {spec.name!r}: use letters, digits and . _ + - (starting with a letter or "
                         "digit; no spaces, '=', '/', ',' or brackets), e.g. 'my-dbc'")
    builtin = spec.name in _BUILTIN
    if spec.name in _PRESETS and not overwrite:
        if builtin:
            raise ValueError(f"preset {spec.name!r} is built in (one of the paper's methods or ablations): register "
                             f"yours under a new name, e.g. get_preset({spec.name!r}).replace(name='my-{spec.name}', "
                             "...)")
        raise ValueError(f"preset {spec.name!r} already exists (pass overwrite=True to replace it)")
    spec.validate()
    if builtin and _PRESETS[spec.name] != spec:
        logging.getLogger("metricrl").warning(
            "register_preset(overwrite=True) replaces the built-in preset %r: agent=%s is then your method, and "
            "its runs and reports carry the paper's name; a new name keeps them apart", spec.name, spec.name)
    _PRESETS[spec.name] = spec
    return spec


def get_preset(name: str) -> MethodSpec:
    load_plugins()
    if name not in _PRESETS:
        by_lower = {k.lower(): k for k in _PRESETS}  # agent=SAC: a matter of case
        close = [by_lower[c] for c in difflib.get_close_matches(str(name).lower(), list(by_lower), n=3)]
        hint = f" (did you mean {' or '.join(close)}?)" if close else ""
        base = str(name)[:-3]
        if str(name).endswith("-ln") and base in _PRESETS:   # a plugin's method: no -ln twin is made for it
            hint = (f" ('-ln' twins exist for the built-in presets only: pass agent={base} agent.layer_norm=true, "
                    f"or register {name!r} in your plugin)")
        raise ValueError(f"unknown preset {name!r}{hint}; valid presets: the {len(_PRESETS)} that `metricrl presets` "
                         f"(or metricrl.agents.list_presets()) lists (a method of your own: register it in a module "
                         f"and list that in {PLUGIN_ENV}=, see docs/agents.md)")
    return _PRESETS[name]


def list_presets() -> dict[str, str]:
    """name -> one-line description, in registration order."""
    load_plugins()
    return {k: v.description for k, v in _PRESETS.items()}


def _add(name: str, description: str, **kw) -> MethodSpec:
    return register_preset(MethodSpec(name=name, description=description, **kw))


# ---------------------------------------------------------------------------- the 7 benchmarked agents
_DBC = dict(transition="probabilistic", zp=True, rp="next_latent", metric_loss="mse", d_psi="huber_mean",
            d_R="huber", d_T="L2_mean", next_latent="transition_gaussian")
_DBC_NORMED = dict(_DBC, d_T="huber_mean", max_norm=True, max_norm_p=1)
_MICO = dict(metric_loss="huber", d_psi="mico", beta=0.1, d_R="abs", d_T="psi", next_latent="ema_encoder",
             target_trick=True)
_SIMSR = dict(encoder_post="l2_norm", transition="probabilistic", zp=True, metric_loss="huber", d_psi="simsr",
              d_R="abs", d_T="psi", next_latent="transition_sample")
_RAP = dict(transition="probabilistic", zp=True, rp="next_latent", lambda_ZP=1e-4, lambda_RP=1e-4,
            reward_variance=True, lambda_SR=0.5, metric_loss="rap_huber", d_psi="mico", beta=1e-6, d_R="rap",
            d_T="L2_mean", next_latent="transition_gaussian", actor_lr=5e-4, critic_lr=5e-4, encoder_lr=5e-4,
            feature_dim=100)
_DEEPMDP = dict(transition="probabilistic", zp=True, rp="state_action")

_BASE = {
    "sac": ("SAC (SAC-AE style shared encoder), RL loss only", {}),
    "deepmdp": ("DeepMDP: SAC + ZP (probabilistic model) + RP on (z, a)", _DEEPMDP),
    "dbc": ("DBC: scaled-Huber d_Psi, Huber d_R, W2 (L2_mean) d_T, MSE; ZP + RP on z_hat'", _DBC),
    "dbc-normed": ("DBC-normed: DBC with Huber-mean d_T and L1 MaxNorm (radius 50 x action repeat)", _DBC_NORMED),
    "mico": ("MICo: angular d_Psi (beta 0.1), |dr|, EMA next latents, target trick, Huber; no ZP/RP", _MICO),
    "rap": ("RAP: reward-variance d_R, MICo d_Psi (beta 1e-6), Huber of squares; lr 5e-4, feature dim 100", _RAP),
    "simsr": ("SimSR: L2-normalised encoder, 1 - cos, sampled next latents, ZP, Huber", _SIMSR),
}
_ABLATIONS = {
    "dbc-normed-huber": ("DBC-normed with a Huber metric loss", dict(_DBC_NORMED, metric_loss="huber")),
    "dbc-normed-target": ("DBC-normed with the target trick", dict(_DBC_NORMED, target_trick=True)),
    "dbc-normed-huber-target": ("DBC-normed with Huber metric loss and the target trick",
                                dict(_DBC_NORMED, metric_loss="huber", target_trick=True)),
    "simsr-basic": ("SimSR with EMA-encoder next latents (no model in the target); ZP trained alongside",
                    dict(_SIMSR, next_latent="ema_encoder")),
    "simsr-basic-nozp": ("SimSR-basic without ZP (no transition model)",
                         dict(_SIMSR, next_latent="ema_encoder", zp=False, transition="none")),
    "simsr-withrp": ("SimSR plus RP on the sampled next latent", dict(_SIMSR, rp="next_latent")),
}
for _name, (_desc, _kw) in {**_BASE, **_ABLATIONS}.items():
    _add(_name, _desc, **_kw)
for _name, (_desc, _kw) in {**_BASE, **_ABLATIONS}.items():
    _add(f"{_name}-ln", f"{_desc}; + LayerNorm on the representation (paper §5.2)", **dict(_kw, layer_norm=True))

# ---------------------------------------------------------------------------- isolated metric estimation
# The acting agent is SAC (with LayerNorm by default, as in paper §5.3) trained by the RL loss only; a separate
# encoder phi_tilde (feature dim 50, own EMA target, orthogonal init) learns only from the chosen objective.
# Latent models act on phi_tilde; "detached" ZP/RP only train the models (decisions #11 fixes).
_ISO_BASE = dict(isolated=True, iso_feature_dim=50, layer_norm=True)
_ISO_DBC = dict(_DBC, zp_detach=True, rp_detach=True)
_ISO = {
    "dbc": ("DBC metric loss on phi_tilde (models on detached phi_tilde)", _ISO_DBC),
    "dbc-normed": ("DBC-normed metric loss on phi_tilde (MaxNorm on phi_tilde and its model)",
                   dict(_ISO_DBC, d_T="huber_mean", iso_max_norm=True)),
    "mico": ("MICo metric loss on phi_tilde (EMA phi_tilde on the next observation, target trick)", _MICO),
    "simsr": ("SimSR metric loss on L2-normalised phi_tilde (next latents sampled from a model trained by ZP "
              "on detached phi_tilde)", dict(_SIMSR, encoder_post="auto", iso_encoder_post="l2_norm",
                                              zp_detach=True)),
    "zp": ("DeepMDP w/o RP: ZP shapes phi_tilde (RP model on detached phi_tilde)",
           dict(transition="probabilistic", zp=True, rp="next_latent", rp_detach=True)),
    "deepmdp": ("DeepMDP: ZP + RP (on z_hat') shape phi_tilde", dict(transition="probabilistic", zp=True,
                                                                      rp="next_latent")),
}
for _m in ("dbc", "dbc-normed", "mico", "simsr"):
    _d, _kw = _ISO[_m]
    _kw = dict(_kw, transition=_kw.get("transition", "probabilistic") if _kw.get("transition", "none") != "none"
               else "probabilistic", zp=True, zp_detach=False)
    # ZP now trains phi_tilde through the model: a note on detached models no longer holds
    _head, _, _note = _d.partition(" (")
    _ISO[f"{_m}-zp"] = (_head.replace(" metric loss", " metric loss + ZP (gradient into phi_tilde)", 1)
                        + ("" if not _note or "detached" in _note else f" ({_note}"), _kw)
for _m, (_d, _kw) in _ISO.items():
    for _iso_ln in (False, True):
        for _base_ln in (True, False):
            _n = f"isolated-{_m}" + ("-ln" if _iso_ln else "") + ("" if _base_ln else "-nobaseln")
            # pixel encoders end in LayerNorm by default (encoder_post=auto): these two switches are state-only
            _auto = _kw.get("iso_encoder_post", "auto") == "auto"
            _desc = (f"isolated: {_d}; base SAC {'with LN' if _base_ln else 'without LN (state; pixels keep it)'}"
                     + (f"; LN on phi_tilde{' (pixels: there anyway)' if _auto else ''}" if _iso_ln else ""))
            _add(_n, _desc, **dict(_ISO_BASE, **_kw, layer_norm=_base_ln, iso_layer_norm=_iso_ln))

BENCHMARKED = ("sac", "deepmdp", "dbc", "dbc-normed", "mico", "rap", "simsr")
_BUILTIN.update(_PRESETS)
