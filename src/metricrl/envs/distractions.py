"""Distractions: state noise, random projection, pixel backgrounds with compositing, and ``emit``.

Everything random takes an explicit ``numpy.random.Generator``; nothing uses a global RNG.
"""

from __future__ import annotations

import functools

import numpy as np

from . import media

__all__ = [
    "STATE_DISTRACTIONS", "PIXEL_DISTRACTIONS", "background_mask", "composite", "random_projection",
    "StateDistraction", "Background", "NoBackground", "ImageBackground", "VideoBackground",
    "NoiseBackground", "make_background", "MEDIA_DISTRACTIONS", "uses_offline_media",
]

STATE_DISTRACTIONS = ("none", "gaussian", "random_projection")
PIXEL_DISTRACTIONS = ("none", "images", "images_gray", "video", "video_gray", "noise")
#: the pixel settings whose backgrounds come from media folders (and so have held-out media: an OOD evaluation)
MEDIA_DISTRACTIONS = ("images", "images_gray", "video", "video_gray")


def uses_offline_media(obs: str, distraction: str, media_dir, media_eval_dir) -> bool:
    """A pixel run with image / video backgrounds and without both media folders: the bundled clips."""
    return obs == "pixels" and distraction in MEDIA_DISTRACTIONS and not (media_dir and media_eval_dir)


# ----------------------------------------------------------------------------------------- state
@functools.lru_cache(maxsize=16)
def _projection_cached(dim: int, std: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x9E37]))
    while True:
        a = rng.normal(0.0, std, size=(dim, dim))
        if np.linalg.matrix_rank(a) == dim:
            a.setflags(write=False)
            return a


def random_projection(dim: int, std: float = 1.0, seed: int = 0) -> np.ndarray:
    """Full-rank (dim, dim) float64 matrix with N(0, std^2) entries, redrawn until full rank.

    A pure function of (dim, std, seed), so the train and eval envs of one run share it.
    """
    return _projection_cached(int(dim), float(std), int(seed))


