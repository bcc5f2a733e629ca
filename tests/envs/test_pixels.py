import numpy as np
import pytest

from metricrl.envs import NOISE_RATIOS, PIXEL_TASKS, make, media


def _mask(frame):
    """Independent background mask of one channel-first RGB frame (int arithmetic)."""
    r, g, b = (frame[c].astype(np.int32) for c in range(3))
    return (b - g > 0) & (b - r > 0)


@pytest.mark.parametrize("task", PIXEL_TASKS)
def test_noise_ratio_fast(task):
    env = make(task, obs="pixels", distraction="none", seed=0, render_quality="fast")
    obs, info = env.reset()
    assert obs.shape == (9, 84, 84) and obs.dtype == np.uint8
    ratio = 100 * _mask(info["clean_obs"][-3:]).mean()
    assert abs(ratio - NOISE_RATIOS[task]) <= 1.0, (task, ratio)
    env.close()


@pytest.mark.parametrize("task", ["cheetah/run", "finger/spin", "walker/walk"])
def test_noise_ratio_standard(task):
    env = make(task, obs="pixels", distraction="none", seed=0, render_quality="standard")
    _, info = env.reset()
    ratio = 100 * _mask(info["clean_obs"][-3:]).mean()
    assert abs(ratio - NOISE_RATIOS[task]) <= 1.0, (task, ratio)


@pytest.fixture(scope="module")
def video_env():
    return make("cheetah/run", obs="pixels", distraction="video", seed=0, num_frames=10, time_limit=60)


def test_video_compositing_and_advance(video_env):
    env = video_env
    bank = env.unwrapped.background.bank
    assert bank.shape == (10, 3, 84, 84) and bank.dtype == np.uint8
    obs, info = env.reset()
    loc = info["bg_index"]
    locs = [loc]
    prev = obs
    for t in range(14):        # more than N=10 steps: wraps
        obs, _, _, trunc, info = env.step(np.zeros(6))
        locs.append(info["bg_index"])
        clean = info["clean_obs"][-3:]
        m = _mask(clean)
        assert m.any() and (~m).any()
        frame = obs[-3:]
        np.testing.assert_array_equal(frame[:, ~m], clean[:, ~m])                   # foreground kept
        np.testing.assert_array_equal(frame[:, m], bank[(loc + t + 1) % 10][:, m])  # background replaced
        if t:
            np.testing.assert_array_equal(obs[:6], prev[3:])                       # stack shifts by one frame
        prev = obs
    assert locs == [(loc + t) % 10 for t in range(15)]


def test_video_new_start_each_episode(video_env):
    starts = {video_env.reset()[1]["bg_index"] for _ in range(8)}
    assert len(starts) > 1


def test_images_fixed_over_run():
    env = make("cheetah/run", obs="pixels", distraction="images_gray", seed=1, time_limit=20)
    img = env.unwrapped.background.image
    assert img.shape == (1, 84, 84) and img.dtype == np.uint8
    for ep in range(2):
        obs, info = env.reset()
        for _ in range(3):
            obs, *_, info = env.step(np.zeros(6))
            m = _mask(info["clean_obs"][-3:])
            for c in range(3):
                np.testing.assert_array_equal(obs[6 + c][m], img[0][m])
    # an independently loaded copy of one of the offline train images matches
    train = [media.load_image(str(p), 84, True) for p in media.offline_images("train")]
    assert any(np.array_equal(img, t) for t in train)


def test_noise_background_fresh():
    env = make("cheetah/run", obs="pixels", distraction="noise", seed=0, time_limit=20)
    obs0, info0 = env.reset()
    obs1, *_, info1 = env.step(np.zeros(6))
    m = _mask(info1["clean_obs"][-3:])
    f1 = obs1[-3:][:, m].astype(np.float64)
    assert 0.4 < (f1 == 0).mean() < 0.6            # clip(255 N(0,1)): half zeros
    assert 0.1 < (f1 == 255).mean() < 0.22
    f0 = obs0[-3:]
    m0 = _mask(info0["clean_obs"][-3:])
    both = m & m0
    assert (obs1[-3:][:, both] != f0[:, both]).mean() > 0.3    # fresh noise each frame


