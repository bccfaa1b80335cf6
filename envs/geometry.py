"""Distances from points to segments and polylines, in any dimension and unit (m in 3D, px in an image).

The one implementation the task builder, the witnesses, the reconstruction metrics and the
controllers' clearances share. A segment of zero length stands for its first end point.
"""

from __future__ import annotations

import numpy as np


def closest_on_segment(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., D): the nearest point to each of `points` (..., D) on the segment from `a` (D,) to `b` (D,)."""
    a = np.asarray(a, dtype=np.float64)
    ab = np.asarray(b, dtype=np.float64) - a
    length2 = float(ab @ ab)
    if length2 == 0.0:
        return np.broadcast_to(a, np.shape(points)).copy()
    t = np.clip(((points - a) @ ab) / length2, 0.0, 1.0)
    return a + t[..., None] * ab


def segment_offsets(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., D): `points` (..., D) less their nearest points on the segment from `a` (D,) to `b` (D,)."""
    return points - closest_on_segment(points, a, b)


def segment_distances(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...): distance of each of `points` (..., D) to the segment from `a` (D,) to `b` (D,)."""
    return np.linalg.norm(segment_offsets(points, a, b), axis=-1)


def polyline_distances(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """(N,): distance of each of `points` (N, D) to the polyline through `polyline` (M, D).

    Raises:
        ValueError: `polyline` is not an (M, D) array with M ≥ 2, or `points` not (N, D).
    """
    polyline = np.asarray(polyline, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    if polyline.ndim != 2 or len(polyline) < 2:
        raise ValueError(f"a polyline needs at least two points as an (M, D) array, got shape {polyline.shape}")
    if points.ndim != 2 or points.shape[1] != polyline.shape[1]:
        raise ValueError(f"points must be (N, {polyline.shape[1]}) like the polyline, got shape {points.shape}")
    a, ab = polyline[:-1], np.diff(polyline, axis=0)  # (M-1, D)
    rel = points[:, None] - a[None]  # (N, M-1, D)
    length2 = (ab * ab).sum(-1)
    num = (rel * ab).sum(-1)
    t = np.clip(np.divide(num, length2, out=np.zeros_like(num), where=length2 > 0), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * ab, axis=-1).min(axis=1)
