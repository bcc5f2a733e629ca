"""N distracting DMC envs stepped synchronously in one process (no subprocesses, no auto-reset).

Not a ``gymnasium.vector.VectorEnv`` subclass: it follows its reset/step signature and returns stacked
numpy arrays, but never auto-resets (all envs truncate at the same step; the caller calls ``reset()``).
"""

from __future__ import annotations

import numpy as np

from .dmc import IMAGE_SIZE, DistractingDMCEnv, emit_args, emit_pixels, is_int, resolve_settings
from . import distractions as D
from .tasks import get_task

__all__ = ["DistractingVectorEnv", "make_vector"]


class DistractingVectorEnv:
    def __init__(self, envs: list[DistractingDMCEnv]):
        self.envs = envs
        e0 = envs[0]
        self.num_envs = len(envs)
        self.task = e0.task
        self.obs_type = e0.obs_type
        self.distraction = e0.distraction
        self.split = e0.split
        self.obs_shape = e0.obs_shape
        self.clean_shape = e0.clean_shape
        self.action_dim = e0.action_dim
        self.action_repeat = e0.action_repeat
        self.max_steps = e0.max_steps
        self.single_observation_space = e0.observation_space
        self.single_action_space = e0.action_space
        self.projection = e0.projection
        self.has_ood = e0.has_ood
        # Gaussian state noise drawn for all envs at once from each env's own generator is cheap, but the
        # concatenation / projection is batched here.
        self._sd = e0.state_distraction
        self.shared_background = self.split == "train" or self.num_envs == 1

    @property
    def unwrapped(self):
        return self

    # ----------------------------------------------------------------------------------- state
    def _state_batch(self, first: bool, actions=None):
        n = self.num_envs
        clean = np.empty((n, self.clean_shape[0]), np.float64)
        rew = np.zeros(n, np.float64)
        trunc = np.zeros(n, bool)
        infos = [None] * n
        for i, e in enumerate(self.envs):
            if first:
                e._check_open()
                e._dm.reset()
                e._t = 0
                e._needs_reset = False
            else:
                rew[i], trunc[i], infos[i] = e._physics_step(actions[i])
            clean[i] = e._state()
        sd = self._sd
        if sd.kind == "none":
            obs = clean.astype(np.float32)
        else:
            xi = np.stack([sd.noise(e.noise_rng, ()) for e in self.envs])
            obs = sd.apply(clean, xi)
        return obs, clean.astype(np.float32), rew, trunc, infos

    # --------------------------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options=None):
        if seed is not None and not is_int(seed, 0):
            raise ValueError(f"reset(seed=...) must be a non-negative integer (or None), got {seed!r}")
        if seed is not None:
            for i, e in enumerate(self.envs):
                e.reseed(seed + i)
        if self.obs_type == "state":
            obs, clean, _, _, _ = self._state_batch(True)
            return obs, {"clean_obs": clean}
        res = [e.reset() for e in self.envs]
        return self._stack(res)

    def _stack(self, res):
        obs = np.stack([r[0] for r in res])
        info = {"clean_obs": np.stack([r[1]["clean_obs"] for r in res])}
        if "bg_index" in res[0][1]:
            info["bg_index"] = np.array([r[1]["bg_index"] for r in res])
        return obs, info

    def step(self, actions):
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, self.action_dim):
            raise ValueError(f"actions must have shape {(self.num_envs, self.action_dim)}, got {actions.shape}")
        bad = np.isnan(np.asarray(actions, np.float64)).any(axis=1)
        if bad.any():   # checked for all envs first: no env steps when one would fail
            raise ValueError(f"actions of envs {np.flatnonzero(bad).tolist()} contain NaN: the policy's output is not a "
                             "number (diverged weights?); pass finite values in [-1, 1]")
        if self.obs_type == "state":
            obs, clean, rew, trunc, infos = self._state_batch(False, actions)
            info = {"clean_obs": clean}
        else:
            res = [e.step(a) for e, a in zip(self.envs, actions)]
            obs, info = self._stack([(r[0], r[4]) for r in res])
            rew = np.array([r[1] for r in res], np.float64)
            trunc = np.array([r[3] for r in res], bool)
            infos = [r[4] for r in res]
        errs = [i for i, inf in enumerate(infos) if inf and "physics_error" in inf]
        if errs:
            info["physics_error"] = np.array([i in errs for i in range(self.num_envs)])
            # all envs truncate together: an env with a physics error ends the vector episode
            trunc[:] = True
            for e in self.envs:
                e._t = e.max_steps
        return obs, rew, np.zeros(self.num_envs, bool), trunc, info

    def emit(self, clean_obs: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
        """(B, *clean_shape) -> (B, k, *obs_shape). Pixel positives use env e's background, e ~ U{0..N-1}
        per positive when the envs have their own media (eval), else the shared bank / image."""
        k, rng = emit_args(k, rng)
        if self.obs_type == "state" or self.shared_background:
            return self.envs[0].emit(clean_obs, k, rng)
        clean = np.asarray(clean_obs)
        if clean.ndim != 4 or clean.shape[1:] != self.clean_shape:
            raise ValueError(f"emit expects clean pixel stacks of shape (B, {', '.join(map(str, self.clean_shape))}) "
                             f"(info['clean_obs']), got {clean.shape}")
        b = clean.shape[0]
        out = np.empty((b, int(k)) + self.obs_shape, np.uint8)
        owner = rng.integers(self.num_envs, size=(b, int(k)))
        for i, e in enumerate(self.envs):
            rows, cols = np.nonzero(owner == i)
            if len(rows):
                out[rows, cols] = emit_pixels(e.background, clean[rows], 1, rng)[:, 0]
        return out

    def get_state(self) -> dict:
        return {"envs": [e.get_state() for e in self.envs]}

    def set_state(self, state: dict) -> None:
        if len(state["envs"]) != self.num_envs:
            raise ValueError(f"state is for {len(state['envs'])} envs, this vector env has {self.num_envs}")
        for e, s in zip(self.envs, state["envs"]):
            e.set_state(s)

    def close(self):
        for e in self.envs:
            e.close()

    def __len__(self):
        return self.num_envs


def make_vector(task, obs: str = "state", distraction: str = "none", seed: int = 0, num_envs: int = 10,
                split: str = "train", **settings) -> DistractingVectorEnv:
    """``num_envs`` envs, env i seeded with seed + i.

    split "train": one background source built from ``media_seed`` (default: seed) is shared by all envs
    (same frame bank / image in memory), each env with its own video start per episode.
    split "eval": env i builds its own background from held-out media with media_seed + i (its own N frames).
    """
    t = get_task(task)
    s = resolve_settings(obs, distraction, settings)   # fail fast before building anything
    if not is_int(num_envs, 1):
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    if not is_int(seed, 0):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if split not in ("train", "eval"):
        raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
    shared = None
    if obs == "pixels" and split == "train":
        mseed = seed if s["media_seed"] is None else s["media_seed"]
        rng = np.random.default_rng(np.random.SeedSequence([int(mseed), 3]))
        shared = D.make_background(distraction, split, rng, s["media_dir"], s["media_eval_dir"], s["num_frames"],
                                   s["pixel_noise_std"], IMAGE_SIZE)
    envs = []
    for i in range(int(num_envs)):
        kw = dict(settings)
        if obs == "state" and kw.get("projection_seed") is None:
            kw["projection_seed"] = seed          # one A for the whole run
        if obs == "pixels" and split == "eval":
            kw["media_seed"] = (seed if s["media_seed"] is None else s["media_seed"]) + i
        bg = None
        if shared is not None:
            bg = shared if isinstance(shared, (D.NoBackground, D.NoiseBackground, D.ImageBackground)) else \
                D.VideoBackground(shared.bank, shared.kind)     # own position, shared bank
        envs.append(DistractingDMCEnv(t, obs=obs, distraction=distraction, seed=seed + i, split=split,
                                      background=bg, _share_renderer=envs[0] if envs else None, **kw))
    return DistractingVectorEnv(envs)
