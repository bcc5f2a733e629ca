"""gymnasium registration: ``metricrl/<domain>-<task>-<obs>-<distraction>-v0``.

E.g. ``gymnasium.make("metricrl/cheetah-run-state-gaussian-v0", seed=0, noise_dim=16)``; every keyword of
:func:`metricrl.envs.make` (seed, split, settings) can be passed to ``gymnasium.make``.
"""

from __future__ import annotations

import gymnasium as gym

from .distractions import PIXEL_DISTRACTIONS, STATE_DISTRACTIONS
from .tasks import PIXEL_TASKS, STATE_TASKS, TASKS, Task, get_task

__all__ = ["gym_id", "register_all", "register_task_ids"]

NAMESPACE = "metricrl"


def gym_id(task: str, obs: str = "state", distraction: str = "none") -> str:
    """The registered id of (task, obs, distraction); raises ``ValueError`` for a combination that is not one.

    The paper's benchmarks are registered, and a new task of :func:`metricrl.envs.register_task` with either obs
    type: a paper task outside its 20 state / 14 pixel tasks (e.g. point_mass/easy with state observations) has no
    id; build it with :func:`metricrl.envs.make`.
    """
    if obs not in ("state", "pixels"):
        raise ValueError(f"obs must be 'state' or 'pixels', got {obs!r}")
    valid = STATE_DISTRACTIONS if obs == "state" else PIXEL_DISTRACTIONS
    if distraction not in valid:
        raise ValueError(f"Unknown {obs} distraction {distraction!r}; valid for obs={obs!r}: {', '.join(valid)}")
    try:
        t = get_task(task, obs=obs)
    except ValueError as e:
        raise ValueError(f"{e}. Only the benchmark's tasks (and registered ones) have gymnasium ids; use "
                         "metricrl.envs.make(...) for other tasks.") from None
    return _id(t, obs, distraction)


def _id(task: Task, obs: str, distraction: str) -> str:
    return f"{NAMESPACE}/{task.domain}-{task.task}-{obs}-{distraction}-v0"


def _entry(task, obs, distraction, **kwargs):
    from .dmc import make

    return make(task, obs=obs, distraction=distraction, **kwargs)


def _register(task: Task, obs: str, distraction: str) -> str:
    # from the Task itself, not get_task: this runs while metricrl.envs is imported, before any plugin may be
    env_id = _id(task, obs, distraction)
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=_entry, kwargs={"task": task.name, "obs": obs, "distraction": distraction},
                     disable_env_checker=True)
    return env_id


def register_all() -> list[str]:
    """The ids of the paper's benchmarks: its 20 state tasks with the state distractions, its 14 pixel tasks with
    the pixel ones."""
    return [_register(TASKS[t], obs, d)
            for obs, tasks, dists in (("state", STATE_TASKS, STATE_DISTRACTIONS), ("pixels", PIXEL_TASKS, PIXEL_DISTRACTIONS))
            for t in tasks for d in dists]


def register_task_ids(task: Task) -> list[str]:
    """The ids of a task added by :func:`metricrl.envs.register_task`: every distraction of each obs type it belongs
    to (both for a new task; a paper task changed with ``overwrite=True`` keeps its benchmarks)."""
    return [_register(task, obs, d)
            for obs, dists in (("state", STATE_DISTRACTIONS), ("pixels", PIXEL_DISTRACTIONS))
            if getattr(task, obs) for d in dists]
