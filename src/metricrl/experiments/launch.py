"""Launch sweep runs through existing engines: a local process pool, submitit (Slurm) or Ray.

Every engine runs the same thing: the train command as a subprocess,
``[*train_cmd, *run.args(), "keep_replay=false", f"threads={threads}", f"out={run_dir}"]`` (``keep_replay``
unless the run sets it: :data:`SWEEP_RUN_DEFAULTS`), with its stdout/stderr
appended to ``<run_dir>/run.log``. A run is finished iff ``<run_dir>/summary.json`` says
``"status": "finished"``; finished runs are skipped, unfinished ones are simply re-run (the trainer
resumes from its checkpoint in the same directory).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import numbers
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from metricrl.cli import DIE_WITH_PARENT_ENV
from metricrl.experiments.sweeps import Run, parse_bool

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


# ----------------------------------------------------------------------------- run state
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


def _env(threads: int, die_with_parent: bool = False) -> dict[str, str]:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[k] = str(threads)
    env.pop(DIE_WITH_PARENT_ENV, None)
    if die_with_parent:  # the trainer asks the kernel for a SIGTERM when this process dies (metricrl.cli)
        env[DIE_WITH_PARENT_ENV] = str(os.getpid())
    return env


def execute(cmd: Sequence[str], run_dir: str | Path, threads: int = 1, timeout: float | None = None,
            on_start=None, die_with_parent: bool = False, blocked: Sequence[int] = (),
            cwd: str | None = None) -> int:
    """Run one train command, logging to ``run_dir/run.log``; returns its exit code (124 on time-out).
    ``blocked``: signals the trainer never receives (a blocked mask survives fork and exec). ``cwd``: where
    relative paths of the command (``media_dir=clips``) are read from (None: this process's folder)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "run.log", "ab") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} $ {shlex.join(map(str, cmd))}\n".encode())
        log.flush()
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, blocked) if blocked else None
        try:  # blocked here for the instant of the fork only: one arriving meanwhile is delivered just after
            proc = subprocess.Popen(list(map(str, cmd)), stdout=log, stderr=subprocess.STDOUT,
                                    env=_env(threads, die_with_parent and execs_trainer(cmd)),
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


# ----------------------------------------------------------------------------- local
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


# ----------------------------------------------------------------------------- slurm (submitit)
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

    def __init__(self, cmd: Sequence[str], run_dir: str, threads: int = 1, timeout: float | None = None):
        self.cmd, self.run_dir, self.threads, self.timeout = list(cmd), str(run_dir), threads, timeout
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
                       blocked=(usr,))

    def checkpoint(self, *args: Any, **kwargs: Any):
        submitit = import_submitit()

        if self._proc is not None:
            terminate(self._proc)
        fresh = TrainJob(self.cmd, self.run_dir, self.threads, self.timeout)
        return submitit.helpers.DelayedSubmission(fresh, *args, **kwargs)

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_proc"] = None
        return d


