"""Distracting DeepMind Control environments (issue #2). See docs/envs.md."""

from __future__ import annotations

import logging as _logging
import os as _os

if not _os.environ.get("MUJOCO_GL"):
    # Must happen before dm_control / mujoco rendering is imported anywhere.
    _os.environ["MUJOCO_GL"] = "egl"
elif _os.environ["MUJOCO_GL"].lower() not in ("egl", "osmesa", "glfw"):
    _logging.getLogger(__name__).warning(
        "MUJOCO_GL=%r is not one of egl, osmesa, glfw; pixel rendering may fail.", _os.environ["MUJOCO_GL"])

from .tasks import (ALL_TASKS, CASE_STUDY_TASKS, NOISE_RATIOS, PIXEL_TASKS, STATE_TASKS, TASKS, Task,  # noqa: E402
                    get_task, register_task)
from .distractions import PIXEL_DISTRACTIONS, STATE_DISTRACTIONS  # noqa: E402
from .dmc import DistractingDMCEnv, make  # noqa: E402
from .vector import DistractingVectorEnv, make_vector  # noqa: E402
from .registration import gym_id, register_all  # noqa: E402

register_all()

__all__ = [
    "make", "make_vector", "get_task", "register_task", "Task", "TASKS", "ALL_TASKS", "STATE_TASKS", "PIXEL_TASKS",
    "CASE_STUDY_TASKS", "NOISE_RATIOS", "STATE_DISTRACTIONS", "PIXEL_DISTRACTIONS", "DistractingDMCEnv",
    "DistractingVectorEnv", "gym_id", "register_all",
]
