"""``launch_sweep``: the pending runs of a sweep through one launcher, a summary of the outcome in
``<root>/<sweep>/sweep_summary.json``, and the checks of its arguments before any run folder is read."""

from __future__ import annotations

import numbers
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from metricrl.experiments.sweeps import Run
from metricrl.experiments.launch.runs import (
    LAUNCHERS, Outcome, _touched_since, _whole, _why_failed, _write_json, pending_runs, run_status,
)
from metricrl.experiments.launch.local import launch_local
from metricrl.experiments.launch.slurm import launch_slurm
from metricrl.experiments.launch.ray_cluster import launch_ray


def launch(runs: Sequence[Run], launcher: str = "local", **kw: Any) -> list[Outcome]:
    """``runs`` through one launcher (``kw``: that launcher's arguments) -> their outcomes."""
    if launcher == "local":
        return launch_local(runs, **kw)
    if launcher == "slurm":
        return launch_slurm(runs, **kw)
    if launcher == "ray":
        return launch_ray(runs, **kw)
    raise ValueError(f"launcher={launcher!r}; choose one of {', '.join(LAUNCHERS)}")


def _check_launch_args(launcher: str, threads: Any, jobs: Any, timeout: Any, max_runs: Any) -> None:
    """What `metricrl sweep` checks on its command line, for Python callers: before any run folder is read."""
    if launcher not in LAUNCHERS:
        raise ValueError(f"launcher={launcher!r}; choose one of {', '.join(LAUNCHERS)}")
    if not _whole(threads) or threads < 1:
        raise ValueError(f"threads={threads!r}: expected an integer >= 1 (torch threads per run)")
    if jobs != "auto" and (not _whole(jobs) or jobs < 1):   # jobs=0 ran one at a time, 'many' was int()'s error
        raise ValueError(f"jobs={jobs!r}: expected 'auto' or an integer >= 1 (runs at a time)")
    if timeout is not None and not (isinstance(timeout, numbers.Real) and not isinstance(timeout, bool)
                                    and timeout > 0):
        raise ValueError(f"timeout={timeout!r}: expected None or a number of seconds > 0")
    if max_runs is not None and (not _whole(max_runs) or max_runs < 0):
        raise ValueError(f"max_runs={max_runs!r}: expected None (no limit) or an integer >= 0")


def launch_sweep(runs: Sequence[Run], sweep: str, root: str | Path = "runs", launcher: str = "local",
                 train_cmd: Sequence[str] | None = None, threads: int = 1, jobs: int | str = "auto",
                 timeout: float | None = None, max_runs: int | None = None, progress: bool = True,
                 options: dict | None = None, out=None, retry_diverged: bool = False) -> dict:
    """Skip finished (and, unless ``retry_diverged``, diverged) runs, launch the rest, print and write
    ``<root>/<sweep>/sweep_summary.json``."""
    _check_launch_args(launcher, threads, jobs, timeout, max_runs)
    out = out or sys.stdout
    root = Path(root)
    t0 = time.time()
    status = run_status(runs)
    todo = pending_runs(runs, max_runs, status, retry_diverged)
    skipped = [r.run_dir for r, state, _ in status if state == "finished"]
    diverged = [] if retry_diverged else [r.run_dir for r, state, b in status if state == "diverged" and not b]
    busy = [r.run_dir for r, _, b in status if b]
    held = len(runs) - len(skipped) - len(diverged) - len(busy) - len(todo)
    kw: dict[str, Any] = dict(train_cmd=train_cmd, threads=threads, jobs=jobs, timeout=timeout,
                              progress=progress, options=options)
    if launcher == "slurm":
        kw["folder"] = root / sweep / ".submitit"
    path = root / sweep / "sweep_summary.json"
    try:
        outcomes = launch(todo, launcher, **kw) if todo else []
    except KeyboardInterrupt:
        # the previous invocation's summary must not stand for this one: what is known now, marked interrupted
        states = [state for _, state, _ in run_status(runs)]
        started = sum(_touched_since(Path(r.run_dir) / "run.log", t0) for r in todo)  # execute opens it first
        _write_json(path, {"sweep": sweep, "launcher": launcher, "root": str(root), "total": len(runs),
                           "interrupted": True, "launched": started, "to_launch": len(todo),
                           "finished": states.count("finished"),
                           "diverged": states.count("diverged"), "wall_time_s": round(time.time() - t0, 2),
                           "logs": "each run's stdout/stderr: <run_dir>/run.log"})
        raise
    done = [o for o in outcomes if o.ok]
    submitted = [o for o in outcomes if o.status == "submitted"]
    failed = [o for o in outcomes if not o.ok and o.status != "submitted" and not o.taken]
    # runs another process finished or held by the time their turn came: not this sweep's failures
    skipped += [Path(o.run_dir) for o in outcomes if o.taken == "skipped"]
    busy += [Path(o.run_dir) for o in outcomes if o.taken == "busy"]
    summary = {
        "sweep": sweep, "launcher": launcher, "root": str(root), "total": len(runs),
        "launched": len(todo), "done": len(done), "failed": len(failed),
        "resumed": sum(o.resumed and not o.taken for o in outcomes), "skipped": len(skipped), "busy": len(busy),
        "busy_runs": [str(d) for d in busy], "not_launched": held,
        "diverged": len(diverged), "diverged_runs": [str(d) for d in diverged],
        "submitted": len(submitted), "wall_time_s": round(time.time() - t0, 2),
        "failed_runs": [{"run_dir": o.run_dir, "rc": o.rc, "status": o.status,
                         "log": str(Path(o.run_dir) / "run.log")} for o in failed],
        "logs": "each run's stdout/stderr: <run_dir>/run.log",
    }
    _write_json(path, summary)
    print(f"sweep {sweep!r} [{launcher}]: {summary['total']} runs: {summary['done']} done, "
          f"{summary['failed']} failed, {summary['resumed']} resumed, {summary['skipped']} skipped "
          f"(already finished)" + (f", {held} not launched (max_runs)" if held else "")
          + (f", {len(submitted)} submitted" if submitted else "")
          + (f", {len(busy)} busy (a trainer is running in them; not launched again)" if busy else ""), file=out)
    for f in summary["failed_runs"]:
        print(f"  FAILED {_why_failed(f['rc'], f['status'], timeout)}: {f['log']}", file=out)
    if diverged:
        print(f"  {len(diverged)} diverged before and not launched again (resumed from its last checkpoint with the "
              "same seed and config it would diverge again; change the config, e.g. a learning rate, or pass "
              "retry_diverged=true):", file=out)
        for d in diverged[:10]:
            print(f"    {d}/run.log", file=out)
        if len(diverged) > 10:
            print(f"    ... ({len(diverged) - 10} more in {path})", file=out)
    print(f"  logs: <run_dir>/run.log; summary: {path}", file=out)
    return summary
