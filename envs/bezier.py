"""Piecewise quadratic Bézier curves: evaluation, the paper's least-squares fit, the shape vector.

Conventions (DESIGN.md §4):
- 2D points are (u, v) image coordinates in pixels, u to the right, v down, origin top-left, the
  centre of pixel (row i, column j) at (u=j, v=i).
- A curve of M segments has 2M+1 control points p0..p2M; segment i uses p_{2i}, p_{2i+1}, p_{2i+2}.
- Fitting follows the paper: the ordered points are split into M parts, the end points of the parts
  are the even control points, the odd ones come from the closed-form least squares
  p_{2i+1} = Σ w_j r_j / Σ w_j², w_j = 2(1-s_j)s_j, r_j = q_j - (1-s_j)² p_{2i} - s_j² p_{2i+2}.
  Reading taken (PAPER_NOTES.md): "uniformly divided" means equal arc length, and each part is
  resampled at equal arc-length steps before the fit, so the result does not depend on how densely
  or unevenly the input points are spaced (pixel skeletons and projected polylines alike).
- Shape vector: S = [p1..p2M] (2×2M) per view, S̄ = [S_1; ...; S_K]^T (2MK×2),
  x_s = vec(S̄) column-major: all 2MK u-coordinates, then all 2MK v-coordinates.
"""

from __future__ import annotations

import numpy as np

from continuum_bench.contracts import N_SEGMENTS, N_VIEWS


def evaluate(control_points: np.ndarray, samples_per_segment: int = 20) -> np.ndarray:
    """Points along the piecewise quadratic curve, (M*samples_per_segment + 1, 2), base to tip."""
    cp = np.asarray(control_points, dtype=np.float64)
    n_seg = (len(cp) - 1) // 2
    s = np.linspace(0.0, 1.0, samples_per_segment, endpoint=False)
    b0, b1, b2 = (1 - s) ** 2, 2 * (1 - s) * s, s**2
    parts = [b0[:, None] * cp[2 * i] + b1[:, None] * cp[2 * i + 1] + b2[:, None] * cp[2 * i + 2] for i in range(n_seg)]
    parts.append(cp[-1][None, :])
    return np.concatenate(parts, axis=0)


def bernstein_weights(n_segments: int, segment: int, s: float) -> np.ndarray:
    """Weights w (2M+1,) with curve point b_segment(s) = Σ_k w_k p_k (linear in control points)."""
    w = np.zeros(2 * n_segments + 1)
    w[2 * segment] = (1 - s) ** 2
    w[2 * segment + 1] = 2 * (1 - s) * s
    w[2 * segment + 2] = s**2
    return w


def weights_at(t: np.ndarray, n_segments: int = N_SEGMENTS) -> np.ndarray:
    """(len(t), 2M+1) Bernstein weights of the curve points at global parameters t in [0, 1]
    (segment floor(M t), local s = M t − segment): points = weights @ control points. `evaluate`
    samples the same parameters uniformly."""
    out = []
    for ti in np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0):
        seg = min(int(ti * n_segments), n_segments - 1)
        out.append(bernstein_weights(n_segments, seg, ti * n_segments - seg))
    return np.array(out)


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length along an ordered polyline, starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def fit(
    points: np.ndarray,
    n_segments: int = N_SEGMENTS,
    samples_per_segment: int = 24,
) -> np.ndarray:
    """Least-squares piecewise quadratic Bézier fit of an ordered polyline, base to tip.

    `points` (N, 2) must hold at least two distinct points; the first is p0 and the last p2M.
    Returns the (2M+1, 2) control points.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise ValueError(f"fit() needs an (N>=2, 2) array of ordered points, got {pts.shape}")
    cum = arc_length(pts)
    total = cum[-1]
    if not np.isfinite(total) or total <= 0:
        raise ValueError("fit() needs a polyline of positive, finite length")
    n = samples_per_segment
    # Equal-arc-length samples: segment i covers [i, i+1] * total / M, n samples each, ends shared.
    t = (np.arange(n_segments)[:, None] + np.linspace(0.0, 1.0, n)[None, :]) * (total / n_segments)
    t = t.ravel()
    q = np.stack([np.interp(t, cum, pts[:, 0]), np.interp(t, cum, pts[:, 1])], axis=1)
    q = q.reshape(n_segments, n, 2)
    s = np.linspace(0.0, 1.0, n)
    w = 2 * (1 - s) * s
    cp = np.empty((2 * n_segments + 1, 2))
    cp[0] = pts[0]
    for i in range(n_segments):
        start = cp[2 * i]
        end = q[i, -1]
        r = q[i] - ((1 - s) ** 2)[:, None] * start - (s**2)[:, None] * end
        cp[2 * i + 1] = (w[:, None] * r).sum(axis=0) / (w**2).sum()
        cp[2 * i + 2] = end
    return cp


def shape_vector(view_control_points: list[np.ndarray]) -> np.ndarray:
    """x_s from per-view control points [(2M+1, 2), ...]: drops p0, vec(S̄) column-major."""
    s_bar = np.concatenate([np.asarray(cp)[1:] for cp in view_control_points], axis=0)
    return s_bar.T.reshape(-1)  # rows of S̄^T are the u then v columns of S̄


def split_shape_vector(x_s: np.ndarray, n_views: int = N_VIEWS) -> np.ndarray:
    """Inverse of shape_vector without p0: (n_views, 2M, 2) points p1..p2M per view."""
    x = np.asarray(x_s, dtype=np.float64)
    k = x.shape[-1] // 2
    s_bar = np.stack([x[..., :k], x[..., k:]], axis=-1)  # (..., 2MK, 2)
    return s_bar.reshape(*x.shape[:-1], n_views, k // n_views, 2)


def with_base(points_wo_base: np.ndarray, base_px: np.ndarray) -> np.ndarray:
    """Prepend the fixed base point p0 to p1..p2M of one view."""
    return np.concatenate([np.asarray(base_px, dtype=np.float64)[None, :], points_wo_base], axis=0)
