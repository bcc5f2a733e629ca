"""Command line: `metricrl <command> [key=value ...]`.

    metricrl train agent=simsr task=walker/walk obs=state distraction=gaussian noise_std=8 seed=1 out=runs/x
    metricrl presets            # the method presets (agent=...)
    metricrl tasks              # the task table
    metricrl config             # every config key with its default
    metricrl sweep <name|file.yaml> [overrides] launcher=local|slurm|ray [dry_run=true]
    metricrl evaluate <run dir> [key=value ...] [eval_seed=k] [json=path]   # score its latest checkpoint
    metricrl report <run dirs...> --out <dir>
    metricrl demo [out=demo_out]  # the README's main job
    metricrl envdemo [out_dir] [task=cheetah/run]   # PNGs of every distraction setting of a task
    metricrl --version
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

USAGE = __doc__


def _setup_logging(quiet: bool = False) -> None:
    logging.basicConfig(level=logging.WARNING, format="[%(asctime)s %(levelname)s] %(message)s",
                        datefmt="%H:%M:%S")
    logging.getLogger("metricrl").setLevel(logging.WARNING if quiet else logging.INFO)
    logging.getLogger("absl").setLevel(logging.ERROR)  # dm_control's model-compiler deprecation chatter
    import warnings

    default_show = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        # our own warnings (short media folder, corrupt clip, physics error) are messages for the user, not
        # for a developer: one log line, without the source line Python would echo
        if f"{os.sep}metricrl{os.sep}" in str(filename):
            logging.getLogger("metricrl").warning("%s", message)
        else:
            default_show(message, category, filename, lineno, file, line)

    warnings.showwarning = show


DIE_WITH_PARENT_ENV = "METRICRL_DIE_WITH_PARENT"  # = the launcher's pid (set by experiments.launch)


def die_with_parent() -> None:
    """With ``METRICRL_DIE_WITH_PARENT=<launcher pid>`` (set by the Ray launcher): ask the kernel for a SIGTERM
    when the launching process dies, which the trainer handles like a pre-emption (checkpoint, exit 143).
    Linux only; elsewhere nothing happens."""
    want = os.environ.get(DIE_WITH_PARENT_ENV)
    if not want or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != want:  # the launcher died before the prctl: we are an orphan already
        os.kill(os.getpid(), signal.SIGTERM)


class EarlySignal:
    """Stands in for the trainer's handlers while ``metricrl train`` starts up (imports, envs, replay: seconds): a
    pre-emption signal (SIGTERM; SIGUSR1/2, what sbatch --signal sends) is remembered instead of killing the
    process, and the trainer acts on it as on one that came just after its start (checkpoint at the end of the
    first episode, exit 143)."""

    SIGNALS = ("SIGTERM", "SIGUSR1", "SIGUSR2")

    def __init__(self):
        self.received: int | None = None

    def __call__(self, signum, frame):
        if self.received is None:
            self.received = signum


def _catch_early_signals() -> dict:
    """Installs one EarlySignal for the signals whose handler is the default; returns what to restore."""
    import signal

    handler, old = EarlySignal(), {}
    for name in EarlySignal.SIGNALS:
        sig = getattr(signal, name)
        try:
            if signal.getsignal(sig) == signal.SIG_DFL:
                old[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            pass
    return old


def cmd_train(args: list[str]) -> int:
    import signal

    old = _catch_early_signals()
    try:
        return _cmd_train(args)
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _cmd_train(args: list[str]) -> int:
    from metricrl.training.config import ConfigError, build_config, parse_overrides

    if any(a in ("-h", "--help") for a in args):
        print(TRAIN_HELP)
        print(_config_table())
        return 0
    try:
        cfg = build_config(parse_overrides(args))
    except ConfigError as e:
        print(f"metricrl train: {e}", file=sys.stderr)
        return 2
    _setup_logging(cfg.quiet)
    from metricrl.training.trainer import DiskFullError, DivergenceError, Preempted, train

    die_with_parent()

    try:
        run_dir = train(cfg)
    except ConfigError as e:
        print(f"metricrl train: {e}", file=sys.stderr)
        return 2
    except Preempted as e:
        print(f"metricrl train: {e}", file=sys.stderr)
        return 143
    except DivergenceError as e:
        print(f"metricrl train: diverged: {e}", file=sys.stderr)
        return 3
    except DiskFullError as e:
        print(f"metricrl train: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("metricrl train: interrupted; rerun the same command to resume from the last checkpoint",
              file=sys.stderr)
        return 130
    print(f"run finished: {run_dir}")
    return 0


EVALUATE_HELP = """usage: metricrl evaluate <run dir> [key=value ...] [eval_seed=k] [json=path]

