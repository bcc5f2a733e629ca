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
