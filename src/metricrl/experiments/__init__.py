"""Experiments at scale: named sweeps (sweeps.py + sweeps/*.yaml), launchers (the launch package: local, submitit,
ray) and reports (the report package). See docs/experiments.md."""

from __future__ import annotations


def main_sweep(argv: list[str]) -> int:
    from metricrl.experiments.sweeps import main_sweep as _main

    return _main(argv)


def main_report(argv: list[str]) -> int:
    from metricrl.experiments.report import main_report as _main

    return _main(argv)


__all__ = ["main_sweep", "main_report"]
