"""The paper's geometry-aware obstacle avoidance on top of the hybrid controller (the overall controller).

Per view (image coordinates, px):
1. Closest point. The fitted Bézier curve (p0 fixed, p1..p6 from the shape vector) is discretized
   into K = `n_curve_points` points o_j; p_c = argmin_j ‖o_j − p_obs‖ and d = ‖p_c − p_obs‖, with
   p_obs the obstacle's image centre.
2. Escape direction v_c = (p_c − p_obs) / d.
3. Shape velocity v_s = (∂p_c/∂x_s)† v_c, where ∂p_c/∂x_s (2, 24) holds the Bernstein weights of
   p_c in that view's control points (zero for the other view; p0 is fixed). This is the reading
   taken for the paper's J_c = ∂x_s/∂p_c.
4. Escape rate u̇_e = α max(d_w − d, 0) Ĵ_s† v_s, with α = `alpha` (1/(s·px)) and d_w =
   `warning_distance_px`. The paper writes Ĵ_s; mapping a shape velocity to a command rate needs
   Ĵ_s†.
Two views: u̇_o = u̇_e^(1) if d1 > d2 else u̇_e^(2) (escape in the view nearer to clearing).
Switching rule: if d1 > d_w or d2 > d_w, u̇ = the hybrid law (control/hybrid.py; the paper's
u̇_s + u̇_p); otherwise u̇ = u̇_o + u̇_p, with u̇_p = Ĵ_p† v_p the position controller alone. One
clear view proves that there is no 3D contact, provided d_w covers the obstacle's image radius, the
robot's half-width and a margin. Readings and measurements: docs/decisions.md §9 and §10.

The obstacle centre per view comes in `obs["obstacle_px"]` (2, 2), NaN for a view where it is not
seen; a view where it was seen before keeps its last position (an obstacle hidden behind the
robot has not gone away), a view where it was never seen counts as clear (d = inf). An obstacle
centre on the curve (d = 0) defines no direction; that view's u̇_e is 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from continuum_bench.contracts import N_INPUTS, N_SEGMENTS, N_VIEWS, POINTS_PER_VIEW, SHAPE_DIM
from continuum_bench.control.hybrid import HybridConfig, HybridController
from continuum_bench.control.jacobians import damped_pinv
from continuum_bench.envs import bezier
from continuum_bench.selfmodel.node import SelfModels


@dataclass(frozen=True, kw_only=True)
class ObstacleConfig:
    warning_distance_px: float = 16.0  # d_w: obstacle image radius (~5-6 px) + robot half-width (~2 px) + margin
    alpha: float = 3.0  # escape gain, 1/(s·px)
    n_curve_points: int = 90  # K, points on the discretized curve (30 per segment)


def curve_weights(n_points: int, n_segments: int = N_SEGMENTS) -> np.ndarray:
    """(K, 2M+1) Bernstein weights of K points spread uniformly in the curve parameter."""
    per = max(2, n_points // n_segments)
    rows = []
    for i in range(n_segments):
        for s in np.linspace(0.0, 1.0, per, endpoint=(i == n_segments - 1)):
            rows.append(bezier.bernstein_weights(n_segments, i, float(s)))
    return np.array(rows)


def closest_point(
    control_points: np.ndarray, obstacle_px: np.ndarray, weights: np.ndarray
) -> tuple[int, np.ndarray, float]:
    """(index j, p_c (2,), d) of the discretized curve point nearest the obstacle centre."""
    pts = weights @ control_points
    dist = np.linalg.norm(pts - obstacle_px, axis=1)
    j = int(np.argmin(dist))
    return j, pts[j], float(dist[j])


def closest_point_jacobian(view: int, w: np.ndarray) -> np.ndarray:
    """∂p_c/∂x_s (2, 24) for a curve point with Bernstein weights w (2M+1,) in `view`."""
    jac = np.zeros((2, SHAPE_DIM))
    half = SHAPE_DIM // 2
    for k in range(1, len(w)):  # p0 is fixed
        n = view * POINTS_PER_VIEW + (k - 1)
        jac[0, n] = w[k]
        jac[1, half + n] = w[k]
    return jac


class ObstacleAwareController(HybridController):
    """The paper's overall controller: hybrid shape-position control plus per-view escape."""

    name = "node"

    def __init__(
        self,
        models: SelfModels,
        base_px: np.ndarray,
        config: HybridConfig = HybridConfig(),
        obstacle: ObstacleConfig = ObstacleConfig(),
        control_dt_s: float | None = None,
    ):
        super().__init__(models, config, control_dt_s)
        self.base_px = np.asarray(base_px, dtype=np.float64).reshape(N_VIEWS, 2)
        self.obstacle = obstacle
        self._weights = curve_weights(obstacle.n_curve_points)
        self._last_obstacle = np.full((N_VIEWS, 2), np.nan)

    def reset(self) -> None:
        super().reset()
        self._last_obstacle = np.full((N_VIEWS, 2), np.nan)

    def _obstacle_px(self, obs: dict) -> np.ndarray:
        seen = obs.get("obstacle_px")
        if seen is not None:
            seen = np.asarray(seen, dtype=np.float64).reshape(N_VIEWS, 2)
            ok = np.isfinite(seen).all(axis=1)
            self._last_obstacle[ok] = seen[ok]
        return self._last_obstacle

    def view_escapes(self, shape: np.ndarray, obstacle_px: np.ndarray, js_pinv: np.ndarray):
        """Per view: (d, u̇_e); d = inf and u̇_e = 0 where no obstacle is known."""
        cps = bezier.split_shape_vector(shape)  # (2, 6, 2)
        d_w, alpha = self.obstacle.warning_distance_px, self.obstacle.alpha
        out = []
        for v in range(N_VIEWS):
            if not np.isfinite(obstacle_px[v]).all():
                out.append((np.inf, np.zeros(N_INPUTS)))
                continue
            cp = bezier.with_base(cps[v], self.base_px[v])
            j, pc, d = closest_point(cp, obstacle_px[v], self._weights)
            if d < 1e-9:
                out.append((d, np.zeros(N_INPUTS)))  # centre on the curve: no defined direction
                continue
            v_c = (pc - obstacle_px[v]) / d
            b = closest_point_jacobian(v, self._weights[j])
            v_s = np.linalg.pinv(b) @ v_c
            out.append((d, alpha * max(d_w - d, 0.0) * (js_pinv @ v_s)))
        return out

    def rate(self, obs: dict) -> np.ndarray:
        shape, _, _ = self._state(obs)
        js, jp = self.jacobians(obs)
        du_hybrid, terms = self.hybrid_rate(obs, js, jp)
        du_s, du_p = terms["du_s"], terms["du_p"]
        escapes = self.view_escapes(shape, self._obstacle_px(obs), damped_pinv(js, self.config.pinv_damping_shape_px))
        (d1, e1), (d2, e2) = escapes
        d_w = self.obstacle.warning_distance_px
        avoid = not (d1 > d_w or d2 > d_w)
        du_o = e1 if d1 > d2 else e2
        self.last_terms = {"du_s": du_s, "du_p": du_p, "du_o": du_o, "avoid": avoid, "d_px": [d1, d2]}
        return du_o + du_p if avoid else du_hybrid
