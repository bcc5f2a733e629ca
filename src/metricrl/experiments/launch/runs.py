"""What every launcher shares: the state of a run folder (finished, busy, killed, ...), the train command of a
run, running it as a subprocess with its output in ``<run_dir>/run.log``, and the outcome of a launch."""

from __future__ import annotations

import json
import numbers
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from metricrl.cli import DIE_WITH_PARENT_ENV
from metricrl.experiments.sweeps import Run
from metricrl.plugins import PLUGIN_ENV, absolute_plugin_env

LAUNCHERS = ("local", "slurm", "ray")
DEFAULT_TRAIN_CMD = (sys.executable, "-m", "metricrl", "train")


class Stopped(KeyboardInterrupt):
    """A sweep stopped by a signal other than Ctrl-C (SIGTERM, SIGHUP), which it handles as Ctrl-C; ``label``
    names it in the messages ("SIGTERM: stopping ..." rather than "Ctrl-C: ...")."""

    def __init__(self, label: str):
        super().__init__(label)
        self.label = label
        global _LAST_STOP
        _LAST_STOP = label


#: the label of the last Stopped raised: ray.wait turns the handler's Stopped into a plain KeyboardInterrupt
_LAST_STOP: str | None = None


def _stop_label(e: BaseException) -> str:
    return getattr(e, "label", None) or _LAST_STOP or "Ctrl-C"


class LaunchError(RuntimeError):
    """A launcher that cannot start (no Slurm here, no Ray cluster at the given address)."""


def default_train_cmd() -> list[str]:
    """``METRICRL_TRAIN_CMD`` (a shell-quoted command) if set, else ``python -m metricrl train``."""
    env = os.environ.get("METRICRL_TRAIN_CMD")
    return shlex.split(env) if env else list(DEFAULT_TRAIN_CMD)


def read_summary(run_dir: str | Path) -> dict | None:
    path = Path(run_dir) / "summary.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_state(run_dir: str | Path) -> str:
    """``finished`` | ``failed`` | ``running`` (summary says so) | ``partial`` (files, no summary) | ``new``."""
    s = read_summary(run_dir)
    if s is not None:
        return str(s.get("status", "partial"))
    d = Path(run_dir)
    if d.is_dir() and any(p.name != "run.log" for p in d.iterdir()):
        return "partial"
    return "new"


def is_finished(run_dir: str | Path) -> bool:
    return run_state(run_dir) == "finished"


def is_busy(run_dir: str | Path) -> bool:
    """A trainer holds the run's ``.lock`` right now (another sweep, a Slurm job still running after a Ctrl-C,
    a manual ``metricrl train``): launching it again would only be refused by that lock."""
    from metricrl.training.config import run_locked

    return run_locked(run_dir)


def run_status(runs: Sequence[Run]) -> list[tuple[Run, str, bool]]:
    """(run, run_state, busy) in sweep order: one summary read per run, a lock probe only for unfinished ones. A
    summary that says ``running`` with no trainer holding the run is ``killed`` (it died with no last word)."""
    out = []
    for r in runs:
        state = run_state(r.run_dir)
        busy = state != "finished" and is_busy(r.run_dir)
        out.append((r, _unless_killed(state, busy), busy))
    return out


def pending_runs(runs: Sequence[Run], max_runs: int | None = None,
                 status: list[tuple[Run, str, bool]] | None = None, retry_diverged: bool = False) -> list[Run]:
    """Runs that still need work and are not busy in another process, in sweep order, at most ``max_runs``
    (``status``: a :func:`run_status` of ``runs`` already taken). Diverged runs only with ``retry_diverged``:
    resumed from their last checkpoint with the same seed and config they would diverge again."""
    done = {"finished"} if retry_diverged else {"finished", "diverged"}
    todo = [r for r, state, busy in (status if status is not None else run_status(runs))
            if state not in done and not busy]
    return todo[:max_runs] if max_runs is not None else todo


#: trainer settings a sweep's runs get unless the sweep file or its command line sets them: runtime keys only (they
#: change neither the run folder nor what a resume accepts). A finished sweep run drops its replay buffer (~20 GiB per
#: pixel run); ``keep_replay=true`` keeps it (to extend runs later).
SWEEP_RUN_DEFAULTS = {"keep_replay": "false"}


