#!/usr/bin/env bash
# Main job: install (first run only) and run the demo episode on the default simulated robot.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. .venv/bin/activate
export MUJOCO_GL="${MUJOCO_GL:-egl}"
continuum-bench demo --out results/demo "$@"
