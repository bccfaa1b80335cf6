#!/usr/bin/env bash
# Creates .venv (if missing) and installs continuum-bench with its test extras.
# torch is pinned first to the CPU build (2.13.0): an unpinned torch would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
. .venv/bin/activate
# Install once; again only when pyproject.toml (dependencies, entry points) changes. The package is
# installed editable, so code changes need no reinstall.
STAMP=".venv/.installed-pyproject.sha256"
WANT="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; then
  python -m pip install --quiet --upgrade pip
  python -m pip install --quiet "torch==2.13.0"
  python -m pip install --quiet -e ".[dev]"
  echo "$WANT" > "$STAMP"
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
python - <<'PY'
import os
os.environ.setdefault("MUJOCO_GL", "egl")
try:
    import mujoco
    r = mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8)
    r.close()
except Exception as exc:  # noqa: BLE001
    raise SystemExit(
        f"Offscreen rendering does not work here (MUJOCO_GL={os.environ['MUJOCO_GL']}): {exc}\n"
        "Install EGL or OSMesa (Debian: apt-get install libegl1 libgl1 libosmesa6) and retry, "
        "or set MUJOCO_GL=osmesa."
    )
PY
