"""The data of a task instance (`TaskConfig`, `TaskInstance`) and the recording of a static reference.

A `TaskInstance` is one seeded episode: its references, the start, the obstacle's path and, for
the obstacle tasks, the witness that proves it solvable (envs/witness.py). References carry
`*_ref[k]`, the value expected at the end of control period k, and rates by central differences;
the controller is given the reference of the current time, `TaskInstance.observation_at(k)` =
`*_ref[k − 1]` (docs/decisions.md §12). A static reference (`static_reference`) is what the robot
itself did: driven to a command, held `TaskConfig.settle_steps` periods, its shape and tip averaged
over `TaskConfig.average_frames` frames, recorded through the env the episodes run in (so it is
reachable and is what the encoder reports for that pose). The obstacle task's reference is recorded
with the obstacle in place (`obstacle_m`): where it touches the robot's silhouette in a view, the
encoder reads that view differently (docs/decisions.md §11). The task builders: envs/tasks.py
(regulation, tracking, the `TASKS` registry) and envs/obstacle_tasks.py (obstacle, self-motion).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from continuum_bench.contracts import SHAPE_DIM, TIP_DIM
from continuum_bench.envs.witness import Witness, WitnessConfig, reset_options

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


def static_reference(
    env: TendonRobotEnv, u: np.ndarray, seed: int, cfg: TaskConfig, obstacle_m: np.ndarray | None = None
) -> dict:
    """Settle at command u (`cfg.settle_steps` periods from reset(seed)), then average `cfg.average_frames` frames.

    `obstacle_m` (3,) m: the obstacle's position during the recording (the episode's first one), so
    that the reference is what the encoder reports for the pose with the obstacle in view; None:
    no obstacle (it must not overlap the robot: `reset` raises ValueError then).

    Returns:
        {"shape" (24,) px, "tip" (3,) m: the averages; "backbone" (N, 3) m of the last frame, or
        None without ground truth; "images": view -> image of the last frame, or None}.
    """
    options = {"initial_u": u, "settle_steps": cfg.settle_steps}
    if obstacle_m is not None:
        options["obstacle_m"] = np.asarray(obstacle_m, dtype=np.float64)
    obs, info = env.reset(seed=seed, options=options)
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


def constant_reference(inst_kwargs: dict, ref: dict, n: int) -> dict:
    """`inst_kwargs` with a static reference `ref` (from `static_reference`) held for n periods (zero rates)."""
    inst_kwargs.update(
        shape_ref=np.repeat(ref["shape"][None], n, axis=0),
        shape_ref_rate=np.zeros((n, SHAPE_DIM)),
        tip_ref=np.repeat(ref["tip"][None], n, axis=0),
        tip_ref_rate=np.zeros((n, TIP_DIM)),
        backbone_ref=ref["backbone"],
        goal_images=ref["images"],
    )
    return inst_kwargs
