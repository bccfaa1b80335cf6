"""The four tasks of the paper as concrete, seeded episodes with references recorded from the robot.

Every reference is something the robot itself did, recorded through the same env (so a reference
shape is reachable and is what the encoder reports for that pose). Durations and sizes are
`TaskConfig` fields:
1. regulation: the robot is driven to a random command in [−u_max, u_max]^6 (`reference_u_max`),
   held `settle_steps` periods, and its shape and tip are averaged over `average_frames` frames;
   the episode starts from the straight pose. 10 s.
2. tracking: a command path whose tip traces an ∞ (lobes along x) or an 8 (lobes along y) in the
   horizontal plane (a 1:2 Lissajous figure on the two bending pairs of all segments) is driven
   once and the shapes and tips are recorded every control period; the episode starts on the
   reference. 30 s.
3. obstacle: regulation past a static obstacle placed on the naive path (envs/obstacle_tasks.py).
   Simulation only. 15 s.
4. self_motion: the tip held while the obstacle sweeps through the body (envs/obstacle_tasks.py).
   Simulation only. 10 s.
Obstacle and self-motion instances are certified: each carries a witness (envs/witness.py), a
command sequence that solves it on the simulator.
`TASKS` registers the four builders (`TaskSpec`); `build_tasks` builds the requested ones in
that order from one rng. The task API is importable from here: `TaskConfig`, `TaskInstance`
(envs/task_instance.py: the data, the reference-time convention `observation_at(k)` =
`*_ref[k − 1]`), the four builders, `TASKS`, `TASK_NAMES`, `build_tasks`. Readings and
measurements: docs/decisions.md §11-§13.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from continuum_bench.contracts import N_INPUTS
from continuum_bench.envs.obstacle_tasks import obstacle_tasks, self_motion_tasks
from continuum_bench.envs.task_instance import TaskConfig, TaskInstance, constant_reference, static_reference

if TYPE_CHECKING:
    from continuum_bench.envs.env import TendonRobotEnv

__all__ = [
    "TASKS",
    "TASK_NAMES",
    "TaskConfig",
    "TaskInstance",
    "TaskSpec",
    "build_tasks",
    "obstacle_tasks",
    "regulation_tasks",
    "self_motion_tasks",
    "tracking_command",
    "tracking_tasks",
]


def regulation_tasks(
    env: TendonRobotEnv, rng: np.random.Generator, n: int, cfg: TaskConfig = TaskConfig()
) -> list[TaskInstance]:
    n_steps = int(round(cfg.regulation_duration_s / env.backend.control_dt_s))
    out = []
    for i in range(n):
        u = rng.uniform(-cfg.reference_u_max, cfg.reference_u_max, N_INPUTS)
        ref = static_reference(env, u, int(rng.integers(2**31 - 1)), cfg)
        out.append(
            TaskInstance(
                **constant_reference(
                    dict(task="regulation", name=f"regulation_{i:02d}", n_steps=n_steps, initial_u=None, reference_u=u),
                    ref,
                    n_steps,
                )
            )
        )
    return out


def tracking_command(kind: str, t_s: np.ndarray, cfg: TaskConfig = TaskConfig()) -> np.ndarray:
    """(T, 6) commands: a 1:2 Lissajous on the (a/c, b/d) pairs of every segment."""
    w = 2 * np.pi * cfg.tracking_loops / cfg.tracking_duration_s
    slow, fast = np.sin(w * t_s), 0.5 * np.sin(2 * w * t_s)
    if kind == "infinity":
        ac, bd = slow, fast
    elif kind == "eight":
        ac, bd = fast, slow
    else:
        raise ValueError(f"unknown tracking path {kind!r}; use 'infinity' or 'eight'")
    u = np.zeros((len(t_s), N_INPUTS))
    for s, amp in enumerate(cfg.tracking_amplitude_u):
        u[:, 2 * s] = amp * ac
        u[:, 2 * s + 1] = amp * bd
    return u


def tracking_tasks(env: TendonRobotEnv, rng: np.random.Generator, cfg: TaskConfig = TaskConfig()) -> list[TaskInstance]:
    dt = env.backend.control_dt_s
    n_steps = int(round(cfg.tracking_duration_s / dt))
    out = []
    for kind in ("infinity", "eight"):
        t = np.arange(n_steps + 1) * dt
        cmds = tracking_command(kind, t, cfg)
        obs, info = env.reset(
            seed=int(rng.integers(2**31 - 1)), options={"initial_u": cmds[0], "settle_steps": cfg.settle_steps}
        )
        shapes, tips, bbs = [], [], []
        for k in range(1, n_steps + 1):
            obs, _, _, _, info = env.step(cmds[k])
            shapes.append(obs["shape"])
            tips.append(obs["tip"])
            bbs.append(info["ground_truth"]["backbone_m"] if "ground_truth" in info else np.zeros((1, 3)))
        shapes, tips = np.asarray(shapes, np.float64), np.asarray(tips, np.float64)
        out.append(
            TaskInstance(
                task="tracking",
                name=f"tracking_{kind}",
                n_steps=n_steps,
                shape_ref=shapes,
                shape_ref_rate=np.gradient(shapes, dt, axis=0),
                tip_ref=tips,
                tip_ref_rate=np.gradient(tips, dt, axis=0),
                backbone_ref=np.asarray(bbs),
                initial_u=cmds[0],
                reference_u=cmds[1:],
                settle_steps=cfg.settle_steps,
            )
        )
    return out


@dataclass(frozen=True, kw_only=True)
class TaskSpec:
    """One entry of `TASKS`: how to build a task's instances and what it needs.

    build(env, planner_env, rng, n, cfg) -> instances; `planner_env` is a projected-mode env used
    for cheap look-ahead; n is ignored by tasks with a fixed set of instances (tracking).
    """

    build: Callable[..., list[TaskInstance]]
    default_episodes: int
    fixed_instances: bool  # True: always the same set (tracking's two paths), `episodes` ignored
    needs_simulator: bool  # places the obstacle from the simulated 3D backbone
    summary: str


# The four tasks of the paper, in the order instances are built (the order the rng is consumed in).
TASKS: dict[str, TaskSpec] = {
    "regulation": TaskSpec(
        build=lambda env, planner, rng, n, cfg: regulation_tasks(env, rng, n, cfg),
        default_episodes=4,
        fixed_instances=False,
        needs_simulator=False,
        summary="shape-position regulation to a reachable reference",
    ),
    "tracking": TaskSpec(
        build=lambda env, planner, rng, n, cfg: tracking_tasks(env, rng, cfg),
        default_episodes=2,
        fixed_instances=True,
        needs_simulator=False,
        summary="tracking of references whose tip traces an infinity and an 8",
    ),
    "obstacle": TaskSpec(
        build=obstacle_tasks,
        default_episodes=10,
        fixed_instances=False,
        needs_simulator=True,
        summary="regulation past a static obstacle on the naive path",
    ),
    "self_motion": TaskSpec(
        build=self_motion_tasks,
        default_episodes=10,
        fixed_instances=False,
        needs_simulator=True,
        summary="tip held while an obstacle sweeps through the body",
    ),
}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)


# Instances per task that `eval`, `compare` and `sweep` run by default: the benchmark's rates
# (tracking's two paths are fixed instances, not a count).
DEFAULT_EPISODES: dict[str, int] = {
    name: spec.default_episodes for name, spec in TASKS.items() if not spec.fixed_instances
}


def build_tasks(
    env: TendonRobotEnv,
    planner_env: TendonRobotEnv,
    tasks: tuple[str, ...],
    rng: np.random.Generator,
    episodes: dict,
    cfg: TaskConfig = TaskConfig(),
) -> list[TaskInstance]:
    """All requested task instances, in `TASKS` order.

    Args:
        env: the env the episodes run in (its observation mode records the references).
        planner_env: a projected-mode env for look-ahead (obstacle placement).
        tasks: names from TASKS.
        rng: the only source of randomness.
        episodes: task -> number of instances (default `TaskSpec.default_episodes`).

    Raises:
        ValueError: an unknown task name.
    """
    unknown = set(tasks) - set(TASKS)
    if unknown:
        raise ValueError(f"unknown tasks {sorted(unknown)}; choose from {TASK_NAMES}")
    out: list[TaskInstance] = []
    for name, spec in TASKS.items():
        if name in tasks:
            out += spec.build(env, planner_env, rng, episodes.get(name, spec.default_episodes), cfg)
    return out
