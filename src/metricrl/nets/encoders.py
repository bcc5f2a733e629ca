"""Encoders (reference-facts §4) and their output post-processing.

Every encoder is split in two parts so that the actor can share exactly what the reference shares:

* ``trunk``: the part tied between critic and actor (pixel: the four convolutions; state: all Linear layers);
* ``head``: the part the actor owns a copy of (pixel: fc + post-processing; state: post-processing only,
  i.e. LayerNorm when present).

``encoder(x) == encoder.head(encoder.trunk(x))``. ``encoder.make_actor_head()`` builds the actor's own head and
``encoder.actor_detach`` says where the actor's features are detached: ``"before_head"`` (pixel, SAC-AE: the
actor's fc+LN are trained by the actor loss) or ``"after_head"`` (state: nothing of the actor encoder trains).
"""

from __future__ import annotations


import torch
import torch.nn.functional as F
from torch import nn

POST_TOKENS = ("layer_norm", "l2_norm", "max_norm", "tanh")


def max_norm(z: torch.Tensor, p: float, radius: float) -> torch.Tensor:
    """Project rows onto the L_p ball of the given radius: z / max(1, ||z||_p / radius)."""
    norm = torch.linalg.vector_norm(z, ord=p, dim=-1, keepdim=True)
    return z / torch.clamp(norm / radius, min=1.0)


class FastSequential(nn.Sequential):
    """nn.Sequential of Linear / ReLU / LeakyReLU / LayerNorm (or nested FastSequential) layers whose forward
    calls the layers' functional ops directly, skipping each layer's ``Module.__call__`` (≈ 2 µs of Python per
    layer and call). Same ops on the same parameters, so the same values and state_dict keys; forward hooks
    registered on the individual layers are not run. Do not append layers after construction."""

    def __init__(self, *layers: nn.Module):
        super().__init__(*layers)
        plan = []
        for m in self:
            if type(m) is nn.Linear:
                plan.append((0, m))
            elif type(m) is nn.ReLU:
                plan.append((1, m))
            elif type(m) is nn.LeakyReLU:
                plan.append((2, m))
            elif type(m) is nn.LayerNorm:
                plan.append((3, m))
            elif type(m) is FastSequential:
                plan.append((4, m))
            else:
                plan.append((5, m))
        self._plan = plan

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for kind, m in self._plan:
            if kind == 0:
                x = F.linear(x, m.weight, m.bias)
            elif kind == 1:
                x = F.relu(x, m.inplace)
            elif kind == 2:
                x = F.leaky_relu(x, m.negative_slope, m.inplace)
            elif kind == 3:
                x = F.layer_norm(x, m.normalized_shape, m.weight, m.bias, m.eps)
            elif kind == 4:
                x = m.forward(x)
            else:
                x = m(x)
        return x


def parse_post(post: str) -> tuple[str, ...]:
    """'none' | 'layer_norm' | 'l2_norm' | 'l2_norm+layer_norm' | '...+max_norm' -> tuple of tokens (in order)."""
    if post in ("", "none"):
        return ()
    tokens = tuple(post.split("+"))
    for t in tokens:
        if t not in POST_TOKENS:
            raise ValueError(f"unknown encoder post-processing step {t!r} in {post!r}; valid steps: {POST_TOKENS}")
    if len(set(tokens)) != len(tokens):
        raise ValueError(f"post-processing {post!r} repeats a step")
    return tokens


