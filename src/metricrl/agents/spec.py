"""MethodSpec: the paper's Table 1 (tab:cand_summary) as data.

One frozen dataclass; each field is one column of Table 1 (d_R, d_T, d_Psi, metric loss, target trick,
auxiliary losses, transition model, normalisation) or a coefficient / learning rate / schedule. All
fields are plain str / int / float / bool / None so that OmegaConf can hold them.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, fields

from metricrl.metrics.distances import check_distance, get_distance, list_distances
from metricrl.metrics.metric_loss import METRIC_LOSSES

ENCODER_POSTS = ("auto", "none", "layer_norm", "l2_norm", "l2_norm+layer_norm", "layer_norm+tanh")  # last: SAC-AE
TRANSITIONS = ("none", "deterministic", "probabilistic", "ensemble")
RP_KINDS = ("none", "next_latent", "state_action")
NEXT_LATENTS = ("transition_gaussian", "transition_mean", "transition_sample", "ema_encoder")


@dataclass(frozen=True)
class MethodSpec:
    name: str = "custom"
    description: str = ""

    # ---- representation (agent encoder phi) -------------------------------------------------------
    feature_dim: int = 50
    encoder_post: str = "auto"             # auto = layer_norm (pixel) / none (state); see ENCODER_POSTS
    layer_norm: bool = False               # paper §5.2 ablation: add LayerNorm to the representation
    max_norm: bool = False                 # DBC-normed: MaxNorm on the encoder output and transition mean
    max_norm_p: int = 1
    max_norm_radius: float | None = None   # None: C/2 = c_R (r_max - r_min)/(1 - c_T)/2 = 50 x action repeat

    # ---- SAC core --------------------------------------------------------------------------------
    hidden_dim: int | None = None          # None: 256 state, 1024 pixel (decisions #4)
    discount: float = 0.99
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    encoder_lr: float = 1e-3
    alpha_lr: float = 1e-4
    actor_beta1: float = 0.9
    critic_beta1: float = 0.9
    alpha_beta1: float = 0.5
    init_temperature: float = 0.1
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    critic_tau: float = 0.01
    encoder_tau: float = 0.05
    actor_update_freq: int = 1             # decisions #3 (paper table: 2), on agent.grad_steps
    target_update_freq: int = 1

    # ---- latent models -----------------------------------------------------------------------------
    transition: str = "none"               # TRANSITIONS
    ensemble_size: int = 5
    model_hidden_dim: int = 512
    sigma_min: float = 1e-4
    sigma_max: float = 10.0
    decoder_lr: float = 1e-3
    decoder_weight_decay: float = 1e-7

    # ---- auxiliary losses ---------------------------------------------------------------------------
    zp: bool = False                       # Gaussian NLL of sg(online next latent)
    lambda_ZP: float = 1.0
    zp_detach: bool = False                # ZP trains only the model, not the encoder
    rp: str = "none"                       # RP_KINDS: on the sampled next latent (DBC family) or on (z, a)
    lambda_RP: float = 1.0
    rp_detach: bool = False
    reward_variance: bool = False          # RAP's state reward mean/variance model
    lambda_SR: float = 0.5

    # ---- metric loss ------------------------------------------------------------------------------
    metric_loss: str | None = None         # None | mse | huber | rap_huber
    lambda_M: float = 0.5
    c_R: float = 1.0
    c_T: float = 0.99
    d_R: str = "huber"
    d_T: str = "L2_mean"                   # closed form between Gaussians, or "psi" (d_Psi on next latents)
    d_psi: str = "huber_mean"
    next_latent: str = "transition_gaussian"   # NEXT_LATENTS
    target_trick: bool = False             # second element of each pair (and next latents) from the EMA encoder
    beta: float = 0.1                      # angular weight of the MICo distance
    mico_half_norm: bool = False           # decisions #6

    # ---- isolated metric estimation (paper §4.4, §5.3) ------------------------------------------------
    isolated: bool = False                 # metric / ZP / RP act on a separate encoder phi_tilde
    iso_feature_dim: int = 50
    iso_encoder_post: str = "auto"
    iso_layer_norm: bool = False
    iso_max_norm: bool = False
    iso_lr: float = 1e-3

    # ---- update order -------------------------------------------------------------------------------
    sequential_update: bool = True         # the reference's exact order (fresh forwards after each step);
                                           # False = the fused, one-step-stale opt-in speed switch (docs/agents.md)

    def __post_init__(self):
        self.validate()

    # ------------------------------------------------------------------------------------------------
    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    def replace(self, **kw) -> MethodSpec:
        unknown = sorted(set(kw) - set(self.field_names()))
        if unknown:
            raise ValueError(f"unknown MethodSpec field(s) {unknown}; valid fields: {self.field_names()}")
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> MethodSpec:
        return cls().replace(**dict(d))

    # ------------------------------------------------------------------------------------------------
    @property
    def has_metric(self) -> bool:
        return self.metric_loss is not None and self.lambda_M > 0

    @property
    def has_latent_losses(self) -> bool:
        """Whether anything besides the RL loss trains an encoder (phi, or phi_tilde when isolated)."""
        return self.has_metric or self.zp or self.rp != "none" or self.reward_variance

    @property
    def trains_branch_encoder(self) -> bool:
        """Whether a latent loss with a positive weight has a gradient into the branch encoder (phi / phi_tilde)."""
        return (self.has_metric or (self.zp and not self.zp_detach and self.lambda_ZP > 0)
                or (self.rp != "none" and not self.rp_detach and self.lambda_RP > 0)
                or (self.reward_variance and self.lambda_SR > 0))

    def inert_fields(self) -> dict[str, str]:
        """Fields whose value cannot change what this spec trains, with the reason (``agent.lambda_M=0.3`` on
        SAC, ``agent.beta`` without MICo's distance, ...): the runner warns when a command line sets one."""
        out: dict[str, str] = {}

        def inert(names, why):
            out.update({n: why for n in names})

        uses_bound = (self.max_norm or self.iso_max_norm) and self.max_norm_radius is None
        if self.metric_loss is None:
            inert(("lambda_M", "d_R", "d_T", "d_psi", "next_latent", "beta", "mico_half_norm"),  # target_trick: refused
                  "it has no metric loss (metric_loss=null)")
            if not uses_bound:
                inert(("c_R", "c_T"), "it has no metric loss (metric_loss=null) and no MaxNorm radius derived "
                                      "from c_R, c_T")
        elif self.d_psi != "mico":
            inert(("beta", "mico_half_norm"), f"they shape only MICo's distance, and d_psi={self.d_psi!r}")
        if not self.zp:
            inert(("lambda_ZP", "zp_detach"), "zp=false")
        if self.rp == "none":
            inert(("lambda_RP", "rp_detach"), "rp='none'")
        if not self.reward_variance:
            inert(("lambda_SR",), "reward_variance=false")
        has_models = self.transition != "none" or self.rp != "none" or self.reward_variance
        if not has_models:
            inert(("model_hidden_dim", "decoder_lr", "decoder_weight_decay"),
                  "it has no transition model or reward decoder")
        if self.transition != "ensemble":
            inert(("ensemble_size",), f"transition={self.transition!r} (not an ensemble)")
        if self.transition in ("none", "deterministic"):
            inert(("sigma_min", "sigma_max"), f"transition={self.transition!r} has no sigma")
        if not self.isolated:
            inert(("iso_feature_dim", "iso_lr"), "isolated=false")  # the other iso_* are refused by validate()
        if not (self.max_norm or self.iso_max_norm):
            inert(("max_norm_p", "max_norm_radius"), "max_norm=false")
        if self.isolated or not self.has_latent_losses:
            inert(("encoder_lr",), "no latent loss steps the agent's encoder optimizer (the critic's lr trains it)")
        return out

    def resolved_post(self, pixel: bool, isolated_encoder: bool = False) -> str:
        """Post-processing string of the agent encoder (or of phi_tilde)."""
        post, ln, mn = ((self.iso_encoder_post, self.iso_layer_norm, self.iso_max_norm) if isolated_encoder
                        else (self.encoder_post, self.layer_norm, self.max_norm))
        if post == "auto":
            post = "layer_norm" if pixel else "none"
        tokens = [] if post == "none" else post.split("+")
        if ln and "layer_norm" not in tokens:
            tokens.append("layer_norm")
        if mn:
            tokens.append("max_norm")
        return "+".join(tokens) if tokens else "none"

    def validate(self) -> None:
        def bad(msg):
            raise ValueError(f"MethodSpec {self.name!r}: {msg}")

        for f in fields(self):
            v = getattr(self, f.name)
            kind, optional = _FIELD_KINDS[f.name]
            if v is None:
                if not optional:
                    bad(f"{f.name} must be {_KIND_WORDS[kind]}, got None")
                continue
            if kind is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)                                  # lambda_M=1 from a command line means 1.0
                object.__setattr__(self, f.name, v)
            elif kind is int and isinstance(v, float) and v.is_integer():
                v = int(v)                                    # hidden_dim=1e3 (YAML's float) means 1000
                object.__setattr__(self, f.name, v)
            if not (isinstance(v, kind) and (kind is bool or not isinstance(v, bool))):
                bad(f"{f.name} must be {_KIND_WORDS[kind]}{' or null' if optional else ''}, got {v!r}")
            if kind is float and not math.isfinite(v):        # inf / nan passed the range checks below
                bad(f"{f.name} must be a finite number, got {v!r}")
        if not self.init_temperature > 0:
            bad(f"init_temperature must be positive (its log is learned), got {self.init_temperature!r}")
        for name in ("actor_lr", "critic_lr", "encoder_lr", "alpha_lr", "decoder_lr", "iso_lr",   # 0 freezes
                     "lambda_ZP", "lambda_RP", "lambda_SR", "lambda_M", "c_R", "c_T", "beta", "decoder_weight_decay"):
            if not getattr(self, name) >= 0:
                bad(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.has_metric and not self.c_T < 1.0:
            bad(f"c_T must be < 1 with a metric loss (the target c_R d_R + c_T d_T has a fixed point, the metric, "
                f"only for c_T < 1; the paper uses the discount, 0.99), got {self.c_T!r}")
        if not 0.0 <= self.discount <= 1.0:
            bad(f"discount must lie in [0, 1], got {self.discount!r}")
        for name in ("actor_beta1", "critic_beta1", "alpha_beta1"):
            if not 0.0 <= getattr(self, name) < 1.0:
                bad(f"{name} (Adam's beta1) must lie in [0, 1), got {getattr(self, name)!r}")
        if not self.log_std_min < self.log_std_max:
            bad(f"need log_std_min < log_std_max, got {self.log_std_min!r}, {self.log_std_max!r}")
        for name in ("encoder_post", "iso_encoder_post"):
            if getattr(self, name) not in ENCODER_POSTS:
                bad(f"{name}={getattr(self, name)!r} is not one of {ENCODER_POSTS}")
        if self.transition not in TRANSITIONS:
            bad(f"transition={self.transition!r} is not one of {TRANSITIONS}")
        if self.rp not in RP_KINDS:
            bad(f"rp={self.rp!r} is not one of {RP_KINDS}")
        if self.next_latent not in NEXT_LATENTS:
            bad(f"next_latent={self.next_latent!r} is not one of {NEXT_LATENTS}")
        if self.metric_loss is not None and self.metric_loss not in METRIC_LOSSES:
            bad(f"metric_loss={self.metric_loss!r} is not one of {(None,) + METRIC_LOSSES}")
        for name in ("feature_dim", "iso_feature_dim", "actor_update_freq", "target_update_freq", "ensemble_size",
                     "model_hidden_dim"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                bad(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if self.hidden_dim is not None and not (isinstance(self.hidden_dim, int) and self.hidden_dim >= 1):
            bad(f"hidden_dim must be None (auto) or an integer >= 1, got {self.hidden_dim!r}")
        if self.max_norm_p not in (1, 2):
            bad(f"max_norm_p must be 1 or 2, got {self.max_norm_p!r}")
        if self.max_norm or self.iso_max_norm:
            if self.max_norm_radius is None:
                if not self.c_T < 1.0 or not self.c_R > 0:
                    bad("MaxNorm needs a bound: set max_norm_radius, or keep 0 < c_R and c_T < 1 so that the "
                        "radius C/2 = c_R (r_max - r_min)/(1 - c_T)/2 exists")
            elif not self.max_norm_radius > 0:
                bad(f"max_norm_radius must be positive, got {self.max_norm_radius}")
        if not 0.0 <= self.critic_tau <= 1.0 or not 0.0 <= self.encoder_tau <= 1.0:
            bad("critic_tau and encoder_tau must lie in [0, 1]")
        if self.sigma_min <= 0 or self.sigma_max <= self.sigma_min:
            bad("need 0 < sigma_min < sigma_max")
        iso_set = [f"{n}={getattr(self, n)!r}" for n, off in (("iso_layer_norm", False), ("iso_max_norm", False),
                                                             ("iso_encoder_post", "auto")) if getattr(self, n) != off]
        if not self.isolated and iso_set:
            one = len(iso_set) == 1
            bad(f"{', '.join(iso_set)} describe{'s' if one else ''} phi_tilde and need{'s' if one else ''} isolated=True "
                f"(reset {'it' if one else 'them'} too, e.g. agent.{iso_set[0].split('=')[0]}="
                f"{'auto' if iso_set[0].startswith('iso_encoder_post') else 'false'})")

        needs_model = [w for w, on in (("zp=True", self.zp), ("rp='next_latent'", self.rp == "next_latent")) if on]
        if needs_model and self.transition == "none":
            bad(f"{' and '.join(needs_model)} need{'s' if len(needs_model) == 1 else ''} a transition model, but "
                "transition='none' (set agent.transition=probabilistic, or turn it off)")
        if self.reward_variance and not self.lambda_SR > 0:
            bad("reward_variance=True needs a reward signal for the variance model: lambda_SR must be > 0")
        # names are checked whether or not this spec uses them: a sweep-wide agent.d_psi=L3 must not pass on SAC
        for kind, name in (("psi", self.d_psi), ("reward", self.d_R)):
            try:
                get_distance(kind, name)
            except ValueError as e:
                bad(str(e))
        if self.d_T != "psi" and self.d_T not in list_distances("transition"):
            bad(f"unknown transition distance d_T={self.d_T!r}; valid: {list_distances('transition') + ['psi']}")
        if self.has_metric:
            # a user's distance with a wrong signature, shape or NaN: here, not after the warm-up; called as the
            # metric loss will (no variances without RAP's model, no stds from a model that has none)
            with_std = self.transition != "deterministic" and self.next_latent != "transition_mean"
            for kind, name in (("psi", self.d_psi), ("reward", self.d_R), ("transition", self.d_T)):
                if name != "psi":   # d_T="psi": d_Psi between next latents, probed above
                    try:
                        check_distance(kind, name, with_var=self.reward_variance, with_std=with_std)
                    except ValueError as e:
                        bad(str(e))
            if self.d_R.startswith("rap") and not self.reward_variance:
                bad(f"d_R={self.d_R!r} needs RAP's reward variance model: set reward_variance=True")
            if self.next_latent.startswith("transition") and self.transition == "none":
                bad(f"the metric target uses next_latent={self.next_latent!r}, which needs a transition model, "
                    "but transition='none'")
            if (self.next_latent.startswith("transition") and self.transition != "none"
                    and not (self.zp or self.rp == "next_latent")):
                bad(f"the metric target uses the transition model (next_latent={self.next_latent!r}) but nothing "
                    "trains it: set zp=True or rp='next_latent'")
            if self.d_T != "psi":
                if self.transition == "deterministic":
                    # the reference compares a deterministic model's predictions with d_psi on the means
                    bad(f"closed-form d_T={self.d_T!r} compares Gaussians, but transition='deterministic' has "
                        "no sigma: use d_T='psi' with next_latent='transition_mean' (the reference's d_T for "
                        "deterministic models), or transition='probabilistic'")
                if self.next_latent != "transition_gaussian":
                    bad(f"closed-form d_T={self.d_T!r} compares the transition model's Gaussians: it needs "
                        f"next_latent='transition_gaussian', got {self.next_latent!r} (or use d_T='psi')")
            elif self.next_latent == "transition_gaussian":
                bad("d_T='psi' compares next latents: choose next_latent from "
                    "'transition_mean', 'transition_sample', 'ema_encoder'")
            if (self.target_trick or self.next_latent == "ema_encoder") and not self.encoder_tau > 0:
                bad("the target trick / EMA next latents need an EMA encoder: encoder_tau must be > 0")
        elif self.metric_loss is None and self.target_trick:
            bad("target_trick=True without a metric loss has no effect; set metric_loss")
        if self.isolated and not self.trains_branch_encoder:
            bad("isolated=True but no loss trains phi_tilde, so its DF would be that of a random encoder: set a "
                "metric loss with lambda_M > 0, or zp=True with zp_detach=False and lambda_ZP > 0, or rp with "
                "rp_detach=False and lambda_RP > 0, or reward_variance=True")


def _field_kinds() -> dict[str, tuple[type, bool]]:
    """field name -> (str | int | float | bool, whether None is allowed), from the annotations."""
    out = {}
    for name, hint in typing.get_type_hints(MethodSpec).items():
        args = typing.get_args(hint) or (hint,)
        kinds = [a for a in args if a is not type(None)]
        assert len(kinds) == 1 and kinds[0] in (str, int, float, bool), (name, hint)
        out[name] = (kinds[0], type(None) in args)
    return out


_KIND_WORDS = {str: "a string", int: "an integer", float: "a number", bool: "true or false"}
_FIELD_KINDS = _field_kinds()
