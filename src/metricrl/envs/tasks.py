"""The task table: the paper's 20 state tasks and 14 pixel tasks (reference-facts §9.6, decisions #2)."""

from __future__ import annotations

import difflib
import logging
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Task",
    "STATE_TASKS",
    "PIXEL_TASKS",
    "CASE_STUDY_TASKS",
    "ALL_TASKS",
    "TASKS",
    "get_task",
    "register_task",
    "NOISE_RATIOS",
]

log = logging.getLogger("metricrl")

CONTROL_STEPS_PER_EPISODE = 1000

# Paper App. F.1 (decisions #2): 4 by default.
_ACTION_REPEAT = {
    "cartpole/swingup": 8,
    "cartpole/swingup_sparse": 8,
    "finger/spin": 2,
    "walker/stand": 2,
    "walker/walk": 2,
    "walker/run": 2,
}

# Paper tab:state_levels, ascending difficulty.
STATE_TASKS: tuple[str, ...] = (
    "ball_in_cup/catch", "cartpole/balance", "cartpole/balance_sparse", "walker/stand",
    "cartpole/swingup", "walker/walk", "reacher/easy", "finger/spin", "quadruped/walk",
    "cartpole/swingup_sparse", "reacher/hard", "finger/turn_easy", "walker/run", "cheetah/run",
    "pendulum/swingup", "quadruped/run", "finger/turn_hard", "hopper/stand", "acrobot/swingup",
    "hopper/hop",
)

# Paper tab:pixel_levels, ascending difficulty.
PIXEL_TASKS: tuple[str, ...] = (
    "cartpole/balance", "cartpole/balance_sparse", "walker/stand", "finger/spin",
    "cartpole/swingup", "ball_in_cup/catch", "walker/walk", "point_mass/easy",
    "cartpole/swingup_sparse", "reacher/easy", "pendulum/swingup", "cheetah/run", "walker/run",
    "hopper/hop",
)

# Tables tab:5.2ln, §5.2, §5.3.
CASE_STUDY_TASKS: tuple[str, ...] = (
    "cartpole/balance", "finger/turn_easy", "walker/run", "quadruped/run", "finger/turn_hard",
    "hopper/hop",
)

# Paper tab:noise-ratios (reference-facts §14.5): fraction of background-masked pixels, in percent.
NOISE_RATIOS: dict[str, float] = {
    "cartpole/balance": 98.3, "cartpole/balance_sparse": 98.3, "walker/stand": 92.6,
    "finger/spin": 94.3, "cartpole/swingup": 98.3, "ball_in_cup/catch": 99.0, "walker/walk": 92.6,
    "point_mass/easy": 99.7, "cartpole/swingup_sparse": 98.3, "reacher/easy": 96.5,
    "pendulum/swingup": 98.9, "cheetah/run": 95.4, "walker/run": 92.6, "hopper/hop": 97.3,
}


@dataclass(frozen=True)
class Task:
    """One DMC task as the paper runs it (or as a user registered it: :func:`register_task`)."""

    name: str                 # "domain/task"
    domain: str
    task: str
    action_repeat: int
    camera_id: int = 0
    state: bool = True        # runs with obs=state: the paper's state benchmark, or a registered task
    pixels: bool = False      # runs with obs=pixels: the paper's pixel benchmark, or a registered task
    noise_ratio: float | None = None   # paper tab:noise-ratios (percent), pixel tasks only
    registered: bool = False  # added by register_task, not one of the paper's

    @property
    def reward_range(self) -> tuple[float, float]:
        """Reward per agent step: [0, action_repeat] (sum of per-control-step rewards in [0, 1])."""
        return (0.0, float(self.action_repeat))

    @property
    def episode_steps(self) -> int:
        """Agent steps per episode: ceil(1000 / action_repeat)."""
        return -(-CONTROL_STEPS_PER_EPISODE // self.action_repeat)

    @property
    def gym_name(self) -> str:
        return f"{self.domain}-{self.task}"


def _build() -> dict[str, Task]:
    names = list(dict.fromkeys(STATE_TASKS + PIXEL_TASKS))
    out = {}
    for n in names:
        dom, tk = n.split("/")
        out[n] = Task(
            name=n, domain=dom, task=tk, action_repeat=_ACTION_REPEAT.get(n, 4), camera_id=0,
            state=n in STATE_TASKS, pixels=n in PIXEL_TASKS, noise_ratio=NOISE_RATIOS.get(n),
        )
    return out


TASKS: dict[str, Task] = _build()
_PAPER: dict[str, Task] = dict(TASKS)   # as the paper runs them, whatever register_task(overwrite=True) did since
ALL_TASKS: tuple[str, ...] = tuple(TASKS)


def _normalise(name: str) -> str:
    s = str(name).strip()
    for sep in (":", "-", "."):
        if "/" not in s and sep in s:
            dom, _, tk = s.partition(sep)
            s = f"{dom}/{tk}"
    return s


def _lookup(key: str) -> Task | None:
    # the user's plugins first (once per process): they may register this task, or overwrite a paper task
    from metricrl.plugins import load_plugins

    load_plugins()
    return TASKS.get(key)


def get_task(name: str | Task, obs: str | None = None) -> Task:
    """Look up a task by "domain/task" (also accepts "domain-task").

    With ``obs`` ("state" or "pixels") the task must belong to that benchmark (a new registered task belongs to
    both).
    Unknown names raise a ``ValueError`` listing the valid names and the closest match.
    """
    if obs not in (None, "state", "pixels"):
        raise ValueError(f"obs={obs!r}: choose 'state' or 'pixels' (or None for any task)")
    if isinstance(name, Task):
        task = name
    else:
        key = _normalise(name)
        task = _lookup(key)
        if task is None:
            if _in_suite(key):
                raise ValueError(f"Unknown task {name!r}: it is a DeepMind Control task the paper does not run; "
                                 f"register it first: register_task({key!r}) from metricrl.envs, in a file named in "
                                 f"METRICRL_PLUGINS for the command line and sweeps (docs/envs.md \"Your own task\")")
            valid = ALL_TASKS if obs is None else (STATE_TASKS if obs == "state" else PIXEL_TASKS)
            valid = (*valid, *(n for n, t in TASKS.items() if n not in _PAPER and (obs is None or getattr(t, obs))))
            close = difflib.get_close_matches(key, list(TASKS), n=1, cutoff=0.5)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"Unknown task {name!r}.{hint} Valid tasks: {', '.join(valid)} (another DeepMind "
                             "Control task: metricrl.envs.register_task, docs/envs.md)")
    if obs == "pixels" and not task.pixels:
        raise ValueError(
            f"Task {task.name!r} is not one of the paper's 14 pixel tasks. Pixel tasks: {', '.join(PIXEL_TASKS)}"
        )
    if obs == "state" and not task.state:
        raise ValueError(
            f"Task {task.name!r} is not one of the paper's 20 state tasks. State tasks: {', '.join(STATE_TASKS)}"
        )
    return task


