"""How close a predicted robot comes to the obstacle: node_mpc's safety measure s and its barrier B(s).

Every function takes predicted shape vectors `shapes` (E, K, H, 24) px (E ensemble members, K plans,
H control periods; layout in continuum_bench.contracts) and returns s (K, H), pessimistic over the
ensemble: mean_e d − κ std_e d (κ = `risk_std`; no spread term for E = 1). p0, the base, is fixed
at `base_px` (2, 2) px; p1..p6 are predicted.

Image clearance (`image_clearance`, px)
    Per view v and member e: d_{e,v,k} = min over the discretized predicted curve (the weights of
    `control.obstacle.curve_weights`) of the distance to the obstacle's image centre, extrapolated
    with its velocity (px per period), minus its image radius (0 where unknown) and the robot's
    half-width. A view where the obstacle is unknown (NaN centre) counts as clear. A 3D contact
    point projects into both views, so contact needs c_1 < 0 and c_2 < 0: s_k = max_v c_{v,k} (one
    clear view proves no contact).

3D clearance (`scene_3d`, then `clearance_3d`, mm)
    For calibrated cameras. `scene_3d` takes, once per period, the correspondence of the measured
    shape's two views (epipolar matching, envs/reconstruction.py) and the obstacle triangulated
    from its two image centres (velocity: the least-squares slope of its last triangulated centres;
    radius: its image radius over the image scale there, mean of the views). `clearance_3d` matches the
    predicted curves of both views point to point with that correspondence, triangulates them, and
    returns s_k = min distance to the extrapolated centre − obstacle radius − the robot's radius;
    with a sweep of L periods, the distance to the segment from the centre extrapolated to step k
    to the centre extrapolated to step k + L (`geometry.segment_distances`).
    Two overlapping views do not mean contact (docs/decisions.md §10a).

Barrier (`barrier`)
    B(s) = w_B (1 − s/m)² for s < m (m: the barrier margin, in the units of s), and a plan predicted
    closer than the hard margin (which covers the prediction error) costs `CONTACT_COST` × (1 +
    hard − s) more per period: a constraint, not a trade.

Approach rate (`approach_penalty`)
    A discrete-time control-barrier condition on h = s − hard: inside the margin a plan may close at
    most the fraction γ of what is left per period, h_k ≥ (1 − γ) h_{k−1}, h_{−1} that of the
    measured shape. It costs w Σ_k max(0, (1 − γ) h_{k−1} − h_k)² over the periods with s_k < m.
    The models under-predict fast motion (docs/decisions.md §10d), so plans that dive to the hard
    margin in a period or two touch; this keeps the last periods of an approach slow.
"""

from __future__ import annotations

import numpy as np

from continuum_bench.contracts import N_VIEWS
from continuum_bench.envs import bezier, geometry
from continuum_bench.envs.reconstruction import (
    TwoViewGeometry,
    image_scale_px_per_m,
    reconstruct,
    triangulate,
    triangulate_batch,
)

SEGMENT_SLACK_MM = 5.0  # epipolar_clearance: how much closer than its ends a view-2 segment can pass
CONTACT_COST = 1e6  # per period of predicted contact (plus 1e6 per unit of overlap): a constraint, not a trade


def _pessimistic(d: np.ndarray, risk_std: float) -> np.ndarray:
    """(E, K, H) member distances -> (K, H): mean − κ std over the members."""
    return d.mean(0) - risk_std * (d.std(0) if d.shape[0] > 1 else 0.0)


def _coords(cps: np.ndarray, base_px: np.ndarray, weights: np.ndarray, v: int, origin=None):
    """(x, y), each (E, K, H, P) px: the coordinates of the points Σ_j w_pj (p_j − origin) of the
    discretized curves of view v.

    `cps`: (E, K, H, 2, 6, 2) predicted p1..p6 (p0 = `base_px[v]`); `weights`: (P, 7) Bézier
    weights; `origin`: (H, 2) px per period, or None (0). One matrix product per coordinate.
    """
    e, k, h = cps.shape[:3]
    out = []
    for i in range(2):
        c = np.empty((e, k, h, 7))
        c[..., 0] = base_px[v, i] if origin is None else base_px[v, i] - origin[:, i]
        c[..., 1:] = cps[..., v, :, i] if origin is None else cps[..., v, :, i] - origin[:, i, None]
        out.append(c @ weights.T)
    return out[0], out[1]


