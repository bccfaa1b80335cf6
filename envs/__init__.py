"""Gymnasium side of continuum_bench: backends, envs and the registration table.

Importing this package selects an offscreen OpenGL backend (MUJOCO_GL=egl unless already set)
and registers the env ids below with Gymnasium.
"""

from continuum_bench.envs.gl import ensure_gl_backend

ensure_gl_backend()

from gymnasium.envs.registration import register, registry  # noqa: E402

# One table for every registered id: (id, entry point, max_episode_steps, default kwargs).
ENV_TABLE = (
    ("ContinuumBench/TendonRobot-v0", "continuum_bench.envs.env:TendonRobotEnv", 200, {}),
    ("ContinuumBench/TendonRobotGoal-v0", "continuum_bench.envs.goal_env:TendonRobotGoalEnv", 200, {}),
)


def register_envs() -> None:
    for env_id, entry_point, max_steps, kwargs in ENV_TABLE:
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point, max_episode_steps=max_steps, kwargs=kwargs)


register_envs()
