import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import continuum_bench  # noqa: E402,F401  (registers env ids)


@pytest.fixture(scope="session")
def tiny_tasks():
    """A TaskConfig with every task a few periods long (smoke runs); obstacle episodes fit a 5-period-leg witness."""
    from continuum_bench.envs.tasks import TaskConfig
    from continuum_bench.envs.witness import WitnessConfig

    return TaskConfig(
        regulation_duration_s=0.6,
        tracking_duration_s=1.0,
        obstacle_duration_s=1.0,
        self_motion_duration_s=0.6,
        settle_steps=4,
        average_frames=2,
        witness=WitnessConfig(leg_periods=5),
    )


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
