"""One agent that composes the parts a MethodSpec asks for (reference-facts §3, §5, §7).

SAC core always; ZP / RP / RAP's reward-variance model when the spec asks; a metric loss when the spec
has one; an isolated encoder phi_tilde (with its own EMA target and latent models) when ``spec.isolated``.
The latent losses (ZP, RP, SR, metric) act on the *latent branch* encoder: phi for ordinary agents,
phi_tilde for isolated ones. Nothing here looks at the method's name.

Data flow of one update (default, ``sequential_update=True``: the reference's order, reference-facts §7):
  h = trunk(x) with grad, trunk(x') and EMA phi_bar(x') (and phi_bar(x) with the target trick) no-grad;
  critic target from actor(x') and Q_bar(phi_bar(x')); critic step (Q + encoder);
  latent losses on a fresh phi(x) (and ZP target sg(phi(x'))) after the critic step; encoder + decoder steps;
  actor / alpha on fresh, detached features; soft updates.
``sequential_update=False`` is the opt-in fused variant (docs/agents.md "Deviations"): the latent losses and the
actor reuse the features computed at the parameters the update started from (one optimizer step stale).
"""

from __future__ import annotations

import contextlib
import copy
import math
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.variable import Variable

from metricrl.agents.spec import MethodSpec
from metricrl.metrics.distances import metric_bound
from metricrl.metrics.metric_loss import MetricConfig, metric_loss, sample_permutation
from metricrl.nets.encoders import PRECISIONS, PixelEncoder, make_encoder, pixels_to_float
from metricrl.nets.models import RewardDecoder, StateRewardVarianceDecoder, make_transition_model
from metricrl.nets.sac import Actor, TwinQ


class Batch(NamedTuple):
    obs: Any          # uint8 (B, 9, 84, 84) pixels or float32 (B, n) state
    action: Any       # float32 (B, |A|)
    reward: Any       # float32 (B,)
    next_obs: Any


def _adam(params, lr, beta1=0.9, weight_decay=0.0):
    # fused Adam: one kernel per parameter tensor (CPU and CUDA); same maths as the reference's torch.optim.Adam
    return torch.optim.Adam(list(params), lr=lr, betas=(beta1, 0.999), weight_decay=weight_decay, fused=True)


class _AdamStep:
    """Steps a fused ``torch.optim.Adam`` from a list of gradients without the optimizer's Python bookkeeping.

    The first step (and any step whose set of present gradients differs from the cached one) goes through
    ``opt.step()`` itself, which creates the state; later steps call the same ``torch._fused_adam_`` kernel on
    the cached state lists, with the hyperparameters read from ``opt.param_groups[0]`` each time. Bit-identical
    to ``opt.step()``; the optimizer (and its ``state_dict``) stays the source of truth. ``p.grad`` is never
    left set. Call :meth:`reset` after ``opt.load_state_dict``.
    """

    def __init__(self, opt: torch.optim.Adam):
        assert len(opt.param_groups) == 1 and opt.param_groups[0]["fused"]
        self.opt = opt
        self.params = list(opt.param_groups[0]["params"])
        self._cache = None

    def reset(self):
        self._cache = None

    def __call__(self, grads) -> None:
        key = tuple(g is not None for g in grads)
        if not any(key):   # no loss reached these parameters this step (e.g. every latent loss detached)
            return
        c = self._cache
        if c is None or c[0] != key:
            for p, g in zip(self.params, grads):
                p.grad = g
            self.opt.step()
            for p in self.params:
                p.grad = None
            live = [p for p, k in zip(self.params, key) if k]
            st = [self.opt.state[p] for p in live]
            # each parameter keeps its own 0-dim step tensor, but as a view of one buffer, so that the step
            # count is one add_ (CPU has no fast _foreach_add_: one scalar add with its scalar-to-tensor
            # conversion per parameter); same values, and opt.step() still increments each view once
            buf = torch.stack([x["step"] for x in st])
            for i, x in enumerate(st):
                x["step"] = buf[i]
            self._cache = (key, live, [x["exp_avg"] for x in st], [x["exp_avg_sq"] for x in st],
                           [x["step"] for x in st], all(key), buf)
            return
        _, live, m, v, steps, full, buf = c
        g = self.opt.param_groups[0]
        assert not g["amsgrad"] and not g["maximize"] and not g["decoupled_weight_decay"]
        buf.add_(1)
        torch._fused_adam_(live, list(grads) if full else [x for x in grads if x is not None], m, v, [], steps,
                           amsgrad=False, lr=g["lr"], beta1=g["betas"][0], beta2=g["betas"][1],
                           weight_decay=g["weight_decay"], eps=g["eps"], maximize=False)


