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


@pytest.fixture(scope="module")
def core_lib(tmp_path_factory):
    """The hardware protocol's C core, built on the host (skipped without gcc unless CI requires it)."""
    import os
    import shutil

    from continuum_bench.envs.hardware.ccore import build_core

    if shutil.which("gcc") is None and shutil.which("cc") is None:
        if os.environ.get("CONTINUUM_BENCH_REQUIRE_FIRMWARE") == "1":
            pytest.fail("CONTINUUM_BENCH_REQUIRE_FIRMWARE=1 but no host C compiler (apt-get install gcc)")
        pytest.skip("no host C compiler (gcc): the C protocol core cannot be built here")
    return build_core(tmp_path_factory.mktemp("ccore"))