class PostProcess(nn.Module):
    """Encoder output post-processing, applied in the order written (e.g. 'l2_norm+layer_norm')."""

    def __init__(self, feature_dim: int, post: str = "none", max_norm_p: float = 1.0,
                 max_norm_radius: float | None = None):
        super().__init__()
        self.tokens = parse_post(post)
        if "max_norm" in self.tokens and (max_norm_radius is None or not max_norm_radius > 0):
            raise ValueError("max_norm post-processing needs a positive max_norm_radius")
        self.ln = nn.LayerNorm(feature_dim) if "layer_norm" in self.tokens else None
        self.p = float(max_norm_p)
        self.radius = None if max_norm_radius is None else float(max_norm_radius)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        for t in self.tokens:
            if t == "layer_norm":
                z = self.ln(z)
            elif t == "tanh":   # SAC-AE's squashing after LayerNorm (the reference omits it)
                z = torch.tanh(z)
            elif t == "l2_norm":
                # F.normalize's values (x / max(||x||, 1e-12)) without its Python-level norm wrapper
                z = z / torch.linalg.vector_norm(z, 2.0, -1, keepdim=True).clamp_min(1e-12)
            else:
                z = max_norm(z, self.p, self.radius)
        return z

    def extra_repr(self) -> str:
        return f"tokens={self.tokens}, p={self.p}, radius={self.radius}"


def delta_orthogonal_init(w: torch.Tensor, gain: float) -> None:
    """Zero the kernel, then an orthogonal matrix at the centre tap (reference-facts §3.1)."""
    with torch.no_grad():
        w.zero_()
        mid_h, mid_w = w.shape[2] // 2, w.shape[3] // 2
        centre = torch.empty(w.shape[0], w.shape[1])
        nn.init.orthogonal_(centre, gain)
        w[:, :, mid_h, mid_w].copy_(centre)


def weight_init(m: nn.Module) -> None:
    """Orthogonal Linear weights with zero bias; delta-orthogonal conv (ReLU gain); LayerNorm default."""
    if isinstance(m, nn.Linear):
        nn.init.orthogonal_(m.weight.data)
        if m.bias is not None:
            m.bias.data.fill_(0.0)
    elif isinstance(m, nn.Conv2d):
        delta_orthogonal_init(m.weight.data, nn.init.calculate_gain("relu"))
        if m.bias is not None:
            m.bias.data.fill_(0.0)


class StateEncoder(nn.Module):
    """obs -> 256 -> 256 -> feature_dim, LeakyReLU(0.01), then post-processing (reference-facts §4.2)."""

    actor_detach = "after_head"

    def __init__(self, obs_dim: int, feature_dim: int, post: str = "none", max_norm_p: float = 1.0,
                 max_norm_radius: float | None = None, width: int = 256):
        super().__init__()
        self.obs_dim, self.feature_dim = obs_dim, feature_dim
        self._post_args = (post, max_norm_p, max_norm_radius)
        self.trunk = FastSequential(
            nn.Linear(obs_dim, width), nn.LeakyReLU(0.01, inplace=True),
            nn.Linear(width, width), nn.LeakyReLU(0.01, inplace=True),
            nn.Linear(width, feature_dim),
        )
        self.head = PostProcess(feature_dim, *self._post_args)
        self.apply(weight_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(x))

    def make_actor_head(self) -> nn.Module:
        return PostProcess(self.feature_dim, *self._post_args)


PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}


