"""Render-free observation path: project the simulated backbone and fit the same Bézier curve."""

from __future__ import annotations

import numpy as np

from continuum_bench.envs import bezier
from continuum_bench.envs.camera import project


def projected_control_points(backbone_m: np.ndarray, camera_matrix: np.ndarray) -> np.ndarray:
    """(7, 2) control points of the backbone centre line seen through one camera; p0 = base."""
    return bezier.fit(project(camera_matrix, backbone_m))
