"""Two-view 3D reconstruction of the backbone from the shape vector (the paper's "two 2D curves
characterize the 3D configuration", tested against the simulator's 3D truth).

Input: the 24-number shape vector (both views' control points p1..p6, px), each view's fixed base
point p0 (px) and both cameras' 3 × 4 projection matrices ([u, v, 1]ᵀ ~ P [x, y, z, 1]ᵀ). Method:
1. Each view's piecewise quadratic Bézier curve is sampled densely (`samples_per_segment`).
2. Correspondence by epipolar geometry: the fundamental matrix F of the two cameras maps a view-1
   point x₁ to its epipolar line l₂ = F x₁ in view 2; the view-2 curve crosses l₂ where the same
   3D point can project. Where it crosses several times, dynamic programming picks one crossing
   per view-1 point so that the 3D path is shortest and the view-2 parameter never runs backwards
   (base to base, tip to tip: both ends correspond by construction). A view-1 point whose line
   misses the curve takes the parameter interpolated from its neighbours.
3. Triangulation of each matched pair by the linear (DLT) method.

Where the view-2 curve runs along its epipolar lines (a part of the robot that is level in both
views, seen edge-on in depth), the crossing is ill-conditioned: a tiny image error moves it far
along the curve, and the 3D point along the view-1 ray. `Reconstruction.sin_angle` (the sine of
the angle between l₂ and the curve at the match) flags those points; `continuum-bench validate
shape` measures how often they occur and what they cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from continuum_bench.contracts import N_VIEWS
from continuum_bench.envs import bezier
from continuum_bench.envs.geometry import polyline_distances


@dataclass(frozen=True)
class TwoViewGeometry:
    """Both cameras: projection matrices (2, 3, 4) and the base point p0 of each view (2, 2) px.

    Raises:
        ValueError: wrong shapes or non-finite entries.
    """

    cameras: np.ndarray
    base_px: np.ndarray

    def __post_init__(self):
        cams = np.asarray(self.cameras, dtype=np.float64)
        base = np.asarray(self.base_px, dtype=np.float64)
        if cams.shape != (N_VIEWS, 3, 4) or base.shape != (N_VIEWS, 2):
            raise ValueError(f"need cameras (2, 3, 4) and base_px (2, 2), got {cams.shape} and {base.shape}")
        if not (np.isfinite(cams).all() and np.isfinite(base).all()):
            raise ValueError("camera matrices and base points must be finite")
        object.__setattr__(self, "cameras", cams)
        object.__setattr__(self, "base_px", base)

    @property
    def fundamental(self) -> np.ndarray:
        """F (3, 3) with x₂ᵀ F x₁ = 0 for the projections x₁, x₂ of one 3D point (homogeneous px)."""
        p1, p2 = self.cameras
        c1 = camera_centre(p1)
        e2 = p2 @ c1  # the epipole in view 2
        ex = np.array([[0.0, -e2[2], e2[1]], [e2[2], 0.0, -e2[0]], [-e2[1], e2[0], 0.0]])
        return ex @ p2 @ np.linalg.pinv(p1)


def camera_centre(p: np.ndarray) -> np.ndarray:
    """The homogeneous camera centre C (4,), P C = 0, scaled to C[3] = 1."""
    _, _, vt = np.linalg.svd(p)
    c = vt[-1]
    return c / c[3]


def image_scale_px_per_m(p: np.ndarray, x: np.ndarray) -> float:
    """Image scale (px per m) of camera p (3, 4) at the 3D point x (3,), across the viewing ray:
    the RMS singular value of the projection's Jacobian ∂(u, v)/∂x there."""
    h = p @ np.append(x, 1.0)
    jac = (p[:2, :3] * h[2] - np.outer(h[:2], p[2, :3])) / h[2] ** 2
    return float(np.linalg.norm(jac) / np.sqrt(2.0))


