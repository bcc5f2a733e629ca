"""Atomic checkpoint files and the global RNG states they carry."""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path

import numpy as np
import torch


def atomic_save(obj, path: Path) -> None:
    """torch.save to a temp file, fsync, then rename: a kill mid-write leaves the old file intact. A failed
    write (a full disk) raises the file's OSError and removes the partial temp file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            try:
                torch.save(obj, f)
            except RuntimeError as e:
                # torch's zip writer turns the file's OSError (ENOSPC, EDQUOT, EIO) into "[enforce fail at
                # inline_container.cc] unexpected pos": give the caller the OSError, which says what happened
                if isinstance(e.__context__, OSError):
                    raise e.__context__ from e
                raise
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    os.replace(tmp, path)


def load(path: Path):
    return torch.load(Path(path), map_location="cpu", weights_only=False)


STATE, PREVIOUS = "state.pt", "state.prev.pt"


def save_state(obj, folder: Path) -> None:
    """``state.pt`` atomically, keeping the one before as ``state.prev.pt`` (a fallback for a state.pt that a
    full disk, a bad copy or a flaky file system corrupted after the write)."""
    folder = Path(folder)
    tmp = folder / (STATE + ".tmp")
    atomic_save(obj, tmp)  # complete and fsynced before anything is renamed
    if (folder / STATE).exists():
        os.replace(folder / STATE, folder / PREVIOUS)
    os.replace(tmp, folder / STATE)  # a kill between the two renames leaves PREVIOUS + the tmp: both found


def has_state(folder: Path) -> bool:
    folder = Path(folder)
    return any((folder / n).is_file() for n in (STATE, STATE + ".tmp", PREVIOUS))


REPLAY, REPLAY_DROPPED = "replay", "replay_dropped.json"


def replay_dropped(folder: Path) -> dict | None:
    """What :func:`drop_replay` recorded in a checkpoint folder ({} if the record cannot be read); None: the replay
    buffer was not dropped."""
    path = Path(folder) / REPLAY_DROPPED
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def drop_replay(folder: Path, step: int) -> int:
    """Delete the replay buffer (``replay/``) of a finished run's checkpoint folder, and ``state.prev.pt`` (the
    previous checkpoint: a finished run's ``state.pt`` is complete) -> bytes freed. The record
    ``replay_dropped.json`` is made durable first (temp file, fsync, rename, fsync of the folder), so a kill
    midway leaves a checkpoint that says its replay is gone, never a half-deleted buffer that a resume would
    load; a second call finishes a deletion cut short."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    replay, prev = folder / REPLAY, folder / PREVIOUS
    drop_prev = prev.is_file() and (folder / STATE).is_file()  # never the only checkpoint left
    freed = sum(p.stat().st_size for p in replay.iterdir() if p.is_file()) if replay.is_dir() else 0
    freed += prev.stat().st_size if drop_prev else 0
    if replay_dropped(folder) is None:
        tmp = folder / (REPLAY_DROPPED + ".tmp")
        with open(tmp, "w") as f:
            json.dump({"step": int(step), "bytes": freed}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, folder / REPLAY_DROPPED)
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    if replay.exists():
        shutil.rmtree(replay)
    if drop_prev:
        prev.unlink()
    return freed


class CheckpointError(RuntimeError):
    """No checkpoint file of a run could be read."""


def load_state(folder: Path) -> tuple[dict, Path]:
    """The newest readable trainer state of a checkpoint folder -> (state, its path).

    Tries ``state.pt``, then a complete ``state.pt.tmp`` (a kill between save_state's renames), then
    ``state.prev.pt``; warns when it falls back; raises CheckpointError when none exists or none loads."""
    import logging

    folder = Path(folder)
    errors = []
    for name in (STATE, STATE + ".tmp", PREVIOUS):
        path = folder / name
        if not path.is_file():
            continue
        try:
            state = load(path)
        except Exception as e:  # noqa: BLE001 - truncated zip, unpickling error, ...: try the next one
            errors.append(f"{name}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
            continue
        if errors:
            logging.getLogger("metricrl").warning("checkpoint %s could not be read (%s); using %s instead",
                                                  folder / STATE, "; ".join(errors), path.name)
        return state, path
    if not errors:
        raise CheckpointError(f"no checkpoint in {folder}")
    raise CheckpointError(f"no checkpoint file in {folder} can be read ({'; '.join(errors)}): they are corrupt "
                          "or truncated. Restore them from a copy, or move the run folder away and start over")


def global_rng_state() -> dict:
    state = {"python": random.getstate(), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_global_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def generator_state(rng: np.random.Generator) -> dict:
    return rng.bit_generator.state


def set_generator_state(rng: np.random.Generator, state: dict) -> None:
    rng.bit_generator.state = state
