"""Offscreen OpenGL selection for MuJoCo rendering.

MuJoCo reads MUJOCO_GL when it is first imported, so `ensure_gl_backend()` must run before
`import mujoco` anywhere in the process; importing `continuum_bench.envs` does that.
"""

from __future__ import annotations

import os

DEFAULT_GL = "egl"


def ensure_gl_backend() -> str:
    """Default MUJOCO_GL (and PyOpenGL's platform) to EGL unless the user chose otherwise."""
    backend = os.environ.setdefault("MUJOCO_GL", DEFAULT_GL)
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


class RenderingUnavailableError(RuntimeError):
    """No working OpenGL backend for offscreen rendering."""


def make_renderer(model, height: int, width: int):
    """A mujoco.Renderer, or a RenderingUnavailableError that names the fix."""
    import mujoco

    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # mujoco raises several types depending on the GL backend
        backend = os.environ.get("MUJOCO_GL", "<unset>")
        raise RenderingUnavailableError(
            f"MuJoCo could not create an offscreen OpenGL context with MUJOCO_GL={backend!r} "
            f"({type(exc).__name__}: {exc}). Fixes: install EGL (Debian: `apt-get install "
            "libegl1 libgl1`) or OSMesa (`apt-get install libosmesa6`) and set MUJOCO_GL=egl or "
            "MUJOCO_GL=osmesa before starting Python; or use obs_mode='projected', which needs "
            "no rendering."
        ) from exc