def triangulate(x1: np.ndarray, x2: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of N matched pixel pairs (N, 2), (N, 2) -> (N, 3) m."""
    p1, p2 = cameras
    a = np.stack(
        [
            x1[:, 0:1] * p1[2] - p1[0],
            x1[:, 1:2] * p1[2] - p1[1],
            x2[:, 0:1] * p2[2] - p2[0],
            x2[:, 1:2] * p2[2] - p2[1],
        ],
        axis=1,
    )  # (N, 4, 4)
    _, _, vt = np.linalg.svd(a)
    x = vt[:, -1]
    return x[:, :3] / x[:, 3:]


def triangulate_batch(x1: np.ndarray, x2: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """Midpoint triangulation of matched pixel pairs of any batch shape (..., 2) -> (..., 3) m: the
    point half-way between the two viewing rays where they pass closest (closed form, no solve, so
    it suits large batches; equal to `triangulate` for exact correspondences)."""
    centres, rays = [], []
    for x, p in ((x1, cameras[0]), (x2, cameras[1])):
        m_inv = np.linalg.inv(p[:, :3])
        centres.append(-m_inv @ p[:, 3])
        rays.append(x @ m_inv[:, :2].T + m_inv[:, 2])
    (c1, c2), (d1, d2) = centres, rays
    w0 = c1 - c2
    a, b, c = (d1 * d1).sum(-1), (d1 * d2).sum(-1), (d2 * d2).sum(-1)
    d, e = (d1 * w0).sum(-1), (d2 * w0).sum(-1)
    denom = np.maximum(a * c - b * b, 1e-18)
    s = ((b * e - c * d) / denom)[..., None]
    t = ((a * e - b * d) / denom)[..., None]
    return 0.5 * (c1 + s * d1 + c2 + t * d2)


@dataclass(frozen=True)
class Reconstruction:
    """A reconstructed backbone: points (N, 3) m base to tip, and per point the sine of the angle
    between the epipolar line and the view-2 curve at its match (small: ill-conditioned; 0 where
    the line missed the curve and the parameter was interpolated)."""

    points_m: np.ndarray
    sin_angle: np.ndarray
    t_view2: np.ndarray  # (N,) the view-2 curve parameter in [0, 1] matched to each view-1 point (uniform in [0, 1])


def reconstruct(
    shape: np.ndarray, geometry: TwoViewGeometry, samples_per_segment: int = 20, view2_oversampling: int = 5
) -> Reconstruction:
    """The 3D backbone seen by both views (module docstring).

    Args:
        shape: (24,) shape vector, px.
        geometry: the cameras and base points.
        samples_per_segment: view-1 samples per Bézier segment (3·this + 1 points are returned).
        view2_oversampling: view-2 samples per view-1 sample.

    Raises:
        ValueError: a shape vector that is not 24 finite numbers.
    """
    x = np.asarray(shape, dtype=np.float64)
    if x.shape != (24,) or not np.isfinite(x).all():
        raise ValueError(f"shape must be 24 finite numbers (px), got shape {x.shape}")
    cps = bezier.split_shape_vector(x)  # (2, 6, 2)
    c1 = bezier.evaluate(bezier.with_base(cps[0], geometry.base_px[0]), samples_per_segment)
    c2 = bezier.evaluate(bezier.with_base(cps[1], geometry.base_px[1]), samples_per_segment * view2_oversampling)
    t2, sin = _match(c1, c2, geometry)
    n2 = len(c2)
    pos = t2 * (n2 - 1)
    j = np.clip(np.floor(pos).astype(int), 0, n2 - 2)
    a = (pos - j)[:, None]
    x2 = c2[j] + a * (c2[j + 1] - c2[j])
    return Reconstruction(points_m=triangulate(c1, x2, geometry.cameras), sin_angle=sin, t_view2=t2)


def _match(c1: np.ndarray, c2: np.ndarray, geometry: TwoViewGeometry) -> tuple[np.ndarray, np.ndarray]:
    """(view-2 parameter in [0, 1] per view-1 point, sine of the crossing angle) by DP (module docstring)."""
    n1, n2 = len(c1), len(c2)
    h1 = np.concatenate([c1, np.ones((n1, 1))], axis=1)
    h2 = np.concatenate([c2, np.ones((n2, 1))], axis=1)
    lines = h1 @ geometry.fundamental.T
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    signed = lines @ h2.T  # (n1, n2) px from each epipolar line
    tangents = np.diff(c2, axis=0)
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-12)
    # every sign change of every row: the crossings (row i, segment k, fraction along it)
    rows, k = np.nonzero(np.sign(signed[:, :-1]) != np.sign(signed[:, 1:]))
    keep = (rows > 0) & (rows < n1 - 1)  # base and tip correspond by construction
    rows = np.concatenate([[0], rows[keep], [n1 - 1]])
    k = np.concatenate([[0], k[keep], [n2 - 2]])
    s0, s1 = signed[rows, k], signed[rows, k + 1]
    frac = np.where(s0 != s1, s0 / np.where(s0 != s1, s0 - s1, 1.0), 0.0)
    frac[0], frac[-1] = 0.0, 1.0
    pts = triangulate_batch(c1[rows], c2[k] + frac[:, None] * (c2[k + 1] - c2[k]), geometry.cameras)
    t_all = (k + frac) / (n2 - 1)
    sin_all = np.abs((tangents[k] * lines[rows, :2]).sum(-1))
    cands: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (t, 3D point, sin) per view-1 point
    for i in range(n1):
        m = rows == i
        cands.append((t_all[m], pts[m], sin_all[m]))
    have = [i for i in range(n1) if len(cands[i][0])]
    cost = {have[0]: np.zeros(1)}
    back: dict[int, np.ndarray] = {}
    prev = have[0]
    for i in have[1:]:
        (tp, xp, _), (tc, xc, _) = cands[prev], cands[i]
        d = np.linalg.norm(xc[None] - xp[:, None], axis=2) * 1e3  # mm between consecutive 3D candidates
        backwards = np.clip(tp[:, None] - tc[None], 0.0, None)
        c = cost[prev][:, None] + d**2 + 1e6 * backwards**2
        back[i] = np.argmin(c, axis=0)
        cost[i] = c.min(axis=0)
        prev = i
    choice = {prev: int(np.argmin(cost[prev]))}
    for a, b in zip(have[-1:0:-1], have[-2::-1]):
        choice[b] = int(back[a][choice[a]])
    t = np.full(n1, np.nan)
    sin = np.zeros(n1)
    for i in have:
        t[i] = cands[i][0][choice[i]]
        sin[i] = cands[i][2][choice[i]]
    ok = np.isfinite(t)
    t = np.interp(np.arange(n1), np.flatnonzero(ok), t[ok])
    return t, sin


def backbone_errors_m(reconstructed: np.ndarray, true_backbone: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(per true backbone point (M,), per reconstructed point (N,)): the distance (m) to the other
    polyline. The first says how well the true shape is covered, the second catches excursions."""
    return polyline_distances(true_backbone, reconstructed), polyline_distances(reconstructed, true_backbone)