def build_command(run: Run, train_cmd: Sequence[str] | None = None, threads: int = 1) -> list[str]:
    cmd = list(train_cmd) if train_cmd is not None else default_train_cmd()
    defaults = [f"{k}={v}" for k, v in SWEEP_RUN_DEFAULTS.items() if k not in run.overrides]
    return [*cmd, *run.args(), *defaults, f"threads={threads}", f"out={run.run_dir}"]


def execs_trainer(cmd: Sequence[str]) -> bool:
    """``cmd`` runs ``metricrl train`` itself (``python -m metricrl train``, ``metricrl train``), so the trainer's
    parent is the launcher. Under a wrapper that forks (``timeout``, ``srun``, ``uv run``) its parent is the
    wrapper, and a trainer told to die with the launcher would take the wrapper for a dead launcher and stop."""
    cmd = [str(c) for c in cmd]
    if len(cmd) >= 4 and Path(cmd[0]).name.startswith("python") and cmd[1:4] == ["-m", "metricrl", "train"]:
        return True
    return len(cmd) >= 2 and Path(cmd[0]).name == "metricrl" and cmd[1] == "train"


def forwarded_env() -> dict[str, str]:
    """What a trainer started on a cluster's worker needs from this process's environment, which the worker does not
    inherit (a Ray cluster's workers have the environment of ``ray start``; a Slurm cluster may export none):
    ``METRICRL_PLUGINS``, with its file paths made absolute, so that the trainer finds the user's presets and
    tasks, where the worker has none of its own. The node's other settings (``MUJOCO_GL``, CUDA) are its own."""
    plugins = absolute_plugin_env()
    return {PLUGIN_ENV: plugins} if plugins else {}


def _env(threads: int, die_with_parent: bool = False, extra: dict[str, str] | None = None) -> dict[str, str]:
    # ``extra`` fills in what this process lacks: a worker's own value (its node's, a runtime_env) is kept
    env = {**(extra or {}), **os.environ}
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[k] = str(threads)
    env.pop(DIE_WITH_PARENT_ENV, None)
    if die_with_parent:  # the trainer asks the kernel for a SIGTERM when this process dies (metricrl.cli)
        env[DIE_WITH_PARENT_ENV] = str(os.getpid())
    return env


