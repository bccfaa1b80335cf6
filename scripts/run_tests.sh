#!/usr/bin/env bash
# Install (first run only), run the static checks (ruff lint + format, import contracts: scripts/lint.py)
# and the default test suite (slow tests: add -m slow).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. .venv/bin/activate
export MUJOCO_GL="${MUJOCO_GL:-egl}"
python scripts/lint.py
python -m pytest -q "$@"