def _grad(loss: torch.Tensor, inputs: tuple, allow_unused: bool = False, retain_graph: bool = False):
    """``torch.autograd.grad(loss, inputs, ...)`` for a scalar loss without its Python argument handling:
    the same engine call with the same ones_like seed gradient (same values); ``inputs`` must be a tuple."""
    return Variable._execution_engine.run_backward((loss,), (torch.ones_like(loss),), retain_graph, False,
                                                   inputs, allow_unused, False)


class Agent:
    """SAC + whatever latent losses the spec asks for. Build with :func:`make_agent`."""

    def __init__(self, spec: MethodSpec, obs_shape: tuple[int, ...], action_dim: int, action_repeat: float,
                 device: str | torch.device = "cpu", precision: str = "fp32"):
        spec.validate()
        self.spec = spec
        if isinstance(obs_shape, (int, np.integer)) or not hasattr(obs_shape, "__iter__"):
            raise ValueError(f"obs_shape must be a tuple, (n,) (state) or (C, H, W) (pixels), got {obs_shape!r}"
                             + (f": for a state vector write ({obs_shape},)" if isinstance(obs_shape, int) else ""))
        self.obs_shape = tuple(int(s) for s in obs_shape)
        if len(self.obs_shape) not in (1, 3):
            raise ValueError(f"obs_shape must be (n,) (state) or (C, H, W) (pixels), got {obs_shape}")
        self.pixel = len(self.obs_shape) == 3
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}")
        if precision != "fp32" and not self.pixel:
            raise ValueError(f"precision={precision!r} applies to the pixel encoder only; state agents run in "
                             "fp32 (their 256-wide matmuls gain nothing from bf16 on CPU)")
        self.precision = precision
        self.action_dim = int(action_dim)
        if self.action_dim < 1 or self.action_dim != action_dim:
            raise ValueError(f"action_dim must be an integer >= 1, got {action_dim!r}")
        if not float(action_repeat) > 0:  # rewards lie in [0, action_repeat]: the metric bound C depends on it
            raise ValueError(f"action_repeat must be > 0, got {action_repeat!r}")
        self.action_repeat = float(action_repeat)
        if device == "auto":   # as the trainer's device=auto
            device = "cuda" if torch.cuda.is_available() else "cpu"
        try:
            self.device = torch.device(device)
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"device={device!r} is not a torch device: use 'cpu', 'cuda', 'cuda:<index>' or "
                             "'auto' (CUDA when there is one)") from e
        if self.device.type not in ("cpu", "cuda"):
            raise ValueError(f"device={device!r}: metricrl runs on 'cpu' or 'cuda' ('auto': CUDA when there is one)")
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device={str(device)!r}, but this torch build sees no CUDA GPU "
                             f"(torch.cuda.is_available() is False): use device='cpu'")
        self.grad_steps = 0
        self.permutation_fn: Callable[[int], torch.Tensor] | None = None   # tests inject fixed permutations

        s = spec
        hidden = s.hidden_dim if s.hidden_dim is not None else (1024 if self.pixel else 256)
        self.hidden_dim = hidden
        # rewards lie in [0, action_repeat] (DMC reward in [0, 1] summed over the repeat)
        self.metric_bound = metric_bound(s.c_R, s.c_T, 0.0, self.action_repeat) if s.c_T < 1 else math.inf
        self.max_norm_radius = s.max_norm_radius if s.max_norm_radius is not None else self.metric_bound / 2
        mn = dict(max_norm_p=s.max_norm_p, max_norm_radius=self.max_norm_radius)

        # ---- SAC core ------------------------------------------------------------------------------
        self.encoder = make_encoder(self.obs_shape, s.feature_dim, s.resolved_post(self.pixel), **mn)
        self.actor = Actor(s.feature_dim, self.action_dim, hidden, self.encoder.make_actor_head(),
                           s.log_std_min, s.log_std_max)
        self.critic = TwinQ(s.feature_dim + self.action_dim, hidden)
        self.encoder_target = copy.deepcopy(self.encoder)
        self.critic_target = copy.deepcopy(self.critic)
        for p in list(self.encoder_target.parameters()) + list(self.critic_target.parameters()):
            p.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(s.init_temperature), requires_grad=True)
        self.target_entropy = -float(self.action_dim)

        # ---- latent branch: phi (ordinary) or phi_tilde (isolated) ------------------------------------
        nets: dict[str, nn.Module] = dict(encoder=self.encoder, actor=self.actor, critic=self.critic,
                                          encoder_target=self.encoder_target, critic_target=self.critic_target)
        # Isolated agents (paper §4.4: "regardless of the metric learning method, a SAC agent collects data"):
        # phi_tilde and its models are initialised and sampled from their own generator, so the acting agent
        # draws exactly what sac-ln draws: same weights, actions and data for every phi_tilde objective.
        self.branch_rng: torch.Generator | None = None
        fork = torch.random.fork_rng(devices=[]) if s.isolated else contextlib.nullcontext()
        with fork:
            if s.isolated:
                seed = int(torch.randint(0, 2**62, (1,)).item())   # from a copy of the global state
                # the CPU generator only (the fork restores it); torch.manual_seed would reseed CUDA's for good
                torch.default_generator.manual_seed(seed)
                self._branch_seed = seed + 1
                self.branch_rng = torch.Generator(device=self.device)
                self.branch_rng.manual_seed(self._branch_seed)
            self._build_branch(s, nets, mn)
        self.nets = nn.ModuleDict(nets).to(self.device)
        for m in self.nets.modules():
            if isinstance(m, PixelEncoder):
                m.set_precision(precision)
        self._pixel_dtype = PRECISIONS[precision]
        self.log_alpha = self.log_alpha.detach().to(self.device).requires_grad_(True)

        self.metric_cfg = None
        if s.has_metric:
            self.metric_cfg = MetricConfig(d_psi=s.d_psi, d_R=s.d_R, d_T=s.d_T, loss=s.metric_loss, c_R=s.c_R,
                                           c_T=s.c_T, bound=self.metric_bound, beta=s.beta,
                                           half_norm=s.mico_half_norm)
        self.need_ema_x = s.has_metric and s.target_trick
        self.need_ema_next = s.has_metric and s.next_latent == "ema_encoder"
        self.need_transition_for_metric = s.has_metric and s.next_latent.startswith("transition")

        # ---- optimizers (reference-facts §3.3) -------------------------------------------------------
        self._enc_params = list(self.encoder.parameters())
        self._q_params = list(self.critic.parameters())
        self._actor_params = list(self.actor.parameters())
        self._model_params = [p for k in ("transition", "reward_decoder", "reward_var_decoder") if k in nets
                              for p in nets[k].parameters()]
        self.optimizers: dict[str, torch.optim.Optimizer] = {
            "actor": _adam(self._actor_params, s.actor_lr, s.actor_beta1),
            "critic": _adam(self._enc_params + self._q_params, s.critic_lr, s.critic_beta1),
            "alpha": _adam([self.log_alpha], s.alpha_lr, s.alpha_beta1),
        }
        self._branch_params: list[nn.Parameter] = []
        if s.has_latent_losses:
            if s.isolated:
                self._branch_params = list(self.metric_encoder.parameters())
                self.optimizers["metric"] = _adam(self._branch_params, s.iso_lr)
            else:
                self.optimizers["encoder"] = _adam(self._enc_params, s.encoder_lr)
        if self._model_params:
            self.optimizers["decoder"] = _adam(self._model_params, s.decoder_lr, weight_decay=s.decoder_weight_decay)

        self._step = {k: _AdamStep(o) for k, o in self.optimizers.items()}
        self._crit_all = tuple(self._enc_params + self._q_params)
        self._latent_all = tuple(self._enc_params + self._model_params)
        self._actor_all = tuple(self._actor_params + [self.log_alpha])
        self._iso_all = self._crit_all + tuple(self._branch_params + self._model_params)

        # soft-update lists
        self._soft = [(list(self.critic_target.parameters()), self._q_params, s.critic_tau),
                      (list(self.encoder_target.parameters()), self._enc_params, s.encoder_tau)]
        if s.isolated:
            self._soft.append((list(self.metric_encoder_target.parameters()),
                               list(self.metric_encoder.parameters()), s.encoder_tau))

    def _build_branch(self, s: MethodSpec, nets: dict[str, nn.Module], mn: dict) -> None:
        """phi_tilde (isolated) and the transition / reward models, added to ``nets``."""
        if s.isolated:
            self.metric_encoder = make_encoder(self.obs_shape, s.iso_feature_dim,
                                               s.resolved_post(self.pixel, isolated_encoder=True), **mn)
            self.metric_encoder_target = copy.deepcopy(self.metric_encoder)
            for p in self.metric_encoder_target.parameters():
                p.requires_grad_(False)
            nets.update(metric_encoder=self.metric_encoder, metric_encoder_target=self.metric_encoder_target)
            branch_dim, branch_max_norm = s.iso_feature_dim, s.iso_max_norm
        else:
            self.metric_encoder, self.metric_encoder_target = self.encoder, self.encoder_target
            branch_dim, branch_max_norm = s.feature_dim, s.max_norm
        self.branch_dim = branch_dim
        self.transition = self.reward_decoder = self.reward_var_decoder = None
        if s.transition != "none":
            self.transition = make_transition_model(
                s.transition, branch_dim, self.action_dim, s.model_hidden_dim, s.ensemble_size,
                sigma_min=s.sigma_min, sigma_max=s.sigma_max, max_norm_p=s.max_norm_p,
                max_norm_radius=self.max_norm_radius if branch_max_norm else None)
            nets["transition"] = self.transition
        if s.rp != "none":
            in_dim = branch_dim + (self.action_dim if s.rp == "state_action" else 0)
            self.reward_decoder = RewardDecoder(in_dim, s.model_hidden_dim)
            nets["reward_decoder"] = self.reward_decoder
        if s.reward_variance:
            self.reward_var_decoder = StateRewardVarianceDecoder(branch_dim, s.model_hidden_dim)
            nets["reward_var_decoder"] = self.reward_var_decoder

    # ------------------------------------------------------------------------------------------------
    def resolved(self) -> dict[str, Any]:
        """The values this agent resolved from the spec's ``None`` (auto) fields, the obs type and the action
        repeat (written to a run's resolved.yaml, which holds the action repeat itself)."""
        s = self.spec
        out: dict[str, Any] = {"hidden_dim": self.hidden_dim, "precision": self.precision,
                               "encoder_post": s.resolved_post(self.pixel)}
        if s.isolated:
            out["iso_encoder_post"] = s.resolved_post(self.pixel, isolated_encoder=True)
        # 10 significant digits: R/(1 - 0.99) is 199.99999999999983 in floats; the file reads 200.0
        if s.max_norm or s.iso_max_norm:
            out["max_norm_radius"] = float(f"{self.max_norm_radius:.10g}")
        if math.isfinite(self.metric_bound):
            out["metric_bound"] = float(f"{self.metric_bound:.10g}")
        return out

    def __repr__(self) -> str:   # what a notebook shows for `agent`
        learned = {id(p): p.numel() for k, m in self.nets.items() if not k.endswith("_target") for p in m.parameters()}
        return (f"Agent({self.spec.name!r}, obs_shape={self.obs_shape}, action_dim={self.action_dim}, "
                f"device={str(self.device)!r}, grad_steps={self.grad_steps}, "
                f"learned_parameters={sum(learned.values()):,})")   # the EMA targets are copies

    @property
    def eval_encoder(self) -> nn.Module:
        """phi for ordinary agents, phi_tilde for isolated ones: raw obs tensor -> features."""
        return self.metric_encoder if self.spec.isolated else self.encoder

    def _tensor(self, x, float_=True) -> torch.Tensor:
        t = torch.as_tensor(x, device=self.device)
        return t.float() if float_ and t.dtype != torch.float32 else t

    def _obs(self, x) -> torch.Tensor:
        t = torch.as_tensor(x, device=self.device)
        if self.pixel:  # scaled once here, not in each of the update's 4-6 encoder passes
            # a batch of another rank stays as it is, for the caller's shape check to name it
            return pixels_to_float(t, self._pixel_dtype) if t.dtype == torch.uint8 and t.dim() == 4 else t
        return t if t.dtype == torch.float32 else t.float()

    def _actor_features(self, h: torch.Tensor) -> torch.Tensor:
        if self.encoder.actor_detach == "before_head":        # pixel: actor's own fc+LN train on the actor loss
            return self.actor.head(h.detach())
        return self.actor.head(h.detach()).detach()           # state: detached at the encoder output

    @torch.no_grad()
    def act(self, obs, sample: bool = True) -> np.ndarray:
        """obs (B, *obs_shape) numpy or tensor -> actions np.ndarray (B, |A|) in [-1, 1]."""
        x = torch.as_tensor(obs, device=self.device)
        single = x.dim() == len(self.obs_shape)
        if single:
            x = x.unsqueeze(0)
        x = self._obs(x)
        if tuple(x.shape[1:]) != self.obs_shape or x.dim() != len(self.obs_shape) + 1:
            raise ValueError(f"act: obs of shape {tuple(np.shape(obs))} does not fit this agent's obs_shape "
                             f"{self.obs_shape}: pass one observation {self.obs_shape} or a batch (B, *obs_shape)")
        feat = self.actor.head(self.encoder.trunk(x))
        if sample:
            a = self.actor.sample_action(feat)
        else:
            a = torch.tanh(self.actor.dist(feat)[0])
        a = a.cpu().numpy()
        return a[0] if single else a

    # ------------------------------------------------------------------------------------------------
    def _permutation(self, n: int) -> torch.Tensor:
        if self.permutation_fn is not None:
            return self.permutation_fn(n).to(self.device)
        return sample_permutation(n, self.device, self.branch_rng)

    def _encode_online(self, obs, next_obs, need_next: bool):
        """-> (h, z, h_next, z_next): z with gradient, h_next / z_next without."""
        h = self.encoder.trunk(obs)
        with torch.no_grad():
            h_next = self.encoder.trunk(next_obs)
        z = self.encoder.head(h)
        z_next = None
        if need_next:
            with torch.no_grad():
                z_next = self.encoder.head(h_next)
        return h, z, h_next, z_next

    @staticmethod
    @torch.no_grad()
    def _encode_target(enc: nn.Module, obs, next_obs, need_x: bool):
        if need_x:
            out = enc(torch.cat([obs, next_obs]))
            return out[: obs.shape[0]], out[obs.shape[0]:]
        return None, enc(next_obs)

    def _latent_losses(self, z, z_next, zbar, zbar_next, action, reward) -> tuple[torch.Tensor, dict]:
        """ZP, RP, SR and metric losses on branch features. Returns (weighted sum, named terms)."""
        s, terms = self.spec, {}
        total = z.new_zeros(())
        cache: dict[bool, Any] = {}

        def pred(detach: bool):
            if detach not in cache:
                cache[detach] = self.transition(z.detach() if detach else z, action)
            return cache[detach]

        if s.zp:
            zp = self.transition.nll(pred(s.zp_detach), z_next)
            terms["aux/zp"] = zp.detach()
            total = total + s.lambda_ZP * zp
        if s.rp == "next_latent":
            r_hat = self.reward_decoder(self.transition.sample(pred(s.rp_detach), self.branch_rng))
            rp = F.mse_loss(r_hat, reward)
            terms["aux/rp"] = rp.detach()
            total = total + s.lambda_RP * rp
        elif s.rp == "state_action":
            r_hat = self.reward_decoder(torch.cat([z.detach() if s.rp_detach else z, action], -1))
            rp = F.mse_loss(r_hat, reward)
            terms["aux/rp"] = rp.detach()
            total = total + s.lambda_RP * rp
        reward_var = None
        if s.reward_variance:
            mu_r, sig_r = self.reward_var_decoder(z)
            sr = StateRewardVarianceDecoder.loss(mu_r, sig_r, reward)
            terms["aux/sr"] = sr.detach()
            total = total + s.lambda_SR * sr
            reward_var = sig_r.detach().pow(2)
        if self.metric_cfg is not None:
            z2 = zbar if s.target_trick else z
            next_mean, next_std = None, None
            if self.need_transition_for_metric:
                with torch.no_grad():
                    if s.target_trick:
                        pm = self.transition(zbar, action)
                    elif cache:
                        pm = next(iter(cache.values()))
                    else:
                        pm = self.transition(z, action)
                    pm = type(pm)(*(None if t is None else t.detach() for t in pm))
                    if s.next_latent == "transition_sample":
                        next_mean = self.transition.sample(pm, self.branch_rng)
                    else:
                        next_mean, next_std = self.transition.gaussian(pm)
                        if s.next_latent == "transition_mean":
                            next_std = None
            else:
                next_mean = zbar_next
            mt = metric_loss(self.metric_cfg, z, z2, reward, self._permutation(z.shape[0]),
                             next_mean=next_mean, next_std=next_std, reward_var=reward_var)
            terms.update({f"metric/{k}": (v.detach() if k == "loss" else v) for k, v in mt.items()})
            total = total + s.lambda_M * mt["loss"]
        terms["latent/loss"] = total.detach()
        return total, terms

    def _branch_inputs(self, obs, next_obs, z, z_next, zbar, zbar_next):
        """Features for the latent branch: the shared ones (ordinary) or fresh phi_tilde ones (isolated)."""
        s = self.spec
        if not s.isolated:
            return z, z_next, zbar, zbar_next
        zt = self.metric_encoder(obs)
        zt_next = None
        if s.zp:
            with torch.no_grad():
                zt_next = self.metric_encoder(next_obs)
        ztbar = ztbar_next = None
        if self.need_ema_x or self.need_ema_next:
            with torch.no_grad():
                if self.need_ema_x and self.need_ema_next:
                    ztbar, ztbar_next = self._encode_target(self.metric_encoder_target, obs, next_obs, True)
                elif self.need_ema_x:
                    ztbar = self.metric_encoder_target(obs)
                else:
                    ztbar_next = self.metric_encoder_target(next_obs)
        return zt, zt_next, ztbar, ztbar_next

    def _latent_step(self, grads) -> None:
        """Encoder and decoder steps from the gradients of the latent loss w.r.t. ``self._latent_all``."""
        ne = len(self._enc_params)
        self._step["encoder"](grads[:ne])
        if "decoder" in self._step:
            self._step["decoder"](grads[ne:])

    def _critic_loss(self, h_next, zbar_next, z, action, reward):
        s = self.spec
        # inference mode (no autograd bookkeeping at all): target_q only enters q - target_q, which saves nothing
        with torch.inference_mode():
            a_next, logp_next = self.actor.sample_pi(self.actor.head(h_next))
            q_next = self.critic_target(zbar_next, a_next).min(0).values
            target_q = reward + s.discount * (q_next - self.log_alpha.exp() * logp_next)
        q = self.critic(z, action)
        critic_loss = (q - target_q).pow(2).mean(1).sum()     # MSE(Q1, y) + MSE(Q2, y)
        q1, q2 = q.detach().mean(1).unbind()                   # one reduction (same values as q[i].mean())
        return critic_loss, {"critic/loss": critic_loss.detach(), "critic/q1": q1, "critic/q2": q2,
                             "critic/target_q": target_q.mean()}

    def _actor_loss(self, h, z):
        feat = self._actor_features(h)
        pi, logp = self.actor.sample_pi(feat)
        q_pi = self.critic(z.detach(), pi).min(0).values
        alpha = self.log_alpha.exp()
        actor_loss = (alpha.detach() * logp - q_pi).mean()
        alpha_loss = (alpha * (-logp - self.target_entropy).detach()).mean()
        return actor_loss, alpha_loss, logp

    def loss_graph(self, batch: Batch) -> dict[str, torch.Tensor]:
        """The update's losses with their graphs, without stepping anything (for tests and inspection):
        {"critic", "actor", "alpha", "latent"} built by the same helpers as :meth:`update`."""
        s = self.spec
        obs, next_obs = self._obs(batch.obs), self._obs(batch.next_obs)
        action, reward = self._tensor(batch.action), self._tensor(batch.reward).reshape(-1)
        ordinary_latent = s.has_latent_losses and not s.isolated
        h, z, h_next, z_next = self._encode_online(obs, next_obs, need_next=ordinary_latent and s.zp)
        zbar, zbar_next = self._encode_target(self.encoder_target, obs, next_obs,
                                              need_x=ordinary_latent and self.need_ema_x)
        out = {"critic": self._critic_loss(h_next, zbar_next, z, action, reward)[0]}
        if s.has_latent_losses:
            bz, bz_next, bzbar, bzbar_next = self._branch_inputs(obs, next_obs, z, z_next, zbar, zbar_next)
            out["latent"] = self._latent_losses(bz, bz_next, bzbar, bzbar_next, action, reward)[0]
        out["actor"], out["alpha"], _ = self._actor_loss(h, z)
        return out

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One gradient update. Returns a flat dict of detached scalar tensors (no host sync)."""
        s = self.spec
        obs, next_obs = self._obs(batch.obs), self._obs(batch.next_obs)
        if tuple(obs.shape[1:]) != self.obs_shape or next_obs.shape != obs.shape:
            raise ValueError(f"update: batch obs {tuple(obs.shape)} / next_obs {tuple(next_obs.shape)} do not fit "
                             f"this agent's obs_shape {self.obs_shape}: both must be (B, *obs_shape)")
        action = self._tensor(batch.action)
        reward = self._tensor(batch.reward)
        b = obs.shape[0]
        if tuple(action.shape) != (b, self.action_dim) or tuple(reward.shape) not in ((b,), (b, 1)):
            raise ValueError(f"update: batch action {tuple(action.shape)} / reward {tuple(reward.shape)} do not fit "
                             f"{b} observations and this agent's action_dim {self.action_dim}: action must be "
                             f"(B, {self.action_dim}), reward (B,) or (B, 1)")
        reward = reward.reshape(-1)
        if b < 2 and s.has_metric:   # the only pair of a batch of one is (x, x): target 0, nothing to learn
            raise ValueError(f"update: {s.name}'s metric loss compares pairs of the batch's samples; a batch of "
                             f"{b} has none (pass B >= 2)")
        step = self.grad_steps
        terms: dict[str, torch.Tensor] = {}
        ordinary_latent = s.has_latent_losses and not s.isolated

        # ---- encode once -----------------------------------------------------------------------------
        h, z, h_next, z_next = self._encode_online(obs, next_obs, need_next=ordinary_latent and s.zp)
        zbar, zbar_next = self._encode_target(self.encoder_target, obs, next_obs,
                                              need_x=ordinary_latent and self.need_ema_x)

        # ---- critic ------------------------------------------------------------------------------------
        critic_loss, ct = self._critic_loss(h_next, zbar_next, z, action, reward)
        terms.update(ct)

        # ---- latent losses and optimizer steps --------------------------------------------------------
        crit_params = self._crit_all
        step_ = self._step
        if not s.has_latent_losses:
            step_["critic"](_grad(critic_loss, crit_params))
        elif s.isolated:
            bz, bz_next, bzbar, bzbar_next = self._branch_inputs(obs, next_obs, z, z_next, zbar, zbar_next)
            latent, lt = self._latent_losses(bz, bz_next, bzbar, bzbar_next, action, reward)
            terms.update(lt)
            nc, nb = len(crit_params), len(self._branch_params)
            g = _grad(critic_loss + latent, self._iso_all, allow_unused=True)
            step_["critic"](g[:nc])
            step_["metric"](g[nc:nc + nb])
            if "decoder" in step_:
                step_["decoder"](g[nc + nb:])
        elif s.sequential_update:
            # the reference's order: critic step, then fresh phi(x), phi(x') for the latent losses
            step_["critic"](_grad(critic_loss, crit_params))
            z = self.encoder(obs)
            z_next = None
            if s.zp:
                with torch.no_grad():
                    z_next = self.encoder(next_obs)
            latent, lt = self._latent_losses(z, z_next, zbar, zbar_next, action, reward)
            terms.update(lt)
            self._latent_step(_grad(latent, self._latent_all, allow_unused=True))
        else:
            latent, lt = self._latent_losses(z, z_next, zbar, zbar_next, action, reward)
            terms.update(lt)
            g_critic = _grad(critic_loss, crit_params, retain_graph=True)
            g_latent = _grad(latent, self._latent_all, allow_unused=True)
            step_["critic"](g_critic)
            self._latent_step(g_latent)

        # ---- actor and temperature ---------------------------------------------------------------------
        if step % s.actor_update_freq == 0:
            if s.sequential_update:
                with torch.no_grad():
                    h = self.encoder.trunk(obs)
                    z = self.encoder.head(h)
            actor_loss, alpha_loss, logp = self._actor_loss(h, z)
            g = _grad(actor_loss + alpha_loss, self._actor_all, allow_unused=True)
            step_["actor"](g[:-1])
            step_["alpha"](g[-1:])
            terms.update({"actor/loss": actor_loss.detach(), "actor/entropy": -logp.detach().mean(),
                          "alpha/loss": alpha_loss.detach()})
        terms["alpha/value"] = self.log_alpha.detach().exp()

        # ---- soft target updates -----------------------------------------------------------------------
        if step % s.target_update_freq == 0:
            with torch.no_grad():
                for tgt, src, tau in self._soft:
                    torch._foreach_lerp_(tgt, src, tau)
        self.grad_steps += 1
        return terms

    # ------------------------------------------------------------------------------------------------
    def nonfinite_parameters(self) -> list[str]:
        """Names of the parameters (and log_alpha) holding a NaN or inf: a finite loss can still take a step that
        overflows the weights (a huge lr, an inf gradient of a finite loss). One host sync."""
        named = [(n, p) for n, p in self.nets.named_parameters()] + [("log_alpha", self.log_alpha)]
        with torch.no_grad():
            ok = torch.stack(torch._foreach_norm([p.detach() for _, p in named], float("inf"))).isfinite()  # max |w|
        if bool(ok.all()):
            return []
        return [n for (n, _), good in zip(named, ok.tolist()) if not good]

    def checkpoint_state(self) -> dict:
        """Everything needed to continue training bit-identically: nets (incl. targets), optimizers, log_alpha,
        grad_steps, and an isolated agent's branch generator (everything else draws from the global torch RNG,
        which the runner checkpoints)."""
        return copy.deepcopy({
            "spec": self.spec.to_dict(),
            "nets": self.nets.state_dict(),
            "log_alpha": self.log_alpha.detach(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "grad_steps": self.grad_steps,
            "branch_rng": None if self.branch_rng is None else {"device": self.branch_rng.device.type,
                                                                "state": self.branch_rng.get_state()},
        })

    def load_checkpoint_state(self, state: dict) -> None:
        if state.get("spec") is not None and state["spec"] != self.spec.to_dict():
            diff = sorted(k for k in state["spec"] if state["spec"][k] != self.spec.to_dict().get(k))
            raise ValueError(f"checkpoint was written by a different MethodSpec (fields differ: {diff})")
        self.nets.load_state_dict(state["nets"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"].to(self.device))
        for k, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
            self._step[k].reset()
        self.grad_steps = int(state["grad_steps"])
        saved = state.get("branch_rng")
        if self.branch_rng is not None and saved is not None:    # older checkpoints: none kept
            if saved["device"] == self.branch_rng.device.type:
                self.branch_rng.set_state(saved["state"])
            else:
                # a CUDA generator's state does not fit a CPU one (a GPU run evaluated or resumed on CPU): a stream
                # of its own per step, so training goes on deterministically; evaluation never draws from it
                self.branch_rng.manual_seed(self._branch_seed + 7919 * self.grad_steps)
                warnings.warn(f"phi_tilde's random stream was saved on {saved['device']} and this agent runs on "
                              f"{self.branch_rng.device.type}: it restarts from a seed (the acting agent is unaffected)",
                              stacklevel=2)


def make_agent(spec_or_name: MethodSpec | str, obs_shape, action_dim: int, action_repeat: float,
               device: str | torch.device = "cpu", precision: str = "fp32") -> Agent:
    """Build the agent of a MethodSpec (or a preset name). Pixel iff len(obs_shape) == 3. ``device``: "cpu",
    "cuda[:i]", a torch.device, or "auto" (CUDA when there is one).

    ``precision="bf16"`` (pixel only): the encoder's convolutions and fc compute in bfloat16 on float32
    parameters (about 2x faster on CPUs with AMX and on recent GPUs; docs/agents.md "Precision")."""
    from metricrl.agents.presets import get_preset

    spec = get_preset(spec_or_name) if isinstance(spec_or_name, str) else spec_or_name
    if not isinstance(spec, MethodSpec):
        raise ValueError(f"make_agent needs a MethodSpec or a preset name, got {type(spec_or_name).__name__}")
    return Agent(spec, obs_shape, action_dim, action_repeat, device, precision)
