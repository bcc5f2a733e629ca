"""ReplayBuffer: stack rebuild vs a synthetic frame-stacked env stream, episode ends, wrap-around,
eviction, sampling, memory formula, and incremental crash-safe checkpoints."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from metricrl.training.replay import ReplayBuffer


def _frame_for(uid: int, frame_shape, dtype) -> np.ndarray:
    """A frame whose bytes encode ``uid`` (unique per env, episode and step)."""
    nbytes = int(np.prod(frame_shape)) * np.dtype(dtype).itemsize
    raw = np.zeros(nbytes, dtype=np.uint8)
    code = np.frombuffer(np.int64(uid).tobytes(), dtype=np.uint8)
    raw[: min(8, nbytes)] = code[: min(8, nbytes)]
    raw[-1] = uid % 251  # something non-zero at the end too
    if np.dtype(dtype) == np.uint8:
        return raw.reshape(frame_shape)
    return (np.arange(int(np.prod(frame_shape)), dtype=np.float64) * 0.001 + uid).astype(dtype).reshape(
        frame_shape
    )


class StackedStream:
    """Fake vector env: N envs, each frame unique; frame stack of k (reset frame repeated k times)."""

    def __init__(self, num_envs, frame_shape, k, episode_len, dtype=np.uint8, action_dim=2):
        self.n, self.frame_shape, self.k, self.T, self.dtype = num_envs, frame_shape, k, episode_len, dtype
        self.action_dim = action_dim
        self.uid = 0
        self.stacks = None

    def _frames(self):
        out = []
        for _ in range(self.n):
            out.append(_frame_for(self.uid, self.frame_shape, self.dtype))
            self.uid += 1
        return out

    def _obs(self):
        return np.stack([np.concatenate(list(d), axis=0) for d in self.stacks])

    def reset(self):
        self.t = 0
        self.stacks = [deque([f] * self.k, maxlen=self.k) for f in self._frames()]
        return self._obs()

    def step(self):
        self.t += 1
        for d, f in zip(self.stacks, self._frames()):
            d.append(f)
        return self._obs(), self.t >= self.T


def run_stream(buf, env, num_steps, rng, record=None, check_every=None):
    """Drive ``buf`` with ``env`` for ``num_steps`` vector steps; record every transition."""
    obs, first, t_abs = None, True, buf.state_dict()["t_count"]
    for step in range(num_steps):
        if first:
            obs = env.reset()
        action = rng.standard_normal((env.n, env.action_dim)).astype(np.float32)
        reward = rng.standard_normal(env.n).astype(np.float32)
        next_obs, trunc = env.step()
        buf.add(obs, action, reward, next_obs, first=first)
        if record is not None:
            for i in range(env.n):
                record[(t_abs, i)] = (obs[i].copy(), action[i], reward[i], next_obs[i].copy())
        t_abs += 1
        obs, first = next_obs, trunc
        if check_every and step % check_every == 0:
            check_all_valid(buf, record)
    return t_abs


def check_all_valid(buf, record):
    st = buf.state_dict()
    lo = st["t_count"] - st["len"] // buf.num_envs
    ts = np.repeat(np.arange(lo, st["t_count"]), buf.num_envs)
    envs = np.tile(np.arange(buf.num_envs), st["t_count"] - lo)
    got = buf.gather(ts, envs)
    for j, (t, i) in enumerate(zip(ts.tolist(), envs.tolist())):
        o, a, r, no = record[(t, i)]
        np.testing.assert_array_equal(got["obs"][j], o)
        np.testing.assert_array_equal(got["next_obs"][j], no)
        np.testing.assert_array_equal(got["action"][j], a)
        assert got["reward"][j] == r


@pytest.mark.parametrize("episode_len", [1, 2, 7, 13])
def test_pixel_stacks_equal_env_stream_across_episodes_wrap_and_eviction(episode_len):
    rng = np.random.default_rng(0)
    env = StackedStream(3, (3, 2, 2), 3, episode_len)
    # T = 20 transitions per env; min_episode_len=5 -> shorter episodes force frame evictions
    buf = ReplayBuffer(60, 3, (9, 2, 2), 2, frame_stack=3, obs_dtype=np.uint8, min_episode_len=5)
    record = {}
    run_stream(buf, env, 137, rng, record, check_every=3)
    check_all_valid(buf, record)
    assert 0 < len(buf) <= 60
    if episode_len >= 5:
        assert len(buf) == 60  # the frame ring is large enough: a full buffer


def test_state_stream_frame_stack_1():
    rng = np.random.default_rng(1)
    env = StackedStream(4, (5,), 1, 6, dtype=np.float32, action_dim=3)
    buf = ReplayBuffer(40, 4, (5,), 3, frame_stack=1, obs_dtype=np.float32, min_episode_len=6)
    record = {}
    run_stream(buf, env, 53, rng, record, check_every=5)
    check_all_valid(buf, record)
    assert len(buf) == 40


def test_next_obs_at_truncation_is_final_obs_not_reset():
    env = StackedStream(2, (3, 1, 1), 3, 4)
    buf = ReplayBuffer(100, 2, (9, 1, 1), 2, frame_stack=3, obs_dtype=np.uint8)
    rng = np.random.default_rng(0)
    record = {}
    run_stream(buf, env, 8, rng, record)  # two full episodes of 4
    last_of_ep0 = buf.gather(np.array([3, 3]), np.array([0, 1]))
    first_of_ep1 = buf.gather(np.array([4, 4]), np.array([0, 1]))
    for i in range(2):
        np.testing.assert_array_equal(last_of_ep0["next_obs"][i], record[(3, i)][3])
        # the next episode starts from a reset stack: one frame repeated, and not ep0's final frame
        o = first_of_ep1["obs"][i]
        np.testing.assert_array_equal(o[0:3], o[6:9])
        assert not np.array_equal(o, last_of_ep0["next_obs"][i])


def test_sample_shapes_determinism_and_indices():
    rng = np.random.default_rng(0)
    env = StackedStream(3, (3, 2, 2), 3, 5)
    buf = ReplayBuffer(30, 3, (9, 2, 2), 2, frame_stack=3, obs_dtype=np.uint8, min_episode_len=5)
    record = {}
    run_stream(buf, env, 40, rng, record)
    b1 = buf.sample(64, np.random.default_rng(7), return_indices=True)
    b2 = buf.sample(64, np.random.default_rng(7), return_indices=True)
    assert b1["obs"].shape == (64, 9, 2, 2) and b1["obs"].dtype == np.uint8
    assert b1["action"].shape == (64, 2) and b1["reward"].shape == (64,)
    for k in b1:
        np.testing.assert_array_equal(b1[k], b2[k])
    for j in range(64):
        o, a, r, no = record[(int(b1["index"][j]), int(b1["env"][j]))]
        np.testing.assert_array_equal(b1["obs"][j], o)
        np.testing.assert_array_equal(b1["next_obs"][j], no)
    # uniform over the 30 valid (t, env) pairs
    big = buf.sample(30000, np.random.default_rng(1), return_indices=True)
    ids = (big["index"] - big["index"].min()) * 3 + big["env"]
    counts = np.bincount(ids, minlength=30)
    assert counts.size == 30 and counts.min() > 800 and counts.max() < 1200

    # an int (or None) was an AttributeError deep in the draw; a fresh seed per call would repeat the batch
    for bad in (7, None):
        with pytest.raises(TypeError, match="rng must be a numpy.random.Generator kept across calls"):
            buf.sample(4, bad)
        with pytest.raises(TypeError, match="rng must be a numpy.random.Generator"):
            buf.sample_torch(4, bad)


def test_sample_torch_cpu():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    env = StackedStream(2, (3, 2, 2), 3, 5)
    buf = ReplayBuffer(20, 2, (9, 2, 2), 2, frame_stack=3, obs_dtype=np.uint8)
    run_stream(buf, env, 10, rng)
    t = buf.sample_torch(8, np.random.default_rng(3), "cpu")
    n = buf.sample(8, np.random.default_rng(3))
    assert t["obs"].dtype == torch.uint8
    for k in n:
        np.testing.assert_array_equal(t[k].numpy(), n[k])


def test_errors():
    buf = ReplayBuffer(20, 2, (9, 2, 2), 2, frame_stack=3, obs_dtype=np.uint8)
    env = StackedStream(2, (3, 2, 2), 3, 5)
    o = env.reset()
    no, _ = env.step()
    a, r = np.zeros((2, 2)), np.zeros(2)
    with pytest.raises(ValueError, match="first=True"):
        buf.add(o, a, r, no)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="reset frame"):
        buf.add(no, a, r, no, first=True)  # not a reset stack
    buf.add(o, a, r, no, first=True)
    with pytest.raises(ValueError, match="continue"):
        buf.add(o, a, r, no)  # obs is not the previous next_obs
    with pytest.raises(ValueError, match="shape"):
        buf.add(no[:1], a, r, no)
    with pytest.raises(ValueError, match="multiple of frame_stack"):
        ReplayBuffer(20, 2, (8, 2, 2), 2, frame_stack=3)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(1, 2, (4,), 2)


def test_memory_formula():
    for args, kw in [
        ((100, 10, (9, 84, 84), 6, 3, np.uint8), {}),
        ((37, 3, (5,), 2, 1, np.float32), {"min_episode_len": 4}),
    ]:
        buf = ReplayBuffer(*args, **kw)
        assert ReplayBuffer.nbytes_for(*args, **kw) == buf.nbytes
    one_million_pixels = ReplayBuffer.nbytes_for(1_000_000, 10, (9, 84, 84), 6, 3, np.uint8)
    assert one_million_pixels <= 22e9, one_million_pixels  # reference: 63.5 GB
    per_transition = one_million_pixels / 1e6
    assert 3 * 84 * 84 <= per_transition < 1.02 * 3 * 84 * 84 + 64


# ---------------------------------------------------------------- checkpoints
def _filled(tmp_segment_bytes=512, steps=25, seed=0):
    rng = np.random.default_rng(seed)
    env = StackedStream(3, (3, 4, 4), 3, 6)
    buf = ReplayBuffer(
        90, 3, (12 - 3, 4, 4), 2, frame_stack=3, obs_dtype=np.uint8, min_episode_len=6,
        segment_bytes=tmp_segment_bytes,
    )
    record = {}
    run_stream(buf, env, steps, rng, record)
    return buf, env, rng, record


def _same(a, b, n=256):
    assert a.state_dict() == b.state_dict()
    x, y = a.sample(n, np.random.default_rng(5)), b.sample(n, np.random.default_rng(5))
    for k in x:
        np.testing.assert_array_equal(x[k], y[k])


def test_incremental_save_load(tmp_path):
    buf, env, rng, record = _filled()
    n_first = buf.save(tmp_path)
    assert n_first > 4
    files_before = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")}
    run_stream(buf, env, 3, rng)  # a few more vector steps (a new episode)
    dirty = int((buf._dirty_f & buf._written_f).sum() + (buf._dirty_t & buf._written_t).sum())
    n_second = buf.save(tmp_path)
    assert n_second == dirty and 0 < n_second < n_first
    files_after = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.npz")}
    kept = set(files_before) & set(files_after)
    assert len(kept) == len(files_after) - n_second  # untouched segments were not rewritten
    assert all(files_before[f] == files_after[f] for f in kept)
    assert buf.save(tmp_path) == 0  # nothing changed since
    fresh = ReplayBuffer(90, 3, (9, 4, 4), 2, frame_stack=3, obs_dtype=np.uint8, min_episode_len=6,
                         segment_bytes=512)
    fresh.load(tmp_path)
    _same(buf, fresh)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["state"] == buf.state_dict()
    # a loaded buffer keeps saving incrementally into the same folder, and a new folder gets everything
    assert fresh.save(tmp_path) == 0
    assert fresh.save(tmp_path / "other") == int(fresh._written_f.sum() + fresh._written_t.sum()) >= n_first
    _same(buf, ReplayBuffer.from_checkpoint(tmp_path / "other", segment_bytes=512))
    _same(buf, ReplayBuffer.from_checkpoint(tmp_path))  # other segmentation: still loads


def test_the_generation_before_is_kept_until_the_next_save_and_load_can_roll_back_to_it(tmp_path):
    """A trainer state records the replay save_id it goes with; a newer replay save (the state that goes with
    it never written) must not cost the older one."""
    new = lambda: ReplayBuffer(90, 3, (9, 4, 4), 2, frame_stack=3, obs_dtype=np.uint8,  # noqa: E731
                               min_episode_len=6, segment_bytes=512)
    buf, env, rng, _ = _filled(steps=40)  # 40 vector steps > 30 slots per env: the ring has wrapped
    buf.save(tmp_path)
    first = buf.save_id
    snapshot = new()
    snapshot.load(tmp_path)
    run_stream(buf, env, 12, rng)  # overwrites slots the first generation still holds
    buf.save(tmp_path)
    assert buf.save_id == first + 1
    assert json.loads((tmp_path / "manifest.prev.json").read_text())["save_id"] == first

    newest = new()
    newest.load(tmp_path, save_id=first + 1)
    _same(buf, newest)
    back = new()
    back.load(tmp_path, save_id=first)  # the state on disk is the older one: restore exactly that
    _same(snapshot, back)
    assert json.loads((tmp_path / "manifest.json").read_text())["save_id"] == first  # made current again
    again = new()
    again.load(tmp_path)
    _same(snapshot, again)  # the newer generation's files are gone, the older one is complete
    # saving on from the rolled-back buffer is incremental and loads back exactly
    run_stream(back, env, 2, rng)
    back.save(tmp_path)
    last = new()
    last.load(tmp_path, save_id=back.save_id)
    _same(back, last)
    # a generation that is not kept: the newest one is loaded (the trainer rewinds its counters)
    other = new()
    other.load(tmp_path, save_id=first - 5)
    _same(back, other)


def test_load_rejects_other_config(tmp_path):
    buf, *_ = _filled()
    buf.save(tmp_path)
    with pytest.raises(ValueError, match="config"):
        ReplayBuffer(90, 3, (9, 4, 4), 3, frame_stack=3, obs_dtype=np.uint8, min_episode_len=6).load(tmp_path)


@pytest.mark.parametrize("damage", ["segment", "manifest", "no_manifest"])
def test_unreadable_checkpoint_files_give_one_clear_error(tmp_path, damage):
    from metricrl.training.replay import ReplayCheckpointError

    buf, *_ = _filled()
    buf.save(tmp_path)
    if damage == "segment":
        seg = sorted(tmp_path.glob("frames-*.npz"))[0]
        seg.write_bytes(seg.read_bytes()[:100])
        match = f"replay segment .*{seg.name} cannot be read.*start over"
    elif damage == "manifest":
        (tmp_path / "manifest.json").write_text('{"format": ')
        match = "no readable replay checkpoint manifest"
    else:
        (tmp_path / "manifest.json").unlink()
        match = "no readable replay checkpoint manifest"
    fresh = ReplayBuffer(90, 3, (9, 4, 4), 2, frame_stack=3, obs_dtype=np.uint8, min_episode_len=6,
                         segment_bytes=512)
    with pytest.raises(ReplayCheckpointError, match=match):
        fresh.load(tmp_path)
    if damage != "segment":  # no usable manifest: the next save writes the folder whole instead of crashing
        assert buf.save(tmp_path) > 0
        fresh.load(tmp_path)
        _same(buf, fresh)


def test_crash_during_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    buf, env, rng, _ = _filled(steps=25)
    buf.save(tmp_path)
    good = ReplayBuffer.from_checkpoint(tmp_path, segment_bytes=512)
    run_stream(buf, env, 40, rng)  # wraps around: every segment dirty, many rows overwritten
    import metricrl.training.replay as replay_mod

    real = replay_mod.os.replace
    calls = {"n": 0}

    def dying_replace(src, dst):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt("simulated crash mid-save")
        return real(src, dst)

    monkeypatch.setattr(replay_mod.os, "replace", dying_replace)
    with pytest.raises(KeyboardInterrupt):
        buf.save(tmp_path)
    monkeypatch.setattr(replay_mod.os, "replace", real)
    _same(good, ReplayBuffer.from_checkpoint(tmp_path, segment_bytes=512))
    # and the next save still produces a complete, loadable checkpoint of the newer state
    buf.save(tmp_path)
    _same(buf, ReplayBuffer.from_checkpoint(tmp_path, segment_bytes=512))


_CHILD = textwrap.dedent(
    """
    import json, os, signal, sys
    import numpy as np
    import metricrl.training.replay as replay_mod
    from metricrl.training.replay import ReplayBuffer
    folder, mode = sys.argv[1], sys.argv[2]
    buf = ReplayBuffer.from_checkpoint(folder, segment_bytes=4096, strict=False)
    n = buf.num_envs
    def frame(g):  # frame g of env i is filled with a value derived from (g, i)
        return np.stack([np.full((3, 8, 8), (g * 7 + i) % 256, np.uint8) for i in range(n)])
    g = buf.state_dict()["f_count"] - 1
    def advance(steps):
        global g
        for _ in range(steps):
            o = np.concatenate([frame(max(g - 2, 0)), frame(max(g - 1, 0)), frame(g)], axis=1)
            buf.add(o, np.full((n, 2), g, np.float32), np.full(n, g, np.float32),
                    np.concatenate([frame(g - 1), frame(g), frame(g + 1)], axis=1))
            g += 1
    advance(9)
    buf.save(folder)
    print(json.dumps(buf.state_dict()), flush=True)   # the last good checkpoint
    advance(23)                                       # several dirty segments
    print(json.dumps(buf.state_dict()), flush=True)   # what the next save would hold
    real_replace, real_unlink = os.replace, os.unlink
    calls = {"replace": 0}
    def die():
        os.kill(os.getpid(), signal.SIGKILL)
    def replace(src, dst):
        calls["replace"] += 1
        is_manifest = str(dst).endswith("manifest.json")
        if (mode == "seg1" and calls["replace"] == 1) or (mode == "seg3" and calls["replace"] == 3) \\
                or (mode == "manifest" and is_manifest):
            die()
        return real_replace(src, dst)
    def unlink(path, *a, **k):
        if mode == "cleanup":
            die()
        return real_unlink(path, *a, **k)
    replay_mod.os.replace = replace
    os.unlink = unlink
    buf.save(folder)
    print("finished", flush=True)
    """
)


def _check_self_consistent(buf):
    st = buf.state_dict()
    lo = st["t_count"] - st["len"] // buf.num_envs
    ts = np.repeat(np.arange(lo, st["t_count"]), buf.num_envs)
    envs = np.tile(np.arange(buf.num_envs), st["t_count"] - lo)
    got = buf.gather(ts, envs)
    g = got["action"][:, 0].astype(np.int64)  # the child stores the obs frame id as the action
    np.testing.assert_array_equal(got["reward"], g)
    newest = got["obs"][:, 6:, 0, 0]
    np.testing.assert_array_equal(newest, ((g * 7 + envs) % 256)[:, None].repeat(3, 1))
    nxt = got["next_obs"][:, 6:, 0, 0]
    np.testing.assert_array_equal(nxt, (((g + 1) * 7 + envs) % 256)[:, None].repeat(3, 1))


@pytest.mark.parametrize("mode", ["seg1", "seg3", "manifest", "cleanup", "none"])
def test_sigkill_during_save_leaves_a_loadable_checkpoint(tmp_path, mode):
    """A real SIGKILL at each point of a save: before any segment, between segments, just before the
    manifest replace, during the cleanup of superseded files (and no kill)."""
    n = 4
    buf = ReplayBuffer(400, n, (9, 8, 8), 2, frame_stack=3, obs_dtype=np.uint8, segment_bytes=4096)
    f0 = np.stack([np.full((3, 8, 8), (0 * 7 + i) % 256, np.uint8) for i in range(n)])
    f1 = np.stack([np.full((3, 8, 8), (1 * 7 + i) % 256, np.uint8) for i in range(n)])
    buf.add(np.concatenate([f0] * 3, 1), np.zeros((n, 2)), np.zeros(n),
            np.concatenate([f0, f0, f1], 1), first=True)
    buf.save(tmp_path)
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[2] / "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path), mode], env=env,
                       capture_output=True, text=True, timeout=120)
    lines = p.stdout.splitlines()
    assert len(lines) >= 2, p.stderr
    last_good, newer = json.loads(lines[0]), json.loads(lines[1])
    if mode == "none":
        assert p.returncode == 0 and lines[2] == "finished"
    else:
        assert p.returncode == -signal.SIGKILL and "finished" not in lines
    loaded = ReplayBuffer.from_checkpoint(tmp_path, segment_bytes=4096)
    expected = newer if mode in ("cleanup", "none") else last_good
    assert loaded.state_dict() == expected
    _check_self_consistent(loaded)
    # the folder keeps working after the crash: an incremental save of the loaded buffer, reload
    loaded.save(tmp_path)
    again = ReplayBuffer.from_checkpoint(tmp_path, segment_bytes=4096)
    _same(loaded, again)


def test_sample_torch_cuda_matches_numpy():
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    rng = np.random.default_rng(0)
    env = StackedStream(2, (3, 2, 2), 3, 5)
    buf = ReplayBuffer(20, 2, (9, 2, 2), 2, frame_stack=3, obs_dtype=np.uint8)
    run_stream(buf, env, 10, rng)
    r_t, r_n = np.random.default_rng(3), np.random.default_rng(3)
    for _ in range(3):  # alternating pinned buffers are reused safely
        t = buf.sample_torch(8, r_t, "cuda")
        n = buf.sample(8, r_n)
        assert t["obs"].device.type == "cuda"
        for k in n:
            np.testing.assert_array_equal(t[k].cpu().numpy(), n[k])


def test_checkpoint_files_get_the_usual_permissions(tmp_path):
    """Segment files and manifests have the mode open() gives (0666 minus the umask), not mkstemp's 0600,
    so that a lab's shared run folders stay readable to the group like state.pt and the CSVs."""
    import stat

    buf = _filled()[0]
    buf.save(tmp_path)
    (tmp_path / "plain").write_text("x")   # what open() gives in this process
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir() if p.is_file()}
    want = modes.pop("plain")
    assert want & 0o044 and set(modes.values()) == {want}, modes
