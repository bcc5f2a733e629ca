"""gymnasium registration: ``metricrl/<domain>-<task>-<obs>-<distraction>-v0``.

E.g. ``gymnasium.make("metricrl/cheetah-run-state-gaussian-v0", seed=0, noise_dim=16)``; every keyword of
:func:`metricrl.envs.make` (seed, split, settings) can be passed to ``gymnasium.make``.
"""

from __future__ import annotations

import gymnasium as gym

from .distractions import PIXEL_DISTRACTIONS, STATE_DISTRACTIONS
from .tasks import PIXEL_TASKS, STATE_TASKS, get_task

__all__ = ["gym_id", "register_all"]

NAMESPACE = "metricrl"


def gym_id(task: str, obs: str = "state", distraction: str = "none") -> str:
    """The registered id of (task, obs, distraction); raises ``ValueError`` for a combination that is not one.

    Only the paper's benchmarks are registered: a task outside the 20 state / 14 pixel tasks (e.g.
    point_mass/easy with state observations) has no id; build it with :func:`metricrl.envs.make`.
    """
    if obs not in ("state", "pixels"):
        raise ValueError(f"obs must be 'state' or 'pixels', got {obs!r}")
    valid = STATE_DISTRACTIONS if obs == "state" else PIXEL_DISTRACTIONS
    if distraction not in valid:
        raise ValueError(f"Unknown {obs} distraction {distraction!r}; valid for obs={obs!r}: {', '.join(valid)}")
    try:
        t = get_task(task, obs=obs)
    except ValueError as e:
        raise ValueError(f"{e}. Only the benchmark's tasks have gymnasium ids; use metricrl.envs.make(...) for "
                         "other tasks.") from None
    return f"{NAMESPACE}/{t.domain}-{t.task}-{obs}-{distraction}-v0"


def _entry(task, obs, distraction, **kwargs):
    from .dmc import make

    return make(task, obs=obs, distraction=distraction, **kwargs)


def register_all() -> list[str]:
    ids = []
    for obs, tasks, dists in (("state", STATE_TASKS, STATE_DISTRACTIONS), ("pixels", PIXEL_TASKS, PIXEL_DISTRACTIONS)):
        for t in tasks:
            for d in dists:
                env_id = gym_id(t, obs, d)
                if env_id not in gym.registry:
                    gym.register(env_id, entry_point=_entry, kwargs={"task": t, "obs": obs, "distraction": d},
                                 disable_env_checker=True)
                ids.append(env_id)
    return ids
