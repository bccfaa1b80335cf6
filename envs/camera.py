"""Pinhole camera matrices of MuJoCo cameras and projection of world points to pixels.

Pixel convention (same as the encoder): u to the right, v down, the centre of pixel (row i, col j)
at (u=j, v=i). MuJoCo cameras look along their local -z with local +y up.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np


def camera_matrix(model: mujoco.MjModel, data: mujoco.MjData, camera: str, width: int, height: int) -> np.ndarray:
    """3×4 projection matrix P with [u, v, 1]^T ~ P [x, y, z, 1]^T for a world point (metres)."""
    cam_id = model.camera(camera).id
    fovy = math.radians(float(model.cam_fovy[cam_id]))
    f = 0.5 * height / math.tan(0.5 * fovy)
    intrinsics = np.array([[f, 0.0, 0.5 * width - 0.5], [0.0, f, 0.5 * height - 0.5], [0.0, 0.0, 1.0]])
    rot = data.cam_xmat[cam_id].reshape(3, 3)  # columns: camera axes in world
    pos = data.cam_xpos[cam_id]
    flip = np.diag([1.0, -1.0, -1.0])  # camera (x right, y up, looks -z) -> image (u right, v down, depth +)
    extrinsics = np.hstack([flip @ rot.T, (-flip @ rot.T @ pos)[:, None]])
    return intrinsics @ extrinsics


def project(P: np.ndarray, points_m: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of world points (N, 3)."""
    pts = np.asarray(points_m, dtype=np.float64)
    hom = pts @ P[:, :3].T + P[:, 3]
    return hom[:, :2] / hom[:, 2:3]