def test_eval_media_disjoint_from_train():
    for kind in ("images", "clips"):
        tr = {p.name for p in getattr(media, f"offline_{kind}")("train")}
        ev = {p.name for p in getattr(media, f"offline_{kind}")("eval")}
        assert tr and ev and not tr & ev
    trb = make("cheetah/run", obs="pixels", distraction="video", seed=0, num_frames=50).background.bank
    evb = make("cheetah/run", obs="pixels", distraction="video", seed=0, num_frames=50, split="eval").background.bank
    flat_tr = {f.tobytes() for f in trb}
    assert not any(f.tobytes() in flat_tr for f in evb)
    tri = make("cheetah/run", obs="pixels", distraction="images", seed=0).background.image
    evi = [media.load_image(str(p), 84, False) for p in media.offline_images("eval")]
    assert not any(np.array_equal(tri, e) for e in evi)


def test_offline_colour_image_backgrounds_are_in_colour():
    """Six of the 13 bundled photographs are gray (R = G = B): the colour `images` setting drew them for 14 of 40
    seeds (media seeds 0, 3, 4, ...), where it was the gray setting (seed 0: bit-identical observations)."""
    for split in ("train", "eval"):
        for seed in range(40):
            img = media.choose_image(None, split, False, np.random.default_rng(seed))
            assert img.shape == (3, 84, 84) and (img[0] != img[1]).mean() > 0.05, (split, seed)
        # a seed whose first draw was a colour photograph keeps it (a run started before the fix resumes on it)
        every = media.offline_images(split)
        kept = 0
        for seed in range(40):
            first = every[np.random.default_rng(seed).permutation(len(every))[0]]
            if first.name not in media.OFFLINE_GRAY_IMAGES:
                img = media.choose_image(None, split, False, np.random.default_rng(seed))
                assert np.array_equal(img, media.load_image(str(first), 84, False)), (split, seed)
                kept += 1
        assert kept >= 15
        # the gray setting keeps every photograph, gray ones included
        assert len(every) == {"train": 8, "eval": 5}[split]
        assert {p.name for p in media.offline_images(split, colour=True)} < {p.name for p in media.offline_images(split)}
    col = make("cheetah/run", obs="pixels", distraction="images", seed=0).reset(seed=0)[0]
    gray = make("cheetah/run", obs="pixels", distraction="images_gray", seed=0).reset(seed=0)[0]
    assert not np.array_equal(col, gray) and (col[6] != col[7]).any()


@pytest.mark.parametrize("dist", ["video", "images", "noise", "video_gray"])
def test_pixel_emit(dist):
    env = make("walker/walk", obs="pixels", distraction=dist, seed=0, num_frames=10, time_limit=10)
    _, info = env.reset()
    clean = [info["clean_obs"]]
    for _ in range(3):
        clean.append(env.step(env.action_space.sample())[4]["clean_obs"])
    clean = np.stack(clean)                           # (4, 9, 84, 84)
    out = env.unwrapped.emit(clean, 5, np.random.default_rng(0))
    assert out.shape == (4, 5, 9, 84, 84) and out.dtype == np.uint8
    for b in range(4):
        for f in range(3):
            cf = clean[b, 3 * f:3 * f + 3]
            m = _mask(cf)
            for j in range(5):
                pf = out[b, j, 3 * f:3 * f + 3]
                np.testing.assert_array_equal(pf[:, ~m], cf[:, ~m])
                if dist == "images":
                    np.testing.assert_array_equal(pf[:, m], np.broadcast_to(env.background.image, pf.shape)[:, m])
    if dist != "images":
        assert not np.array_equal(out[:, 0], out[:, 1])   # fresh distraction per positive
    if dist.startswith("video"):   # 3 consecutive frames of the bank
        bank = env.background.bank
        m0 = _mask(clean[0, 0:3])
        idx = [i for i in range(10) if np.array_equal(out[0, 0, 0:3][:, m0],
                                                      np.broadcast_to(bank[i], (3, 84, 84))[:, m0])]
        assert idx
        i = idx[0]
        m2 = _mask(clean[0, 6:9])
        np.testing.assert_array_equal(out[0, 0, 6:9][:, m2], np.broadcast_to(bank[(i + 2) % 10], (3, 84, 84))[:, m2])


