"""Frame-once replay buffer with per-env streams and incremental, crash-safe segment checkpoints.

Design (decisions.md #15; fixes reference-facts.md §13.2 item 8 and §13.5)
-------------------------------------------------------------------------
* Each env ``i`` of the vector env owns a *frame stream*: every single frame it shows (the reset
  frame of an episode, then the newest frame of each ``next_obs``) is written exactly **once** into a
  ring ``frames[F, num_envs, *frame_shape]``. For pixels (``obs_shape=(9, 84, 84)``,
  ``frame_stack=3``) a frame is ``(3, 84, 84)`` uint8; for state (``frame_stack=1``) a frame is the
  whole float32 observation. One mechanism serves both.
* Each frame carries ``ep_pos = min(position in its episode, frame_stack - 1)``. The stack whose newest
  frame is ``g`` is rebuilt as frames ``g - min(frame_stack - 1 - j, ep_pos[g])`` for ``j = 0..k-1``
  (oldest first): at the start of an episode the reset frame is repeated, exactly as the env's frame
  stack does at reset, and frames of different envs or episodes never mix.
* A transition stores its action, its reward and the absolute index ``g`` of its observation's newest
  frame; its next observation is **always** frame ``g + 1`` of the same env stream. At truncation that
  frame is the final observation of the episode (the next episode starts with a fresh reset frame
  written by ``add(..., first=True)``), so next observations are correct across episode ends without
  any side table, and a newer next observation can never be paired with an older action.
* Validity is tracked by counters, not by slot arithmetic: a transition is valid iff its slot has not
  been reused *and* every frame it needs is still in the frame ring. The frame ring holds
  ``T + ceil(T / min_episode_len) + frame_stack + 1`` frames per env (``T = capacity // num_envs``), so
  with episodes of at least ``min_episode_len`` transitions the buffer holds ``capacity`` transitions;
  with shorter episodes the oldest transitions are evicted early (``len`` stays below capacity) but
  nothing is ever corrupted.
* All envs of the vector env step in lockstep and start episodes together (docs/architecture.md: all
  envs truncate together, the caller resets all of them), so ``first`` is one bool per vector step.

API
---
``add(obs, action, reward, next_obs, first=False)`` once per vector step, where ``obs`` is what the
agent acted on (``(N, *obs_shape)``), ``action`` ``(N, A)``, ``reward`` ``(N,)``, ``next_obs`` what
``venv.step`` returned. Pass ``first=True`` on the first step of every episode (``obs`` is then the
reset observation, for pixels the reset frame repeated ``frame_stack`` times); otherwise ``obs`` must
be the previous call's ``next_obs`` (checked cheaply on the newest frame when ``strict=True``).

Checkpoints: ``save(folder)`` rewrites only the ring segments written since the last save into that
folder, each as a *new versioned file* (temp file + fsync + ``os.replace``), then atomically replaces
``manifest.json`` (which names the valid version of every segment and holds the counters), and only
then deletes superseded files. A crash at any point before the manifest replace leaves the previous
manifest and every file it names intact, so the last good checkpoint always loads.
"""

from __future__ import annotations

import json
import math
import os
import re
import uuid
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ReplayBuffer"]


class ReplayCheckpointError(ValueError):
    """A replay checkpoint whose files cannot be read."""


_MANIFEST = "manifest.json"
_PREV_MANIFEST = "manifest.prev.json"  # the generation before: what a not-yet-replaced trainer state refers to
_FORMAT = 1
_SEG_RE = re.compile(r"^(frames|trans)-(\d{6})\.v(\d+)\.npz$")
_DEFAULT_SEGMENT_BYTES = 64 * 1024 * 1024


