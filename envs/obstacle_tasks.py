"""The obstacle tasks: regulation past a static obstacle, and self-motion (simulation only).

3. obstacle (`obstacle_tasks`): a regulation reference whose straight command interpolation from
   the start would hit a static obstacle: the obstacle is placed on the body of that naive path
   half-way, and the draw is kept only if the obstacle centre is at least `obstacle_clear_m` plus
   its radius from the start and reference backbones and, in at least one view, more than
   `warning_distance_px` + 2 px from each of them (`image_distances`), so the reference is reached
   only by passing it, and only if a witness is found (below). 15 s. The reference is recorded
   with the obstacle in place, as in the episode: where the obstacle touches the reference pose's
   silhouette in a view, the encoder reports a different shape there (up to 16 px), and a
   reference recorded without it would be a shape no pose measures (docs/decisions.md §11).
4. self_motion (`self_motion_tasks`): the robot starts on a reference pose, holds its tip, and the
   obstacle moves toward the middle of its body (a random horizontal heading made perpendicular to
   the body's local tangent) at `self_motion_speed_m_s`, from `self_motion_approach_m` away to
   where the body was. The controller also gets the start shape as its shape reference
   (`TaskInstance.shape_objective=True`): the paper's overall controller, whose shape term is on
   whenever one view is clear of the obstacle. A draw is kept only if a witness is found. 10 s.
Certified instances: every obstacle and self-motion instance carries a `Witness`
(envs/witness.py), a command sequence found on the simulator in the projected `planner_env` that
solves it (obstacle: no contact, 3D clearance ≥ 5 mm, ends within the regulation bars;
self-motion: no contact, tip within 3 mm of its start), with its own replayed metrics: the proof
the instance is solvable and the upper bound for every controller. Draws without one are rejected
and counted (`TaskInstance.info["no_witness"]`). A witness replays exactly through the harness
(`TaskInstance.reset_options()` is the episode's start; the physics is deterministic). Both
builders need a simulated backend (3D backbone truth) and raise ValueError otherwise.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from continuum_bench.contracts import N_INPUTS
from continuum_bench.envs.backend import is_sim_backend
from continuum_bench.envs.camera import project
from continuum_bench.envs.geometry import polyline_distances
from continuum_bench.envs.task_instance import TaskConfig, TaskInstance, constant_reference, static_reference
from continuum_bench.envs.witness import obstacle_witness, self_motion_witness

if TYPE_CHECKING:
    from continuum_bench.envs.env import TendonRobotEnv


def _require_simulator(env: TendonRobotEnv, task: str) -> None:
    if not is_sim_backend(env.backend):
        raise ValueError(
            f"the {task} task places the obstacle from the simulated 3D backbone; on a real robot "
            "run regulation and tracking (place a physical obstacle by hand and judge contact yourself)"
        )


def _point_polyline_distance(point: np.ndarray, line: np.ndarray) -> float:
    """Distance of one point (D,) to the polyline `line` (M, D) (`geometry.polyline_distances`)."""
    return float(polyline_distances(point[None], line)[0])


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
        ref = static_reference(env, u, seed, cfg, obstacle_m=p)  # in the episode's scene
        out.append(
            TaskInstance(
                **constant_reference(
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
            ref = static_reference(env, u, int(rng.integers(2**31 - 1)), cfg)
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
                **constant_reference(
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
