"""Command line entry point: `metricrl <command> [key=value ...]`."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    print("metricrl: commands arrive with the training runner", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
