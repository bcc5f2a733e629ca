"""Denoising factor (paper §4.3, Def. DF; reference-facts.md §10.2), batched.

    Pos = E ||phi(x) - phi(x+)||_2 over (anchor, positive) pairs
    Neg = E ||phi(x) - phi(x-)||_2 over (anchor, negative) pairs
    DF  = (Neg - Pos) / (Neg + Pos), and 0.0 when Neg + Pos == 0 (e.g. a constant encoder); NaN when the
          features hold a NaN (never a plausible-looking 0.0).

Everything is encoded in large batches under ``torch.no_grad`` with the encoder in eval mode (an
``nn.Module`` or a bound method of one: each submodule's training flag is restored afterwards; a lambda or other
wrapper cannot be seen into, so call ``.eval()`` on its model yourself); the anchors, positives and negatives
are each encoded once, as given (an observation given twice is encoded twice).
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np
import torch

__all__ = ["DFResult", "DFAccumulator", "auto_batch_size", "denoising_factor", "encode", "eval_mode"]


@dataclass(frozen=True)
class DFResult:
    """``df`` in [-1, 1]; ``pos`` / ``neg`` are the mean L2 feature distances of the two pair kinds."""

    df: float
    pos: float
    neg: float

    @classmethod
    def from_scores(cls, pos: float, neg: float) -> "DFResult":
        pos, neg = float(pos), float(neg)
        den = neg + pos
        if den != den:  # NaN features (a diverged encoder): report it, do not turn it into DF = 0
            return cls(df=float("nan"), pos=pos, neg=neg)
        return cls(df=(neg - pos) / den if den > 0 else 0.0, pos=pos, neg=neg)


class DFAccumulator:
    """Streams (anchor, example) pair distances, chunk by chunk, into the two means of Def. DF."""

    def __init__(self) -> None:
        self.pos_sum = 0.0
        self.neg_sum = 0.0
        self.n_pos = 0
        self.n_neg = 0

    @staticmethod
    def _dist_sum(anchor_feats: torch.Tensor, feats: torch.Tensor) -> tuple[float, int]:
        # anchor_feats (B, d), feats (B, K, d) -> sum over all B*K pair distances (float64)
        if feats.shape[0] != anchor_feats.shape[0] or feats.shape[-1] != anchor_feats.shape[-1]:
            raise ValueError(
                f"features {tuple(feats.shape)} do not match anchor features {tuple(anchor_feats.shape)}"
            )
        d = torch.linalg.vector_norm(feats.double() - anchor_feats.double()[:, None, :], dim=-1)
        return float(d.sum()), int(d.numel())

    def add_positives(self, anchor_feats: torch.Tensor, pos_feats: torch.Tensor) -> None:
        s, n = self._dist_sum(anchor_feats, pos_feats)
        self.pos_sum += s
        self.n_pos += n

    def add_negatives(self, anchor_feats: torch.Tensor, neg_feats: torch.Tensor) -> None:
        s, n = self._dist_sum(anchor_feats, neg_feats)
        self.neg_sum += s
        self.n_neg += n

    def result(self) -> DFResult:
        if self.n_pos == 0 or self.n_neg == 0:
            raise ValueError("DF needs at least one positive and one negative pair")
        return DFResult.from_scores(self.pos_sum / self.n_pos, self.neg_sum / self.n_neg)


@contextlib.contextmanager
def eval_mode(encoder: Any) -> Iterator[None]:
    """Put every submodule of an ``nn.Module`` (or of the module a bound method belongs to) in eval mode,
    restoring each one's flag on exit."""
    encoder = _module_of(encoder)
    if not isinstance(encoder, torch.nn.Module):
        yield
        return
    flags = [(m, m.training) for m in encoder.modules()]
    encoder.eval()
    try:
        yield
    finally:
        for m, f in flags:
            m.training = f


def _module_of(encoder: Any) -> Any:
    """The ``nn.Module`` behind ``encoder``: itself, or the owner of a bound method (``agent.encoder.forward``)."""
    owner = getattr(encoder, "__self__", None)
    return owner if not isinstance(encoder, torch.nn.Module) and isinstance(owner, torch.nn.Module) else encoder


