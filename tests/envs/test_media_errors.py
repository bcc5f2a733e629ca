import warnings

import numpy as np
import pytest

from metricrl.envs import make, media

from clipgen import write_clip


def test_missing_folder(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(ValueError, match="does not exist") as e:
        make("cheetah/run", obs="pixels", distraction="video", media_dir=str(missing))
    assert str(missing) in str(e.value)


def test_empty_folder(tmp_path):
    (tmp_path / "readme.txt").write_text("no media")
    with pytest.raises(ValueError, match="no video clip"):
        make("cheetah/run", obs="pixels", distraction="video", media_dir=str(tmp_path))


def test_nothing_decodable(tmp_path):
    (tmp_path / "bad.mp4").write_bytes(b"\x00garbage" * 100)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError, match="could be decoded"):
            make("cheetah/run", obs="pixels", distraction="video", media_dir=str(tmp_path), num_frames=5)


def test_corrupt_clip_skipped_and_short_bank_cycled(tmp_path):
    (tmp_path / "a_corrupt.mp4").write_bytes(np.random.default_rng(0).bytes(4096))
    write_clip(tmp_path / "b_good.mp4", n=6)
    with pytest.warns(RuntimeWarning) as rec:
        env = make("cheetah/run", obs="pixels", distraction="video", media_dir=str(tmp_path), num_frames=9, seed=0)
    msgs = [str(w.message) for w in rec]
    assert any("a_corrupt.mp4" in m for m in msgs)
    assert sum("fewer than num_frames" in m for m in msgs) == 1
    bank = env.background.bank
    assert bank.shape == (9, 3, 84, 84) and bank.dtype == np.uint8
    good = media.decode_clip(str(tmp_path / "b_good.mp4"), 84, False)
    assert len(good) == 6
    np.testing.assert_array_equal(bank[6:], bank[:3])          # the 6 available frames are cycled
    r = next(i for i in range(6) if np.array_equal(bank[0], good[i]))   # random start in the clip
    np.testing.assert_array_equal(bank[:6], np.roll(good, -r, axis=0))


def test_image_folder_and_sequence_clip(tmp_path):
    from skimage.io import imsave

    seq = tmp_path / "seq"
    seq.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        imsave(seq / f"{i:05d}.png", rng.integers(0, 255, (40, 50, 3), dtype=np.uint8), check_contrast=False)
    assert media.list_clips(tmp_path) == (seq,)
    env = make("cheetah/run", obs="pixels", distraction="video", media_dir=str(tmp_path), num_frames=4)
    assert env.background.bank.shape == (4, 3, 84, 84)
    env = make("cheetah/run", obs="pixels", distraction="images", media_dir=str(tmp_path))
    assert env.background.image.shape == (3, 84, 84)


def test_upstream_settotalmass_note_is_not_logged(caplog):
    """dm_control's cheetah XML triggers a MuJoCo deprecation note per env built; metricrl drops it."""
    import logging

    from metricrl.envs import make

    with caplog.at_level(logging.WARNING):
        make("cheetah/run", obs="state", distraction="gaussian", seed=0).close()
    assert not [r for r in caplog.records if "settotalmass" in r.getMessage()]


def test_short_bank_warning_is_one_log_line_in_the_cli_and_silent_for_the_offline_default(tmp_path):
    import subprocess
    import sys

    media = tmp_path / "clips"
    media.mkdir()
    write_clip(media / "a.mp4", n=6)
    tiny = ["agent=sac", "task=cartpole/balance", "obs=pixels", "distraction=video", "steps=20", "num_envs=2",
            "eval_episodes=2", "max_episode_steps=10", "init_steps=20", "init_updates=1", "batch_size=8", "quiet=true",
            "threads=1"]

    def train(*extra):
        r = subprocess.run([sys.executable, "-m", "metricrl", "train", *tiny, *extra], capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        return r.stderr

    err = train(f"media_dir={media}", f"out={tmp_path / 'a'}")
    lines = [ln for ln in err.splitlines() if "fewer than num_frames" in ln]
    assert len(lines) == 1 and "WARNING]" in lines[0] and "num_frames=6 to silence" in lines[0], err
    assert "warnings.warn" not in err and "return VideoBackground" not in err  # no echoed source line
    err = train(f"out={tmp_path / 'b'}")  # the offline default: short by design
    assert "fewer than num_frames" not in err, err


def test_audio_only_clip_says_it_has_no_video_stream(tmp_path):
    import av

    with av.open(str(tmp_path / "song.mp4"), "w") as c:   # an audio-only download with a video extension
        s = c.add_stream("aac", rate=8000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
        frame.sample_rate = 8000
        for p in [*s.encode(frame), *s.encode()]:
            c.mux(p)
    with pytest.raises(media.MediaError, match="has no video stream"):
        media.decode_clip(str(tmp_path / "song.mp4"))
    with pytest.warns(RuntimeWarning, match=r"song\.mp4.*has no video stream \(streams: audio\)"):
        with pytest.raises(ValueError, match="None of the 1 background clips could be decoded.*media_eval_dir"):
            make("cartpole/balance", obs="pixels", distraction="video", split="eval", media_eval_dir=str(tmp_path))
