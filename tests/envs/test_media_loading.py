"""Background media that loads wrongly without an error: CMYK / palette images, truncated clips, fake images,
folders whose setting (train / eval) or ignored files the errors should name, single-image held-out folders."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
import warnings

import numpy as np
import pytest
from PIL import Image

from metricrl.envs import make, media

from clipgen import write_avi_with_drop_frames, write_clip, write_vfr_clip


# ------------------------------------------------------------------------------------------------ images
def test_cmyk_jpeg_loads_in_its_colours(tmp_path):
    p = tmp_path / "red.jpg"
    Image.new("RGB", (40, 30), (250, 0, 0)).convert("CMYK").save(p, "JPEG")
    img = media.load_image(str(p), 84, False)
    assert img.shape == (3, 84, 84)
    r, g, b = (int(c) for c in img[:, 42, 42])
    assert r >= 240 and g <= 10 and b <= 10, (r, g, b)        # was cyan [5, 255, 255]


@pytest.mark.parametrize("mode", ["YCbCr", "LAB", "P", "PA"])
def test_tiff_modes_imread_reads_as_raw_channels_load_as_rgb(tmp_path, mode):
    p = tmp_path / f"x_{mode}.tif"
    Image.new("RGB", (40, 30), (250, 0, 0)).convert(mode).save(p)
    r, g, b = (int(c) for c in media.load_image(str(p), 84, False)[:, 10, 10])
    assert r >= 235 and g <= 15 and b <= 15, (mode, r, g, b)   # YCbCr (74, 85, 253), LAB/P/PA: gray levels


@pytest.mark.parametrize("ext", [".bmp", ".tiff", ".webp"])
def test_common_image_kinds_are_used(tmp_path, ext):
    Image.new("RGB", (40, 30), (20, 200, 60)).save(tmp_path / f"a{ext}")
    assert media.list_images(tmp_path) == (tmp_path / f"a{ext}",)
    env = make("cartpole/balance", obs="pixels", distraction="images", media_dir=str(tmp_path))
    np.testing.assert_allclose(env.background.image[:, 40, 40], [20, 200, 60], atol=3)


def test_camera_mpo_jpeg_still_loads_its_first_image(tmp_path):
    p = tmp_path / "cam.jpg"
    Image.new("RGB", (40, 30), (0, 0, 250)).save(p, "MPO", save_all=True,
                                                  append_images=[Image.new("RGB", (20, 15), (250, 0, 0))])
    np.testing.assert_allclose(media.load_image(str(p), 84, False)[:, 5, 5], [0, 0, 250], atol=4)


@pytest.mark.parametrize("content", [b"", b"just some text\n", np.random.default_rng(0).bytes(3000)])
def test_a_fake_image_says_it_is_not_an_image(tmp_path, content):
    p = tmp_path / "x.png"
    p.write_bytes(content)
    with pytest.raises(media.MediaError, match=r"x\.png.*is not an image file Pillow or skimage can read"):
        media.load_image(str(p), 84, False)
    Image.new("RGB", (10, 10), (0, 99, 0)).save(tmp_path / "y.png")
    with pytest.warns(RuntimeWarning, match=r"x\.png.*not an image file Pillow or skimage can read"):
        for s in range(6):   # some media seed tries x.png first
            env = make("cartpole/balance", obs="pixels", distraction="images", media_dir=str(tmp_path), media_seed=s)
            assert env.background.image[1, 0, 0] == 99


# ------------------------------------------------------------------------------------------------- clips
def _truncate(path, frac):
    b = path.read_bytes()
    path.write_bytes(b[: int(len(b) * frac)])


@pytest.mark.filterwarnings("ignore:Background clips in")
def test_truncated_clip_is_skipped_as_corrupt_not_shortened(tmp_path):
    write_clip(tmp_path / "a_cut.avi", n=60)
    _truncate(tmp_path / "a_cut.avi", 0.6)
    with pytest.raises(media.MediaError, match=r"a_cut\.avi.*truncated or corrupt.*declares 60 frames, only \d+ decode"):
        media.decode_clip(str(tmp_path / "a_cut.avi"), 84, False)
    write_clip(tmp_path / "b_good.avi", n=10, seed=1)
    with pytest.warns(RuntimeWarning, match=r"Skipping background clip .*a_cut\.avi.*truncated"):
        env = make("cartpole/balance", obs="pixels", distraction="video", media_dir=str(tmp_path), num_frames=40)
    good = media.decode_clip(str(tmp_path / "b_good.avi"), 84, False, 40)
    assert {f.tobytes() for f in env.background.bank} == {f.tobytes() for f in good}   # b's 10 frames only


def test_truncated_faststart_mp4_is_corrupt(tmp_path):
    import av

    rng = np.random.default_rng(0)
    p = tmp_path / "web.mp4"           # moov first (web downloads): a cut file still opens
    with av.open(str(p), "w", options={"movflags": "faststart"}) as c:
        s = c.add_stream("mpeg4", rate=10)
        s.width = s.height = 32
        s.pix_fmt = "yuv420p"
        for _ in range(60):
            img = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
            for pk in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pk)
        for pk in s.encode():
            c.mux(pk)
    assert len(media.decode_clip(str(p), 84, False)) == 60
    cut = tmp_path / "web_cut.mp4"     # another name: decode_clip caches by path
    cut.write_bytes(p.read_bytes()[: int(p.stat().st_size * 0.6)])
    with pytest.raises(media.MediaError, match=r"web_cut\.mp4.*truncated or corrupt: its container declares 60 frames"):
        media.decode_clip(str(cut), 84, False)


def test_clips_shorter_than_asked_or_of_unknown_length_still_load(tmp_path):
    write_clip(tmp_path / "short.avi", n=7)
    assert len(media.decode_clip(str(tmp_path / "short.avi"), 84, False, 1000)) == 7
    write_clip(tmp_path / "long.avi", n=60)
    _truncate(tmp_path / "long.avi", 0.6)
    assert len(media.decode_clip(str(tmp_path / "long.avi"), 84, False, 3)) == 3    # the first 3 are intact


@pytest.mark.parametrize("name, codec", [("cut.mkv", "mpeg4"), ("cut.webm", "libvpx")])
def test_truncated_matroska_clip_is_corrupt_by_its_header_duration(tmp_path, name, codec):
    # webm / mkv store no frame count; the segment duration (6 s at 10 fps) survives a cut-off download
    write_clip(tmp_path / name, n=60, codec=codec)
    assert len(media.decode_clip(str(tmp_path / name), 84, False)) == 60
    media.decode_clip.cache_clear()
    _truncate(tmp_path / name, 0.6)
    with pytest.raises(media.MediaError, match=r"truncated or corrupt: its container declares 60 frames, only \d+"):
        media.decode_clip(str(tmp_path / name), 84, False)
    assert len(media.decode_clip(str(tmp_path / name), 84, False, 10)) == 10   # the first frames asked for are intact


# 30 frames at 33 ms, a 5 s pause, 30 more; and 10 fps for 1 s, then 30 fps
VFR_PAUSE = [i * 33 for i in range(30)] + [5000 + i * 33 for i in range(30)]
VFR_SLOW_START = [i * 100 for i in range(10)] + [1000 + i * 33 for i in range(60)]


@pytest.mark.parametrize("name, codec, times", [("pause.webm", "libvpx", VFR_PAUSE), ("pause.mkv", "libvpx", VFR_PAUSE),
                                                ("pause.mp4", "mpeg4", VFR_PAUSE),
                                                ("slow_start.webm", "libvpx", VFR_SLOW_START)])
def test_a_whole_variable_frame_rate_clip_loads_and_a_cut_one_is_still_corrupt(tmp_path, name, codec, times):
    """Its frames are fewer than duration x average rate (the matroska count), but reach the declared end."""
    write_vfr_clip(tmp_path / name, times, codec=codec)
    assert len(media.decode_clip(str(tmp_path / name), 84, False)) == len(times)
    if name.endswith(".mp4"):   # cut, a plain mp4 loses its index (at the end): no longer opens (tested above)
        return
    media.decode_clip.cache_clear()
    _truncate(tmp_path / name, 0.6)
    with pytest.raises(media.MediaError, match=r"truncated or corrupt"):
        media.decode_clip(str(tmp_path / name), 84, False)


def test_an_avi_with_null_drop_frames_loads_and_a_cut_one_is_still_corrupt(tmp_path):
    write_avi_with_drop_frames(tmp_path / "drops.avi", n=30)
    assert len(media.decode_clip(str(tmp_path / "drops.avi"), 84, False)) == 30     # the header counts 60
    media.decode_clip.cache_clear()
    _truncate(tmp_path / "drops.avi", 0.5)
    with pytest.raises(media.MediaError, match=r"truncated or corrupt: its container declares 60 frames"):
        media.decode_clip(str(tmp_path / "drops.avi"), 84, False)


@pytest.mark.filterwarnings("ignore:Background clips in")
def test_a_decode_error_midway_skips_the_clip_with_a_warning(tmp_path):
    write_clip(tmp_path / "a_mid.avi", n=60)
    _truncate(tmp_path / "a_mid.avi", 0.9)          # PyAV raises InvalidDataError after ~54 frames
    write_clip(tmp_path / "b.avi", n=5, seed=2)
    with pytest.warns(RuntimeWarning, match=r"a_mid\.avi.*could not be decoded"):
        env = make("cartpole/balance", obs="pixels", distraction="video", media_dir=str(tmp_path), num_frames=58)
    good = media.decode_clip(str(tmp_path / "b.avi"), 84, False, 58)
    assert {f.tobytes() for f in env.background.bank} == {f.tobytes() for f in good}   # b's 5 frames only


# ---------------------------------------------------------------------------------------- folder errors
def test_content_errors_name_the_setting_and_the_ignored_files(tmp_path):
    (tmp_path / "a.gif").write_bytes(b"GIF89a")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(media.MediaError, match=r"media_eval_dir='[^']*' \(the held-out OOD eval backgrounds\) holds "
                                               r"no video clip.*2 file\(s\) of other kinds \(\.gif, \.txt\)"):
        make("cartpole/balance", obs="pixels", distraction="video", split="eval", media_eval_dir=str(tmp_path))
    with pytest.raises(media.MediaError, match=r"media_dir='[^']*' \(the training / ID backgrounds\) holds no image.*"
                                               r"\.webp.*2 file\(s\) of other kinds"):
        make("cartpole/balance", obs="pixels", distraction="images", media_dir=str(tmp_path))
    (tmp_path / "bad.mp4").write_bytes(b"\x00garbage" * 100)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(media.MediaError, match=r"None of the 1 background clips could be decoded from media_eval_dir='.*OOD eval"):
            make("cartpole/balance", obs="pixels", distraction="video", split="eval", media_eval_dir=str(tmp_path))
        with pytest.raises(media.MediaError, match=r"Nothing in media_dir='.*training / ID backgrounds\) could be"):
            make("cartpole/balance", obs="pixels", distraction="images", media_dir=str(tmp_path))


# ----------------------------------------------------------------------------------------- single image
def test_a_single_held_out_image_warns_once_that_the_ood_df_is_trivial(tmp_path):
    ev, tr = tmp_path / "eval", tmp_path / "train"
    ev.mkdir(), tr.mkdir()
    Image.new("RGB", (20, 20), (10, 20, 30)).save(ev / "only.png")
    Image.new("RGB", (20, 20), (40, 50, 60)).save(tr / "only.png")
    with pytest.warns(RuntimeWarning) as rec:
        for _ in range(2):
            env = make("cartpole/balance", obs="pixels", distraction="images_gray", split="eval",
                       media_eval_dir=str(ev), media_dir=str(tr))
    msgs = [str(w.message) for w in rec if "single image" in str(w.message)]
    assert len(msgs) == 1 and "media_eval_dir=" in msgs[0] and "df_ood is 1" in msgs[0], msgs
    assert env.background.image.shape == (1, 84, 84)
    with warnings.catch_warnings():
        warnings.simplefilter("error")        # the ID DF on images is 1 by design: no news for media_dir
        make("cartpole/balance", obs="pixels", distraction="images", media_dir=str(tr))
        Image.new("RGB", (20, 20), (70, 80, 90)).save(tr / "second.png")
        ev2 = tmp_path / "eval2"
        ev2.mkdir()
        for n in ("a.png", "b.png"):
            Image.new("RGB", (20, 20), (1, 2, 3)).save(ev2 / n)
        make("cartpole/balance", obs="pixels", distraction="images", split="eval", media_eval_dir=str(ev2))


def test_a_float_tiff_pillow_cannot_open_loads_through_imread(tmp_path):
    tifffile = pytest.importorskip("tifffile")
    img = np.zeros((20, 30, 3), np.float32)
    img[..., 0] = 1.0                                  # pure red in skimage's [0, 1] float convention
    tifffile.imwrite(tmp_path / "red.tif", img)
    out = media.load_image(str(tmp_path / "red.tif"))
    assert out.shape == (3, 84, 84) and out[:, 40, 40].tolist() == [255, 0, 0]


def test_a_whole_webm_whose_audio_outlasts_its_video_is_not_called_truncated(tmp_path):
    path = tmp_path / "av.webm"   # 4 s of video at 10 fps, 4.5 s of audio: the segment lasts 4.5 s
    write_clip(path, n=40, codec="libvpx", audio_s=4.5)
    assert len(media.decode_clip(str(path), 84, False)) == 40


def test_a_truncated_jpeg_is_named_as_such(tmp_path):
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(tmp_path / "whole.jpg", quality=95)
    data = (tmp_path / "whole.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) * 6 // 10])
    assert media.load_image(str(tmp_path / "whole.jpg")).shape == (3, 84, 84)
    with pytest.raises(media.MediaError, match=r"cut\.jpg.*not an image file Pillow or skimage can read.*truncated"):
        media.load_image(str(tmp_path / "cut.jpg"))


@pytest.mark.parametrize("ext", ["png", "tiff"])
def test_an_animated_png_or_multipage_tiff_gives_its_first_frame(tmp_path, ext):
    colours = [(200, 10, 10), (10, 200, 10), (10, 10, 200)]
    frames = [Image.new("RGB", (20, 20), c) for c in colours]
    frames[0].save(tmp_path / f"anim.{ext}", save_all=True, append_images=frames[1:])
    with Image.open(tmp_path / f"anim.{ext}") as im:
        assert im.n_frames == 3
    img = media.load_image(str(tmp_path / f"anim.{ext}"), 84)
    assert img.shape == (3, 84, 84)
    assert (img.reshape(3, -1) == np.array(colours[0], np.uint8)[:, None]).all()   # a flat first frame stays flat


@pytest.mark.parametrize("compression", ["tiff_lzw", "jpeg"])
def test_compressed_tiffs_that_pillow_reads_load(tmp_path, compression):
    """tifffile needs the imagecodecs package for LZW / JPEG-compressed TIFFs; Pillow reads them itself."""
    Image.new("RGB", (20, 20), (250, 10, 10)).save(tmp_path / "a.tif", compression=compression)
    img = media.load_image(str(tmp_path / "a.tif"), 84)
    assert img.shape == (3, 84, 84)
    assert np.abs(img.reshape(3, -1).mean(axis=1) - [250, 10, 10]).max() < 6      # JPEG is lossy


def test_a_still_image_under_a_video_extension_is_named_and_a_one_frame_eval_bank_warned(tmp_path):
    (tmp_path / "eval").mkdir()
    Image.new("RGB", (32, 32), (0, 200, 0)).save(tmp_path / "eval" / "photo.mp4", format="PNG")
    with pytest.warns(RuntimeWarning, match=r"photo\.mp4' is a still image \(png_pipe\), not a video"):
        clip = media.decode_clip(str(tmp_path / "eval" / "photo.mp4"), 84, False)
    assert clip.shape == (1, 3, 84, 84)
    rng = np.random.default_rng(0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        bank = media.build_frame_bank(str(tmp_path / "eval"), "eval", 10, False, rng)
    said = " ".join(str(w.message) for w in caught)
    assert bank.shape == (10, 3, 84, 84)
    assert "give one distinct frame" in said and "df_ood is 1 for any encoder" in said
    assert f"Background clips in {tmp_path / 'eval'} give only 1 frames" in said            # the folder, not the file
    assert "sets the training and the held-out bank alike" in said