def _parse_time(value: Any) -> int:
    """Minutes (rounded up) from a Slurm time: ``90`` (minutes), ``"90:30"`` (minutes:seconds), ``"01:30:00"``,
    ``"2-12"`` (days-hours), ``"1-00:30"``, ``"1-00:00:00"``; raises LaunchError for anything else or <= 0 (0
    means no limit to Slurm: pass a real one)."""
    text = str(value).strip()
    m = re.fullmatch(r"(?:(\d+)-)?(\d+)(?::(\d+))?(?::(\d+))?", text)
    if not m:
        raise LaunchError(f"slurm.time={value!r}: expected minutes (90), MM:SS, HH:MM:SS, D-HH, D-HH:MM or "
                          "D-HH:MM:SS, as sbatch --time takes")
    days, a, b, c = (None if g is None else int(g) for g in m.groups())
    if days is None:
        seconds = (a * 60 if b is None else a * 60 + b if c is None else a * 3600 + b * 60 + c)
    else:
        seconds = days * 86400 + a * 3600 + (b or 0) * 60 + (c or 0)
    if seconds <= 0:
        raise LaunchError(f"slurm.time={value!r}: the time limit must be positive (0 is no limit to Slurm)")
    return -(-seconds // 60)


def _strict_bool(key: str, value: Any) -> bool:
    if (out := parse_bool(value)) is None:
        raise LaunchError(f"{key}={value!r}: expected true or false")
    return out


def _number(key: str, value: Any, kind=int, minimum: float = 0):
    try:
        out = kind(str(value).strip())
    except ValueError:
        out = None
    if out is None or not math.isfinite(out) or out < minimum:
        what = "an integer" if kind is int else "a number"
        raise LaunchError(f"{key}={value!r}: expected {what} >= {minimum:g}")
    return out


#: slurm.<key> options metricrl reads (any other key goes to sbatch as --key=value)
SLURM_OPTIONS = ("time", "mem_gb", "gpus", "cpus", "partition", "account", "qos", "constraint", "comment",
                 "array_parallelism", "max_array_size", "max_num_timeout", "cluster", "folder", "wait", "name")
RAY_OPTIONS = ("address", "num_cpus", "num_cpus_per_run", "num_gpus_per_run", "keep")


def slurm_options(options: dict | None, threads: int = 1) -> dict[str, Any]:
    """The ``slurm.*`` options checked and typed (LaunchError naming the bad one), without submitting anything:
    a dry run and the sweep's pre-check refuse what a launch would. Keys: timeout_min, mem ("auto" or GB),
    gpus, cpus, array_parallelism, max_array_size, max_num_timeout, cluster (None = slurm, needs sbatch),
    folder, wait, name, slurm (partition/account/... as submitit's slurm_* parameters), extra (other keys:
    sbatch's own options)."""
    opts = dict(options or {})
    out: dict[str, Any] = {"folder": opts.pop("folder", None), "name": str(opts.pop("name", "metricrl"))}
    cluster = opts.pop("cluster", None)
    if cluster is not None and str(cluster) not in ("slurm", "local", "debug"):
        raise LaunchError(f"slurm.cluster={cluster!r}: choose slurm, local (submitit runs the jobs on this machine) "
                          "or debug (in this process)")
    out["cluster"] = None if cluster is None else str(cluster)
    out["timeout_min"] = _parse_time(opts.pop("time", "24:00:00"))
    mem = str(opts.pop("mem_gb", "auto")).strip().lower()
    out["mem"] = "auto" if mem == "auto" else _number("slurm.mem_gb", mem, float, 0.001)
    out["gpus"] = _number("slurm.gpus", opts.pop("gpus", 0), int, 0)
    out["cpus"] = _number("slurm.cpus", opts.pop("cpus", threads), int, 1)
    out["array_parallelism"] = _number("slurm.array_parallelism", opts.pop("array_parallelism", 256), int, 1)
    out["max_array_size"] = _number("slurm.max_array_size", opts.pop("max_array_size", 1000), int, 1)
    out["max_num_timeout"] = _number("slurm.max_num_timeout", opts.pop("max_num_timeout", 10), int, 0)
    out["wait"] = _strict_bool("slurm.wait", opts.pop("wait", True))
    out["slurm"] = {f"slurm_{k}": opts.pop(k) for k in ("partition", "account", "qos", "constraint", "comment")
                    if k in opts}
    out["extra"] = opts
    return out


def ray_options(options: dict | None, threads: int = 1) -> dict[str, Any]:
    """The ``ray.*`` options checked and typed; an unknown key is an error (a typo would be dropped silently)."""
    opts = dict(options or {})
    unknown = sorted(set(opts) - set(RAY_OPTIONS))
    if unknown:
        import difflib

        hints = [f"{k} (did you mean {close[0]}?)" if (close := difflib.get_close_matches(k, RAY_OPTIONS, 1))
                 else k for k in unknown]
        raise LaunchError(f"unknown ray option(s): {', '.join('ray.' + h for h in hints)}; launcher=ray takes "
                          f"{', '.join('ray.' + k for k in RAY_OPTIONS)}")
    return {"address": opts.get("address") or None,
            "num_cpus": _number("ray.num_cpus", opts.get("num_cpus", os.cpu_count() or 1), int, 1),
            "num_cpus_per_run": _number("ray.num_cpus_per_run", opts.get("num_cpus_per_run", threads), float, 0.01),
            "num_gpus_per_run": _number("ray.num_gpus_per_run", opts.get("num_gpus_per_run", 0), float, 0),
            "keep": _strict_bool("ray.keep", opts.get("keep", "false"))}


def check_launcher_options(launcher: str, options: dict | None, threads: int = 1,
                           runs: Sequence[Run] | None = None) -> None:
    """What a launch of ``launcher`` with these options would refuse, refused now (for dry runs and the sweep's
    pre-check): bad values, unknown ray keys, local.* keys, a slurm.mem_gb too small for a run's buffer."""
    if launcher == "slurm":
        opts = slurm_options(options, threads)
        if runs and opts["mem"] != "auto":
            _check_memory(runs, opts["mem"])
    elif launcher == "ray":
        opts = ray_options(options, threads)
        if not opts["address"] and opts["num_cpus_per_run"] > opts["num_cpus"]:
            raise LaunchError(_ray_too_big("CPU", opts["num_cpus_per_run"], opts["num_cpus"], local=True))
    elif options:
        raise LaunchError(f"launcher={launcher} takes no {launcher}.* options, got "
                          f"{', '.join(f'{launcher}.{k}' for k in options)}")


#: what a trainer needs besides its replay buffer (torch, the envs, evaluation batches, checkpoint writes)
TRAINER_OVERHEAD_GB = 6.0


def run_memory_gb(run: Run) -> tuple[float, float]:
    """-> (GB the run's job needs, GB of it its replay buffer holds once full), from its config alone (no
    env is built: state observations are sized for the largest task, 80 dims + the noise dims)."""
    # seeds share one config; the device is the compute nodes' (validate_runs checked the rest)
    return _memory_gb(tuple(a for a in run.args() if not a.startswith(("seed=", "device="))))


@functools.lru_cache(maxsize=4096)
def _memory_gb(args: tuple[str, ...]) -> tuple[float, float]:
    from metricrl.training import build_config, parse_overrides
    from metricrl.training.config import replay_capacity
    from metricrl.training.replay import ReplayBuffer

    cfg = build_config(parse_overrides(list(args)))
    capacity = replay_capacity(cfg)
    if cfg.obs == "pixels":
        geometry = dict(obs_shape=(9, 84, 84), frame_stack=3, obs_dtype="uint8")
    else:
        geometry = dict(obs_shape=(80 + int(cfg.noise_dim or 0),), frame_stack=1, obs_dtype="float32")
    replay = ReplayBuffer.nbytes_for(capacity, cfg.num_envs, action_dim=12, **geometry) / 1e9
    return replay + TRAINER_OVERHEAD_GB, replay


def _check_memory(runs: Sequence[Run], mem: float) -> None:
    """An explicit slurm.mem_gb is refused only where the buffer alone cannot fit (the trainer's share is an
    estimate)."""
    need = {r.run_dir: run_memory_gb(r) for r in runs}
    short = [r for r in runs if need[r.run_dir][1] + 0.5 > mem]
    if short:
        n, replay = need[short[0].run_dir]
        raise LaunchError(
            f"slurm.mem_gb={mem:g} is too little for {len(short)} of {len(runs)} runs, e.g. {short[0].run_dir}: "
            f"its replay buffer holds {replay:.1f} GB once full, and the trainer needs ~{TRAINER_OVERHEAD_GB:g} "
            f"GB more; pass slurm.mem_gb={math.ceil(n)} or more, slurm.mem_gb=auto (each run asks for what it "
            "needs), or a smaller replay_capacity=; nothing was submitted")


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


# ----------------------------------------------------------------------------- ray
def _ray_execute(cmd, run_dir, threads, timeout, cwd=None):
    # a Ray worker can be killed outright (Ctrl-C's shutdown, a cancel, a lost node) without running any Python
    # handler: the trainer (its own session) would train on as an orphan holding the run's lock
    if why := taken(run_dir):
        return why
    # the sweep's folder where this node has it (a shared file system): a worker's own is its raylet's
    return execute(cmd, run_dir, threads, timeout, die_with_parent=True,
                   cwd=cwd if cwd and os.path.isdir(cwd) else None)


def _ray_too_big(kind: str, need: float, have: float, local: bool) -> str:
    key = "num_cpus_per_run" if kind == "CPU" else "num_gpus_per_run"
    fix = (f"lower ray.{key} (default: threads) or raise ray.num_cpus" if kind == "CPU" and local
           else f"lower ray.{key}" + ("" if local else ", or add such a node to the cluster"))
    where = "the local Ray cluster" if local else "the Ray cluster"
    return (f"each run asks Ray for {need:g} {kind}(s) (ray.{key}) but {where} has {have:g}: "
            f"{'no run would ever start' if local else 'the runs wait until the cluster has such a node'}; {fix}")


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
        refs = {task.remote(build_command(a, train_cmd, threads), str(a.run_dir), threads, timeout, os.getcwd()): r
                for r, a in zip(runs, there)}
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


# ----------------------------------------------------------------------------- sweep
def launch(runs: Sequence[Run], launcher: str = "local", **kw: Any) -> list[Outcome]:
    if launcher == "local":
        return launch_local(runs, **kw)
    if launcher == "slurm":
        return launch_slurm(runs, **kw)
    if launcher == "ray":
        return launch_ray(runs, **kw)
    raise ValueError(f"launcher={launcher!r}; choose one of {', '.join(LAUNCHERS)}")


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


__all__ = [
    "LAUNCHERS", "LaunchError", "launch", "launch_sweep", "check_launcher_options", "slurm_options", "ray_options", "launch_local", "launch_slurm", "launch_ray", "build_command",
    "execute", "run_state", "run_status", "is_finished", "is_busy", "pending_runs", "read_summary", "default_train_cmd", "TrainJob",
]