Rebuilds the run's agent from config.yaml and its latest checkpoint and evaluates it as the runner does
(deterministic episodes, ID and, with held-out media, OOD; returns and DF), printing the figures and writing
them to <run dir>/evaluations/step<N>[-changes].json (or json=path). Evaluation settings may change:
  {keys}
e.g. noise_std=8 (another noise level), media_eval_dir=<folder> (other held-out clips), eval_episodes=50.
eval_seed=k shifts the episodes' seeds and the DF draws (0: the runner's evaluation seeds)."""


def cmd_evaluate(args: list[str]) -> int:
    from metricrl.training.config import ConfigError, parse_overrides
    from metricrl.training.evaluate_run import EVAL_KEYS, evaluate_run, write_result

    if not args or any(a in ("-h", "--help") for a in args):
        print(EVALUATE_HELP.format(keys=", ".join(sorted(EVAL_KEYS))))
        return 0 if args else 2
    run_dir, rest = args[0], args[1:]
    try:
        ov = parse_overrides(rest)
        eval_seed = ov.pop("eval_seed", 0)
        if isinstance(eval_seed, bool) or not isinstance(eval_seed, int) or eval_seed < 0:
            raise ConfigError(f"eval_seed must be a non-negative integer, got {eval_seed!r}")
        out = ov.pop("json", None)
        if "json" in {a.split("=", 1)[0] for a in rest} and (not isinstance(out, str) or not out.strip()):
            raise ConfigError(f"json={out!r}: pass the path of the JSON file to write (or a folder ending in /), "
                              "e.g. json=eval_noise8.json; leave json= out to write it into the run's folder")
        out = None if out is None else os.path.expanduser(str(out))  # a str: a trailing / means a folder
        if out is not None:  # before the (minutes of) evaluation: a destination that cannot be written
            where = Path(out) if out.endswith(("/", os.sep)) or Path(out).is_dir() else Path(out).parent
            try:
                where.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise ConfigError(f"json={out}: cannot create the folder {where} ({e.strerror})") from None
            if not os.access(where, os.W_OK):
                raise ConfigError(f"json={out}: the folder {where} is not writable; pass another json= path")
            target = Path(out).resolve()
            run = Path(run_dir).expanduser().resolve()
            own = target.is_relative_to(run / "checkpoint") or (
                target.is_file() and target.is_relative_to(run) and not target.is_relative_to(run / "evaluations"))
            if own or (target.is_file() and target.suffix.lower() != ".json"):
                # json=<run>/eval.csv replaced the learning history, and killed the training writing it
                what = "a file of the run" if own else "a file that is not JSON"
                raise ConfigError(f"json={out} would overwrite {what}; pass a new .json path, a folder, or leave "
                                  f"json= out (the result then goes to {Path(run_dir) / 'evaluations'})")
        _setup_logging(bool(ov.get("quiet", True)))
        ov.pop("quiet", None)
        row = evaluate_run(run_dir, ov, eval_seed)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        print(f"metricrl evaluate: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("metricrl evaluate: interrupted; nothing was written", file=sys.stderr)
        return 130
    try:
        path = write_result(run_dir, row, out)
    except OSError as e:  # the figures are not lost: printed as JSON instead
        import json

        print(f"metricrl evaluate: could not write the result ({e}); here it is:", file=sys.stderr)
        print(json.dumps(row, indent=2))
        return 1
    changed = ", ".join(f"{k}={v}" for k, v in row["changed"].items()) or "the run's own settings"
    print(f"{run_dir} at step {row['step']} ({changed}; eval_seed={row['eval_seed']}, {row['eval_seconds']:.1f} s)")
    for tag in ("id", "ood"):
        if row.get(f"return_{tag}") is not None:
            df = f"  DF of {row.get('df_encoder', 'phi')} {row[f'df_{tag}']:.3f} (pos {row[f'pos_{tag}']:.3g}, neg {row[f'neg_{tag}']:.3g})" \
                if row.get(f"df_{tag}") is not None else ""
            print(f"  {tag.upper():3s} return {row[f'return_{tag}']:.4g}{df}")
    print(f"written: {path}")
    return 0


TRAIN_HELP = """usage: metricrl train [key=value ...]

