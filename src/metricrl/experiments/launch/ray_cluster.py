"""The Ray launcher: one task per run on a local or existing Ray cluster, each running the trainer as a
subprocess."""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Sequence

from metricrl.experiments.sweeps import Run
from metricrl.experiments.launch.runs import (
    LaunchError, Outcome, _bar, _log, _outcome, _stop_label, build_command, execute, forwarded_env, run_state,
    taken,
)
from metricrl.experiments.launch.options import _ray_too_big, ray_options


def _ray_execute(cmd, run_dir, threads, timeout, cwd=None, env=None):
    # a Ray worker can be killed outright (Ctrl-C's shutdown, a cancel, a lost node) without running any Python
    # handler: the trainer (its own session) would train on as an orphan holding the run's lock
    if why := taken(run_dir):
        return why
    # the sweep's folder where this node has it (a shared file system): a worker's own is its raylet's
    return execute(cmd, run_dir, threads, timeout, die_with_parent=True,
                   cwd=cwd if cwd and os.path.isdir(cwd) else None, env=env)


def launch_ray(runs: Sequence[Run], train_cmd=None, threads: int = 1, timeout: float | None = None,
               progress: bool = True, options: dict | None = None, **_: Any) -> list[Outcome]:
    """Through Ray. Options (``ray.<key>=``): address (an existing cluster, e.g. ``auto`` or
    ``ray://host:10001``; default: start a local one), num_cpus (local cluster size), num_cpus_per_run
    (= threads), num_gpus_per_run (0). A local cluster started here is shut down at the end; an already
    initialised Ray (``ray.is_initialized()``) is used as is."""
    import ray

    opts = ray_options(options, threads)
    started = False
    if not ray.is_initialized():
        address = opts["address"]
        on_term = signal.getsignal(signal.SIGTERM)
        try:
            if address:
                ray.init(address=str(address), log_to_driver=False)
            else:
                ray.init(num_cpus=opts["num_cpus"], include_dashboard=False,
                         log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            where = (f"connect to the Ray cluster at ray.address={address}" if address
                     else "start a local Ray instance")
            raise LaunchError(f"launcher=ray: cannot {where} ({str(e).splitlines()[0]}). Start a cluster first "
                              "(`ray start --head`), pass its address, or leave ray.address unset for a local "
                              "one") from e
        started = True
        if callable(on_term) and threading.current_thread() is threading.main_thread():
            # ray.init replaced it with a sys.exit; `metricrl sweep`'s SIGTERM = Ctrl-C (checkpoint the trainers)
            signal.signal(signal.SIGTERM, on_term)
    try:
        have = ray.cluster_resources()
        for kind, need in (("CPU", opts["num_cpus_per_run"]), ("GPU", opts["num_gpus_per_run"])):
            if need > have.get(kind, 0):   # Ray queues such a task forever, silently
                msg = _ray_too_big(kind, need, have.get(kind, 0), local=not opts["address"])
                if not opts["address"]:
                    raise LaunchError(msg)
                print(f"metricrl sweep: warning: {msg}", file=sys.stderr)
        task = ray.remote(_ray_execute).options(
            num_cpus=opts["num_cpus_per_run"], num_gpus=opts["num_gpus_per_run"], max_retries=0)
        resumed = {r.run_dir: run_state(r.run_dir) != "new" for r in runs}
        # absolute paths: a worker's working directory is its raylet's (where `ray start` ran), not this one's,
        # so a relative root=runs would train into another folder (another node's disk) than the one checked here
        there = [dataclasses.replace(r, run_dir=Path(r.run_dir).absolute()) for r in runs]
        env = forwarded_env()   # the workers of a cluster started elsewhere lack this process's METRICRL_PLUGINS
        refs = {task.remote(build_command(a, train_cmd, threads), str(a.run_dir), threads, timeout, os.getcwd(),
                            env): r for r, a in zip(runs, there)}
        out: list[Outcome] = []
        bar = _bar(len(runs), progress, "runs")
        left = list(refs)
        try:
            _wait_ray(ray, refs, left, resumed, out, bar, timeout)
        except KeyboardInterrupt as e:
            # as the local launcher: nothing more starts, and each running task's execute() SIGTERMs its trainer,
            # which stops at its episode end with a checkpoint. Ray kills a dead worker's children with SIGKILL,
            # so the tasks must end before any shutdown; a second Ctrl-C leaves at once.
            bar.close()
            print(f"\n{_stop_label(e)}: stopping {len(left)} Ray task(s); running trainers stop at the end of "
                  "their episode with a checkpoint (Ctrl-C again to leave now); rerun the same sweep command to resume",
                  file=sys.stderr)
            _cancel_ray(ray, left)
            raise
        bar.close()
        return out
    finally:
        if started and not opts["keep"]:
            ray.shutdown()


def _cancel_ray(ray, refs: list, grace: float = 150.0) -> None:
    """Cancel tasks so that their trainers checkpoint: a KeyboardInterrupt in each task (execute() SIGTERMs the
    trainer and waits for it), then wait for them; a second Ctrl-C stops the waiting."""
    for ref in refs:
        ray.cancel(ref, force=False)
    try:
        ray.wait(list(refs), num_returns=len(refs), timeout=grace)
    except KeyboardInterrupt:
        pass


def _wait_ray(ray, refs: dict, left: list, resumed: dict, out: list, bar, timeout) -> None:
    """Collect finished tasks into ``out``; ``left`` (mutated in place) holds the refs still running."""
    while left:
        done, rest = ray.wait(left, num_returns=1, timeout=None if timeout is None else timeout + 60)
        left[:] = rest
        if not done:
            _cancel_ray(ray, left)
            out.extend(_outcome(refs[ref], None, resumed[refs[ref].run_dir]) for ref in left)
            break
        for ref in done:
            r = refs[ref]
            try:
                rc = ray.get(ref)
            except Exception as e:  # noqa: BLE001
                _log(r.run_dir, f"ray task failed: {e!r}")
                rc = None
            out.append(_outcome(r, rc, resumed[r.run_dir]))
            bar.update(1)