def execute(cmd: Sequence[str], run_dir: str | Path, threads: int = 1, timeout: float | None = None,
            on_start=None, die_with_parent: bool = False, blocked: Sequence[int] = (),
            cwd: str | None = None, env: dict[str, str] | None = None) -> int:
    """Run one train command, logging to ``run_dir/run.log``; returns its exit code (124 on time-out).
    ``blocked``: signals the trainer never receives (a blocked mask survives fork and exec). ``cwd``: where
    relative paths of the command (``media_dir=clips``) are read from (None: this process's folder). ``env``:
    variables for the trainer that this process's environment lacks (:func:`forwarded_env` of the process that
    launched it; a value this process has wins)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "run.log", "ab") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} $ {shlex.join(map(str, cmd))}\n".encode())
        log.flush()
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, blocked) if blocked else None
        try:  # blocked here for the instant of the fork only: one arriving meanwhile is delivered just after
            proc = subprocess.Popen(list(map(str, cmd)), stdout=log, stderr=subprocess.STDOUT,
                                    env=_env(threads, die_with_parent and execs_trainer(cmd), env),
                                    start_new_session=True, cwd=cwd)
        finally:
            if mask is not None:
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        if on_start is not None:
            on_start(proc)
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            # polled rather than one blocking wait: an exception injected into this thread (a Ray task's
            # cancel) is only raised between bytecodes, and must reach the `except` below within a second
            while (rc := proc.poll()) is None:
                if deadline is not None and time.monotonic() >= deadline:
                    terminate(proc)
                    log.write(f"\n=== timed out after {timeout}s\n".encode())
                    return 124
                time.sleep(0.2)
            return rc
        except BaseException:
            terminate(proc)
            raise


def terminate(proc: subprocess.Popen, grace: float = 60.0) -> None:
    """SIGTERM (the trainer checkpoints on it), then SIGKILL after ``grace`` seconds."""
    if proc.poll() is not None:
        return
    try:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)
    except ProcessLookupError:
        pass


@dataclass
class Outcome:
    run_dir: str
    rc: int | None
    status: str          # run_state after the attempt
    resumed: bool
    taken: str = ""      # not trained by this sweep after all: "skipped" (finished meanwhile) or "busy"

    @property
    def ok(self) -> bool:
        return self.status == "finished" and not self.taken


def taken(run_dir: str | Path) -> str:
    """Checked again just before a run starts (the sweep's first look may be hours old, and another sweep, a
    manual train or a second submission of the same Slurm array may have got to it since): ``"skipped"`` if it
    has finished, ``"busy"`` if a trainer holds its lock, else ``""``."""
    if is_finished(run_dir):
        return "skipped"
    return "busy" if is_busy(run_dir) else ""


def _outcome(run: Run, rc: int | str | None, resumed: bool) -> Outcome:
    if isinstance(rc, str):  # taken() before the start
        return Outcome(str(run.run_dir), None, run_state(run.run_dir), resumed, rc)
    state = run_state(run.run_dir)
    held = state != "finished" and is_busy(run.run_dir)
    # our trainer has exited: a lock still held is another's, whose lock refused ours (both looked at once)
    busy = rc is not None and held
    return Outcome(str(run.run_dir), rc, _unless_killed(state, held, rc), resumed, "busy" if busy else "")


def _unless_killed(state: str, held: bool, rc: int | None = None) -> str:
    """``killed`` for a summary that still says running while no trainer holds the run and no trainer exited with
    an error code (it died with no last word: SIGKILL, out of memory, a lost Ray node or worker), else ``state``."""
    died = rc is None or (isinstance(rc, int) and rc < 0)
    return "killed" if state == "running" and not held and died else state


def _why_failed(rc: int | None, status: str, timeout: float | None = None) -> str:
    """One line a researcher can act on, for a run that did not finish."""
    how = ("no exit code: the task or job was lost" if rc is None
           else f"killed by signal {-rc}" if rc < 0
           else f"timed out after timeout={timeout:g} s, stopped with a checkpoint if it had one; rerun with a "
                "larger timeout= to resume" if rc == 124 and timeout is not None
           else f"exit code {rc}")
    # a trainer that exited with an error of its own before its first summary fails the same way when rerun
    failed_early = status == "partial" and rc is not None and rc > 0 and rc not in (124, 130, 143)
    what = {"killed": "the trainer died without writing its status (SIGKILL, out of memory, a lost node); "
                      "rerun the sweep to resume from its last checkpoint",
            "running": "still running when the sweep stopped waiting",
            "partial": "stopped before its first checkpoint summary; rerun the sweep to resume",
            "partial_error": "the trainer failed before its first checkpoint summary (see the log: a rerun fails "
                             "the same way until its cause is fixed)",
            "new": "nothing ran (see the log)",
            "failed": "the trainer failed (see the log)",
            "diverged": "diverged (a NaN or inf in a loss)",
            "preempted": "stopped by a signal with a checkpoint; rerun the sweep to resume",
            "interrupted": "stopped at once (a second Ctrl-C); rerun the sweep to resume from its last checkpoint"
            }.get("partial_error" if failed_early else status, status)
    return f"({how}; status {status}: {what})"


def _bar(total: int, enabled: bool, unit: str):
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, unit=unit, dynamic_ncols=True, file=sys.stderr)


def _log(run_dir: str | Path, msg: str) -> None:
    try:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        with open(Path(run_dir) / "run.log", "a") as f:
            f.write(f"\n=== {msg}\n")
    except OSError:
        pass


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}")  # two sweeps on one root: never a half-written file
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def _touched_since(path: Path, t0: float) -> bool:
    try:
        return path.stat().st_mtime >= t0 - 1.0   # coarse file-system clocks
    except OSError:
        return False


def _whole(x: Any) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)
