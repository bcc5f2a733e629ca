"""The local launcher: a pool of trainer subprocesses on this machine, ``jobs`` at a time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Any, Sequence

from metricrl.experiments.sweeps import Run
from metricrl.experiments.launch.runs import (
    Outcome, _bar, _log, _outcome, _stop_label, build_command, execute, run_state, taken,
)


def auto_jobs(threads: int = 1) -> int:
    return max(1, (os.cpu_count() or 1) // max(1, threads))


def launch_local(runs: Sequence[Run], train_cmd=None, threads: int = 1, jobs: int | str = "auto",
                 timeout: float | None = None, progress: bool = True, command: str = "sweep",
                 **_: Any) -> list[Outcome]:
    """A pool of ``jobs`` workers, each running one train subprocess at a time. ``command``: what the Ctrl-C
    message tells the user to rerun."""
    n = auto_jobs(threads) if str(jobs) == "auto" else max(1, int(jobs))
    cores, at_once = os.cpu_count() or 1, min(n, len(runs))
    if at_once * threads > cores:
        print(f"launcher=local: {at_once} runs at a time x threads={threads} is more threads than this "
              f"machine's {cores} cores: the runs contend and each one slows down (jobs=auto runs "
              f"{auto_jobs(threads)} at a time)", file=sys.stderr)
    resumed = {r.run_dir: run_state(r.run_dir) != "new" for r in runs}
    out: list[Outcome] = []
    bar = _bar(len(runs), progress, "runs")
    running: set[subprocess.Popen] = set()
    stopping = threading.Event()

    def started(proc: subprocess.Popen) -> None:
        running.add(proc)
        if stopping.is_set():  # started in the instant of a Ctrl-C
            proc.send_signal(signal.SIGTERM)

    def one(r: Run) -> int | str | None:
        if stopping.is_set():
            return None
        if why := taken(r.run_dir):
            return why
        try:  # die_with_parent: a launcher killed outright (SIGKILL, OOM) leaves no orphan trainer behind
            return execute(build_command(r, train_cmd, threads), r.run_dir, threads, timeout, on_start=started,
                           die_with_parent=True)
        finally:
            running.difference_update([p for p in list(running) if p.poll() is not None])

    pool = ThreadPoolExecutor(max_workers=n)
    futs = {pool.submit(one, r): r for r in runs}
    try:
        for fut in as_completed(futs):
            r = futs[fut]
            try:
                rc = fut.result()
            except Exception as e:  # noqa: BLE001 - a launcher error is one failed run
                _log(r.run_dir, f"launcher error: {e!r}")
                rc = None
            out.append(_outcome(r, rc, resumed[r.run_dir]))
            bar.update(1)
    except KeyboardInterrupt as e:
        # Ctrl-C: start nothing more; the running trainers (their own sessions: the terminal's SIGINT does not
        # reach them) get SIGTERM, finish their episode with a checkpoint and exit. A second Ctrl-C kills them.
        stopping.set()
        for f in futs:
            f.cancel()
        live = [p for p in list(running) if p.poll() is None]
        for p in live:  # first: after a SIGHUP (terminal gone) the messages below may fail
            p.send_signal(signal.SIGTERM)
        try:
            bar.close()
            print(f"\n{_stop_label(e)}: stopping {len(live)} running run(s) at the end of their episode with a "
                  f"checkpoint (Ctrl-C again to kill them); rerun the same {command} command to resume",
                  file=sys.stderr)
        except OSError:
            pass
        try:
            for p in live:
                p.wait()
        except KeyboardInterrupt:
            for p in live:
                if p.poll() is None:
                    p.kill()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    bar.close()
    return out