def pixels_to_float(x: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """uint8 (B, C, H, W) in 0..255 -> ``dtype`` / 255 in channels_last (the encoder's input scaling, §4.1).

    The layout change runs on uint8 (4x fewer bytes) and the division in place: one third of the memory
    traffic of ``(x.float() / 255).contiguous(channels_last)``, with the same values."""
    return x.contiguous(memory_format=torch.channels_last).to(dtype).div_(255.0)


class _PixelTrunk(nn.Module):
    def __init__(self, in_channels: int, num_filters: int, num_layers: int):
        super().__init__()
        convs = [nn.Conv2d(in_channels, num_filters, 3, stride=2)]
        convs += [nn.Conv2d(num_filters, num_filters, 3, stride=1) for _ in range(num_layers - 1)]
        self.convs = nn.ModuleList(convs)
        self.compute_dtype = torch.float32      # PixelEncoder.set_precision

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # uint8 pixels, or floats already scaled by pixels_to_float (the agent converts a batch once per update)
        # channels_last: markedly faster conv backward on CPU (oneDNN), same conv values
        dt = self.compute_dtype
        if x.dtype == torch.uint8:
            h = pixels_to_float(x, dt)
        else:
            h = x.to(dt).contiguous(memory_format=torch.channels_last)
        for conv in self.convs:
            if dt == torch.float32:
                h = torch.relu_(conv(h))    # in-place: conv backward needs its input, not its output
            else:                           # mixed precision: float32 parameters cast per call (autograd-tracked)
                h = torch.relu(F.conv2d(h, conv.weight.to(dt), conv.bias.to(dt), conv.stride))
        # flattened in (H, W, C) order, a view of the channels_last output (the reference's (C, H, W) order
        # costs a copy each way): the fc layer sees a fixed permutation of its inputs, an equivalent model
        # under its orthogonal initialisation
        return h.permute(0, 2, 3, 1).flatten(1)


class _PixelHead(nn.Sequential):
    """fc -> post-processing. The fc computes in the dtype of its input (the trunk's compute dtype) and always
    returns float32 features, so everything after the encoder is float32 whatever the precision."""

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        fc, post = self[0], self[1]
        if h.dtype == torch.float32:
            return post(fc(h))
        return post(F.linear(h, fc.weight.to(h.dtype), fc.bias.to(h.dtype)).float())


class PixelEncoder(nn.Module):
    """uint8 (C,84,84) /255 (or floats already scaled, see pixels_to_float) -> Conv(C->32, s2) + 3x
    Conv(32->32, s1), ReLU, no padding -> fc -> post (§4.1)."""

    actor_detach = "before_head"

    def __init__(self, obs_shape: tuple[int, int, int], feature_dim: int, post: str = "layer_norm",
                 max_norm_p: float = 1.0, max_norm_radius: float | None = None, num_filters: int = 32,
                 num_layers: int = 4):
        super().__init__()
        c, h, w = obs_shape
        self.feature_dim = feature_dim
        self._post_args = (post, max_norm_p, max_norm_radius)
        self.trunk = _PixelTrunk(c, num_filters, num_layers)
        oh = (h - 3) // 2 + 1 - 2 * (num_layers - 1)
        ow = (w - 3) // 2 + 1 - 2 * (num_layers - 1)
        if oh <= 0 or ow <= 0:
            raise ValueError(f"pixel observation {obs_shape} is too small for {num_layers} conv layers")
        self.trunk_dim = num_filters * oh * ow
        self.head = self._new_head()
        self.apply(weight_init)
        self.trunk.to(memory_format=torch.channels_last)

    def _new_head(self) -> nn.Module:
        return _PixelHead(nn.Linear(self.trunk_dim, self.feature_dim), PostProcess(self.feature_dim, *self._post_args))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(x))

    @property
    def precision(self) -> str:
        return next(k for k, v in PRECISIONS.items() if v == self.trunk.compute_dtype)

    def set_precision(self, precision: str) -> "PixelEncoder":
        """'fp32' (default) or 'bf16': mixed precision for the convolutions and the fc (bfloat16 compute on
        float32 parameters, gradients and optimizer state; float32 features out). Parameters are unchanged."""
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}")
        self.trunk.compute_dtype = PRECISIONS[precision]
        return self

    def make_actor_head(self) -> nn.Module:
        head = self._new_head()
        head.apply(weight_init)
        return head


def make_encoder(obs_shape: tuple[int, ...], feature_dim: int, post: str, max_norm_p: float = 1.0,
                 max_norm_radius: float | None = None) -> nn.Module:
    """Pixel encoder when len(obs_shape) == 3, state MLP encoder when len(obs_shape) == 1."""
    if len(obs_shape) == 3:
        return PixelEncoder(tuple(obs_shape), feature_dim, post, max_norm_p, max_norm_radius)
    if len(obs_shape) == 1:
        return StateEncoder(int(obs_shape[0]), feature_dim, post, max_norm_p, max_norm_radius)
    raise ValueError(f"obs_shape must be (n,) for state or (C, H, W) for pixels, got {obs_shape}")


__all__ = ["FastSequential", "PRECISIONS", "PixelEncoder", "PostProcess", "StateEncoder", "delta_orthogonal_init",
           "make_encoder", "max_norm", "parse_post", "pixels_to_float", "weight_init"]
