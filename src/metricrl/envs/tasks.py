"""The task table: the paper's 20 state tasks and 14 pixel tasks (reference-facts §9.6, decisions #2)."""

from __future__ import annotations

import difflib
from dataclasses import dataclass

__all__ = [
    "Task",
    "STATE_TASKS",
    "PIXEL_TASKS",
    "CASE_STUDY_TASKS",
    "ALL_TASKS",
    "TASKS",
    "get_task",
    "NOISE_RATIOS",
]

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
    """One DMC task as the paper runs it."""

    name: str                 # "domain/task"
    domain: str
    task: str
    action_repeat: int
    camera_id: int = 0
    state: bool = True        # in the paper's state benchmark
    pixels: bool = False      # in the paper's pixel benchmark
    noise_ratio: float | None = None   # paper tab:noise-ratios (percent), pixel tasks only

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
ALL_TASKS: tuple[str, ...] = tuple(TASKS)


def _normalise(name: str) -> str:
    s = str(name).strip()
    for sep in (":", "-", "."):
        if "/" not in s and sep in s:
            dom, _, tk = s.partition(sep)
            s = f"{dom}/{tk}"
    return s


def get_task(name: str | Task, obs: str | None = None) -> Task:
    """Look up a task by "domain/task" (also accepts "domain-task").

    With ``obs`` ("state" or "pixels") the task must belong to that benchmark. Unknown names raise a
    ``ValueError`` listing the valid names and the closest match.
    """
    if obs not in (None, "state", "pixels"):
        raise ValueError(f"obs={obs!r}: choose 'state' or 'pixels' (or None for any task)")
    if isinstance(name, Task):
        task = name
    else:
        key = _normalise(name)
        if key not in TASKS:
            valid = ALL_TASKS if obs is None else (STATE_TASKS if obs == "state" else PIXEL_TASKS)
            close = difflib.get_close_matches(key, list(TASKS), n=1, cutoff=0.5)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"Unknown task {name!r}.{hint} Valid tasks: {', '.join(valid)}")
        task = TASKS[key]
    if obs == "pixels" and not task.pixels:
        raise ValueError(
            f"Task {task.name!r} is not one of the paper's 14 pixel tasks. Pixel tasks: {', '.join(PIXEL_TASKS)}"
        )
    if obs == "state" and not task.state:
        raise ValueError(
            f"Task {task.name!r} is not one of the paper's 20 state tasks. State tasks: {', '.join(STATE_TASKS)}"
        )
    return task