def _float_dtype(encoder: Any) -> torch.dtype:
    """The dtype float observations are given in: the module's floating parameters' (a ``.double()`` model gets
    float64), else float32."""
    m = _module_of(encoder)
    if isinstance(m, torch.nn.Module):
        for t in m.parameters():
            if t.is_floating_point():
                return t.dtype
    return torch.float32


def _resolve_device(encoder: Any, device: Any) -> torch.device:
    if device is not None:
        return torch.device(device)
    encoder = _module_of(encoder)
    if isinstance(encoder, torch.nn.Module):
        for t in encoder.parameters():
            return t.device
        for t in encoder.buffers():
            return t.device
    return torch.device("cpu")


def _as_tensor(x: Any, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(x))
    if t.is_floating_point() and t.dtype != dtype:
        t = t.to(dtype)
    return t


# words of torch's dtype-mismatch errors: linear ("mat1 and mat2 must have the same dtype", "Byte"), conv
# ("Input type (unsigned char) and bias type (float) should be the same"), others ("expected scalar type")
_DTYPE_ERROR_WORDS = ("dtype", "unsigned char", "scalar type", "input type")


def _dtype_error(e: Exception) -> bool:
    """Whether torch's error is a dtype mismatch (not, e.g., "you tried to allocate N bytes")."""
    text = str(e)
    return "alloc" not in text.lower() and ("Byte" in text or "Double" in text
                                            or any(w in text.lower() for w in _DTYPE_ERROR_WORDS))