Runs (or resumes, when out= already holds a checkpoint of the same config) one experiment.
  agent=<preset>            method preset, see `metricrl presets`; agent.<field>=<v> overrides a field
  task=<domain/task>        see `metricrl tasks`
  obs=state|pixels   distraction=<setting>   seed=<n>   steps=<transitions>   out=<dir>
Values are YAML scalars (8, 0.2, 1e-4, true, null, [1, 2]). Keys, defaults and meanings:"""


def _config_table() -> str:
    """Every key, its default as typed on the command line (null, true, ...: pasteable) and what it means."""
    from metricrl.training.config import describe_keys

    rows = describe_keys()
    kw, vw = (max(len(r[i]) for r in rows) for i in (0, 1))
    return "\n".join(f"  {k:<{kw}}  {v:<{vw}}  {m}".rstrip() for k, v, m in rows)


PRESETS_USAGE = """usage: metricrl presets [NAME ...]

Without a name: every preset with its one-line description. With names: each preset's fields (the MethodSpec)
as YAML, every one overridable as agent.<field>=<value> on the command line."""


def cmd_presets(args: list[str]) -> int:
    from metricrl.agents import get_preset, list_presets

    if any(a in ("-h", "--help") for a in args):
        print(PRESETS_USAGE)
        return 0
    try:
        presets = list_presets()
        specs = [get_preset(a) for a in args]
    except ValueError as e:  # a METRICRL_PLUGINS entry that does not import, an unknown name
        print(f"metricrl presets: {e}", file=sys.stderr)
        return 2
    if specs:
        import yaml

        for spec in specs:
            print(yaml.safe_dump({spec.name: spec.to_dict()}, sort_keys=False, allow_unicode=True), end="")
        return 0
    width = max(len(n) for n in presets)
    for name, desc in presets.items():
        print(f"{name:<{width}}  {desc}")
    return 0


def cmd_tasks(args: list[str]) -> int:
    from metricrl.envs import PIXEL_TASKS, STATE_TASKS, TASKS
    from metricrl.plugins import load_plugins

    try:
        load_plugins()   # the tasks a plugin registers are listed too
    except ValueError as e:
        print(f"metricrl tasks: {e}", file=sys.stderr)
        return 2
    print(f"{'':<26} {'':>13} {'in the paper (obs)':>18}")
    print(f"{'task':<26} {'action_repeat':>13} {'state':>8} {'pixels':>9}")
    paper = sorted(n for n, t in TASKS.items() if not t.registered)
    for name in paper + sorted(n for n, t in TASKS.items() if t.registered):
        t = TASKS[name]
        print(f"{name:<26} {t.action_repeat:>13} {'yes' if name in STATE_TASKS else '-':>8} "
              f"{'yes' if name in PIXEL_TASKS else '-':>9}{'  registered' if t.registered else ''}")
    print(f"Every task trains with obs=state or obs=pixels; 'yes' marks the paper's benchmark sets "
          f"({len(STATE_TASKS)} state, {len(PIXEL_TASKS)} pixel tasks),\nwhich the sweeps use; 'registered': "
          "added or changed by metricrl.envs.register_task (docs/envs.md).")
    return 0


DEMO_USAGE = """usage: metricrl demo [key=value ...]

The README's main job: SAC and SimSR on cartpole/balance (state, 32 Gaussian noise dims, sigma 1), three seeds
each, 20,000 transitions, then `metricrl report` into <out>/report (learning curves of return and DF, a markdown
table). Rerun to resume. Keys: task, steps, seeds (1,2,3), agents (sac,simsr), out (demo_out), jobs (auto: the
runs go cores/threads at a time, each a `metricrl train` subprocess logging to <run dir>/run.log; 1: one by one
in this process); any other key=value goes to every run (see `metricrl train --help`), except agent= and seed=
(use agents= / seeds=)."""

ENVDEMO_USAGE = """usage: metricrl envdemo [out_dir] [task=<domain/task>] [seed=<n>] [<env setting>=<value> ...]

