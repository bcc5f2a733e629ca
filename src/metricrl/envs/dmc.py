"""One distracting DeepMind Control env (gymnasium 1.x API): state or pixels, lean offscreen rendering."""

from __future__ import annotations

import logging
import os
import warnings

import gymnasium as gym
import mujoco
import numpy as np

from . import distractions as D
from .tasks import CONTROL_STEPS_PER_EPISODE, Task, get_task

__all__ = ["DistractingDMCEnv", "make", "resolve_settings", "COMMON_SETTINGS", "STATE_SETTINGS",
           "PIXEL_SETTINGS", "FRAME_STACK", "IMAGE_SIZE"]

log = logging.getLogger(__name__)


class _UpstreamNoise(logging.Filter):
    """Drops MuJoCo's deprecation note on the 'settotalmass' attribute of dm_control's own model XMLs (cheetah,
    ...): harmless, not the user's to fix, and logged once per env built (30 times per run)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "settotalmass" not in record.getMessage()


logging.getLogger("absl").addFilter(_UpstreamNoise())

FRAME_STACK = 3
IMAGE_SIZE = 84

COMMON_SETTINGS = {"action_repeat": None, "time_limit": CONTROL_STEPS_PER_EPISODE}
STATE_SETTINGS = {"noise_dim": 32, "noise_std": 1.0, "noise_mean": 0.0, "proj_std": 1.0,
                  "projection_seed": None}
PIXEL_SETTINGS = {"media_dir": None, "media_eval_dir": None, "num_frames": 1000, "pixel_noise_std": 1.0,
                  "render_quality": "fast", "media_seed": None}


def is_int(v, low: int) -> bool:
    """An integer (not a bool, not a float) >= ``low``."""
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= low


#: upper bounds of size settings, far above the paper's, below what fills a machine's memory
MAX_SIZES = {
    "noise_dim": (10_000, "the paper uses up to 128; random_projection's matrix alone grows with the square"),
    "num_frames": (20_000, "the paper uses 1,000; a frame bank keeps its num_frames 84x84 frames in memory"),
}


def resolve_settings(obs: str, distraction: str, settings: dict) -> dict:
    """Validate ``settings`` for (obs, distraction) and fill in the defaults."""
    if obs not in ("state", "pixels"):
        raise ValueError(f"obs must be 'state' or 'pixels', got {obs!r}")
    valid = D.STATE_DISTRACTIONS if obs == "state" else D.PIXEL_DISTRACTIONS
    if distraction not in valid:
        raise ValueError(f"Unknown {obs} distraction {distraction!r}; valid for obs={obs!r}: {', '.join(valid)}")
    own = STATE_SETTINGS if obs == "state" else PIXEL_SETTINGS
    other = PIXEL_SETTINGS if obs == "state" else STATE_SETTINGS
    out = {**COMMON_SETTINGS, **own}
    for key, val in settings.items():
        if key in other and key not in own:
            raise ValueError(f"Setting {key!r} applies only to obs={'pixels' if obs == 'state' else 'state'!r} "
                             f"envs; remove it for obs={obs!r}. Settings for {obs}: "
                             f"{', '.join(list(COMMON_SETTINGS) + list(own))}")
        if key not in out:
            raise ValueError(f"Unknown env setting {key!r}. Valid for obs={obs!r}: "
                             f"{', '.join(list(COMMON_SETTINGS) + list(own))}")
        out[key] = val
    if obs == "pixels" and out["render_quality"] not in ("fast", "standard"):
        raise ValueError(f"render_quality must be 'fast' or 'standard', got {out['render_quality']!r}")
    # integer settings: a float / str / None / bool is an error that names the setting (never silently int()-ed)
    ints = {"time_limit": (1, False, "control steps per episode")}
    if obs == "state":
        ints.update(noise_dim=(0, False, "appended noise dims"), projection_seed=(0, True, "seeds A"))
    else:
        ints.update(num_frames=(1, False, "frames per video bank"), media_seed=(0, True, "seeds the media choice"))
    for key, (low, none_ok, what) in ints.items():
        v = out[key]
        if v is None and none_ok:
            continue
        if not is_int(v, low):
            extra = " or None (default: the env's seed)" if none_ok else ""
            raise ValueError(f"{key} ({what}) must be an integer >= {low}{extra}, got {v!r}")
        out[key] = int(v)
        if key in MAX_SIZES and out[key] > MAX_SIZES[key][0]:  # before any array: 1e9 noise dims was an OOM kill
            high, why = MAX_SIZES[key]
            raise ValueError(f"{key}={out[key]:,} is more than {high:,} ({why})")
    if obs == "pixels":
        for key in ("media_dir", "media_eval_dir"):
            v = out[key]
            if v is not None and (not isinstance(v, (str, os.PathLike)) or not str(v).strip()):
                raise ValueError(f"{key} must be a folder path (str or os.PathLike) or None for the offline "
                                 f"default, got {v!r}" + (" (an empty path would search the working directory)"
                                                          if isinstance(v, str) else ""))
    ar = out["action_repeat"]
    if ar is not None and not is_int(ar, 1):
        raise ValueError(f"action_repeat must be an integer >= 1 (or None for the task's own), got {ar!r}")
    checks = {"noise_std": "nonneg", "noise_mean": "finite", "proj_std": "positive"} if obs == "state" else \
        {"pixel_noise_std": "nonneg"}
    for key, rule in checks.items():
        v = out[key]
        ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and np.isfinite(v)
        if not ok or (rule == "nonneg" and float(v) < 0) or (rule == "positive" and float(v) <= 0):
            want = {"nonneg": "a finite number >= 0", "positive": "a finite number > 0", "finite": "a finite number"}
            raise ValueError(f"{key} must be {want[rule]}, got {v!r}")
    return out


# --------------------------------------------------------------------------------- GL reporting
_GL_REPORTED = False
_VALID_GL = ("egl", "osmesa", "glfw")


def _report_gl_once(renderer_string: str | None = None) -> None:
    global _GL_REPORTED
    if _GL_REPORTED:
        return
    _GL_REPORTED = True
    backend = os.environ.get("MUJOCO_GL", "")
    if backend.lower() not in _VALID_GL:
        log.warning("MUJOCO_GL=%r is not one of %s; rendering may fail or fall back.", backend, _VALID_GL)
    if renderer_string is not None:
        soft = any(s in renderer_string.lower() for s in ("llvmpipe", "softpipe", "swrast", "software"))
        if soft:
            log.warning("MuJoCo renders with a software OpenGL renderer (%s, MUJOCO_GL=%s): pixel envs are "
                        "CPU-bound. Use a GPU with EGL for speed.", renderer_string, backend)
        else:
            log.info("MuJoCo OpenGL renderer: %s (MUJOCO_GL=%s)", renderer_string, backend)


def _gl_renderer_string() -> str | None:
    try:
        from OpenGL import GL

        s = GL.glGetString(GL.GL_RENDERER)
        return s.decode() if isinstance(s, bytes) else (str(s) if s is not None else None)
    except Exception:  # no current context / PyOpenGL missing
        return None


class _Renderer:
    """Renders camera ``camera_id`` at 84x84 to a channel-first (3, H, W) uint8 frame with a ``mujoco.Renderer``.

    fast: offscreen buffer sized to the image, no MSAA, no shadows, no reflections. standard: the model's own
    visual settings (640x480 buffer, 4x MSAA, shadows, reflections), bit-identical to dm_control's
    ``physics.render(84, 84, camera_id)`` (tested). Both through mujoco.Renderer because it makes its GL context
    current on every call: dm_control's renderer remembers which context it made current and would draw into
    another renderer's context after one was used in the same thread (fast and standard envs, or a gym
    ``render()``, in one process gave frames with 10-20 % background instead of ~93 %).
    """

    def __init__(self, physics, camera_id: int, size: int, quality: str, share: "_Renderer | None" = None):
        import mujoco

        self.physics, self.camera_id, self.size, self.quality = physics, camera_id, size, quality
        self._owner = share is None or share._r is None or share.quality != quality
        # the renderer that owns the GL context (None for the owner itself: a reference to self would be a cycle,
        # keeping the GL context alive after the env is dropped until a garbage collection)
        self._src = None if self._owner else share
        if not self._owner:
            # Same task and quality => identical models: one GL context / mujoco.Renderer serves every env of a
            # vector env (the scene is rebuilt from each env's own MjData), which avoids GL context switches.
            self._opt, self._buf, self._flags = share._opt, share._buf, share._flags
            return
        if quality == "fast":
            vis = physics.model.vis
            vis.global_.offwidth = size
            vis.global_.offheight = size
            vis.quality.offsamples = 0
            self._flags = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION)
        else:
            self._flags = ()
        self._own_r = mujoco.Renderer(physics.model.ptr, size, size)
        _report_gl_once(_gl_renderer_string())
        self._opt = mujoco.MjvOption()
        self._buf = np.empty((size, size, 3), np.uint8)

    @property
    def _r(self):
        if self._owner:
            return self._own_r
        return self._src._own_r if self._src is not None else None

    def render(self) -> np.ndarray:
        r = self._r
        if r is None:   # this env, or the vector env's first env whose GL context it shares, was closed
            raise RuntimeError("The env was closed (close() frees its renderer); build a new env with make() / "
                               "make_vector().")
        r.update_scene(self.physics.data.ptr, camera=self.camera_id, scene_option=self._opt)
        flags = r.scene.flags
        for f in self._flags:
            flags[f] = 0
        img = r.render(out=self._buf)
        return np.ascontiguousarray(img.transpose(2, 0, 1))

    def close(self):
        if self._owner and self._own_r is not None:
            try:
                self._own_r.close()
            except Exception:
                pass
            self._own_r = None
        self._src = None


def _physics_error(new: np.ndarray):
    """The PhysicsError dm_control's ``Physics.check_invalid_state`` raises for these new warnings."""
    from dm_control.rl.control import PhysicsError

    names = np.compress(new, list(mujoco.mjtWarning.__members__))
    return PhysicsError(f"Physics state is invalid. Warning(s) raised: {', '.join(names)}")


