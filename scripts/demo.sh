#!/usr/bin/env bash
# Set up (if needed) and run the main job on the offline default: a short SAC vs SimSR study on a
# state task with Gaussian distraction, then a report (PNG learning curves + markdown) in demo_out/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/python -m metricrl demo "$@"