def _in_suite(name: str) -> bool:
    """``name`` ("domain/task") is one of dm_control's suite tasks."""
    from dm_control import suite

    return tuple(name.split("/", 1)) in suite.ALL_TASKS


def _whole(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, np.integer))


def register_task(name: str, action_repeat: int = 4, camera_id: int = 0, overwrite: bool = False) -> Task:
    """Add a DeepMind Control suite task the paper does not run (e.g. ``"humanoid/walk"``), so that ``task=`` of
    ``metricrl train``, the sweeps, :func:`make` and the gymnasium ids take it with every distraction.

    ``action_repeat``: agent steps repeat the action this many control steps (the paper: 4, or 8 / 2 for the tasks
    of App. F.1); ``camera_id``: the camera pixel observations render from. It runs with state and pixel
    observations, every distraction and ID / OOD evaluation, and gets gymnasium ids. Episodes last 1,000 control
    steps like the paper's, whatever the task's own time limit. Put the call in a plugin (``$METRICRL_PLUGINS``,
    as for presets) so that sweeps' trainers and resumes see it. Registering a name again replaces it; a name of
    the paper's table is refused unless ``overwrite=True`` (it then stays in the paper's benchmark sets)."""
    name = name.strip() if isinstance(name, str) else name
    if not isinstance(name, str) or name.count("/") != 1 or not all(name.split("/")):
        raise ValueError(f"task name {name!r}: use 'domain/task' as dm_control names it, e.g. 'humanoid/walk'")
    if name in _PAPER and not overwrite:
        raise ValueError(f"task {name!r} is one of the paper's: it runs as the paper does (action repeat "
                         f"{_PAPER[name].action_repeat}); pass overwrite=True to change it anyway")
    if not _whole(action_repeat) or not 1 <= action_repeat <= CONTROL_STEPS_PER_EPISODE:
        raise ValueError(f"action_repeat={action_repeat!r}: an integer from 1 to {CONTROL_STEPS_PER_EPISODE}")
    if not _whole(camera_id) or camera_id < 0:
        raise ValueError(f"camera_id={camera_id!r}: a camera index >= 0 (0: dm_control's default camera)")
    from dm_control import suite

    domain, task = name.split("/")
    if not _in_suite(name):
        same = sorted(f"{d}/{k}" for d, k in suite.ALL_TASKS if d == domain)
        close = difflib.get_close_matches(name, [f"{d}/{k}" for d, k in suite.ALL_TASKS], n=1, cutoff=0.5)
        raise ValueError(f"dm_control's suite has no task {name!r}: "
                         + (f"domain {domain!r} has {', '.join(same)}" if same else
                            f"no domain {domain!r}{f'; did you mean {close[0]!r}?' if close else ''} (domains: "
                            f"{', '.join(sorted({d for d, _ in suite.ALL_TASKS}))})"))
    if domain == "lqr":   # the one suite domain outside [0, 1] rewards: metric bounds and MaxNorm radii assume them
        raise ValueError(f"{name}: LQR's reward (1 - cost) has no lower bound and its episodes end when solved, "
                         "while metricrl's tasks reward in [0, 1] per control step over 1,000 steps (the metric "
                         "methods' bounds derive from it); it cannot be registered")
    ncam = suite.load(domain, task).physics.model.ncam   # a missing camera would only show at the first render
    if camera_id >= ncam:
        raise ValueError(f"camera_id={camera_id}: {name} has {ncam} camera(s)"
                         + (f", 0 to {ncam - 1}" if ncam else ": it cannot render pixel observations"))
    paper = _PAPER.get(name)
    if paper is not None:
        log.warning("task %r: the paper's settings replaced (overwrite=True): action_repeat %d -> %d, camera %d -> %d",
                    name, paper.action_repeat, action_repeat, paper.camera_id, camera_id)
    TASKS[name] = spec = Task(name=name, domain=domain, task=task, action_repeat=int(action_repeat),
                              camera_id=int(camera_id), state=paper.state if paper else True,
                              pixels=paper.pixels if paper else True, noise_ratio=paper.noise_ratio if paper else None,
                              registered=True)
    from .registration import register_task_ids

    register_task_ids(spec)
    return spec
