"""The README's main job: a short study on the offline default, then a report.

SAC and SimSR on a state task with IID Gaussian distraction (m = 32, sigma = 1), three seeds each, a small
budget; then `metricrl report` writes learning curves of return and DF (PNG) and a markdown table.
On a machine with 2 or more cores the runs go two (cores / threads) at a time, each a `metricrl train`
subprocess with one torch thread, logging to its run.log: on 2 cores two such runs got through the demo
1.4 to 1.6 times as fast as one run at a time with two threads (7 min 3 s and 6 min 17 s against 10 min 8 s).
jobs=1 runs them one by one in this process. Every run checkpoints, so an interrupted demo resumes.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

DEFAULTS = dict(task="cartpole/balance", steps=20_000, seeds="1,2,3", agents="sac,simsr", out="demo_out",
                jobs="auto")
PER_RUN = {"agent": "agents", "seed": "seeds"}  # train keys the demo sets for each run from its own lists
RUN_DEFAULTS = ("obs=state", "distraction=gaussian", "eval_every=2500", "quiet=true", "keep_replay=true")


def _jobs(text: str, threads: int, n_runs: int) -> int:
    """``jobs=auto``: the local launcher's (cores // threads-per-run; threads=0, auto, counts as 1), at most one
    per run."""
    if str(text) == "auto":
        from metricrl.experiments.launch import auto_jobs

        jobs = auto_jobs(max(1, threads))
    else:
        try:
            jobs = int(text)
        except ValueError:
            jobs = 0
        if jobs < 1:
            raise ValueError(f"jobs={text!r}: pass a whole number of runs at a time (>= 1) or jobs=auto")
    return min(jobs, max(1, n_runs))


def main(argv: list[str] | None = None) -> int:
    from metricrl.training.config import ConfigError, build_config, parse_overrides

    opts = dict(DEFAULTS)
    extra = []
    for arg in argv or []:
        key, _, value = arg.partition("=")
        if key in opts:
            opts[key] = value
        elif key in PER_RUN:  # it would override every run's own: runs/sac/seed_1 training dbc, or seed 1 thrice
            print(f"metricrl demo: {key}= is set per run by the demo; pass {PER_RUN[key]}= (a comma-separated "
                  "list) instead", file=sys.stderr)
            return 2
        else:
            extra.append(arg)
    out = Path(opts["out"])
    given = {a.split("=", 1)[0].strip().lstrip("+") for a in extra}  # the user's keys win, silently
    defaults = [d for d in RUN_DEFAULTS if d.split("=", 1)[0] not in given]
    runs = []  # (label, run_dir, args, cfg): every config is checked before the first run starts
    for agent in str(opts["agents"]).split(","):
        for seed in str(opts["seeds"]).split(","):
            run_dir = out / "runs" / agent / f"seed_{seed}"
            args = [f"agent={agent}", f"task={opts['task']}", f"seed={seed}", f"steps={opts['steps']}",
                    f"out={run_dir}", *defaults, *extra]
            try:
                cfg = build_config(parse_overrides(args))
            except ConfigError as e:
                print(f"metricrl demo: {e}", file=sys.stderr)
                return 2
            runs.append((f"{agent} seed {seed}", run_dir, args, cfg))
    try:
        jobs = _jobs(opts["jobs"], runs[0][3].threads if runs else 0, len(runs))
    except ValueError as e:
        print(f"metricrl demo: {e}", file=sys.stderr)
        return 2
    t0 = time.time()
    rc = _in_process(runs) if jobs == 1 else _in_parallel(runs, jobs)
    if rc:
        return rc
    from metricrl.experiments.report import main_report

    report_dir = out / "report"
    rc = main_report([*(str(r[1]) for r in runs), "--out", str(report_dir), "--quiet"])
    print(f"[demo] finished in {time.time() - t0:.0f}s; report in {report_dir} (open {report_dir}/report.md)")
    return rc


def _describe(label: str, run_dir: Path, cfg) -> str:
    setting = (f"gaussian m={cfg.noise_dim}, sigma={cfg.noise_std:g}" if cfg.distraction == "gaussian"
               else cfg.distraction)  # what the runs get, overrides included
    return f"{label} on {cfg.task} ({cfg.obs}, {setting}), {cfg.steps} transitions -> {run_dir}"


INTERRUPTED = ("[demo] interrupted; rerun the same command to continue (finished runs are kept, the stopped "
               "ones resume from their checkpoints)")


def _in_process(runs) -> int:
    from metricrl.training.config import ConfigError
    from metricrl.training.trainer import DiskFullError, DivergenceError, Preempted, train

    for label, run_dir, _, cfg in runs:
        print(f"[demo] training {_describe(label, run_dir, cfg)}", flush=True)
        t = time.time()
        try:
            train(cfg)
        except (Preempted, KeyboardInterrupt):
            print(INTERRUPTED, file=sys.stderr)
            return 130
        except (DiskFullError, DivergenceError, ConfigError) as e:  # e.g. a full disk: say so, no traceback
            print(f"metricrl demo: {e}", file=sys.stderr)
            return 1
        print(f"[demo]   done in {time.time() - t:.0f}s", flush=True)
    return 0


def _in_parallel(runs, jobs: int) -> int:
    from metricrl.experiments.launch import launch_local
    from metricrl.experiments.sweeps import Run

    threads = runs[0][3].threads or 1
    each = f"{threads} torch thread{'s' if threads > 1 else ''} each"
    print(f"[demo] {len(runs)} runs, {jobs} at a time ({each}; jobs=1 runs them one by one); each logs to "
          "<run dir>/run.log:", flush=True)
    todo = []
    for label, run_dir, args, cfg in runs:
        print(f"[demo]   {_describe(label, run_dir, cfg)}", flush=True)
        overrides = dict(a.split("=", 1) for a in args if not a.startswith(("out=", "threads=")))
        todo.append(Run("demo", "demo", overrides, run_dir))
    t = time.time()
    # SIGTERM (a batch system stopping the demo) as Ctrl-C: the trainers checkpoint, and are waited for
    main_thread = threading.current_thread() is threading.main_thread()  # only it may set a handler
    old = signal.signal(signal.SIGTERM, _raise_interrupt) if main_thread else None
    watch = _Progress([(r[1], r[3].steps) for r in runs])
    try:
        outcomes = launch_local(todo, threads=threads, jobs=jobs, progress=False, command="demo")
    except KeyboardInterrupt:
        watch.close()
        print(INTERRUPTED, file=sys.stderr)
        return 130
    finally:
        watch.close()
        if main_thread:
            signal.signal(signal.SIGTERM, old if old is not None else signal.SIG_DFL)
    labels = {str(r[1]): r[0] for r in runs}
    bad = [o for o in outcomes if o.status != "finished"]  # a run finished before this rerun is fine
    for o in sorted(bad, key=lambda o: list(labels).index(o.run_dir)):
        why = ("another trainer holds it: wait for it, or stop it" if o.taken == "busy"
               else f"{o.status}, exit code {o.rc}")
        print(f"metricrl demo: {labels[o.run_dir]} did not finish ({why}){_last_words(o.run_dir)}; its log: "
              f"{Path(o.run_dir) / 'run.log'}", file=sys.stderr)
    if bad:
        return 130 if all(o.status == "preempted" for o in bad) else 1
    print(f"[demo]   {len(runs)} runs done in {time.time() - t:.0f}s", flush=True)
    return 0


class _Progress:
    """One bar over every run's transitions (a run-count bar would sit at 0/6 for minutes): a thread reads each
    run's progress every 2 s from its files, train.csv's last row (written every steps/10) or a finished
    summary.json."""

    def __init__(self, runs: list[tuple[Path, int]], every: float = 2.0):
        from tqdm import tqdm

        self.runs, self.every = runs, every
        # not on a terminal (nohup, a CI log): a redraw every 30 s, not a carriage-return line every 2 s
        self.tty = sys.stderr.isatty()
        self.bar = tqdm(total=sum(b for _, b in runs), initial=self._done()[0], unit="step", unit_scale=True,
                        dynamic_ncols=True, file=sys.stderr, desc="[demo] transitions",
                        mininterval=0.1 if self.tty else 30.0)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _done(self) -> tuple[int, int]:
        steps = finished = 0
        for run_dir, budget in self.runs:
            n = run_progress(run_dir, budget)
            steps += n
            finished += n >= budget
        return steps, finished

    def _loop(self) -> None:
        while not self.stop.wait(self.every):
            self._refresh()

    def _refresh(self) -> None:
        steps, finished = self._done()
        if steps > self.bar.n:
            self.bar.update(steps - self.bar.n)
        self.bar.set_postfix_str(f"{finished}/{len(self.runs)} runs finished", refresh=self.tty)

    def close(self) -> None:
        if not self.stop.is_set():
            self.stop.set()
            self.thread.join()
            self._refresh()
            self.bar.close()


def run_progress(run_dir: Path, budget: int) -> int:
    """Transitions a run has done, as far as its files tell: ``budget`` once summary.json says finished, else the
    step of train.csv's last row (0 before the first)."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        if summary.get("status") == "finished":
            return budget
    except (OSError, ValueError):
        pass
    try:
        with open(run_dir / "train.csv", "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 8192))
            last = f.read().decode(errors="replace").strip().splitlines()[-1]
        return min(budget, int(float(last.split(",", 1)[0])))
    except (OSError, ValueError, IndexError):  # no file yet, only its header, a row being written
        return 0


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _last_words(run_dir: str) -> str:
    """The log's last line (the trainer's error message), if any."""
    try:
        lines = [ln.strip() for ln in (Path(run_dir) / "run.log").read_text(errors="replace").splitlines()]
    except OSError:
        return ""
    lines = [ln for ln in lines if ln and not ln.startswith("===")]
    return f": {lines[-1][:300]}" if lines else ""


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
