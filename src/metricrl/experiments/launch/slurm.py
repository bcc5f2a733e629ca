"""The Slurm launcher (submitit): one job per run, or ``slurm.cluster=local|debug`` to try it here."""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from metricrl.experiments.sweeps import Run
from metricrl.experiments.launch.runs import (
    LaunchError, Outcome, _bar, _log, _outcome, _stop_label, build_command, execute, forwarded_env, run_state, taken,
    terminate,
)
from metricrl.experiments.launch.options import _check_memory, run_memory_gb, slurm_options


def import_submitit():
    """``import submitit`` without its import-time ``logging.config.dictConfig``, which closes every logging handler
    the process already has (absl's, set up by dm_control, then closes the stream it writes to: a notebook's or a
    test's stderr). Its logger gets the console handlers that config would give it; ``SUBMITIT_LOG_LEVEL`` is
    honoured (``NOCONFIG``: none)."""
    if "submitit" in sys.modules:
        return sys.modules["submitit"]
    asked = os.environ.get("SUBMITIT_LOG_LEVEL")
    os.environ["SUBMITIT_LOG_LEVEL"] = "NOCONFIG"
    try:
        import submitit
    finally:
        if asked is None:
            os.environ.pop("SUBMITIT_LOG_LEVEL", None)
        else:
            os.environ["SUBMITIT_LOG_LEVEL"] = asked
    level = (asked or "INFO").upper()
    if level != "NOCONFIG":
        import logging

        logger = logging.getLogger("submitit")
        fmt = logging.Formatter("%(name)s %(levelname)s (%(asctime)s) - %(message)s")
        out, err = logging.StreamHandler(sys.stdout), logging.StreamHandler(sys.stderr)
        out.addFilter(lambda record: record.levelno < logging.WARNING)  # warnings once, on stderr
        err.setLevel(logging.WARNING)
        for h in (err, out):
            h.setFormatter(fmt)
            logger.addHandler(h)
        logger.setLevel(int(level) if level.isdigit() else level)
    return submitit


