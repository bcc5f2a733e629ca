#!/usr/bin/env bash
# Set up (if needed) and run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
# pytest-xdist: one worker per core, at most 4 (each holds torch and MuJoCo), each taking one test file at a time
# (tests/conftest.py groups them); METRICRL_TEST_WORKERS=0 runs every test in this one process.
workers=${METRICRL_TEST_WORKERS:-$(nproc 2>/dev/null || echo 1)}
if [ "$workers" -gt 4 ]; then workers=4; fi
if [ "$workers" -lt 2 ]; then workers=0; fi
exec .venv/bin/python -m pytest -q -x -n "$workers" --dist loadgroup --durations=15 "$@"
