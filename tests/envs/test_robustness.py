"""Odd media folders / images, bad argument values and API misuse: clear errors or correct behaviour."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
import struct
import warnings
import zlib

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

from metricrl.envs import gym_id, make, make_vector, media

from clipgen import write_clip


def _write_png16(path, arr):
    """A 16-bit PNG written by hand (Pillow cannot write 16-bit RGB; gray is enough here)."""
    arr = np.asarray(arr, np.uint16)
    h, w = arr.shape
    raw = b"".join(b"\x00" + arr[y].astype(">u2").tobytes() for y in range(h))

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _seq(folder, n=3, size=20):
    folder.mkdir(parents=True)
    for i in range(n):
        Image.fromarray(np.full((size, size, 3), 40 * (i + 1), np.uint8)).save(folder / f"{i:05d}.png")
    return folder


# ------------------------------------------------------------------------------------------ media folders
def test_media_dir_that_is_a_file_says_so(tmp_path):
    clip = tmp_path / "clip.mp4"
    write_clip(clip)
    with pytest.raises(ValueError, match="is a file, not a folder") as e:
        make("cartpole/balance", obs="pixels", distraction="video", media_dir=str(clip))
    assert str(tmp_path) in str(e.value)          # names the folder to pass instead


def test_empty_media_dir_is_rejected_not_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _seq(tmp_path / "junk")                       # the working directory holds an image sequence
    with pytest.raises(ValueError, match="media_dir must be a folder path"):
        make("cartpole/balance", obs="pixels", distraction="video", media_dir="")
    with pytest.raises(ValueError, match="media_eval_dir must be a folder path"):
        make("cartpole/balance", obs="pixels", distraction="images", split="eval", media_eval_dir=3)
    with pytest.raises(media.MediaError, match="empty string"):
        media.list_clips("")


def test_symlinked_sub_folders_are_followed_once(tmp_path):
    real = tmp_path / "store"
    real.mkdir()
    write_clip(real / "c.mp4")
    seq = _seq(tmp_path / "seqstore" / "s1")
    root = tmp_path / "media"
    root.mkdir()
    os.symlink(real, root / "clips")
    os.symlink(seq, root / "davis_seq")
    os.symlink(root, root / "loop")               # a link cycle must not hang or duplicate clips
    assert media.list_clips(root) == (root / "clips" / "c.mp4", root / "davis_seq")
    assert media.list_images(root) == tuple(root / "davis_seq" / f"{i:05d}.png" for i in range(3))
    env = make("cartpole/balance", obs="pixels", distraction="video", media_dir=str(root), num_frames=9)
    assert env.background.bank.shape == (9, 3, 84, 84)


def test_hidden_entries_are_ignored(tmp_path):
    write_clip(tmp_path / "a.mp4")
    (tmp_path / "._a.mp4").write_bytes(b"\x00\x05\x16\x07AppleDouble")   # macOS resource fork
    _seq(tmp_path / ".ipynb_checkpoints")
    _seq(tmp_path / "__MACOSX" / "x")
    assert media.list_clips(tmp_path) == (tmp_path / "a.mp4",)
    assert media.list_images(tmp_path) == ()
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # no "Skipping background clip" warning
        make("cartpole/balance", obs="pixels", distraction="video", media_dir=str(tmp_path), num_frames=6)


def test_corrupt_frame_of_an_image_sequence_skips_the_frame_not_the_sequence(tmp_path):
    seq = _seq(tmp_path / "s", n=3)
    (seq / "00001_b.png").write_bytes(b"")         # zero-byte frame (interrupted download)
    with pytest.warns(RuntimeWarning, match="00001_b.png"):
        env = make("cartpole/balance", obs="pixels", distraction="video", media_dir=str(tmp_path), num_frames=3)
    bank = env.background.bank
    assert bank.shape == (3, 3, 84, 84)
    assert sorted(int(f.mean()) for f in bank) == [40, 80, 120]   # the three good frames


def test_images_with_only_broken_images_fall_back_to_clips(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"not a png")
    write_clip(tmp_path / "c.mp4", n=4)
    with pytest.warns(RuntimeWarning, match="bad.png"):
        env = make("cartpole/balance", obs="pixels", distraction="images", media_dir=str(tmp_path))
    frames = media.decode_clip(str(tmp_path / "c.mp4"), 84, False, None)
    assert any(np.array_equal(env.background.image, f) for f in frames)


def test_images_on_an_empty_folder_asks_for_images(tmp_path):
    with pytest.raises(ValueError, match=r"holds no image \(.jpg"):
        make("cartpole/balance", obs="pixels", distraction="images", media_dir=str(tmp_path))


def test_long_clip_is_not_decoded_whole(tmp_path, monkeypatch):
    write_clip(tmp_path / "long.mp4", n=40)
    decoded = []
    orig = media.decode_clip

    def spy(*a, **k):
        out = orig(*a, **k)
        decoded.append(len(out))
        return out

    monkeypatch.setattr(media, "decode_clip", spy)
    env = make("cartpole/balance", obs="pixels", distraction="video", media_dir=str(tmp_path), num_frames=5)
    assert env.background.bank.shape == (5, 3, 84, 84)
    assert decoded and max(decoded) <= 5


# ------------------------------------------------------------------------------------------------ images
def test_16bit_png_is_scaled_not_saturated(tmp_path):
    _write_png16(tmp_path / "g16.png", np.full((30, 40), 30000, np.uint16))
    img = media.load_image(str(tmp_path / "g16.png"), 84, False)
    assert img.shape == (3, 84, 84) and img.dtype == np.uint8
    assert abs(float(img.mean()) - 30000 / 257) <= 1.0          # was 255 (white)


def test_gray_alpha_png_gives_an_rgb_background(tmp_path):
    la = np.zeros((30, 40, 2), np.uint8)
    la[..., 0], la[..., 1] = 90, 255
    Image.fromarray(la, mode="LA").save(tmp_path / "la.png")
    img = media.load_image(str(tmp_path / "la.png"), 84, False)
    assert img.shape == (3, 84, 84) and np.all(img == 90)
    env = make("cartpole/balance", obs="pixels", distraction="images", media_dir=str(tmp_path))
    obs, info = env.reset()                      # composites without a broadcasting error
    assert obs.shape == (9, 84, 84)


# ----------------------------------------------------------------------------------------------- settings
@pytest.mark.parametrize("obs, kw, key", [
    ("state", dict(distraction="gaussian", noise_dim=2.5), "noise_dim"),
    ("state", dict(distraction="gaussian", noise_dim="8"), "noise_dim"),
    ("state", dict(distraction="gaussian", noise_dim=None), "noise_dim"),
    ("state", dict(distraction="gaussian", noise_dim=True), "noise_dim"),
    ("state", dict(distraction="none", time_limit=2.5), "time_limit"),
    ("state", dict(distraction="none", time_limit=None), "time_limit"),
    ("state", dict(distraction="random_projection", projection_seed=-1), "projection_seed"),
    ("pixels", dict(distraction="video", num_frames=2.5), "num_frames"),
    ("pixels", dict(distraction="video", num_frames=None), "num_frames"),
    ("pixels", dict(distraction="images", media_seed=-1), "media_seed"),
])
def test_integer_settings_fail_naming_the_setting(obs, kw, key):
    with pytest.raises(ValueError, match=rf"^{key} \(.*\) must be an integer >= \d"):
        make("cheetah/run", obs=obs, **kw)


def test_make_vector_checks_seed_and_num_envs_first():
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        make_vector("cheetah/run", obs="pixels", distraction="images", seed=-1, num_envs=2)
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1, got 2.5"):
        make_vector("cheetah/run", obs="state", num_envs=2.5)


# -------------------------------------------------------------------------------------------- API misuse
@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_step_before_reset_raises(obs):
    env = make("cartpole/balance", obs=obs, distraction="none")
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros(1))
    env.reset()
    env.step(np.zeros(1))


def test_action_of_wrong_size_names_the_expected_shape():
    env = make("cheetah/run", obs="state")
    env.reset()
    with pytest.raises(ValueError, match=r"action must have 6 elements .* got shape \(2,\)"):
        env.step(np.zeros(2))


def test_pixel_emit_checks_the_clean_shape():
    env = make("cartpole/balance", obs="pixels", distraction="noise")
    with pytest.raises(ValueError, match=r"emit expects clean pixel stacks of shape \(B, 9, 84, 84\)"):
        env.emit(np.zeros((2, 9, 64, 64), np.uint8), 2, np.random.default_rng(0))
    ev = make_vector("cartpole/balance", obs="pixels", distraction="images", split="eval", num_envs=2)
    with pytest.raises(ValueError, match=r"emit expects clean pixel stacks of shape \(B, 9, 84, 84\)"):
        ev.emit(np.zeros((2, 9, 64, 64), np.uint8), 2, np.random.default_rng(0))


def test_gymnasium_make_with_render_mode():
    env = gym.make("metricrl/cartpole-balance-pixels-none-v0", render_mode="rgb_array", time_limit=8)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (84, 84, 3) and frame.dtype == np.uint8
    with pytest.raises(ValueError, match="render_mode must be 'rgb_array'"):
        gym.make("metricrl/cartpole-balance-state-none-v0", render_mode="human")


def test_gymnasium_env_checker_passes_without_a_render_fps_warning():
    """render_fps: one frame per agent step, 1 / (control timestep x action repeat): cheetah 1 / (0.01 x 4)."""
    from gymnasium.utils.env_checker import check_env

    env = gym.make("metricrl/cheetah-run-pixels-noise-v0", render_mode="rgb_array", time_limit=40)
    assert env.unwrapped.metadata["render_fps"] == pytest.approx(25.0)
    assert make("walker/walk").metadata["render_fps"] == pytest.approx(1 / (0.025 * 2))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=False)
    assert not [w for w in caught if "render fps" in str(w.message)], [str(w.message) for w in caught]


def test_gym_id_rejects_combinations_that_are_not_registered():
    assert gym_id("cheetah/run", "state", "gaussian") in gym.registry
    with pytest.raises(ValueError, match="not one of the paper's 20 state tasks"):
        gym_id("point_mass/easy", "state", "none")
    with pytest.raises(ValueError, match="Unknown pixels distraction 'gaussian'"):
        gym_id("cheetah/run", "pixels", "gaussian")


def test_nan_action_is_an_error_not_a_silently_ended_episode():
    # np.clip keeps NaN; MuJoCo then rejects the control and the episode ended with only a warning
    env = make("cheetah/run", obs="state", time_limit=40)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="contain.*NaN"):
        env.step(np.array([0, 0, np.nan, 0, 0, 0]))
    t = env._t
    _, _, _, truncated, _ = env.step(np.full(6, np.inf))     # inf is clipped to the bound: a valid action
    assert env._t == t + 1 and not truncated

    venv = make_vector("cheetah/run", obs="state", num_envs=2, time_limit=40)
    venv.reset(seed=0)
    before = [e._physics.data.qpos.copy() for e in venv.envs]
    with pytest.raises(ValueError, match=r"envs \[1\] contain NaN"):
        venv.step(np.array([[0.5] * 6, [0, np.nan, 0, 0, 0, 0]]))
    # no env stepped (env 0 would otherwise be one step ahead of env 1)
    assert all(np.array_equal(b, e._physics.data.qpos) for b, e in zip(before, venv.envs))
    assert [e._t for e in venv.envs] == [0, 0]


@pytest.mark.parametrize("vector", [False, True])
def test_a_closed_pixel_env_says_so(vector):
    env = make_vector("cartpole/balance", obs="pixels", num_envs=2) if vector else make("cartpole/balance", obs="pixels")
    env.reset()
    env.close()
    with pytest.raises(RuntimeError, match="env was closed"):
        env.reset()
    if vector:   # an env sharing the closed first env's GL context does not draw with a freed renderer
        with pytest.raises(RuntimeError, match="env was closed"):
            env.envs[1].reset()


@pytest.mark.parametrize("vector", [False, True])
def test_a_closed_state_env_says_so(vector):
    """A state env has no renderer to fail on: close() itself must mark it closed (docs/envs.md)."""
    env = make_vector("cheetah/run", obs="state", num_envs=2) if vector else make("cheetah/run", obs="state",
                                                                                  distraction="gaussian")
    env.reset()
    env.close()
    with pytest.raises(RuntimeError, match="env was closed"):
        env.step(np.zeros((2, 6)) if vector else np.zeros(6))
    with pytest.raises(RuntimeError, match="env was closed"):
        env.reset(seed=1)


def test_a_dropped_pixel_env_frees_its_renderer_at_once():
    """An env dropped without close() frees its GL renderer when its last reference goes (no reference cycle that
    keeps GL contexts alive until a garbage collection; a notebook making env after env piles them up)."""
    import gc
    import weakref

    env = make("cartpole/balance", obs="pixels")
    env.reset()
    renderer = weakref.ref(env.unwrapped._renderer)
    gc.disable()
    try:
        del env
        assert renderer() is None
    finally:
        gc.enable()


@pytest.mark.parametrize("layout", ["same", "eval_inside_train", "train_inside_eval", "symlinked_clip"])
def test_train_and_held_out_media_must_not_overlap(tmp_path, layout):
    root = tmp_path / "media"
    (root / "eval").mkdir(parents=True)
    write_clip(root / "a.mp4", n=4, size=16)
    write_clip(root / "eval" / "b.mp4", n=4, size=16, seed=1)
    train, held_out = {"same": (root, root), "eval_inside_train": (root, root / "eval"),
                       "train_inside_eval": (root / "eval", root), "symlinked_clip": (tmp_path / "t", root / "eval")}[layout]
    if layout == "symlinked_clip":   # a link to a held-out clip is the same file
        train.mkdir()
        (train / "link.mp4").symlink_to(root / "eval" / "b.mp4")
        write_clip(train / "own.mp4", n=4, size=16, seed=2)
    n, first = (2, "media/a.mp4") if layout == "same" else (1, "eval/b.mp4")   # common real paths, sorted
    kw = dict(obs="pixels", media_dir=str(train), media_eval_dir=str(held_out), num_frames=4)
    for split in ("train", "eval"):
        for dist in ("video", "images_gray"):
            with pytest.raises(ValueError, match=rf"share {n} media file\(s\) \(e\.g\. .*{first}'\).*separate folders"):
                make("cartpole/balance", distraction=dist, split=split, **kw)
    with pytest.raises(ValueError, match=f"share {n} media file"):
        make_vector("cartpole/balance", distraction="video", num_envs=2, **kw)


def test_separate_train_and_held_out_folders_are_accepted(tmp_path):
    for sub, seed in (("train", 0), ("eval", 1)):
        (tmp_path / sub).mkdir()
        write_clip(tmp_path / sub / "a.mp4", n=4, size=16, seed=seed)   # same name, different files
    kw = dict(obs="pixels", distraction="video", media_dir=str(tmp_path / "train"),
              media_eval_dir=str(tmp_path / "eval"), num_frames=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # a 4-frame folder
        banks = [make("cartpole/balance", split=s, **kw).background.bank for s in ("train", "eval")]
    assert not np.array_equal(banks[0], banks[1])
    # none / noise read no media: the folders are not checked
    make("cartpole/balance", obs="pixels", distraction="noise", media_dir=str(tmp_path), media_eval_dir=str(tmp_path))


def test_an_unreadable_media_folder_is_reported_not_read_as_empty(tmp_path, monkeypatch):
    root = tmp_path / "media"
    (root / "locked").mkdir(parents=True)
    write_clip(root / "a.mp4", n=4, size=16)
    write_clip(root / "locked" / "b.mp4", n=4, size=16)
    real_scandir, locked = os.scandir, set()

    def scandir(path="."):   # chmod 000 does not stop root (CI), so deny the listing here
        if os.path.realpath(path) in locked:
            raise PermissionError(13, "Permission denied", os.fspath(path))
        return real_scandir(path)

    monkeypatch.setattr(os, "scandir", scandir)
    locked.add(os.path.realpath(root / "locked"))
    with pytest.warns(RuntimeWarning, match=r"Skipping sub-folder .*locked.*cannot be read \(Permission denied\)"):
        assert media.list_clips(root) == (root / "a.mp4",)
    locked.add(os.path.realpath(root))
    with pytest.raises(ValueError, match=r"media.*cannot be read \(Permission denied\).*chmod u\+rx"):
        make("cartpole/balance", obs="pixels", distraction="video", media_dir=str(root))


def test_emit_checks_k_and_takes_a_seed_for_rng():
    env = make("cheetah/run", obs="state", distraction="gaussian", noise_dim=4)
    venv = make_vector("cheetah/run", obs="state", distraction="gaussian", noise_dim=4, num_envs=2)
    clean = np.zeros((3, 17))
    for e in (env, venv):
        for k in (-1, 2.0, "2", None):
            with pytest.raises(ValueError, match=r"emit: k \(positives per observation\) must be an integer >= 0"):
                e.emit(clean, k, np.random.default_rng(0))
        with pytest.raises(TypeError, match="emit: rng must be a numpy Generator"):
            e.emit(clean, 2, "seed")
        # a seed is what default_rng(seed) gives
        np.testing.assert_array_equal(e.emit(clean, 2, 7), e.emit(clean, 2, np.random.default_rng(7)))
        assert e.emit(clean, np.int64(2), 0).shape == (3, 2, 21)


def test_large_images_are_shrunk_anti_aliased(tmp_path):
    # a 1-pixel checkerboard averages to mid-gray (point sampling would give 0 / 255); 30x30 blocks of one
    # colour give that colour at the output pixel in each block's centre (the kernel stays inside the block)
    yy, xx = np.mgrid[:840, :840]
    Image.fromarray(((yy + xx) % 2 * 255).astype(np.uint8)).save(tmp_path / "checker.png")
    img = media.load_image(str(tmp_path / "checker.png"), 84, False)
    assert img.shape == (3, 84, 84) and np.abs(img.astype(int) - 127.5).max() <= 2
    blocks = np.random.default_rng(0).integers(0, 256, (28, 28, 3), dtype=np.uint8)
    Image.fromarray(np.repeat(np.repeat(blocks, 30, 0), 30, 1)).save(tmp_path / "blocks.png")
    out = media.load_image(str(tmp_path / "blocks.png"), 84, False)
    assert np.abs(out[:, 1::3, 1::3].astype(int) - blocks.transpose(2, 0, 1)).max() <= 1


def test_make_seeds_the_action_space_so_random_actions_repeat():
    """The README's DF snippet steps with env.action_space.sample(): a fixed seed must give the same actions."""
    a, b, c = (make("cheetah/run", obs="state", seed=s) for s in (3, 3, 4))
    xa, xb, xc = ([e.action_space.sample() for _ in range(5)] for e in (a, b, c))
    assert all(np.array_equal(u, v) for u, v in zip(xa, xb))
    assert not all(np.array_equal(u, v) for u, v in zip(xa, xc))


@pytest.mark.parametrize("vector", [False, True])
def test_reset_with_a_bad_seed_names_it(vector):
    env = make_vector("cheetah/run", obs="state", num_envs=2) if vector else make("cheetah/run", obs="state")
    for bad in (-1, 1.5, "3"):
        with pytest.raises(ValueError, match=r"reset\(seed=...\) must be a non-negative integer"):
            env.reset(seed=bad)
    env.reset(seed=np.int64(2))
