#!/usr/bin/env bash
# Main job: install (first run only), then evaluate the best controller (node_mpc: the paper's hybrid
# law on the learned self-models, with predictive obstacle avoidance) on the four tasks on the
# default simulated robot: collect 1000 samples and train the self-models (cached under
# results/cache after the first run), run every episode, write results/eval/.
# Extra arguments go to `continuum-bench eval` (e.g. --seed 1, --episodes 8, --no-video).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
. .venv/bin/activate
export MUJOCO_GL="${MUJOCO_GL:-egl}"
continuum-bench eval --controller node_mpc --tasks all --out results/eval "$@"