def image_clearance(
    shapes: np.ndarray,
    base_px: np.ndarray,
    weights: np.ndarray,
    centre: np.ndarray,
    velocity: np.ndarray,
    radius: np.ndarray,
    half_width_px: float,
    risk_std: float,
) -> np.ndarray:
    """s (K, H) px: max over views of the pessimistic curve-obstacle clearance (module docstring).

    Args:
        weights: (P, 7) Bézier weights of the P points of the discretized curve.
        centre, velocity: (2, 2) px and px per period, per view; NaN centre: unknown (clear).
        radius: (2,) px, NaN where unknown.
    """
    e, k, h, _ = shapes.shape
    cps = bezier.split_shape_vector(shapes)  # (E, K, H, 2, 6, 2)
    per_view = np.full((k, h, N_VIEWS), np.inf)
    steps = np.arange(1, h + 1)[:, None]
    for v in range(N_VIEWS):
        if not np.isfinite(centre[v]).all():
            continue
        obstacle = centre[v] + steps * velocity[v]  # (H, 2)
        dx, dy = _coords(cps, base_px, weights, v, obstacle)  # (E, K, H, P) px from the obstacle; Σ weights = 1
        dist = np.sqrt((dx**2 + dy**2).min(-1))  # (E, K, H)
        r = radius[v] if np.isfinite(radius[v]) else 0.0
        d = dist - r - half_width_px
        per_view[..., v] = _pessimistic(d, risk_std)
    return per_view.max(-1)


def scene_3d(
    shape: np.ndarray,
    cameras: np.ndarray,
    base_px: np.ndarray,
    centre_px: np.ndarray,
    radius_px: np.ndarray,
    prev_centres_m: np.ndarray,
    samples_per_segment: int,
) -> dict:
    """What `clearance_3d` needs this period (module docstring).

    Args:
        shape: (24,) px, the measured shape vector.
        cameras: (2, 3, 4) the views' projection matrices (m to px).
        centre_px, radius_px: (2, 2) and (2,) px, the obstacle in both views (finite).
        prev_centres_m: (n, 3) m, the obstacle's triangulated centres of the n periods before this
            one, oldest first (n = 0: none). The velocity is the least-squares slope of the n + 1
            centres over the periods (n = 1: the difference of the last two).
        samples_per_segment: view-1 samples per Bézier segment of the triangulated curves.
    Returns:
        {"cameras", "w1", "w2" (Bézier weights of the matched points per view), "centre_m" (3,),
        "velocity_m" (3,) m per period, "radius_m"}.
    """
    geometry = TwoViewGeometry(np.asarray(cameras, dtype=np.float64), base_px)
    rec = reconstruct(shape, geometry, samples_per_segment=samples_per_segment)
    n1 = len(rec.points_m)
    t1 = np.linspace(0.0, 1.0, n1)
    centre = triangulate(centre_px[:1], centre_px[1:], geometry.cameras)[0]
    velocity = centre_velocity(np.vstack([np.reshape(prev_centres_m, (-1, 3)), centre[None]]))
    radius = float(np.mean([radius_px[v] / image_scale_px_per_m(geometry.cameras[v], centre) for v in range(N_VIEWS)]))
    return {
        "cameras": geometry.cameras,
        "w1": bezier.weights_at(t1),
        "w2": bezier.weights_at(rec.t_view2),
        "centre_m": centre,
        "velocity_m": velocity,
        "radius_m": radius,
    }


def centre_velocity(centres_m: np.ndarray) -> np.ndarray:
    """(3,) m per period: the least-squares slope of centres (n, 3) m over consecutive periods
    (oldest first); 0 for n < 2, the difference of the two for n = 2."""
    n = len(centres_m)
    if n < 2:
        return np.zeros(3)
    if n == 2:
        return centres_m[1] - centres_m[0]
    k = np.arange(n) - (n - 1) / 2.0
    return k @ (centres_m - centres_m.mean(0)) / float(k @ k)


def clearance_3d(
    shapes: np.ndarray,
    base_px: np.ndarray,
    scene: dict,
    robot_radius_m: float,
    risk_std: float,
    sweep_periods: int = 0,
) -> np.ndarray:
    """s (K, H) mm: pessimistic 3D distance between the triangulated predicted backbone and the
    obstacle sphere of `scene` (from `scene_3d`), less the robot's radius. With `sweep_periods` L > 0
    the obstacle of step k is the capsule its extrapolated centre sweeps from step k to step k + L."""
    h = shapes.shape[2]
    pts = backbone_points_3d(shapes, base_px, scene)  # (E, K, H, P, 3)
    steps = np.arange(1, h + 1)[:, None]
    centre = scene["centre_m"] + steps * scene["velocity_m"]  # (H, 3)
    sweep = sweep_periods * np.asarray(scene["velocity_m"], dtype=np.float64)
    dist = geometry.segment_distances(pts - centre[None, None, :, None, :], np.zeros(3), sweep).min(-1)  # (E, K, H)
    d = (dist - scene["radius_m"] - robot_radius_m) * 1e3
    return _pessimistic(d, risk_std)