def _rngs(seed: int):
    return (np.random.RandomState(int(seed) % 2**32),
            np.random.default_rng(np.random.SeedSequence([int(seed), 1])),
            np.random.default_rng(np.random.SeedSequence([int(seed), 2])))


class DistractingDMCEnv(gym.Env):
    """A DMC task with a state or pixel distraction. Use :func:`make` to build one.

    Randomness (all derived from ``seed``): the DMC task's ``RandomState(seed)`` (initial states),
    ``noise_rng`` (Gaussian state noise, pixel noise) and ``bg_rng`` (video start per episode).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, task: str | Task, obs: str = "state", distraction: str = "none", seed: int = 0,
                 split: str = "train", background: D.Background | None = None, _share_renderer=None,
                 render_mode: str | None = "rgb_array", **settings):
        self.spec_task = get_task(task)
        if split not in ("train", "eval"):
            raise ValueError(f"split must be 'train' or 'eval', got {split!r}")
        if render_mode not in (None, "rgb_array"):   # gymnasium.make(..., render_mode=...) passes it here
            raise ValueError(f"render_mode must be 'rgb_array' (or None), got {render_mode!r}; render() returns an "
                             "(84, 84, 3) uint8 frame")
        s = resolve_settings(obs, distraction, settings)
        self.settings, self.obs_type, self.distraction, self.split = s, obs, distraction, split
        if not is_int(seed, 0):
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed_value = int(seed)
        # validated by resolve_settings (None: the task's own)
        self.action_repeat = int(s["action_repeat"] if s["action_repeat"] is not None else self.spec_task.action_repeat)
        self.max_steps = -(-int(s["time_limit"]) // self.action_repeat)
        self.render_mode = "rgb_array"

        self._task_random, self.noise_rng, self.bg_rng = _rngs(seed)
        # Media are resolved before any rendering so that a bad folder fails fast.
        self.background: D.Background | None = None
        if obs == "pixels":
            if background is None:
                mseed = seed if s["media_seed"] is None else s["media_seed"]
                media_rng = np.random.default_rng(np.random.SeedSequence([int(mseed), 3]))
                background = D.make_background(distraction, split, media_rng, s["media_dir"],
                                               s["media_eval_dir"], s["num_frames"], s["pixel_noise_std"],
                                               IMAGE_SIZE)
            self.background = background

        from dm_control import suite

        self._dm = suite.load(self.spec_task.domain, self.spec_task.task,
                              task_kwargs={"random": self._task_random, "time_limit": float("inf")},
                              visualize_reward=False)
        self._physics, self._task, self._nsub = self._dm._physics, self._dm._task, self._dm._n_sub_steps
        # one rendered frame per agent step (gymnasium's check_env warns without it; video writers read it)
        self.metadata = {**type(self).metadata,
                         "render_fps": 1.0 / (self._dm.control_timestep() * self.action_repeat)}
        self._legacy_step = bool(self._physics.legacy_step)
        # one mj_step (then mj_step1 for the legacy step) unless the legacy step splits it (not with RK4)
        self._whole_mj_step = (not self._legacy_step
                               or self._physics.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4.value)
        aspec = self._dm.action_spec()
        self._a_low = aspec.minimum.astype(np.float64)
        self._a_scale = (aspec.maximum - aspec.minimum).astype(np.float64) / 2.0
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=aspec.shape, dtype=np.float32)
        self.action_space.seed(int(seed))    # action_space.sample() repeats with make(seed=...) too
        self.action_dim = int(aspec.shape[0])
        self.state_dim = int(sum(int(np.prod(v.shape)) for v in self._dm.observation_spec().values()))

        if obs == "state":
            pseed = seed if s["projection_seed"] is None else s["projection_seed"]
            self.state_distraction = D.StateDistraction(distraction, self.state_dim, s["noise_dim"], s["noise_std"],
                                                        s["noise_mean"], s["proj_std"], pseed)
            self.obs_shape = (self.state_distraction.obs_dim,)
            self.clean_shape = (self.state_dim,)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=self.obs_shape, dtype=np.float32)
            self._renderer = None
        else:
            self.state_distraction = None
            self.obs_shape = self.clean_shape = (3 * FRAME_STACK, IMAGE_SIZE, IMAGE_SIZE)
            self.observation_space = gym.spaces.Box(0, 255, shape=self.obs_shape, dtype=np.uint8)
            self._renderer = _Renderer(self._physics, self.spec_task.camera_id, IMAGE_SIZE, s["render_quality"],
                                        share=None if _share_renderer is None else _share_renderer._renderer)
        self.projection = None if self.state_distraction is None else self.state_distraction.projection
        self._t = 0
        self._needs_reset = True      # step() before the first reset() is an error
        self._closed = False
        self._stack = self._clean_stack = None

    # ------------------------------------------------------------------------------- internals
    @property
    def task(self) -> Task:
        return self.spec_task

    @property
    def has_ood(self) -> bool:
        return bool(self.background is not None and self.background.has_ood)

    def _state(self) -> np.ndarray:
        ob = self._task.get_observation(self._physics)
        return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in ob.values()])

    def _observe(self, first: bool):
        if self.obs_type == "state":
            clean = self._state()
            xi = None if self.state_distraction.kind == "none" else self.state_distraction.noise(self.noise_rng, ())
            return self.state_distraction.apply(clean, xi), clean.astype(np.float32)
        frame = self._renderer.render()
        bg = self.background.next(self.noise_rng if self.background.kind == "noise" else self.bg_rng)
        noisy = frame if bg is None else D.composite(frame, bg)
        if first:
            self._stack = np.concatenate([noisy] * FRAME_STACK)
            self._clean_stack = np.concatenate([frame] * FRAME_STACK)
        else:
            self._stack = np.concatenate([self._stack[3:], noisy])
            self._clean_stack = np.concatenate([self._clean_stack[3:], frame])
        return self._stack, self._clean_stack

    def _info(self, clean):
        info = {"clean_obs": clean}
        if isinstance(self.background, D.VideoBackground):
            info["bg_index"] = self.background.loc
        return info

    # --------------------------------------------------------------------------------- gym API
    def _check_open(self):
        if self._closed:   # a pixel env would fail at its first render; a state env must not run on silently
            raise RuntimeError("The env was closed; build a new env with make() / make_vector().")

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._check_open()
        if seed is not None and not is_int(seed, 0):
            raise ValueError(f"reset(seed=...) must be a non-negative integer (or None), got {seed!r}")
        seed = None if seed is None else int(seed)   # gymnasium refuses numpy integers
        super().reset(seed=seed)
        if seed is not None:
            self.reseed(seed)
        self._dm.reset()
        self._t = 0
        self._needs_reset = False
        if self.background is not None:
            self.background.reset(self.bg_rng)
        obs, clean = self._observe(first=True)
        return obs, self._info(clean)

    def step(self, action):
        reward, truncated, extra = self._physics_step(action)
        obs, clean = self._observe(first=False)
        info = self._info(clean)
        if extra:
            info.update(extra)
        return obs, reward, False, truncated, info

    def _physics_step(self, action):
        """Action repeat with the reward summed; returns (reward, truncated, extra_info or None)."""
        self._check_open()
        if self._needs_reset:
            raise RuntimeError("step() called before reset(); call reset() first.")
        if self._t >= self.max_steps:
            raise RuntimeError("Episode is over (truncated); call reset() before step().")
        a = np.asarray(action, dtype=np.float64)
        if a.size != self.action_dim:
            raise ValueError(f"action must have {self.action_dim} elements for {self.spec_task.name} "
                             f"(shape ({self.action_dim},), values in [-1, 1]), got shape {a.shape}")
        if np.isnan(a).any():
            # np.clip keeps NaN: MuJoCo would reject the control (mjWARN_BADCTRL) and the episode would just end
            raise ValueError(f"action contains NaN ({a.reshape(-1).tolist()}) for {self.spec_task.name}: the policy's "
                             "output is not a number (diverged weights?); pass finite values in [-1, 1]")
        a = np.clip(a.reshape(self.action_dim), -1.0, 1.0)
        a = self._a_low + (a + 1.0) * self._a_scale
        reward, error = 0.0, None
        ph, task = self._physics, self._task
        m, d = ph.model.ptr, ph.data.ptr
        warnings_now = d.warning.number  # a view: MuJoCo's counters of invalid-state warnings
        before = warnings_now.copy()
        try:
            for _ in range(self.action_repeat):
                task.before_step(a, ph)
                self._mj_step(m, d)
                if (warnings_now > before).any():  # where Physics.step raises, before this substep's reward
                    raise _physics_error(warnings_now > before)
                task.after_step(ph)
                reward += float(task.get_reward(ph) or 0.0)
            if (warnings_now > before).any():  # from task code, as Physics.check_invalid_state would
                raise _physics_error(warnings_now > before)
        except Exception as e:  # dm_control.rl.control.PhysicsError
            from dm_control.rl.control import PhysicsError

            if not isinstance(e, PhysicsError):
                raise
            error = e
            warnings.warn(f"MuJoCo physics error in {self.spec_task.name} (seed {self.seed_value}) at agent step "
                          f"{self._t}: {e}. The episode is truncated.", RuntimeWarning, stacklevel=3)
        self._t += 1
        if error is not None:
            self._t = self.max_steps
            return reward, True, {"physics_error": str(error)}
        return reward, self._t >= self.max_steps, None

    def _mj_step(self, m, d) -> None:
        """dm_control's ``Physics.step(n_sub_steps)`` on (model, data) (its legacy step: mj_step2 first, mj_step1
        last, so that observations see up-to-date positions), without its per-call Python: ~6 of ~20 us."""
        n = self._nsub
        if self._whole_mj_step:
            mujoco.mj_step(m, d, n)
        else:
            mujoco.mj_step2(m, d)
            if n > 1:
                mujoco.mj_step(m, d, n - 1)
        if self._legacy_step:
            mujoco.mj_step1(m, d)

    def render(self):
        if self._renderer is None:  # a state env: render on demand, in the standard look
            self._renderer = _Renderer(self._physics, self.spec_task.camera_id, IMAGE_SIZE, "standard")
        return self._renderer.render().transpose(1, 2, 0)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
        self._closed = True
        super().close()

    # ------------------------------------------------------------------------------ extensions
    def emit(self, clean_obs: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
        """(B, *clean_shape) clean observations -> (B, k, *obs_shape): same task state, fresh distraction."""
        k, rng = emit_args(k, rng)
        if self.obs_type == "state":
            return self.state_distraction.emit(clean_obs, k, rng)
        clean = np.asarray(clean_obs)
        if clean.ndim != 4 or clean.shape[1:] != self.clean_shape:
            raise ValueError(f"emit expects clean pixel stacks of shape (B, {', '.join(map(str, self.clean_shape))}) "
                             f"(info['clean_obs'] batched), got {clean.shape}")
        return emit_pixels(self.background, clean, k, rng)

    def reseed(self, seed: int) -> None:
        self.seed_value = int(seed)
        rs, n, b = _rngs(seed)
        self._task_random.set_state(rs.get_state())
        self.noise_rng.bit_generator.state = n.bit_generator.state
        self.bg_rng.bit_generator.state = b.bit_generator.state

    def get_state(self) -> dict:
        """Picklable snapshot of every RNG and the episode counters (restore at an episode boundary)."""
        return {"task_random": self._task_random.get_state(), "noise_rng": self.noise_rng.bit_generator.state,
                "bg_rng": self.bg_rng.bit_generator.state, "t": self._t,
                "background": None if self.background is None else self.background.get_state()}

    def set_state(self, state: dict) -> None:
        self._task_random.set_state(state["task_random"])
        self.noise_rng.bit_generator.state = state["noise_rng"]
        self.bg_rng.bit_generator.state = state["bg_rng"]
        self._t = int(state["t"])
        if self.background is not None:
            self.background.set_state(state["background"])


def emit_args(k, rng) -> tuple[int, np.random.Generator]:
    """Checked ``k`` (an integer >= 0) and ``rng`` (a Generator, or a seed for ``np.random.default_rng``)."""
    if not is_int(k, 0):
        raise ValueError(f"emit: k (positives per observation) must be an integer >= 0, got {k!r}")
    if not isinstance(rng, np.random.Generator):
        try:
            rng = np.random.default_rng(rng)
        except (TypeError, ValueError):
            raise TypeError(f"emit: rng must be a numpy Generator (np.random.default_rng(seed)) or a seed, got "
                            f"{rng!r}") from None
    return int(k), rng


def emit_pixels(background: D.Background, clean_obs: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Pixel positives: clean stacks (B, 3*S, H, W) -> (B, k, 3*S, H, W) with fresh backgrounds.

    Video: S consecutive frames of the bank at a random start; image: the run's image; noise: fresh noise.
    Foreground pixels (mask of each clean frame) are kept exactly. Vectorised over the batch; loops over k.
    """
    clean = np.asarray(clean_obs)
    if clean.ndim != 4 or clean.shape[1] % 3:
        raise ValueError(f"emit expects clean pixel stacks (B, 3*S, H, W), got {clean.shape}")
    b, c, h, w = clean.shape
    s = c // 3
    out = np.empty((b, int(k), c, h, w), np.uint8)
    frames = clean.reshape(b, s, 3, h, w)
    mask = D.background_mask(frames)[:, :, None]          # (B, S, 1, H, W), computed once
    for j in range(int(k)):
        bg = background.sample_stacks(b, 1, s, rng)
        if bg is None:
            out[:, j] = clean
            continue
        out[:, j] = np.where(mask, bg[:, 0], frames).reshape(b, c, h, w)
    return out


def make(task: str | Task, obs: str = "state", distraction: str = "none", seed: int = 0, split: str = "train",
         render_mode: str | None = "rgb_array", **settings) -> DistractingDMCEnv:
    """Build one distracting DMC env (see docs/envs.md for the settings)."""
    return DistractingDMCEnv(task, obs=obs, distraction=distraction, seed=seed, split=split,
                             render_mode=render_mode, **settings)
