import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import continuum_bench  # noqa: E402,F401  (registers env ids)


@pytest.fixture(scope="session")
def sim_backend():
    from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig

    b = MujocoBackend(SimConfig())
    yield b
    b.close()


@pytest.fixture(scope="session")
def physics_backend():
    from continuum_bench.envs.mujoco_backend import MujocoBackend, SimConfig

    b = MujocoBackend(SimConfig(render=False))
    yield b
    b.close()


def settle(backend, u, steps=60):
    backend.reset(0)
    for _ in range(steps):
        backend.apply(np.asarray(u, dtype=float))