def test_gallery(tmp_path):
    from metricrl.envs.demo import write_gallery

    paths = write_gallery("cartpole/balance", out_dir=tmp_path, seed=0, steps=1, num_frames=10)
    assert len(paths) == 6 * 2 + 3
    assert all(p.is_file() and p.read_bytes()[:4] == b"\x89PNG" for p in paths)


def test_gallery_routes_settings_by_obs_type_and_checks_out_dir_first(tmp_path, monkeypatch):
    import metricrl.envs.demo as demo

    calls = []

    def fake_make(task, obs, **kw):   # records what each env gets; nothing renders
        calls.append((obs, kw))
        raise StopIteration

    monkeypatch.setattr(demo, "make", fake_make)
    (tmp_path / "f").write_text("")
    for out, why in ((tmp_path / "f", "is a file"), (tmp_path / "f" / "sub", "cannot create")):
        with pytest.raises(ValueError, match=why):
            demo.write_gallery("cartpole/balance", out_dir=out)
    assert calls == []
    with pytest.raises(ValueError, match="Unknown env setting 'noise_dims'"):
        demo.write_gallery("cartpole/balance", out_dir=tmp_path, noise_dims=3)
    with pytest.raises(ValueError, match="num_frames"):
        demo.write_gallery("cartpole/balance", out_dir=tmp_path, num_frames=0)
    with pytest.raises(ValueError, match=r"steps=-1.*integer >= 0"):
        demo.write_gallery("cartpole/balance", out_dir=tmp_path, steps=-1)
    assert calls == []
    kw = dict(noise_dim=3, num_frames=10, media_dir=str(tmp_path), time_limit=8)
    for obs in ("pixels", "state"):   # the first env of each obs type
        with pytest.raises(StopIteration):
            demo.write_gallery("cartpole/balance" if obs == "pixels" else "reacher/hard", out_dir=tmp_path, **kw)
    (pobs, pkw), (sobs, skw) = calls
    assert (pobs, sobs) == ("pixels", "state")
    assert {k: pkw[k] for k in ("num_frames", "media_dir", "time_limit")} == dict(
        num_frames=10, media_dir=str(tmp_path), time_limit=8) and "noise_dim" not in pkw
    assert skw["noise_dim"] == 3 and skw["time_limit"] == 8 and "num_frames" not in skw and "media_dir" not in skw


def test_standard_quality_is_dm_control_render():
    """render_quality="standard" gives exactly dm_control's physics.render(84, 84, camera_id) frame."""
    env = make("walker/walk", obs="pixels", distraction="none", seed=3, render_quality="standard")
    obs, info = env.reset()
    ours = env.render()
    u = env.unwrapped
    ref = u._physics.render(84, 84, camera_id=u.spec_task.camera_id)
    assert ours.shape == (84, 84, 3) and np.array_equal(ours, ref)
    assert np.array_equal(info["clean_obs"][-3:], ref.transpose(2, 0, 1))
    env.close()


