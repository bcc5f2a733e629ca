"""Tiny synthetic video clips for the media tests (written with PyAV, like a user's mp4)."""

import av
import numpy as np


def write_clip(path, n=6, size=32, seed=0, codec="mpeg4", audio_s=0.0):
    """An mpeg4 (or ``codec``) clip of ``n`` random ``size`` x ``size`` frames at 10 fps at ``path``; with
    ``audio_s`` > 0 also a silent opus track that long (it may outlast the video)."""
    rng = np.random.default_rng(seed)
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=10)
        s.width = s.height = size
        s.pix_fmt = "yuv420p"
        a = c.add_stream("libopus", rate=48000) if audio_s > 0 else None
        for _ in range(n):
            img = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
        if a is not None:
            samples = np.zeros((1, 960), np.float32)
            for i in range(int(audio_s * 48000 / 960)):
                fr = av.AudioFrame.from_ndarray(samples, format="flt", layout="mono")
                fr.sample_rate, fr.pts = 48000, i * 960
                for p in a.encode(fr):
                    c.mux(p)
            for p in a.encode():
                c.mux(p)


def write_vfr_clip(path, times_ms, size=32, seed=0, codec="libvpx", rate=30):
    """A variable-frame-rate clip (a phone or screen recording): one random frame at each of ``times_ms``
    (milliseconds), the stream's nominal rate ``rate``."""
    from fractions import Fraction

    rng = np.random.default_rng(seed)
    tb = Fraction(1, 1000)
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=rate)
        s.width = s.height = size
        s.pix_fmt = "yuv420p"
        s.codec_context.time_base = tb
        for t in times_ms:
            f = av.VideoFrame.from_ndarray(rng.integers(0, 255, (size, size, 3), dtype=np.uint8), format="rgb24")
            f.pts, f.time_base = int(t), tb
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def write_avi_with_drop_frames(path, n=20, size=32, seed=0):
    """An AVI of ``n`` frames at 10 fps, each followed by a null "drop" frame (AVI's variable frame rate): the
    header counts 2n frames, n decode, and they span the whole declared length."""
    rng = np.random.default_rng(seed)
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=10)
        s.width = s.height = size
        s.pix_fmt = "yuv420p"
        packets = []
        for i in range(n):
            f = av.VideoFrame.from_ndarray(rng.integers(0, 255, (size, size, 3), dtype=np.uint8), format="rgb24")
            f.pts = i
            packets += s.encode(f)
        packets += s.encode()
        k = 0
        for p in packets:
            p.pts = p.dts = k
            c.mux(p)
            null = av.Packet(b"")
            null.pts = null.dts = k + 1
            null.stream, null.time_base = s, p.time_base
            c.mux(null)
            k += 2