def backbone_points_3d(shapes: np.ndarray, base_px: np.ndarray, scene: dict) -> np.ndarray:
    """(E, K, H, P, 3) m: the triangulated backbone points of predicted shapes (E, K, H, 24) px,
    the two views' curves matched point to point with the correspondence of `scene` (`scene_3d`)."""
    cps = bezier.split_shape_vector(shapes)  # (E, K, H, 2, 6, 2)
    x1 = np.stack(_coords(cps, base_px, scene["w1"], 0), axis=-1)  # (E, K, H, P, 2)
    x2 = np.stack(_coords(cps, base_px, scene["w2"], 1), axis=-1)
    return triangulate_batch(x1, x2, scene["cameras"])


def barrier(s: np.ndarray, weight: float, margin: float, hard: float) -> np.ndarray:
    """B(s) per step: quadratic inside `margin`; below `hard` a predicted contact outweighs any tracking gain."""
    b = weight * np.clip(1.0 - s / margin, 0.0, None) ** 2
    inside = s < hard
    return np.where(inside, CONTACT_COST * (1.0 + hard - s) + b, b)


def approach_penalty(s: np.ndarray, s_now: float, margin: float, hard: float, rate: float, weight: float) -> np.ndarray:
    """(K,) cost of (K, H) clearances `s` closing faster than `rate` (γ) of h = s − `hard` per period
    inside `margin`, starting from the measured clearance `s_now` (module docstring, "Approach rate")."""
    h = s - hard
    prev = np.concatenate([np.full((s.shape[0], 1), s_now - hard), h[:, :-1]], axis=1)
    excess = np.clip((1.0 - rate) * prev - h, 0.0, None) * (s < margin)
    return weight * (excess**2).sum(-1)