def test_fast_standard_and_state_render_in_one_process():
    """Envs of both render qualities and a state env's render() in one process each keep drawing their own
    frames (dm_control's renderer used to draw into the last-used context: ~10 % background after a fast env)."""
    task = "walker/walk"
    std = make(task, obs="pixels", distraction="none", seed=1, render_quality="standard")
    first = std.reset(seed=1)[1]["clean_obs"][-3:]
    assert abs(100 * _mask(first).mean() - NOISE_RATIOS[task]) <= 1.0
    fast = make(task, obs="pixels", distraction="none", seed=1, render_quality="fast")
    state = make("cheetah/run", obs="state", seed=0)
    state.reset()
    for _ in range(2):
        assert abs(100 * _mask(fast.reset(seed=1)[1]["clean_obs"][-3:]).mean() - NOISE_RATIOS[task]) <= 1.0
        again = std.reset(seed=1)[1]["clean_obs"][-3:]
        assert np.array_equal(again, first)
        assert state.render().shape == (84, 84, 3)
        assert np.array_equal(std.reset(seed=1)[1]["clean_obs"][-3:], first)
    for e in (std, fast, state):
        e.close()


def test_offline_video_bank_is_cycled_to_num_frames():
    """The offline clips are shorter than N = 1000: the bank still has N frames (cycled), as config.yaml says."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")   # the offline default cycles without a warning
        env = make("cartpole/balance", obs="pixels", distraction="video", seed=0)
    bank = env.unwrapped.background.bank
    assert bank.shape == (1000, 3, 84, 84)
    period = next(p for p in range(1, 1000) if np.array_equal(bank[p], bank[0]) and np.array_equal(bank[p:], bank[:-p]))
    assert period < 1000 and np.array_equal(bank[:1000 - period], bank[period:])
    ood = make("cartpole/balance", obs="pixels", distraction="video_gray", seed=0, split="eval")
    assert ood.unwrapped.background.bank.shape == (1000, 1, 84, 84)
    env.close(), ood.close()


def test_a_dropped_standard_env_does_not_break_the_next_fast_one():
    """The bench_envs sequence: a standard env garbage-collected, then a fast env. With dm_control's renderer
    the fast frames then came out wrong (2 distinct frames in 60 steps, ~17 % background, ~5,000 'steps/s')."""
    import gc

    env = make("cheetah/run", obs="pixels", distraction="none", seed=0, render_quality="standard")
    env.reset()
    env.step(np.zeros(env.action_space.shape, np.float32))
    env = make("cheetah/run", obs="pixels", distraction="none", seed=0, render_quality="fast")
    gc.collect()
    env.reset()
    rng = np.random.default_rng(0)
    frames = [env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))[4]["clean_obs"][-3:]
              for _ in range(60)]
    assert len({f.tobytes() for f in frames}) > 50
    assert abs(100 * _mask(frames[0]).mean() - NOISE_RATIOS["cheetah/run"]) <= 1.5
    env.close()


def test_gallery_of_an_episode_shorter_than_its_steps(tmp_path):
    """time_limit=8 at action repeat 4: 2 agent steps, fewer than the default 5 (stepping on raised)."""
    from metricrl.envs.demo import write_gallery

    paths = write_gallery("cheetah/run", out_dir=tmp_path, distraction="none", time_limit=8)
    assert [p.name for p in paths] == ["cheetah-run_pixels_none_train.png", "cheetah-run_pixels_none_eval.png",
                                       "cheetah-run_state_none.png"]
    assert all(p.stat().st_size > 0 for p in paths)


def test_gallery_adds_its_distraction_hint_only_to_a_folder_without_clips(tmp_path):
    from PIL import Image

    from metricrl.envs.demo import write_gallery
    from metricrl.envs.media import MediaError

    for name in ("m", "e"):
        (tmp_path / name).mkdir()
        Image.new("RGB", (16, 16), (9, 9, 9)).save(tmp_path / name / "a.png")
    with pytest.raises(ValueError, match=r"no video clip.*distraction=images,images_gray"):
        write_gallery("cartpole/balance", out_dir=tmp_path / "g", distraction="video", media_dir=str(tmp_path / "m"),
                      media_eval_dir=str(tmp_path / "e"))
    with pytest.raises(MediaError, match="share") as e:    # train and eval overlap: no hint about images
        write_gallery("cartpole/balance", out_dir=tmp_path / "g", distraction="images", media_dir=str(tmp_path / "m"),
                      media_eval_dir=str(tmp_path / "m"))
    assert "distraction=<list>" not in str(e.value)