Writes one PNG per distraction setting of the task (pixels: none, images, video, gray, noise, train and held-out
split; state: clean vs observed vector) into out_dir (default demo_out/gallery) and prints the paths.
Env settings (docs/envs.md) go to the envs of their obs type, e.g. to preview your own media:
    metricrl envdemo gallery task=walker/walk media_dir=~/kinetics/train media_eval_dir=~/kinetics/eval
or noise_dim=128 noise_std=4 for the state panels; distraction=images,images_gray draws only those (a folder of
images has no clips for the video panels). Every env is built before the first PNG, so a bad folder writes nothing."""


def cmd_demo(args: list[str]) -> int:
    from metricrl.demo import main as demo_main

    if any(a in ("-h", "--help", "help") for a in args):
        print(DEMO_USAGE)
        return 0
    _setup_logging(quiet=True)
    return demo_main(args)


def cmd_envdemo(args: list[str]) -> int:
    if any(a in ("-h", "--help", "help") for a in args):
        print(ENVDEMO_USAGE)
        return 0
    out, kw = "demo_out/gallery", {}
    for a in args:
        key, eq, value = a.partition("=")
        if not eq:
            if a.startswith("-"):
                print(f"metricrl envdemo: unknown option {a!r}\n{ENVDEMO_USAGE}", file=sys.stderr)
                return 2
            out = a
        elif key == "task":
            kw["task"] = value
        elif key == "seed":
            if not value.isdigit():
                print(f"metricrl envdemo: {a!r}: seed must be an integer >= 0", file=sys.stderr)
                return 2
            kw["seed"] = int(value)
        elif key == "out_dir":
            out = value
        else:   # an env setting: write_gallery routes it by obs type and names the valid ones if unknown
            from metricrl.training.config import _parse_value

            kw[key] = _parse_value(value)
    from metricrl.envs.demo import write_gallery

    try:
        paths = write_gallery(out_dir=out, **kw)
    except ValueError as e:  # an unknown task or setting: the env's message names the valid ones
        print(f"metricrl envdemo: {e}", file=sys.stderr)
        return 2
    for p in paths:
        print(p)
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except BrokenPipeError:  # `metricrl sweep ... dry_run=true | head`: the reader left; stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's final flush does not fail again
        return 141  # 128 + SIGPIPE, what a shell reports for a command killed by the broken pipe


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd in ("--version", "-V", "version"):
        import torch

        from metricrl import __version__

        print(f"metricrl {__version__} (torch {torch.__version__}, python {sys.version.split()[0]})")
        return 0
    if cmd == "train":
        return cmd_train(rest)
    if cmd == "presets":
        return cmd_presets(rest)
    if cmd in ("tasks", "config") and rest:
        if any(a in ("-h", "--help") for a in rest):
            print(f"usage: metricrl {cmd}\n\n" + ("Every task, its action repeat and the benchmark sets it is in."
                                                  if cmd == "tasks" else
                                                  "Every train key with its default and what it means."))
            return 0
        print(f"metricrl {cmd}: takes no arguments, got {' '.join(rest)}"
              + ("; `metricrl presets NAME` shows a preset's fields" if cmd == "config" else ""), file=sys.stderr)
        return 2
    if cmd == "tasks":
        return cmd_tasks(rest)
    if cmd == "config":
        print(_config_table())
        return 0
    if cmd == "evaluate":
        return cmd_evaluate(rest)
    if cmd == "sweep":
        from metricrl.experiments.sweeps import main_sweep

        return main_sweep(rest)
    if cmd == "report":
        from metricrl.experiments.report import main_report

        return main_report(rest)
    if cmd == "demo":
        return cmd_demo(rest)
    if cmd == "envdemo":
        return cmd_envdemo(rest)
    from metricrl.training.config import _suggest

    commands = ("train", "evaluate", "presets", "tasks", "config", "sweep", "report", "demo", "envdemo", "version")
    print(f"metricrl: unknown command {cmd!r}.{_suggest(cmd, commands)}\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