def epipolar_clearance(
    shapes: np.ndarray,
    base_px: np.ndarray,
    weights: np.ndarray,
    scene: dict,
    half_width_px: float,
    robot_radius_m: float,
    risk_std: float,
    near_mm: float,
) -> np.ndarray:
    """s (K, H) mm for a static obstacle: each predicted curve matched by its own epipolar geometry.

    Per member and predicted curve, two lower bounds of the distance between the robot's surface
    and the obstacle sphere (`scene`: "cameras" (2, 3, 4), "centre_m" (3,), "radius_m", and
    "scale_px_per_mm" (2,), each view's image scale at the obstacle), the larger of which counts:
    - the image bound: max over views of the curve's image clearance (as `image_clearance`, per
      member) over that view's scale: one clear view proves no contact;
    - the epipolar bound: every point x₁ of the discretized view-1 curve (the P points of
      `weights`, (P, 7)) whose view-1 image clearance is under `near_mm` is matched to every
      crossing of its epipolar line with the predicted view-2 polyline; each match is triangulated
      on x₁'s viewing ray, and the nearest to the obstacle over all crossings counts (several
      crossings: pessimistic, without a correspondence search). The tips (p6 of both views) are
      matched to each other. Points farther in view 1 count with their view-1 image bound.
    Two overlapping views do not mean contact: the epipolar bound admits what the image bound
    refuses where the views overlap but the 3D points do not meet. Returns mean − κ std over the
    members, mm.
    """
    cams = np.asarray(scene["cameras"], dtype=np.float64)
    centre_m, scale = np.asarray(scene["centre_m"]), np.asarray(scene["scale_px_per_mm"])
    centre_px = np.stack([(c @ np.append(centre_m, 1.0))[:2] / (c @ np.append(centre_m, 1.0))[2] for c in cams])
    radius_px = scene["radius_m"] * 1e3 * scale
    cps = bezier.split_shape_vector(shapes)  # (E, K, H, 2, 6, 2)
    xy = [_coords(cps, base_px, weights, v) for v in range(N_VIEWS)]  # (x, y) per view, each (E, K, H, P) px
    img = []
    for v, (x, y) in enumerate(xy):
        d = np.subtract(x, centre_px[v, 0])
        np.hypot(d, y - centre_px[v, 1], out=d)
        d -= radius_px[v]
        d -= half_width_px
        img.append(d)
    image_mm = np.max([img[v].min(-1) / scale[v] for v in range(N_VIEWS)], axis=0)  # (E, K, H)
    view1_mm = img[0] / scale[0]  # (E, K, H, P)
    # view-1 points that may be near the obstacle, on curves that no view's image bound clears
    near = (view1_mm < near_mm) & (image_mm < near_mm)[..., None]
    epi = np.where(near, np.inf, view1_mm).min(-1)  # the far points: their view-1 image bound
    p1, p2 = cams
    m1_inv = np.linalg.inv(p1[:, :3])
    c1 = -m1_inv @ p1[:, 3]  # camera-1 centre (3,)
    e2 = p2 @ np.append(c1, 1.0)  # its image in view 2 (homogeneous)
    # only pairs (view-1 point, view-2 segment) that can both be near count: a crossing on a far
    # view-2 segment is a 3D point at least that far (the slack covers a segment's bulge)
    seg_near = np.minimum(img[1][..., :-1], img[1][..., 1:]) / scale[1] < near_mm + SEGMENT_SLACK_MM
    n_curves, n_pts = int(np.prod(near.shape[:3])), near.shape[-1]
    points = np.flatnonzero(near)  # the near view-1 points, flat over (E, K, H, P)
    if len(points):
        x1 = np.stack([xy[0][0].reshape(-1)[points], xy[0][1].reshape(-1)[points]], axis=-1)
        rays = x1 @ m1_inv[:, :2].T + m1_inv[:, 2]  # (M, 3) their viewing rays
        b = rays @ p2[:, :3].T  # (M, 3) each ray's direction imaged in view 2 (homogeneous)
        lines = np.cross(e2, b)  # their epipolar lines in view 2
        lines /= np.maximum(np.linalg.norm(lines[:, :2], axis=-1, keepdims=True), 1e-12)
        curve = points // n_pts  # (M,) flat (E, K, H) index of each point's curve
        # each curve's near view-2 segments lie in a window of `width` segments from its column
        # `cols[:, 0]`: only the window's vertices are tested (the others end segments that are not near)
        segs = seg_near.reshape(n_curves, -1)
        any_near = segs.any(-1)
        first = np.where(any_near, segs.argmax(-1), 0)
        last = np.where(any_near, n_pts - 2 - segs[:, ::-1].argmax(-1), 0)
        width = max(int((last - first).max()) + 1, 1)
        cols = np.minimum(first, n_pts - 1 - width)[:, None] + np.arange(width + 1)  # (n_curves, width + 1)
        # each curve's window: its view-2 vertices' coordinates and whether its segments are near
        wx = np.take_along_axis(xy[1][0].reshape(n_curves, n_pts), cols, 1)
        wy = np.take_along_axis(xy[1][1].reshape(n_curves, n_pts), cols, 1)
        wseg = np.take_along_axis(segs, cols[:, :-1], 1)  # (n_curves, width)
        # px of every window vertex from the point's epipolar line (in place, the same products and
        # sums as a·x + b·y + c); a near segment with its ends on both sides is crossed
        side = wx[curve]  # (M, width + 1)
        side *= lines[:, None, 0]
        t = wy[curve]
        t *= lines[:, None, 1]
        side += t
        side += lines[:, None, 2]
        crossed = wseg[curve] & (side[:, :-1] * side[:, 1:] <= 0.0)  # (M, width)
        m, q = np.nonzero(crossed)
        if len(m):
            s0, s1 = side[m, q], side[m, q + 1]
            cm = curve[m]  # the crossed view-2 segments run from window vertex q to q + 1
            q0, q1 = np.stack([wx[cm, q], wy[cm, q]], axis=-1), np.stack([wx[cm, q + 1], wy[cm, q + 1]], axis=-1)
            frac = (s0 / np.where(s0 != s1, s0 - s1, 1.0))[:, None]
            x2 = q0 + frac * (q1 - q0)  # the crossings
            a = b[m, :2] - x2 * b[m, 2:3]  # depth λ on ray 1: x₂ ≃ e₂ + λ b (least squares)
            lam = (a * (x2 * e2[2] - e2[:2])).sum(-1) / np.maximum((a * a).sum(-1), 1e-18)
            dist = np.linalg.norm(c1 + lam[:, None] * rays[m] - centre_m, axis=-1)
            d_mm = np.where(lam > 0, (dist - scene["radius_m"] - robot_radius_m) * 1e3, np.inf)
            flat = epi.reshape(-1)
            np.minimum.at(flat, curve[m], d_mm)
            epi = flat.reshape(epi.shape)
    tips = triangulate_batch(*(np.stack([x[..., -1], y[..., -1]], axis=-1) for x, y in xy), cams)  # (E, K, H, 3)
    tip_mm = (np.linalg.norm(tips - centre_m, axis=-1) - scene["radius_m"] - robot_radius_m) * 1e3
    epi = np.minimum(epi, tip_mm)
    return _pessimistic(np.minimum(np.maximum(image_mm, epi), 1e3), risk_std)  # 1 m: finite where no point matched
