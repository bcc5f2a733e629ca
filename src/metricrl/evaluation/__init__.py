"""Evaluation: episodic return and the denoising factor (issue #4). See docs/architecture.md."""

from .df import DFAccumulator, DFResult, denoising_factor, encode, eval_mode
from .rollout import EvalResult, Rollout, collect_rollout, evaluate, rollout_df

__all__ = [
    "DFResult",
    "DFAccumulator",
    "denoising_factor",
    "encode",
    "eval_mode",
    "EvalResult",
    "Rollout",
    "collect_rollout",
    "rollout_df",
    "evaluate",
]