def auto_batch_size(obs_shape, max_bytes: int = 32 << 20, max_batch: int = 2048) -> int:
    """Observations per encoder forward: at most ``max_bytes`` of float32 input (pixels 9x84x84: 128, where
    a CPU conv encoder runs ~1.7x faster per image than at 2048, whose activations overflow the caches)."""
    per = 4 * int(np.prod(tuple(obs_shape), dtype=np.int64))
    n = max(1, min(max_batch, max_bytes // max(per, 1)))
    return 1 << (n.bit_length() - 1)  # a power of two


def encode(
    encoder: Callable[[torch.Tensor], torch.Tensor],
    x: Any,
    batch_size: int | None = None,
    device: Any = None,
) -> torch.Tensor:
    """Features ``(M, d)`` of raw observations ``x`` ``(M, *obs_shape)``, on ``device``.

    ``batch_size`` None: :func:`auto_batch_size`. Call inside :func:`eval_mode` and ``torch.no_grad``
    (``denoising_factor`` does both).
    """
    t = _as_tensor(x, _float_dtype(encoder))
    if batch_size is None:
        batch_size = auto_batch_size(t.shape[1:])
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    dev = _resolve_device(encoder, device)
    pin = dev.type == "cuda" and t.device.type == "cpu"
    out = []
    for i in range(0, t.shape[0], batch_size):
        xb = t[i : i + batch_size]
        if pin:
            xb = xb.pin_memory()
        try:
            f = encoder(xb.to(dev, non_blocking=pin))
        except RuntimeError as e:  # a float nn.Module on uint8 pixels, a wrapped float64 model on float32
            first = str(e).splitlines()[0] if str(e) else type(e).__name__
            if not _dtype_error(e):
                raise
            if xb.is_floating_point():
                raise ValueError(f"the encoder failed on {xb.dtype} observations ({first}): float observations are "
                                 "given in the dtype of the encoder's parameters, float32 for a callable that is "
                                 "not an nn.Module (e.g. a lambda around a .double() model): pass the module "
                                 "itself, or convert inside the callable, e.g. x.double()") from e
            raise ValueError(f"the encoder failed on the raw {xb.dtype} observations it is given ({first}); "
                             "it gets them as the envs return them (uint8 pixels in 0..255): convert inside it, "
                             "e.g. x.float() / 255") from e
        if not isinstance(f, torch.Tensor) or f.dim() < 1 or f.shape[0] != xb.shape[0]:
            if isinstance(f, torch.Tensor):
                got = f"shape {tuple(f.shape)}"
            else:
                got = f"a {type(f).__module__.split('.')[0]}.{type(f).__name__}" + (
                    f" of shape {tuple(f.shape)} (return torch.as_tensor(...) of it)" if hasattr(f, "shape") else "")
            raise ValueError(f"the encoder must return a torch tensor of features (b, d) for a batch of b = "
                             f"{xb.shape[0]} observations {tuple(xb.shape)}, got {got}")
        out.append(f.reshape(f.shape[0], -1).float())
    if not out:
        raise ValueError("nothing to encode: got an empty batch")
    return torch.cat(out, 0)


def _check_pixel_scale(encoder: Any, xs) -> None:
    """metricrl's pixel encoder divides uint8 by 255 and takes floats as already scaled: float pixels in 0..255
    would be encoded 255x too bright, silently."""
    from metricrl.nets.encoders import PixelEncoder

    ours = isinstance(_module_of(encoder), PixelEncoder)
    for x in xs:  # the dtype first: uint8 observations (the usual case) are never copied or scanned
        t = isinstance(x, torch.Tensor)
        floating = x.is_floating_point() if t else np.issubdtype(x.dtype, np.floating)
        if not floating or not (x.numel() if t else x.size):
            continue
        if ours:
            if float(abs(x).max()) > 1.0:
                raise ValueError("float pixels above 1 given to a metricrl pixel encoder, which reads floats as "
                                 "already scaled to [0, 1]: pass the uint8 observations (it divides by 255 itself) "
                                 "or x / 255")
        elif x.ndim >= 4:  # (B, [K,] C, H, W): images, maybe a wrapped pixel encoder this check cannot see into
            v = x.reshape(-1, *x.shape[-3:])[:64]  # a sample is enough (numpy or torch alike)
            if float(abs(v).max()) > 1.0 and bool((v == v.round()).all()):
                warnings.warn("the observations are float images with whole values above 1 (0..255 pixels?): a "
                              "metricrl pixel encoder, also inside a wrapper, reads floats as already scaled to "
                              "[0, 1]; pass the uint8 observations or x / 255 (ignore this for an encoder of your "
                              "own that scales them)", RuntimeWarning, stacklevel=3)
                return


def denoising_factor(
    encoder: Callable[[torch.Tensor], torch.Tensor],
    anchors: Any,
    positives: Any,
    negatives: Any,
    batch_size: int | None = None,
    device: Any = None,
) -> DFResult:
    """DF of ``encoder`` (paper Def. DF with d = L2).

    Args:
        encoder: ``nn.Module`` or callable mapping a raw obs tensor (float state in the dtype of a module's
            parameters, float32 for other callables / uint8 pixels: it does its own scaling) of shape
            ``(b, *obs_shape)`` to features ``(b, d)``. Eval mode is set for a module or a bound method of one;
            a lambda around a model cannot be seen into (``.eval()`` the model yourself).
        anchors: ``(B, *obs_shape)``; positives: ``(B, K, *obs_shape)``; negatives: ``(B, K', *obs_shape)``
            (numpy arrays or tensors). Positive ``[i, j]`` and negative ``[i, j]`` pair with anchor ``i``.
        batch_size: observations per encoder forward (results do not depend on it); None: auto_batch_size.
        device: where to encode; default: the encoder's parameter device (CPU if it has none).
    """
    anchors, positives, negatives = (x if isinstance(x, torch.Tensor) else np.asarray(x)
                                     for x in (anchors, positives, negatives))  # lists too
    a_shape = tuple(anchors.shape)
    for name, x in (("positives", positives), ("negatives", negatives)):
        if x.ndim != len(a_shape) + 1 or tuple(x.shape[:1]) + tuple(x.shape[2:]) != a_shape:
            raise ValueError(
                f"{name} must have shape (B, K, *obs_shape) with B, obs_shape from anchors "
                f"{a_shape}, got {tuple(x.shape)}"
            )
        if x.shape[1] < 1:
            raise ValueError(f"{name} needs K >= 1 examples per anchor")
    if a_shape[0] < 1:
        raise ValueError("denoising_factor needs at least one anchor")
    _check_pixel_scale(encoder, (anchors, positives, negatives))
    acc = DFAccumulator()
    with eval_mode(encoder), torch.no_grad():
        fa = encode(encoder, anchors, batch_size, device)
        for x, add in ((positives, acc.add_positives), (negatives, acc.add_negatives)):
            b, k = x.shape[:2]
            fx = encode(encoder, x.reshape(b * k, *a_shape[1:]), batch_size, device)
            add(fa, fx.reshape(b, k, -1))
    return acc.result()