class StateDistraction:
    """x = s (none) | [s; xi] (gaussian) | A [s; xi] (random_projection), xi ~ N(mu 1, sigma^2 I_m)."""

    def __init__(self, kind: str, state_dim: int, noise_dim: int = 32, noise_std: float = 1.0,
                 noise_mean: float = 0.0, proj_std: float = 1.0, projection_seed: int = 0):
        if kind not in STATE_DISTRACTIONS:
            raise ValueError(f"Unknown state distraction {kind!r}; valid: {', '.join(STATE_DISTRACTIONS)}")
        if kind != "none" and (int(noise_dim) < 0 or float(noise_std) < 0):
            raise ValueError(f"noise_dim and noise_std must be >= 0, got {noise_dim}, {noise_std}")
        self.kind = kind
        self.state_dim = int(state_dim)
        self.noise_dim = 0 if kind == "none" else int(noise_dim)
        self.noise_std = float(noise_std)
        self.noise_mean = float(noise_mean)
        self.projection = None
        if kind == "random_projection":
            self.projection = random_projection(self.state_dim + self.noise_dim, proj_std, projection_seed)
            self._proj_t = np.ascontiguousarray(self.projection.T)

    @property
    def obs_dim(self) -> int:
        return self.state_dim + self.noise_dim

    def noise(self, rng: np.random.Generator, shape: tuple) -> np.ndarray:
        return rng.normal(self.noise_mean, self.noise_std, size=tuple(shape) + (self.noise_dim,))

    def apply(self, clean: np.ndarray, xi: np.ndarray | None) -> np.ndarray:
        """clean (..., n) float, xi (..., m) -> observation (..., n + m) float32."""
        if self.kind == "none":
            return np.asarray(clean, dtype=np.float32)
        x = np.concatenate([np.asarray(clean, np.float64), xi], axis=-1)
        if self.projection is not None:
            x = x @ self._proj_t
        return x.astype(np.float32)

    def emit(self, clean: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
        """(B, n) clean states -> (B, k, n + m) observations with fresh noise (vectorised)."""
        clean = np.asarray(clean)
        if clean.ndim != 2 or clean.shape[1] != self.state_dim:
            raise ValueError(f"emit expects clean observations of shape (B, {self.state_dim}), got {clean.shape}")
        b = clean.shape[0]
        rep = np.broadcast_to(clean[:, None, :], (b, int(k), self.state_dim))
        if self.kind == "none":
            return np.array(rep, dtype=np.float32)
        return self.apply(rep, self.noise(rng, (b, int(k))))


# ---------------------------------------------------------------------------------------- pixels
def background_mask(frames: np.ndarray) -> np.ndarray:
    """Background pixels of channel-first RGB frames (..., 3, H, W): B > G and B > R (strict)."""
    r, g, b = frames[..., 0, :, :], frames[..., 1, :, :], frames[..., 2, :, :]
    return (b > g) & (b > r)


def composite(frames: np.ndarray, backgrounds: np.ndarray) -> np.ndarray:
    """Replace the background pixels of ``frames`` (..., 3, H, W) by ``backgrounds`` (..., C, H, W), C in {1, 3}.

    Foreground pixels are kept exactly. Arrays broadcast over leading axes.
    """
    mask = background_mask(frames)[..., None, :, :]
    return np.where(mask, backgrounds, frames)


class Background:
    """A background source of one env. ``per_episode`` state (video position) lives in ``state``."""

    kind = "none"
    has_ood = False

    def reset(self, rng: np.random.Generator) -> None:  # new episode
        pass

    def next(self, rng: np.random.Generator) -> np.ndarray | None:
        """Background of the frame rendered now (C, H, W) uint8, or None (no replacement)."""
        return None

    def sample_stacks(self, b: int, k: int, stack: int, rng: np.random.Generator) -> np.ndarray | None:
        """Backgrounds for (b, k) positives of ``stack`` frames: (b, k, stack, C, H, W) or broadcastable."""
        return None

    def get_state(self):
        return None

    def set_state(self, state) -> None:
        pass


class NoBackground(Background):
    pass


class ImageBackground(Background):
    """One fixed image for the whole run (``images`` / ``images_gray``)."""

    has_ood = True

    def __init__(self, image: np.ndarray, kind: str = "images"):
        self.kind = kind
        self.image = image

    def next(self, rng):
        return self.image

    def sample_stacks(self, b, k, stack, rng):
        return self.image[None, None, None]


class VideoBackground(Background):
    """N frames; a random start per episode, then xi_t = xi_{t-1} + 1 mod N per rendered frame."""

    has_ood = True

    def __init__(self, bank: np.ndarray, kind: str = "video"):
        self.kind = kind
        self.bank = bank            # (N, C, H, W) uint8, shared read-only between the envs of a run
        self.loc = 0
        self._fresh = True

    @property
    def num_frames(self) -> int:
        return len(self.bank)

    def reset(self, rng):
        self.loc = int(rng.integers(self.num_frames))
        self._fresh = True

    def next(self, rng):
        if self._fresh:
            self._fresh = False
        else:
            self.loc = (self.loc + 1) % self.num_frames
        return self.bank[self.loc]

    def sample_stacks(self, b, k, stack, rng):
        start = rng.integers(self.num_frames, size=(b, k))
        idx = (start[..., None] + np.arange(stack)) % self.num_frames
        return self.bank[idx]

    def get_state(self):
        return (self.loc, self._fresh)

    def set_state(self, state):
        self.loc, self._fresh = int(state[0]), bool(state[1])


class NoiseBackground(Background):
    """clip(255 * N(0, std^2), 0, 255) per pixel and channel, fresh each frame (decisions #7)."""

    kind = "noise"

    def __init__(self, std: float = 1.0, size: int = 84):
        self.std = float(std)
        self.size = int(size)

    def _draw(self, shape, rng):
        x = rng.standard_normal(size=shape, dtype=np.float32)
        x *= np.float32(255.0 * self.std)
        return np.clip(x, 0, 255).astype(np.uint8)

    def next(self, rng):
        return self._draw((3, self.size, self.size), rng)

    def sample_stacks(self, b, k, stack, rng):
        return self._draw((b, k, stack, 3, self.size, self.size), rng)


def make_background(distraction: str, split: str, rng: np.random.Generator, media_dir=None,
                    media_eval_dir=None, num_frames: int = 1000, pixel_noise_std: float = 1.0,
                    size: int = 84) -> Background:
    """Build one background source. ``rng`` draws the media choice (clip order / fixed image)."""
    if distraction not in PIXEL_DISTRACTIONS:
        raise ValueError(f"Unknown pixel distraction {distraction!r}; valid: {', '.join(PIXEL_DISTRACTIONS)}")
    folder = media_dir if split == "train" else media_eval_dir
    if distraction == "none":
        return NoBackground()
    if distraction == "noise":
        return NoiseBackground(pixel_noise_std, size)
    media.check_disjoint(media_dir, media_eval_dir)   # train and OOD media must not overlap (before decoding)
    gray = distraction.endswith("_gray")
    if distraction.startswith("images"):
        return ImageBackground(media.choose_image(folder, split, gray, rng, size), distraction)
    if int(num_frames) < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    return VideoBackground(media.build_frame_bank(folder, split, int(num_frames), gray, rng, size), distraction)
