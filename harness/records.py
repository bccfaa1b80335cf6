"""What one harness episode leaves behind: per-step arrays, snapshots, and how to save/load them.

Shapes are in the env's shape-vector layout (24 numbers: the 12 u-coordinates of p1..p6 of view1
then view2, then the 12 v-coordinates); `bezier.split_shape_vector` turns them into (2, 6, 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np


@dataclass
class Snapshot:
    """Both camera images at one instant, with the actual and reference control points."""

    t_s: float
    images: np.ndarray  # (2, H, W, 3) uint8, view1 and view2
    control_points: np.ndarray  # (2, 7, 2) px, actual, p0 included
    reference_points: np.ndarray  # (2, 7, 2) px, reference, p0 included
    obstacle_px: np.ndarray  # (2, 2) px, NaN where no obstacle is seen
    planned_points: np.ndarray | None = None  # (H, 2, 7, 2) px: a planning controller's predicted curves


@dataclass
class EpisodeRecord:
    task: str  # a name from continuum_bench.envs.tasks.TASKS
    name: str  # e.g. "regulation_00", "tracking_infinity"
    controller: str
    seed: int
    dt_s: float
    t_s: np.ndarray  # (T,) time at the end of each control period
    shape: np.ndarray  # (T, 24) px, observed
    shape_ref: np.ndarray  # (T, 24) px
    tip: np.ndarray  # (T, 3) m, observed (tracker)
    tip_true: np.ndarray  # (T, 3) m, simulator truth
    tip_ref: np.ndarray  # (T, 3) m
    u: np.ndarray  # (T, 6) command applied in the period that ended at t_s
    backbone: np.ndarray  # (T, N, 3) m, simulator truth
    backbone_ref: np.ndarray  # (N, 3) or (T, N, 3) m, reference backbone
    contact: np.ndarray  # (T,) bool, robot-obstacle contact
    min_clearance_m: np.ndarray  # (T,) m, NaN without obstacle
    image_dist_px: np.ndarray  # (T, 2) px, closest curve point to the obstacle centre per view, NaN without
    avoid_active: np.ndarray  # (T,) bool, the controller's obstacle mode (False if it has none)
    wall_s: float = 0.0
    snapshots: list[Snapshot] = field(default_factory=list)
    has_ground_truth: bool = True  # False on a real robot: tip_true is the tracker, backbone/contact unknown
    hold_active: np.ndarray | None = None  # (T,) bool, the command held at a reached reference; None: not recorded
    probe_active: np.ndarray | None = None  # (T,) bool, the robot probed where the law stalled; None: not recorded
    guard_active: np.ndarray | None = None  # (T,) bool, the chatter guard held some input; None: not recorded
    # (T, 2) m: the 3D clearance margins (soft, hard) the controller kept each period, NaN where it kept
    # none in 3D (no obstacle seen, image-space clearance, no planner); None: not recorded
    margin_m: np.ndarray | None = None
    predict_s: np.ndarray | None = None  # (T,) s, wall time of the controller's predict each period; None: not recorded

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")  # what np.savez_compressed writes
        arrays = {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if f.name != "snapshots" and getattr(self, f.name) is not None
        }
        for i, s in enumerate(self.snapshots):
            for k in ("t_s", "images", "control_points", "reference_points", "obstacle_px"):
                arrays[f"snap{i}_{k}"] = getattr(s, k)
            if s.planned_points is not None:
                arrays[f"snap{i}_planned_points"] = s.planned_points
        arrays["n_snapshots"] = len(self.snapshots)
        np.savez_compressed(path, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> EpisodeRecord:
        with np.load(path, allow_pickle=False) as z:
            d = dict(z)
        snaps = [
            Snapshot(
                **{
                    k: d.pop(f"snap{i}_{k}")
                    for k in ("t_s", "images", "control_points", "reference_points", "obstacle_px")
                },
                planned_points=d.pop(f"snap{i}_planned_points", None),
            )
            for i in range(int(d.pop("n_snapshots")))
        ]
        for k in ("task", "name", "controller"):
            d[k] = str(d[k])
        d["seed"], d["dt_s"], d["wall_s"] = int(d["seed"]), float(d["dt_s"]), float(d["wall_s"])
        d["has_ground_truth"] = bool(d.get("has_ground_truth", True))
        for s in snaps:
            s.t_s = float(s.t_s)
        return cls(**d, snapshots=snaps)
