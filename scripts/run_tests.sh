#!/usr/bin/env bash
# Install (first run only) and run the default test suite (slow tests: add -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. .venv/bin/activate
export MUJOCO_GL="${MUJOCO_GL:-egl}"
python -m pytest -q "$@"
