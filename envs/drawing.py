"""Overlays: fitted curves (blue, dashed) and reference curves (red, solid) on both views."""

from __future__ import annotations

import cv2
import numpy as np

from continuum_bench.envs import bezier

ACTUAL_RGB = (30, 80, 230)
REFERENCE_RGB = (220, 30, 30)


def _polyline(img: np.ndarray, pts: np.ndarray, color, dashed: bool, scale: int) -> None:
    p = np.round(pts * scale + (scale - 1) / 2).astype(np.int32)
    if not dashed:
        cv2.polylines(img, [p.reshape(-1, 1, 2)], False, color, 1, cv2.LINE_AA)
        return
    for i in range(0, len(p) - 1, 4):
        cv2.polylines(img, [p[i : i + 3].reshape(-1, 1, 2)], False, color, 1, cv2.LINE_AA)


def draw_view(
    image: np.ndarray, actual_cp: np.ndarray | None, reference_cp: np.ndarray | None, label: str = "", scale: int = 1
) -> np.ndarray:
    img = np.ascontiguousarray(image)
    if scale != 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    img = img.copy()
    if reference_cp is not None:
        _polyline(img, bezier.evaluate(reference_cp, 30), REFERENCE_RGB, False, scale)
    if actual_cp is not None:
        _polyline(img, bezier.evaluate(actual_cp, 30), ACTUAL_RGB, True, scale)
        for p in actual_cp:
            c = tuple(int(v) for v in np.round(p * scale + (scale - 1) / 2))
            cv2.circle(img, c, 2, ACTUAL_RGB, -1, cv2.LINE_AA)
    if label:
        cv2.putText(img, label, (4, 12 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.35 * scale, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def draw_views(
    images: dict[str, np.ndarray],
    actual: dict[str, np.ndarray],
    reference: dict[str, np.ndarray] | None,
    views,
    scale: int = 1,
) -> np.ndarray:
    """Both views side by side, (H, K*W, 3) uint8."""
    panels = [
        draw_view(images[v], actual.get(v), None if reference is None else reference.get(v), v, scale) for v in views
    ]
    return np.concatenate(panels, axis=1)
