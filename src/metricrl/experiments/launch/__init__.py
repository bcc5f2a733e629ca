"""Launch sweep runs through existing engines: a local process pool, submitit (Slurm) or Ray.

Every engine runs the same thing: the train command as a subprocess,
``[*train_cmd, *run.args(), "keep_replay=false", f"threads={threads}", f"out={run_dir}"]`` (``keep_replay``
unless the run sets it: :data:`SWEEP_RUN_DEFAULTS`), with its stdout/stderr
appended to ``<run_dir>/run.log``. A run is finished iff ``<run_dir>/summary.json`` says
``"status": "finished"``; finished runs are skipped, unfinished ones are simply re-run (the trainer
resumes from its checkpoint in the same directory).

One module a concept: runs (run state, the train command, the subprocess), options (slurm.* / ray.*), local,
slurm, ray_cluster (the three launchers) and sweep (launch_sweep)."""

from metricrl.experiments.launch.runs import (  # noqa: F401
    LAUNCHERS, DEFAULT_TRAIN_CMD, Stopped, LaunchError, default_train_cmd, read_summary, run_state, is_finished,
    is_busy, run_status, pending_runs, SWEEP_RUN_DEFAULTS, build_command, execs_trainer, execute, terminate,
    Outcome, taken,
)
from metricrl.experiments.launch.options import (  # noqa: F401
    SLURM_OPTIONS, RAY_OPTIONS, slurm_options, ray_options, check_launcher_options, TRAINER_OVERHEAD_GB,
    run_memory_gb,
)
from metricrl.experiments.launch.local import auto_jobs, launch_local  # noqa: F401
from metricrl.experiments.launch.slurm import (  # noqa: F401
    import_submitit, TrainJob, NO_SLURM, no_slurm_here, launch_slurm,
)
from metricrl.experiments.launch.ray_cluster import launch_ray  # noqa: F401
from metricrl.experiments.launch.sweep import launch, launch_sweep  # noqa: F401

__all__ = [
    "LAUNCHERS",
    "DEFAULT_TRAIN_CMD",
    "Stopped",
    "LaunchError",
    "default_train_cmd",
    "read_summary",
    "run_state",
    "is_finished",
    "is_busy",
    "run_status",
    "pending_runs",
    "SWEEP_RUN_DEFAULTS",
    "build_command",
    "execs_trainer",
    "execute",
    "terminate",
    "Outcome",
    "taken",
    "SLURM_OPTIONS",
    "RAY_OPTIONS",
    "slurm_options",
    "ray_options",
    "check_launcher_options",
    "TRAINER_OVERHEAD_GB",
    "run_memory_gb",
    "auto_jobs",
    "launch_local",
    "import_submitit",
    "TrainJob",
    "NO_SLURM",
    "no_slurm_here",
    "launch_slurm",
    "launch_ray",
    "launch",
    "launch_sweep",
]
