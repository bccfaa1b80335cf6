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
3. obstacle: a regulation reference whose straight command interpolation from the start would
   hit a static obstacle: the obstacle is placed on the body of that naive path half-way, and the
   draw is kept only if the obstacle centre is at least `obstacle_clear_m` plus its radius from the
   start and reference backbones and, in at least one view, more than `warning_distance_px` + 2 px
   from each of them, so the reference is reached only by passing it, and only if a witness is
   found (below). Simulation only. 15 s.
4. self_motion: the robot starts on a reference pose, holds its tip, and the obstacle moves toward
   the middle of its body (a random horizontal heading made perpendicular to the body's local
   tangent) at `self_motion_speed_m_s`, from
   `self_motion_approach_m` away to where the body was. The controller also gets the start shape as
   its shape reference (`TaskInstance.shape_objective=True`): the paper's overall controller, whose
   shape term is on whenever one view is clear of the obstacle. A draw is kept only if a witness
   is found (below). Simulation only. 10 s.
Certified instances: every obstacle and self-motion instance carries a `Witness`
(envs/witness.py), a command sequence found on the simulator in the projected `planner_env` that
solves it (obstacle: no contact, 3D clearance ≥ 5 mm, ends within the regulation bars;
self-motion: no contact, tip within 3 mm of its start), with its own replayed metrics: the proof
the instance is solvable and the upper bound for every controller. Draws without one are rejected
and counted (`TaskInstance.info["no_witness"]`). A witness replays exactly through the harness
(`TaskInstance.reset_options()` is the episode's start; the physics is deterministic).
References carry `*_ref[k]`, the value expected at the end of control period k, and rates by
central differences. The controller is given the reference of the current time,
`TaskInstance.observation_at(k)` = `*_ref[k − 1]`. Readings and measurements: docs/decisions.md
§11-§13.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM
from continuum_bench.envs.backend import is_sim_backend
from continuum_bench.envs.camera import project
from continuum_bench.envs.witness import (
    Witness,
    WitnessConfig,
    obstacle_witness,
    reset_options,
    self_motion_witness,
)

if TYPE_CHECKING:
    from continuum_bench.envs.env import TendonRobotEnv


@dataclass(frozen=True, kw_only=True)
class TaskConfig:
    regulation_duration_s: float = 10.0
    reference_u_max: float = 0.8  # reference commands are drawn in [-u_max, u_max]^6
    settle_steps: int = 40  # control periods to settle before recording a static reference
    average_frames: int = 5  # frames averaged into a static reference (less encoder noise)
    tracking_duration_s: float = 30.0
    tracking_loops: int = 2
    tracking_amplitude_u: tuple[float, float, float] = (0.45, 0.45, 0.45)  # per segment
    obstacle_duration_s: float = 15.0
    obstacle_clear_m: float = 0.03  # obstacle centre to start/reference backbone, at least
    warning_distance_px: float = 16.0  # d_w, also used to keep the reference reachable
    self_motion_duration_s: float = 10.0
    self_motion_approach_m: float = 0.07  # obstacle start distance from the body
    self_motion_speed_m_s: float = 0.01
    max_draws: int = 200  # rejection-sampling attempts for one obstacle or self-motion instance
    witness: WitnessConfig = WitnessConfig()  # the witness search and its bars (envs/witness.py)


@dataclass
class TaskInstance:
    task: str
    name: str
    n_steps: int
    shape_ref: np.ndarray  # (T, 24) px
    shape_ref_rate: np.ndarray  # (T, 24) px/s
    tip_ref: np.ndarray  # (T, 3) m
    tip_ref_rate: np.ndarray  # (T, 3) m/s
    backbone_ref: np.ndarray  # (N, 3) or (T, N, 3) m
    initial_u: np.ndarray | None  # command the robot settles at before the episode (None: straight)
    obstacle_path_m: np.ndarray | None = None  # (T, 3) obstacle position during period k
    reference_u: np.ndarray | None = None  # (6,) or (T, 6): the command that produced the reference
    goal_images: dict | None = None  # view -> (H, W, 3) image of a static reference pose
    shape_objective: bool = True  # False: the controller gets no shape reference (self-motion: shape free)
    settle_steps: int = 40  # periods the start command is held at reset (with initial_u)
    witness: Witness | None = None  # obstacle and self-motion: the command sequence that solves it
    info: dict = field(default_factory=dict)

    def reset_options(self) -> dict:
        """The env reset options the episode starts from (initial command, obstacle's first position)."""
        return reset_options(self.initial_u, self.obstacle_path_m, self.settle_steps)

    def observation_at(self, k: int) -> dict:
        """What the controller is given before control period k: the reference at the current time.

        The observation at step k is taken at the start of period k, i.e. at the end of period k - 1,
        so the reference for the same instant is `*_ref[k - 1]` (`*_ref[0]` at k = 0: every episode
        starts at rest or on the reference). This is the paper's e(t) = x^d(t) - x(t) with both at
        the same time; handing over `*_ref[k]` instead would make the controller lead by a period.
        """
        j = max(k - 1, 0)
        out = {"tip_ref": self.tip_ref[j], "tip_ref_rate": self.tip_ref_rate[j]}
        if self.shape_objective:
            out.update(shape_ref=self.shape_ref[j], shape_ref_rate=self.shape_ref_rate[j])
        return out


def _require_simulator(env: TendonRobotEnv, task: str) -> None:
    if not is_sim_backend(env.backend):
        raise ValueError(
            f"the {task} task places the obstacle from the simulated 3D backbone; on a real robot "
            "run regulation and tracking (place a physical obstacle by hand and judge contact yourself)"
        )


def _static_reference(env: TendonRobotEnv, u: np.ndarray, seed: int, cfg: TaskConfig) -> dict:
    obs, info = env.reset(seed=seed, options={"initial_u": u, "settle_steps": cfg.settle_steps})
    shapes, tips = [], []
    for _ in range(cfg.average_frames):
        obs, _, _, _, info = env.step(u)
        shapes.append(obs["shape"])
        tips.append(obs["tip"])
    gt = info.get("ground_truth") or {}
    images = env.last_images()
    return {
        "shape": np.mean(shapes, axis=0).astype(np.float64),
        "tip": np.mean(tips, axis=0).astype(np.float64),
        "backbone": np.asarray(gt.get("backbone_m")) if gt else None,
        "images": None if images is None else {k: v.copy() for k, v in images.items()},
    }


def _constant(inst_kwargs: dict, ref: dict, n: int) -> dict:
    inst_kwargs.update(
        shape_ref=np.repeat(ref["shape"][None], n, axis=0),
        shape_ref_rate=np.zeros((n, SHAPE_DIM)),
        tip_ref=np.repeat(ref["tip"][None], n, axis=0),
        tip_ref_rate=np.zeros((n, TIP_DIM)),
        backbone_ref=ref["backbone"],
        goal_images=ref["images"],
    )
    return inst_kwargs


def regulation_tasks(
    env: TendonRobotEnv, rng: np.random.Generator, n: int, cfg: TaskConfig = TaskConfig()
) -> list[TaskInstance]:
    n_steps = int(round(cfg.regulation_duration_s / env.backend.control_dt_s))
    out = []
    for i in range(n):
        u = rng.uniform(-cfg.reference_u_max, cfg.reference_u_max, N_INPUTS)
        ref = _static_reference(env, u, int(rng.integers(2**31 - 1)), cfg)
        out.append(
            TaskInstance(
                **_constant(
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


def _point_polyline_distance(p: np.ndarray, line: np.ndarray) -> float:
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t[:, None] * ab - p, axis=1).min())


def image_distances(backbone: np.ndarray, point: np.ndarray, cams: dict, views) -> list[float]:
    """Per view: smallest image distance between the projected backbone polyline and the point."""
    out = []
    for v in views:
        line = project(cams[v], backbone)
        pt = project(cams[v], point[None])[0]
        out.append(_point_polyline_distance(pt, line))
    return out


def _naive_backbones(
    planner_env: TendonRobotEnv, u0: np.ndarray | None, u1: np.ndarray, n: int, seed: int
) -> list[np.ndarray]:
    opts = {} if u0 is None else {"initial_u": u0}
    _, info = planner_env.reset(seed=seed, options=opts)
    start = np.zeros(N_INPUTS) if u0 is None else u0
    out = []
    for k in range(1, n + 1):
        _, _, _, _, info = planner_env.step(start + (u1 - start) * k / n)
        out.append(info["ground_truth"]["backbone_m"])
    return out


def obstacle_tasks(
    env: TendonRobotEnv, planner_env: TendonRobotEnv, rng: np.random.Generator, n: int, cfg: TaskConfig = TaskConfig()
) -> list[TaskInstance]:
    """Regulation past a static obstacle; `planner_env` is a projected-mode env (no rendering).

    A draw is kept when the obstacle placement rules hold and a witness is found; the instance's
    `info` counts the draws and those rejected for want of a witness (`no_witness`).

    Raises:
        RuntimeError: no draw was kept in `cfg.max_draws`.
    """
    _require_simulator(env, "obstacle")
    dt = env.backend.control_dt_s
    n_steps = int(round(cfg.obstacle_duration_s / dt))
    cams = env.backend.camera_matrices()
    r_obs = env.backend.obstacle_radius_m
    margin = cfg.warning_distance_px + 2.0
    out = []
    for i in tqdm(range(n), desc="certifying obstacle instances", unit="instance", leave=False):
        no_witness = 0
        for draw in range(cfg.max_draws):  # noqa: B007  (the count is recorded below)
            u = rng.uniform(-cfg.reference_u_max, cfg.reference_u_max, N_INPUTS)
            seed = int(rng.integers(2**31 - 1))
            witness_rng = np.random.default_rng(int(rng.integers(2**31 - 1)))
            path = _naive_backbones(planner_env, None, u, 20, seed)
            start_bb, end_bb = _straight_backbone(planner_env, seed), path[-1]
            mid = path[len(path) // 2]
            j = int(rng.integers(int(0.45 * len(mid)), int(0.85 * len(mid))))
            p = mid[j]
            ok = (
                _point_polyline_distance(p, start_bb) >= cfg.obstacle_clear_m + r_obs
                and _point_polyline_distance(p, end_bb) >= cfg.obstacle_clear_m + r_obs
                and max(image_distances(start_bb, p, cams, env.views)) > margin
                and max(image_distances(end_bb, p, cams, env.views)) > margin
            )
            if not ok:
                continue
            obstacle_path = np.repeat(p[None], n_steps, axis=0)
            witness = obstacle_witness(planner_env, u, obstacle_path, witness_rng, cfg.settle_steps, cfg.witness)
            if witness is not None:
                break
            no_witness += 1
        else:
            raise RuntimeError(
                f"no solvable obstacle placement found in {cfg.max_draws} draws ({no_witness} had no witness); "
                "raise TaskConfig.max_draws or relax the placement rules"
            )
        ref = _static_reference(env, u, seed, cfg)
        out.append(
            TaskInstance(
                **_constant(
                    dict(
                        task="obstacle",
                        name=f"obstacle_{i:02d}",
                        n_steps=n_steps,
                        initial_u=None,
                        reference_u=u,
                        obstacle_path_m=obstacle_path,
                        settle_steps=cfg.settle_steps,
                        witness=witness,
                        info={"draws": draw + 1, "no_witness": no_witness},
                    ),
                    ref,
                    n_steps,
                )
            )
        )
    return out


def _straight_backbone(planner_env: TendonRobotEnv, seed: int) -> np.ndarray:
    _, info = planner_env.reset(seed=seed)
    return info["ground_truth"]["backbone_m"]


def self_motion_tasks(
    env: TendonRobotEnv, planner_env: TendonRobotEnv, rng: np.random.Generator, n: int, cfg: TaskConfig = TaskConfig()
) -> list[TaskInstance]:
    """Tip held while the obstacle sweeps through the body; `planner_env` (projected) searches the witness.

    A draw without a witness is rejected and counted in the instance's `info["no_witness"]`.

    Raises:
        RuntimeError: no draw had a witness in `cfg.max_draws`.
    """
    _require_simulator(env, "self_motion")
    dt = env.backend.control_dt_s
    n_steps = int(round(cfg.self_motion_duration_s / dt))
    body_radius_m = planner_env.backend.robot.disk_radius_m
    out = []
    for i in tqdm(range(n), desc="certifying self-motion instances", unit="instance", leave=False):
        for draw in range(cfg.max_draws):  # noqa: B007  (the count is recorded below)
            u = rng.uniform(-0.6 * cfg.reference_u_max, 0.6 * cfg.reference_u_max, N_INPUTS)
            ref = _static_reference(env, u, int(rng.integers(2**31 - 1)), cfg)
            bb = ref["backbone"]
            j = int(rng.integers(int(0.4 * len(bb)), int(0.7 * len(bb))))
            target = bb[j]
            tangent = bb[min(j + 1, len(bb) - 1)] - bb[max(j - 1, 0)]
            heading = rng.uniform(0, 2 * np.pi)
            d = np.array([np.cos(heading), np.sin(heading), 0.0])
            d -= tangent * (d @ tangent) / max(tangent @ tangent, 1e-12)  # perpendicular to the body
            d /= np.linalg.norm(d)
            travel = np.minimum(np.arange(1, n_steps + 1) * dt * cfg.self_motion_speed_m_s, cfg.self_motion_approach_m)
            path = target + d * (cfg.self_motion_approach_m - travel)[:, None]
            witness = self_motion_witness(planner_env, u, path, body_radius_m, cfg.settle_steps, cfg.witness)
            if witness is not None:
                break
        else:
            raise RuntimeError(
                f"no self-motion draw had a witness in {cfg.max_draws} draws; raise TaskConfig.max_draws"
            )
        out.append(
            TaskInstance(
                **_constant(
                    dict(
                        task="self_motion",
                        name=f"self_motion_{i:02d}",
                        n_steps=n_steps,
                        initial_u=u,
                        reference_u=u,
                        obstacle_path_m=path,
                        settle_steps=cfg.settle_steps,
                        witness=witness,
                        info={"draws": draw + 1, "no_witness": draw},
                    ),
                    ref,
                    n_steps,
                )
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
        default_episodes=1,
        fixed_instances=False,
        needs_simulator=True,
        summary="regulation past a static obstacle on the naive path",
    ),
    "self_motion": TaskSpec(
        build=self_motion_tasks,
        default_episodes=1,
        fixed_instances=False,
        needs_simulator=True,
        summary="tip held while an obstacle sweeps through the body",
    ),
}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)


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