def _frame_geometry(obs_shape: tuple[int, ...], frame_stack: int) -> tuple[int, ...]:
    if frame_stack < 1:
        raise ValueError(f"frame_stack must be >= 1, got {frame_stack}")
    if frame_stack == 1:
        return tuple(obs_shape)
    if len(obs_shape) < 1 or obs_shape[0] % frame_stack != 0:
        raise ValueError(
            f"obs_shape {obs_shape}: the first (channel) axis must be a multiple of frame_stack="
            f"{frame_stack} (frames are stacked channel-first, oldest first)"
        )
    return (obs_shape[0] // frame_stack, *obs_shape[1:])


def _sizes(capacity: int, num_envs: int, frame_stack: int, min_episode_len: int) -> tuple[int, int]:
    """(transition rows T, frame rows F) per env stream."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if capacity < num_envs:
        raise ValueError(f"capacity ({capacity}) must be >= num_envs ({num_envs})")
    if min_episode_len < 1:
        raise ValueError(f"min_episode_len must be >= 1, got {min_episode_len}")
    t_rows = capacity // num_envs
    f_rows = t_rows + math.ceil(t_rows / min_episode_len) + frame_stack + 1
    return t_rows, f_rows


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _atomic_write(path: Path, write) -> None:
    """Write via ``write(fileobj)`` to a temp file in the same folder, fsync, then os.replace."""
    # not mkstemp: its files are 0600, which hid a lab's shared run folders; 0666 here minus the umask, as open()
    tmp = str(path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:12]}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class ReplayBuffer:
    """Uniform replay over per-env frame streams; each frame stored once (see module docstring).

    Args:
        capacity: maximum number of transitions (rounded down to a multiple of ``num_envs``).
        num_envs: number of parallel envs ``N`` whose steps are added together.
        obs_shape: shape of one (stacked) observation, e.g. ``(9, 84, 84)`` or ``(56,)``.
        action_dim: action size ``A``.
        frame_stack: frames per observation, stacked on axis 0 oldest first (3 for pixels, 1 for state).
        obs_dtype: storage / output dtype of observations (``np.uint8`` pixels, ``np.float32`` state).
        min_episode_len: shortest episode (in transitions) for which ``capacity`` transitions fit;
            shorter episodes only make the buffer evict its oldest transitions earlier.
        strict: check on each non-first ``add`` that ``obs`` continues the stream (newest frame equal
            to the previous ``next_obs``), and on ``first=True`` that the reset stack repeats one frame.
        segment_bytes: target size of one checkpoint segment file.
    """

    def __init__(
        self,
        capacity: int,
        num_envs: int,
        obs_shape: tuple[int, ...],
        action_dim: int,
        frame_stack: int = 1,
        obs_dtype: Any = np.float32,
        *,
        min_episode_len: int = 100,
        strict: bool = True,
        segment_bytes: int = _DEFAULT_SEGMENT_BYTES,
    ) -> None:
        self.capacity = int(capacity)
        self.num_envs = int(num_envs)
        self.obs_shape = tuple(int(s) for s in obs_shape)
        self.action_dim = int(action_dim)
        self.frame_stack = int(frame_stack)
        self.obs_dtype = np.dtype(obs_dtype)
        self.min_episode_len = int(min_episode_len)
        self.strict = bool(strict)
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}")
        self.frame_shape = _frame_geometry(self.obs_shape, self.frame_stack)
        self._T, self._F = _sizes(self.capacity, self.num_envs, self.frame_stack, self.min_episode_len)
        n = self.num_envs
        # np.empty: pages are only touched (committed) when written.
        self._frames = np.empty((self._F, n, *self.frame_shape), dtype=self.obs_dtype)
        self._ep_pos = np.zeros((self._F,), dtype=np.uint8)
        self._actions = np.empty((self._T, n, self.action_dim), dtype=np.float32)
        self._rewards = np.empty((self._T, n), dtype=np.float32)
        self._obs_frame = np.zeros((self._T,), dtype=np.int64)
        # segments (rows of each ring per checkpoint file)
        self._seg_f = max(1, int(segment_bytes) // max(1, self._frames[0].nbytes + 1))
        row_t = self._actions[0].nbytes + self._rewards[0].nbytes + 8
        self._seg_t = max(1, int(segment_bytes) // row_t)
        self._nseg_f = math.ceil(self._F / self._seg_f)
        self._nseg_t = math.ceil(self._T / self._seg_t)
        self._dirty_f = np.zeros(self._nseg_f, dtype=bool)
        self._dirty_t = np.zeros(self._nseg_t, dtype=bool)
        self._written_f = np.zeros(self._nseg_f, dtype=bool)
        self._written_t = np.zeros(self._nseg_t, dtype=bool)
        # counters (absolute, monotone)
        self._t_count = 0  # transitions ever added (per env)
        self._f_count = 0  # frames ever written (per env)
        self._lo = 0  # oldest valid transition (absolute)
        self._in_episode = False
        # checkpoint bookkeeping
        self._ckpt_folder: str | None = None
        self._ckpt_token: str | None = None
        self._save_id = 0
        self._seg_versions: dict[str, dict[int, int]] = {"frames": {}, "trans": {}}
        self._pinned: list | None = None
        self._pinned_i = 0

    # ------------------------------------------------------------------ sizes
    @staticmethod
    def nbytes_for(
        capacity: int,
        num_envs: int,
        obs_shape: tuple[int, ...],
        action_dim: int,
        frame_stack: int = 1,
        obs_dtype: Any = np.float32,
        *,
        min_episode_len: int = 100,
    ) -> int:
        """Bytes the storage arrays of such a buffer occupy once full (nothing is allocated)."""
        frame_shape = _frame_geometry(tuple(obs_shape), frame_stack)
        t_rows, f_rows = _sizes(capacity, num_envs, frame_stack, min_episode_len)
        frame_bytes = int(np.prod(frame_shape)) * np.dtype(obs_dtype).itemsize
        return int(
            f_rows * num_envs * frame_bytes  # frames
            + f_rows * 1  # ep_pos
            + t_rows * num_envs * action_dim * 4  # actions
            + t_rows * num_envs * 4  # rewards
            + t_rows * 8  # obs_frame
        )

    @property
    def nbytes(self) -> int:
        return int(
            self._frames.nbytes
            + self._ep_pos.nbytes
            + self._actions.nbytes
            + self._rewards.nbytes
            + self._obs_frame.nbytes
        )

    def __len__(self) -> int:
        return (self._t_count - self._valid_lo()) * self.num_envs

    def _valid_lo(self) -> int:
        return max(self._lo, self._t_count - self._T)

    # ------------------------------------------------------------------ add
    def _newest(self, obs: np.ndarray) -> np.ndarray:
        if self.frame_stack == 1:
            return obs
        c = self.frame_shape[0]
        return obs[:, -c:]

    def _check_obs(self, name: str, x: Any) -> np.ndarray:
        x = np.asarray(x)
        expected = (self.num_envs, *self.obs_shape)
        if x.shape != expected:
            raise ValueError(f"{name} has shape {x.shape}, expected {expected} (num_envs, *obs_shape)")
        return x

    def _stack_start(self, t_abs: int) -> int:
        g = int(self._obs_frame[t_abs % self._T])
        return g - min(self.frame_stack - 1, int(self._ep_pos[g % self._F]))

    def _write_frame(self, frame: np.ndarray, ep_pos: int) -> None:
        g = self._f_count
        overwritten = g - self._F  # absolute frame lost by this write (if >= 0)
        self._lo = max(self._lo, self._t_count - self._T)  # slots older than T are reused anyway
        if overwritten >= 0:
            while self._lo < self._t_count and self._stack_start(self._lo) <= overwritten:
                self._lo += 1
        slot = g % self._F
        self._frames[slot] = frame
        self._ep_pos[slot] = ep_pos
        seg = slot // self._seg_f
        self._dirty_f[seg] = True
        self._written_f[seg] = True
        self._f_count = g + 1

    def add(self, obs: Any, action: Any, reward: Any, next_obs: Any, first: bool = False) -> None:
        """Add one vector step (``N`` transitions). ``first=True`` on the first step of each episode."""
        obs = self._check_obs("obs", obs)
        next_obs = self._check_obs("next_obs", next_obs)
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.num_envs, self.action_dim):
            raise ValueError(f"action has shape {action.shape}, expected {(self.num_envs, self.action_dim)}")
        reward = np.asarray(reward, dtype=np.float32).reshape(-1)
        if reward.shape != (self.num_envs,):
            raise ValueError(f"reward has shape {reward.shape}, expected ({self.num_envs},)")
        k = self.frame_stack
        if first:
            newest = self._newest(obs)
            if self.strict and k > 1:
                c = self.frame_shape[0]
                for j in range(k - 1):
                    if not np.array_equal(obs[:, j * c : (j + 1) * c], newest):
                        raise ValueError(
                            "first=True but obs is not one reset frame repeated frame_stack times; "
                            "pass the observation returned by venv.reset()"
                        )
            self._write_frame(newest, 0)
            self._in_episode = True
        else:
            if not self._in_episode:
                raise ValueError("the first add() of a buffer (or after an episode start) needs first=True")
            if self.strict:
                last = self._frames[(self._f_count - 1) % self._F]
                if not np.array_equal(self._newest(obs), last):
                    raise ValueError(
                        "obs does not continue the stream: it must equal the previous add()'s next_obs; "
                        "pass first=True when a new episode starts (after venv.reset())"
                    )
        g_obs = self._f_count - 1
        t = self._t_count
        self._lo = max(self._lo, t + 1 - self._T)  # slot t % T is about to be reused
        row = t % self._T
        self._actions[row] = action
        self._rewards[row] = reward
        self._obs_frame[row] = g_obs
        seg = row // self._seg_t
        self._dirty_t[seg] = True
        self._written_t[seg] = True
        self._t_count = t + 1
        ep_next = min(int(self._ep_pos[g_obs % self._F]) + 1, k - 1)
        self._write_frame(self._newest(next_obs), ep_next)

    # ------------------------------------------------------------------ sample
    def _gather_stack(self, g: np.ndarray, env: np.ndarray, out: np.ndarray) -> None:
        # One np.take over the flattened ring: row (slot * N + env) of a (F*N, frame_size) view, with a
        # (B, k) index array, lands directly in the (B, k * C, ...) output (no temporaries).
        k, n = self.frame_stack, self.num_envs
        flat = self._frames.reshape(self._F * n, -1)
        b = g.shape[0]
        if k == 1:
            idx = (g % self._F) * n + env
        else:
            ep = self._ep_pos[g % self._F].astype(np.int64)
            back = np.minimum(np.arange(k - 1, -1, -1)[None, :], ep[:, None])  # (B, k), oldest first
            idx = ((g[:, None] - back) % self._F) * n + env[:, None]
        # mode="clip" (indices are always in range) lets numpy write into out without buffering
        np.take(flat, idx.reshape(b, -1), axis=0, out=out.reshape(b, k, -1), mode="clip")

    def gather(self, t_abs: np.ndarray, env: np.ndarray, out: dict | None = None) -> dict[str, np.ndarray]:
        """Transitions by absolute index ``t_abs`` (as counted by ``add``) and env index (vectorised)."""
        t_abs = np.asarray(t_abs, dtype=np.int64)
        env = np.asarray(env, dtype=np.int64)
        lo = self._valid_lo()
        if t_abs.size and (t_abs.min() < lo or t_abs.max() >= self._t_count):
            raise IndexError(f"transition indices must lie in the valid range [{lo}, {self._t_count})")
        if env.shape != t_abs.shape or (env.size and (env.min() < 0 or env.max() >= self.num_envs)):
            raise IndexError(f"env indices must match t_abs in shape and lie in [0, {self.num_envs})")
        b = t_abs.shape[0]
        if out is None:
            out = {
                "obs": np.empty((b, *self.obs_shape), dtype=self.obs_dtype),
                "action": np.empty((b, self.action_dim), dtype=np.float32),
                "reward": np.empty((b,), dtype=np.float32),
                "next_obs": np.empty((b, *self.obs_shape), dtype=self.obs_dtype),
            }
        elif not all(out[key].flags.c_contiguous for key in ("obs", "next_obs")):
            raise ValueError("out['obs'] and out['next_obs'] must be C-contiguous arrays")
        rows = t_abs % self._T
        g = self._obs_frame[rows]
        self._gather_stack(g, env, out["obs"])
        self._gather_stack(g + 1, env, out["next_obs"])
        out["action"][...] = self._actions[rows, env]
        out["reward"][...] = self._rewards[rows, env]
        return out

    def _draw(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        n = len(self)
        if n == 0:
            raise ValueError("cannot sample from an empty replay buffer; add transitions first")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not isinstance(rng, np.random.Generator):   # an int seed would give the same batch at every call
            raise TypeError(f"rng must be a numpy.random.Generator kept across calls (e.g. "
                            f"rng = np.random.default_rng(0), once), got {type(rng).__name__}")
        u = rng.integers(0, n, size=batch_size)
        return self._valid_lo() + u // self.num_envs, u % self.num_envs

    def sample(
        self, batch_size: int, rng: np.random.Generator, return_indices: bool = False
    ) -> dict[str, np.ndarray]:
        """Uniform sample with replacement: dict(obs, action, reward, next_obs) of numpy arrays.

        With ``return_indices`` the dict also holds ``index`` (absolute transition) and ``env``.
        """
        t_abs, env = self._draw(batch_size, rng)
        out = self.gather(t_abs, env)
        if return_indices:
            out["index"], out["env"] = t_abs, env
        return out

    def sample_torch(self, batch_size: int, rng: np.random.Generator, device: Any = "cpu") -> dict:
        """Like :meth:`sample` but returns torch tensors on ``device``.

        On CUDA the batch is gathered straight into pinned host memory (two alternating buffers, each
        reused only after its previous copy finished) and copied with ``non_blocking=True``.
        """
        import torch

        device = torch.device(device)
        t_abs, env = self._draw(batch_size, rng)
        if device.type != "cuda":
            return {k: torch.from_numpy(v) for k, v in self.gather(t_abs, env).items()}
        if self._pinned is None or self._pinned[0][0]["obs"].shape[0] != batch_size:
            self._pinned = []
            for _ in range(2):
                host = {
                    "obs": torch.empty((batch_size, *self.obs_shape), dtype=_torch_dtype(self.obs_dtype)),
                    "action": torch.empty((batch_size, self.action_dim), dtype=torch.float32),
                    "reward": torch.empty((batch_size,), dtype=torch.float32),
                    "next_obs": torch.empty(
                        (batch_size, *self.obs_shape), dtype=_torch_dtype(self.obs_dtype)
                    ),
                }
                host = {k: v.pin_memory() for k, v in host.items()}
                self._pinned.append((host, None))
        host, event = self._pinned[self._pinned_i]
        if event is not None:
            event.synchronize()
        self.gather(t_abs, env, out={k: v.numpy() for k, v in host.items()})
        res = {k: v.to(device, non_blocking=True) for k, v in host.items()}
        ev = torch.cuda.Event()
        ev.record()
        self._pinned[self._pinned_i] = (host, ev)
        self._pinned_i ^= 1
        return res

    # ------------------------------------------------------------------ checkpoint
    def _config(self) -> dict[str, Any]:
        return {
            "capacity": self.capacity,
            "num_envs": self.num_envs,
            "obs_shape": list(self.obs_shape),
            "action_dim": self.action_dim,
            "frame_stack": self.frame_stack,
            "obs_dtype": self.obs_dtype.str,
            "min_episode_len": self.min_episode_len,
            "frame_rows": self._F,
            "transition_rows": self._T,
        }

    def state_dict(self) -> dict[str, Any]:
        """Counters (JSON-serialisable); the manifest of a checkpoint stores them."""
        return {
            "t_count": self._t_count,
            "f_count": self._f_count,
            "lo": self._lo,
            "in_episode": self._in_episode,
            "len": len(self),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._t_count = int(state["t_count"])
        self._f_count = int(state["f_count"])
        self._lo = int(state["lo"])
        self._in_episode = bool(state["in_episode"])

    def _seg_rows(self, kind: str, seg: int, rows: int | None = None) -> slice:
        n, total = (self._seg_f, self._F) if kind == "frames" else (self._seg_t, self._T)
        n = n if rows is None else rows
        return slice(seg * n, min((seg + 1) * n, total))

    def _write_segment(self, folder: Path, kind: str, seg: int, version: int) -> None:
        sl = self._seg_rows(kind, seg)
        if kind == "frames":
            arrays = {"frames": self._frames[sl], "ep_pos": self._ep_pos[sl]}
        else:
            arrays = {
                "actions": self._actions[sl],
                "rewards": self._rewards[sl],
                "obs_frame": self._obs_frame[sl],
            }
        path = folder / _seg_name(kind, seg, version)
        _atomic_write(path, lambda f: np.savez(f, **arrays))

    def save(self, folder: str | os.PathLike) -> int:
        """Incremental, crash-safe save into ``folder``; returns the number of segment files written.

        Only segments changed since this buffer's last save to (or load from) the same folder are
        written; any other folder (or one whose manifest another writer replaced) gets a full write.
        """
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        key = str(folder.resolve())
        manifest_path = folder / _MANIFEST
        old = _read_manifest_or_none(manifest_path)
        incremental = self._ckpt_folder == key and old is not None and old.get("token") == self._ckpt_token
        if incremental:
            versions = {k: dict(v) for k, v in self._seg_versions.items()}
            todo_f = np.flatnonzero(self._dirty_f & self._written_f)
            todo_t = np.flatnonzero(self._dirty_t & self._written_t)
            save_id = self._save_id + 1
        else:
            versions = {"frames": {}, "trans": {}}
            todo_f = np.flatnonzero(self._written_f)
            todo_t = np.flatnonzero(self._written_t)
            save_id = max(self._save_id, int(old["save_id"]) if old else 0) + 1
        written = 0
        for kind, todo in (("frames", todo_f), ("trans", todo_t)):
            for seg in todo.tolist():
                self._write_segment(folder, kind, seg, save_id)
                versions[kind][seg] = save_id
                written += 1
        token = uuid.uuid4().hex
        manifest = {
            "format": _FORMAT,
            "save_id": save_id,
            "token": token,
            "config": self._config(),
            "segment_rows": {"frames": self._seg_f, "trans": self._seg_t},
            "state": self.state_dict(),
            "segments": {k: {str(s): v for s, v in sorted(d.items())} for k, d in versions.items()},
        }
        _fsync_dir(folder)
        # The trainer state that refers to the old generation is replaced only after this save returns: keep
        # that generation (its manifest and segment files) until the next save, so that a kill in between, or
        # a fallback to state.prev.pt, finds the exact buffer it refers to (load(save_id=...)).
        if old is not None:
            _write_manifest(folder / _PREV_MANIFEST, old)
        _write_manifest(manifest_path, manifest)
        _fsync_dir(folder)
        self._remove_unreferenced(folder, [versions, _versions_of(old)])
        self._dirty_f[:] = False
        self._dirty_t[:] = False
        self._ckpt_folder, self._ckpt_token = key, token
        self._save_id = save_id
        self._seg_versions = versions
        return written

    @staticmethod
    def checkpoint_bytes(folder: str | os.PathLike) -> int:
        """Bytes of the segment files the current manifest of ``folder`` uses (not the kept generation before)."""
        folder = Path(folder)
        manifest = _read_manifest_or_none(folder / _MANIFEST)
        total = 0
        for kind, segs in _versions_of(manifest).items():
            for seg, ver in segs.items():
                try:
                    total += (folder / _seg_name(kind, seg, ver)).stat().st_size
                except OSError:
                    pass
        return total

    @property
    def save_id(self) -> int:
        """The generation of the last :meth:`save` / :meth:`load` (record it with the state that goes with it)."""
        return self._save_id

    @staticmethod
    def _remove_unreferenced(folder: Path, keep: list[dict]) -> None:
        """Delete segment files that none of the ``keep`` generations ({kind: {seg: version}}) uses, and temps."""
        for p in folder.iterdir():
            m = _SEG_RE.match(p.name)
            if m and not any(k.get(m.group(1), {}).get(int(m.group(2))) == int(m.group(3)) for k in keep):
                p.unlink(missing_ok=True)
            elif p.name.startswith(".") and p.name.endswith(".tmp"):
                p.unlink(missing_ok=True)

    def load(self, folder: str | os.PathLike, save_id: int | None = None) -> None:
        """Restore contents and counters from ``folder`` (written by :meth:`save`) into this buffer.

        ``save_id``: the generation to restore (the one recorded with the trainer state). When the folder is one
        save ahead (a kill between the replay save and the state save, or a fallback to the state before), the
        kept previous generation is restored and made current again; if it is not there, the newest one is
        loaded (the caller then rewinds the counters, losing the overwritten transitions)."""
        folder = Path(folder)
        manifest = _read_manifest_or_none(folder / _MANIFEST)
        rolled_back = False
        if save_id is not None and (manifest is None or int(manifest.get("save_id", -1)) != int(save_id)):
            prev = _read_manifest_or_none(folder / _PREV_MANIFEST)
            if prev is not None and int(prev.get("save_id", -1)) == int(save_id):
                manifest, rolled_back = prev, True
        if manifest is None:
            raise ReplayCheckpointError(f"no readable replay checkpoint manifest in {folder}: the replay buffer of "
                                        "this checkpoint is lost. Restore the checkpoint folder from a copy, or "
                                        "move the run folder away and start over")
        if manifest.get("format") != _FORMAT:
            raise ValueError(f"unsupported replay checkpoint format {manifest.get('format')} in {folder}")
        if manifest["config"] != self._config():
            raise ValueError(
                f"replay checkpoint in {folder} was written by a buffer with config {manifest['config']}, "
                f"this buffer has {self._config()}; construct the buffer with the same arguments"
            )
        rows = manifest["segment_rows"]
        same_segments = rows == {"frames": self._seg_f, "trans": self._seg_t}
        self._written_f[:] = False
        self._written_t[:] = False
        versions: dict[str, dict[int, int]] = {"frames": {}, "trans": {}}
        for kind, segs in manifest["segments"].items():
            for seg_s, ver in segs.items():
                seg = int(seg_s)
                sl = self._seg_rows(kind, seg, rows[kind])
                own = np.arange(sl.start, sl.stop) // (self._seg_f if kind == "frames" else self._seg_t)
                path = folder / _seg_name(kind, seg, ver)
                try:
                    with np.load(path) as z:
                        if kind == "frames":
                            self._frames[sl] = z["frames"]
                            self._ep_pos[sl] = z["ep_pos"]
                            self._written_f[own] = True
                        else:
                            self._actions[sl] = z["actions"]
                            self._rewards[sl] = z["rewards"]
                            self._obs_frame[sl] = z["obs_frame"]
                            self._written_t[own] = True
                except Exception as e:  # noqa: BLE001 - missing, truncated, not a zip, wrong arrays
                    raise ReplayCheckpointError(
                        f"replay segment {path} cannot be read ({type(e).__name__}: {e}); the replay buffer of "
                        "this checkpoint is lost. Restore the checkpoint folder from a copy, or move the run "
                        "folder away and start over") from e
                versions[kind][seg] = int(ver)
        self.load_state_dict(manifest["state"])
        self._dirty_f[:] = False
        self._dirty_t[:] = False
        # a different segmentation (other segment_bytes) cannot be updated in place: next save is full
        self._ckpt_folder = str(folder.resolve()) if same_segments else None
        self._ckpt_token = manifest["token"]
        self._save_id = int(manifest["save_id"])
        self._seg_versions = versions
        if rolled_back:  # the newer generation belongs to no trainer state: drop it, so saves build on this one
            _write_manifest(folder / _MANIFEST, manifest)
            _fsync_dir(folder)
            self._remove_unreferenced(folder, [versions])

    @classmethod
    def from_checkpoint(cls, folder: str | os.PathLike, **kwargs: Any) -> "ReplayBuffer":
        """Build a buffer with the config recorded in ``folder`` and load it."""
        manifest = _read_manifest_or_none(Path(folder) / _MANIFEST)
        if manifest is None:
            raise FileNotFoundError(f"no replay checkpoint manifest in {folder}")
        c = manifest["config"]
        buf = cls(
            c["capacity"], c["num_envs"], tuple(c["obs_shape"]), c["action_dim"], c["frame_stack"],
            np.dtype(c["obs_dtype"]), min_episode_len=c["min_episode_len"], **kwargs,
        )
        buf.load(folder)
        return buf


def _seg_name(kind: str, seg: int, version: int) -> str:
    return f"{kind}-{seg:06d}.v{version}.npz"  # matched by _SEG_RE


def _write_manifest(path: Path, manifest: dict) -> None:
    _atomic_write(path, lambda f: f.write(json.dumps(manifest, indent=1).encode()))


def _versions_of(manifest: dict | None) -> dict[str, dict[int, int]]:
    if not manifest:
        return {}
    return {k: {int(seg): int(v) for seg, v in d.items()} for k, d in manifest.get("segments", {}).items()}


def _read_manifest_or_none(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):  # missing, or not JSON (a truncated copy): no usable manifest
        return None


def _torch_dtype(dtype: np.dtype):
    import torch

    return torch.from_numpy(np.empty(0, dtype=dtype)).dtype
