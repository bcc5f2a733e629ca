"""Tiny synthetic video clips for the media tests (written with PyAV, like a user's mp4)."""

import av
import numpy as np


def write_clip(path, n=6, size=32, seed=0, codec="mpeg4"):
    """An mpeg4 (or ``codec``) clip of ``n`` random ``size`` x ``size`` frames at ``path``."""
    rng = np.random.default_rng(seed)
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=10)
        s.width = s.height = size
        s.pix_fmt = "yuv420p"
        for _ in range(n):
            img = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