class TrainJob:
    """A submitit-checkpointable train command: on time-out / pre-emption submitit calls
    ``checkpoint()``, which SIGTERMs the trainer (it checkpoints) and resubmits the same command, which
    then resumes from the run's checkpoint. (submitit looks for the method, not a base class: importing submitit
    runs its logging.config.dictConfig, which closes every logging handler already set up, so only the slurm
    launcher imports it.)"""

    def __init__(self, cmd: Sequence[str], run_dir: str, threads: int = 1, timeout: float | None = None,
                 env: dict[str, str] | None = None):
        self.cmd, self.run_dir, self.threads, self.timeout = list(cmd), str(run_dir), threads, timeout
        # taken where the job is submitted: a cluster with SBATCH_EXPORT=NONE gives the job none of it
        self.env = forwarded_env() if env is None else dict(env)
        self._proc: subprocess.Popen | None = None

    def __call__(self) -> int | str:
        def keep(proc):
            self._proc = proc
        if why := taken(self.run_dir):  # a job may start hours after its submission
            return why
        # Slurm signals every process of the job step (cgroup) with submitit's time-out signal, the trainer too,
        # which that signal (SIGUSR2) would kill before checkpoint() could SIGTERM it: the trainer blocks it.
        # die_with_parent: a job process killed outright (submitit local's cancel) stops its trainer too.
        usr = getattr(signal, "SIG" + os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2"), signal.SIGUSR2)
        return execute(self.cmd, self.run_dir, self.threads, self.timeout, on_start=keep, die_with_parent=True,
                       blocked=(usr,), env=getattr(self, "env", None))   # a job pickled before it had one

    def checkpoint(self, *args: Any, **kwargs: Any):
        submitit = import_submitit()

        if self._proc is not None:
            terminate(self._proc)
        fresh = TrainJob(self.cmd, self.run_dir, self.threads, self.timeout, getattr(self, "env", None))
        return submitit.helpers.DelayedSubmission(fresh, *args, **kwargs)

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_proc"] = None
        return d


NO_SLURM = "this machine has no Slurm (no `sbatch` on PATH)"


def no_slurm_here(cluster: str | None) -> bool:
    """launcher=slurm with ``slurm.cluster`` ``cluster`` cannot submit from this machine (the default cluster
    needs ``sbatch``; ``local`` / ``debug`` run the jobs here)."""
    return cluster is None and shutil.which("sbatch") is None


def launch_slurm(runs: Sequence[Run], train_cmd=None, threads: int = 1, timeout: float | None = None,
                 progress: bool = True, options: dict | None = None, folder: str | Path | None = None,
                 **_: Any) -> list[Outcome]:
    """Through ``submitit.AutoExecutor``. Options (``slurm.<key>=``): time (minutes or HH:MM:SS, default
    24:00:00), mem_gb (auto: what each run needs, at least 16), gpus (0), cpus (= threads), partition, account,
    qos, constraint, array_parallelism (256), max_array_size (1000: larger sweeps go as several arrays),
    max_num_timeout (requeues, 10), cluster (slurm | local | debug; default slurm, refused without `sbatch`),
    folder (logs; default <root>/<sweep>/.submitit), wait (true: block until done)."""
    submitit = import_submitit()

    opts = slurm_options(options, threads)
    folder = Path(opts["folder"] or folder or "submitit_logs")
    cluster = opts["cluster"]
    if cluster is None:
        if no_slurm_here(cluster):
            # submitit would quietly run every job on this machine instead
            raise LaunchError(f"launcher=slurm, but {NO_SLURM}: run the sweep from a Slurm login node, pass "
                              "slurm.cluster=local to run the jobs through submitit here, or use launcher=local")
        cluster = "slurm"   # submitit's own detection looks for `srun` and falls back to running jobs here
    max_array = opts["max_array_size"]
    if opts["mem"] == "auto":
        mem_of = {r.run_dir: float(max(16, math.ceil(run_memory_gb(r)[0]))) for r in runs}
    else:
        _check_memory(runs, opts["mem"])
        mem_of = {r.run_dir: opts["mem"] for r in runs}
    wait = opts["wait"]
    if cluster == "debug" and not wait:
        # submitit's debug executor runs a job in this process when its result is asked for: not waiting = never
        print("launcher=slurm: slurm.cluster=debug runs the jobs in this process, one after the other; ignoring "
              "slurm.wait=false", file=sys.stderr)
        wait = True
    try:
        ex = submitit.AutoExecutor(folder=folder, cluster=cluster, slurm_max_num_timeout=opts["max_num_timeout"])
    except RuntimeError as e:  # e.g. "Could not detect srun": sbatch without the rest of Slurm
        raise LaunchError(f"launcher=slurm: submitit cannot use this machine's Slurm ({e}); nothing was "
                          "submitted") from e
    params: dict[str, Any] = {
        "timeout_min": opts["timeout_min"],
        "gpus_per_node": opts["gpus"],
        "cpus_per_task": opts["cpus"],
        "tasks_per_node": 1,
        "nodes": 1,
        "name": opts["name"],
        "slurm_array_parallelism": opts["array_parallelism"],
        **opts["slurm"],
    }
    if opts["extra"]:
        params["slurm_additional_parameters"] = dict(opts["extra"])
    ex.update_parameters(**params)   # submitit drops slurm_* keys on non-slurm executors

    resumed = {r.run_dir: run_state(r.run_dir) != "new" for r in runs}
    fns = [TrainJob(build_command(r, train_cmd, threads), str(r.run_dir), threads, timeout) for r in runs]
    # one array per memory request, each cut to max_array_size (Slurm's MaxArraySize is 1001 by default)
    jobs: list[Any] = [None] * len(runs)
    by_mem: dict[float, list[int]] = {}
    for i, r in enumerate(runs):
        by_mem.setdefault(mem_of[r.run_dir], []).append(i)
    for mem, idx in by_mem.items():
        ex.update_parameters(mem_gb=mem)
        for start in range(0, len(idx), max_array):
            chunk = idx[start:start + max_array]
            with ex.batch():
                submitted = [ex.submit(fns[i]) for i in chunk]
            for i, j in zip(chunk, submitted):
                jobs[i] = j
    for r, j in zip(runs, jobs):
        _log(r.run_dir, f"submitted submitit job {j.job_id} (logs in {folder})")
    if not wait:
        return [Outcome(str(r.run_dir), None, "submitted", resumed[r.run_dir]) for r in runs]
    out: list[Outcome] = []
    bar = _bar(len(runs), progress, "runs")
    left = dict(zip(range(len(jobs)), jobs))
    deadline = None if timeout is None else time.time() + timeout * max(1, len(runs)) + 120
    try:
        _wait_submitit(runs, left, resumed, out, bar, deadline)
    except KeyboardInterrupt as e:
        # Ctrl-C stops the waiting, not the jobs: they belong to the cluster now
        bar.close()
        how = _stop_label(e)
        ids = " ".join(sorted({str(j.job_id).split("_")[0] for j in left.values()}))  # array jobs: their root id
        if cluster == "debug":   # the jobs ran in this process: the signal stopped the running one
            print(f"\n{how}: stopped; slurm.cluster=debug ran the jobs in this process, so the running trainer "
                  "checkpointed and nothing keeps running. Rerun the sweep command to resume", file=sys.stderr)
        elif cluster == "local":   # submitit's local jobs are processes of this machine, not Slurm jobs
            print(f"\n{how}: stopped waiting; {len(left)} job(s) that submitit started on this machine may keep "
                  f"running (pids {ids}; `kill <pid>` stops one, and it checkpoints on SIGTERM). Rerunning the sweep "
                  "command skips finished runs and runs whose trainer is still running (its run-folder lock is held)",
                  file=sys.stderr)
        else:
            print(f"\n{how}: stopped waiting; {len(left)} submitted job(s) keep running on the cluster. `scancel "
                  f"{ids}` stops them (each checkpoints on SIGTERM). Rerunning the sweep command skips finished "
                  "runs and runs whose trainer is still running (its run-folder lock is held)", file=sys.stderr)
        raise
    bar.close()
    return out


def _wait_submitit(runs, left: dict, resumed: dict, out: list, bar, deadline) -> None:
    while left:
        for i, job in list(left.items()):
            if job.done():
                try:
                    rc = job.result()
                except Exception as e:  # noqa: BLE001
                    _log(runs[i].run_dir, f"submitit job {job.job_id} failed: {e!r}")
                    rc = None
                out.append(_outcome(runs[i], rc, resumed[runs[i].run_dir]))
                bar.update(1)
                del left[i]
        if left:
            if deadline is not None and time.time() > deadline:
                for i, job in left.items():
                    job.cancel(check=False)
                    out.append(_outcome(runs[i], None, resumed[runs[i].run_dir]))
                break
            time.sleep(0.5)
