"""A gallery of one task under every distraction setting (the interim ``envdemo`` job)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .distractions import PIXEL_DISTRACTIONS
from .dmc import COMMON_SETTINGS, PIXEL_SETTINGS, STATE_SETTINGS, make, resolve_settings
from .tasks import get_task

__all__ = ["write_gallery"]


def _frames_png(path: Path, obs: np.ndarray, clean: np.ndarray, title: str, scale: int = 3) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(10, 2.9))
    pics = [clean[-3:]] + [obs[3 * i:3 * i + 3] for i in range(3)]
    names = ["clean (t)", "frame t-2", "frame t-1", "frame t"]
    for ax, p, n in zip(axes, pics, names):
        ax.imshow(np.repeat(np.repeat(p.transpose(1, 2, 0), scale, 0), scale, 1))
        ax.set_title(n, fontsize=9)
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _state_png(path: Path, obs: np.ndarray, clean: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 2.8))
    ax.bar(np.arange(len(obs)), obs, color="tab:orange", label=f"observation ({len(obs)} dims)")
    ax.bar(np.arange(len(clean)), clean, color="tab:blue", alpha=0.8, label=f"clean state s_t ({len(clean)} dims)")
    ax.set_xlabel("dimension")
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


STATE_GALLERY = ("none", "gaussian", "random_projection")


def write_gallery(task: str = "cheetah/run", out_dir="envdemo", seed: int = 0, steps: int = 5,
                  distraction=None, **settings) -> list[Path]:
    """Write one PNG per distraction setting of ``task`` into ``out_dir``; returns the paths.

    Pixel tasks: none, images, images_gray, video, video_gray, noise, each for the train and the eval
    (held-out media) split. State tasks: none, gaussian, random_projection (clean vs observed vector).
    ``distraction``: only these (a list or "images,images_gray"; e.g. for a folder of images, which has no
    clips for the video panels). ``settings`` (docs/envs.md) go to the envs of their obs type, e.g.
    ``media_dir=``, ``media_eval_dir=`` for the pixel envs and ``noise_dim=`` for the state envs. Every env is
    built (its media loaded) before the first PNG is drawn, so a bad folder writes nothing.
    """
    t = get_task(task)
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps={steps!r}: the random steps before each picture must be an integer >= 0")
    valid = (PIXEL_DISTRACTIONS if t.pixels else ()) + (STATE_GALLERY if t.state else ())
    wanted = valid if distraction is None else (
        [d.strip() for d in distraction.split(",")] if isinstance(distraction, str) else list(distraction))
    bad = [d for d in wanted if d not in valid]
    if bad or not wanted:
        raise ValueError(f"distraction={','.join(map(str, bad or wanted))!r}: not a distraction of {t.name}; "
                         f"choose from {', '.join(dict.fromkeys(valid))} (comma-separated)")
    # each setting goes to the envs of its obs type (media_dir to pixel envs, noise_dim to state envs ...)
    pix = {k: v for k, v in settings.items() if k in {**COMMON_SETTINGS, **PIXEL_SETTINGS}}
    st = {k: v for k, v in settings.items() if k in {**COMMON_SETTINGS, **STATE_SETTINGS}}
    unknown = sorted(set(settings) - set(pix) - set(st))
    if unknown:
        resolve_settings("pixels", "none", {k: settings[k] for k in unknown})   # raises, naming valid ones
    if pix and t.pixels:   # check the values before anything renders
        resolve_settings("pixels", "none", pix)
    if st and t.state:
        resolve_settings("state", "none", st)
    out = Path(out_dir).expanduser()
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {str(out)!r} is a file, not a folder; pass a folder for the gallery PNGs")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:   # before the ~10 s of rendering: a read-only or impossible place
        raise ValueError(f"cannot create the gallery folder {str(out)!r} ({e.strerror}); pass another "
                         "out_dir") from None
    envs = []  # (png path, title, env): all built first
    try:
        if t.pixels:
            for dist in (d for d in PIXEL_DISTRACTIONS if d in wanted):
                for split in ("train", "eval"):
                    try:
                        env = make(t, obs="pixels", distraction=dist, seed=seed, split=split, **pix)
                    except ValueError as e:  # e.g. a folder of images has no clips for the video panels
                        if "no video clip" not in str(e):   # another fault: its own message says what to fix
                            raise
                        raise ValueError(f"{e} (the {dist} panels; distraction=<list> draws only some, e.g. "
                                         "distraction=images,images_gray for a folder of images)") from e
                    envs.append((out / f"{t.domain}-{t.task}_pixels_{dist}_{split}.png",
                                 f"{t.name}  pixels  {dist}  ({split})", env))
        if t.state:
            for dist in (d for d in STATE_GALLERY if d in wanted):
                envs.append((out / f"{t.domain}-{t.task}_state_{dist}.png", f"{t.name}  state  {dist}",
                             make(t, obs="state", distraction=dist, seed=seed, **st)))
        paths = []
        rng = np.random.default_rng(seed)
        for p, title, env in envs:
            obs, info = env.reset()
            for _ in range(min(int(steps), env.max_steps)):   # a short time_limit ends the episode first
                obs, _, _, _, info = env.step(rng.uniform(-1, 1, env.action_dim))
            (_frames_png if env.obs_type == "pixels" else _state_png)(p, obs, info["clean_obs"], title)
            paths.append(p)
    finally:
        for _, _, env in envs:
            env.close()
    return paths
