"""`metricrl report`: the command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from metricrl.experiments.report.stats import METRICS
from metricrl.experiments.report.runs import find_run_dirs
from metricrl.experiments.report.build import build_report


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="metricrl report", description=(
        "Aggregate run directories (any mix of sweeps: every folder with config.yaml) into Markdown, CSV, "
        "LaTeX and PNG."))
    p.add_argument("dirs", nargs="+", help="run directories or folders containing them (searched recursively)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--window", nargs=2, type=float, metavar=("LO", "HI"),
                   help="reporting window in steps (default: [1.95M, 2.05M] if the budget reaches 2.05M, "
                        "else the last 5%% of the budget)")
    p.add_argument("--metric", nargs="+", choices=METRICS, help="metrics to report (default: all present)")
    p.add_argument("--update-times", help="CSV with columns method, obs, ms (ms per model update)")
    p.add_argument("--agg-ci", choices=("bootstrap", "seed-t"), default="bootstrap",
                   help="CI across tasks: stratified bootstrap (default) or t over per-seed task averages")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--baseline",
                   help="baseline method of the probability of improvement; must be a method found (default: "
                        "sac, else the first method); a setting without it uses its first method")
    p.add_argument("--poi-reps", type=int, default=500,
                   help="bootstrap resamples of the probability of improvement (default 500; 0: no CI)")
    p.add_argument("--methods", nargs="+", metavar="PATTERN",
                   help="report only these methods (glob patterns on the method or agent preset name, e.g. "
                        "--methods sac simsr 'dbc-normed*'); default: every method found")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bars (cluster logs)")
    p.add_argument("--finished-only", action="store_true", help="score only finished runs (others still listed)")
    p.add_argument("--sweep", nargs="+", metavar="SWEEP [KEY=VALUE]",
                   help="a sweep name or file, with the overrides / seeds= / filter= it was launched with "
                        "(e.g. --sweep state_noise_std steps=100000): its runs missing under --root are "
                        "listed as 'missing'")
    p.add_argument("--root", default="runs", help="root of --sweep's run dirs (default: runs)")
    return p


def main_report(argv: list[str]) -> int:
    """``metricrl report ...``; returns the exit status."""
    args = _parser().parse_args(list(argv))
    if args.window and args.window[0] > args.window[1]:
        print(f"metricrl report: --window LO HI needs LO <= HI, got {args.window[0]:g} {args.window[1]:g}",
              file=sys.stderr)
        return 2
    missing = [d for d in args.dirs if not Path(d).exists()]
    if missing:  # a typo in a path is not an empty study
        print(f"metricrl report: no such folder: {', '.join(missing)}", file=sys.stderr)
        return 2
    if not args.out.strip():  # --out '' wrote the report into the working folder
        print("metricrl report: --out is empty; pass the folder to write the report into, e.g. --out report/",
              file=sys.stderr)
        return 2

    expected: list[str] = []
    try:
        if args.sweep:
            from metricrl.experiments.sweeps import resolve_runs

            sweep_runs = resolve_runs(args.sweep, args.root)[1]
            if sweep_runs:  # a mistyped override (bogus=1) listed every run as missing
                from metricrl.training import ConfigError, build_config, parse_overrides

                try:
                    build_config(parse_overrides([a for a in sweep_runs[0].args() if not a.startswith("seed=")]))
                except ConfigError as e:
                    raise ValueError(f"--sweep {' '.join(args.sweep)}: its runs have an invalid config ({e})") from None
            if not Path(args.root).expanduser().is_dir():  # every run 'missing': a typo in --root
                raise ValueError(f"--root {args.root} is not a folder; pass the root= the sweep was launched with")
            expected = [str(r.run_dir) for r in sweep_runs]
        if not expected and not find_run_dirs(args.dirs):  # nothing to report: say so, write no empty report
            print(f"metricrl report: no run directories (folders with config.yaml) under {' '.join(args.dirs)}; "
                  "pass the folder your runs were written to (train's out=, sweep's root=)", file=sys.stderr)
            return 2   # bad input, like every other refused argument (it was 1, as for a failed run)
        rep = build_report(args.dirs, args.out, tuple(args.window) if args.window else None, args.metric,
                           args.update_times, args.agg_ci, args.reps, not args.no_figures, args.finished_only,
                           expected, args.baseline, args.poi_reps, progress=not args.quiet,
                           methods=args.methods)
    except (ValueError, OSError) as e:
        print(f"metricrl report: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\nmetricrl report: interrupted; {args.out} may hold a partial report (rerun to rewrite it; "
              "--reps / --poi-reps / --no-figures make it faster)", file=sys.stderr)
        return 130
    n_unf = sum(r.status != "finished" for r in rep.records)
    for path, why in rep.unreadable[:5]:
        print(f"metricrl report: skipped {path}: {why.splitlines()[0]}", file=sys.stderr)
    if len(rep.unreadable) > 5:
        print(f"metricrl report: ... and {len(rep.unreadable) - 5} more unreadable runs (runs.csv lists them)",
              file=sys.stderr)
    for note in rep.not_reported:
        print(f"metricrl report: not reported: {note}", file=sys.stderr)
    bad = f", {len(rep.unreadable)} unreadable" if rep.unreadable else ""
    print(f"report: {len(rep.records)} run{'s' * (len(rep.records) != 1)} ({n_unf} unfinished{bad}) -> "
          f"{Path(args.out) / 'report.md'} "
          f"({len(rep.files)} files)")
    return 0
