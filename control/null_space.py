"""node_mpc around a moving obstacle: the tip held by its law, the body moved down the predicted cost.

Once the obstacle moves (self-motion), node_mpc sends the tip law's command plus a body step in
the null space of the tip Jacobian (`descend`):

1. Tip Jacobian, corrected online (`TipJacobianCorrection`): the learned models' Jacobian J plus a
   correction B fitted to the measured response, Broyden's rank-one update
   B ← B + γ (Δx − (J + B) Δu) Δuᵀ / ‖Δu‖² after every sent step whose largest change is at least
   `min_du`, and B ← `decay` · B every period, so it corrects the model where the robot is now and
   forgets poses it has left. Where the learned Jacobian is several times too small (a tip law that
   overshoots every period), the corrected one stops the swing within a few periods. Its singular
   values are kept at least `min_singular_fraction` of the learned Jacobian's least one (the
   singular vectors, and so the null space, unchanged): a step that the tip did not follow (the
   cables' dry friction holding it) otherwise drives one singular value toward zero, and the tip
   law's pseudo-inverse then sends steps of 0.1 per period along it.
2. The tip law (control/hybrid.py's position controller) on the corrected Jacobian: u_tip.
3. Body direction: plans that ramp the command along each basis vector b_i of the corrected
   Jacobian's null space at ± `body_step_cap` per period on top of the tip law's plan (the tip
   law's step continued) are rolled out on the models and scored with node_mpc's cost (tracking,
   command change, barrier on the predicted 3D clearance); the central differences
   g_i = (J(+b_i) − J(−b_i)) / 2 give the descent direction d = −Σ g_i b_i, to which
   `direction_memory` times the last direction (projected onto the current null space) is added,
   so the body keeps moving one way instead of following each period's noise.
3a. Repel (`repel_target_mm`; `repel_step`): where the measured shape is less than the target
   clear of the obstacle's sweep (the segment from its centre to where it is `MpcConfig.sweep_periods`
   on; clearance as node_mpc's 3D one), a step that moves the backbone point nearest the sweep
   straight away from it by `repel_push_mm` (at most up to the target), to first order on the
   learned shape Jacobian (the point triangulated from the shape moved along each column), in the
   corrected tip Jacobian's null space, at most `repel_max_du` per input, shortened by the tip
   headroom (step 6), is added to the descent's step (the sum capped at `body_step_cap`). It is
   the self-motion witness's rule (envs/witness.py) on the learned models and the controller's
   foresight: the descent's cost holds the start shape, so it leaves the obstacle's path only
   once the barrier outweighs the shape term, too late where the obstacle comes on at its speed.
   Off by default (None): it trades the descent's rare contacts for more tip drift past the
   self-motion bar (docs/decisions.md §10o).
4. Step length (`line_search`): the minimizer over [0, 1] of the parabola through the costs of 0,
   ½ and 1 times the normalized direction (as ramps again), times the cap. Where that is no step
   (under ¼) and `two_sided`, the same along the opposite direction, taken when it gives a step
   and a ramp that costs less than the tip plan alone: central differences of a noisy predicted
   clearance can point uphill, and a body that stops while the obstacle comes on is hit.
5. Tip dead-band: the tip law's step is zero while the measured tip error is inside
   `HoldConfig.tip_deadband_m` (control/hold.py), so that it does not answer the tracker's noise.
6. Tip headroom (`tip_headroom_m`, 3 mm, the self-motion task's tolerance): the step is shortened by the factor
   max(1 − e / headroom, `min_step_fraction`), so that a body step the learned null space does not
   keep off the tip is smaller where the tip is already off its reference. e is the largest measured
   tip error ‖x_p − x_p^d‖ of the last `headroom_periods` periods (a peak hold): read from this
   period's error alone, the factor swings with the tip in a period-2 cycle (a long step moves the
   tip off, so the next step is short, the tip comes back, the next step is long again) that
   reverses some input every period.
7. Reversal gate (`ReversalGate`, `min_reversal`): on each input, a command change opposite to that
   input's last nonzero change is sent only if it is at least `min_reversal`; smaller ones are
   zero. A body direction estimated from noisy predicted costs otherwise flips its small
   components from period to period, and the servos would follow every flip.
8. Chatter guard (`ChatterGuard`, `max_reversal_run`, in `PredictiveController.predict`, every period
   once the obstacle has moved): after that many consecutive periods each of which reversed some
   input's last-period change, the next period holds (sends no change on) every input whose change
   would reverse again. The inputs that do not reverse move as planned, and the held ones move
   again one period later. Steps 6 and 7 make such runs rare; this bounds the ones left (a body
   turning round component by component, a tip law's first steps on a freshly corrected Jacobian).

Why these readings, with measurements: docs/decisions.md §10c.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from continuum_bench.contracts import N_INPUTS, TIP_DIM, ControllerInput
from continuum_bench.control import clearance, mpc_candidates
from continuum_bench.control.hold import measured_errors, tip_in_deadband
from continuum_bench.control.jacobians import damped_pinv
from continuum_bench.control.mpc_candidates import HYBRID
from continuum_bench.envs import geometry


@dataclass(frozen=True, kw_only=True)
class NullSpaceConfig:
    """The moving-obstacle command of node_mpc (module docstring)."""

    jacobian_gain: float = 0.8  # γ of the Broyden update of the tip Jacobian's correction; 0: none
    decay: float = 0.95  # per period: the correction fades away from where it was measured
    min_du: float = 0.01  # steps below this (largest |Δu|) carry no information about the Jacobian
    direction_memory: float = 1.5  # weight of last period's body direction against this period's descent
    two_sided: bool = True  # where the step along the direction is 0, also try the opposite direction
    min_singular_fraction: float | None = 0.5  # corrected Jacobian's singular values ≥ this × the learned one's least
    tip_headroom_m: float | None = 3e-3  # body step × max(1 − tip error / this, `min_step_fraction`); None: off
    min_step_fraction: float = 0.5
    headroom_periods: int = 3  # the headroom reads the largest measured tip error of the last this many periods
    min_reversal: float = 0.005  # an input reverses its direction of motion only by at least this per period; 0: off
    max_reversal_run: int | None = 3  # at most this many consecutive periods reverse some input; None: off
    repel_target_mm: float | None = None  # push the body off the obstacle's sweep up to this clearance; None: off
    repel_push_mm: float = 1.5  # ... by at most this much predicted clearance per period
    repel_max_du: float = 0.025  # ... and by at most this much command per input and period

    def __post_init__(self):
        if not 0.0 <= self.jacobian_gain <= 1.0:
            raise ValueError(f"jacobian_gain must be in [0, 1], got {self.jacobian_gain}")
        if not 0.0 <= self.decay <= 1.0:
            raise ValueError(f"decay must be in [0, 1], got {self.decay}")
        h = self.tip_headroom_m
        if h is not None and not h > 0:
            raise ValueError(f"tip_headroom_m must be > 0 or None, got {h}")
        if not 0.0 <= self.min_step_fraction <= 1.0:
            raise ValueError(f"min_step_fraction must be in [0, 1], got {self.min_step_fraction}")
        f = self.min_singular_fraction
        if f is not None and not 0.0 < f <= 1.0:
            raise ValueError(f"min_singular_fraction must be in (0, 1] or None, got {f}")
        n = self.headroom_periods
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"headroom_periods must be an integer >= 1, got {n!r}")
        r = self.max_reversal_run
        if r is not None and (isinstance(r, bool) or not isinstance(r, int) or r < 1):
            raise ValueError(f"max_reversal_run must be an integer >= 1 or None, got {r!r}")
        if not 0.0 <= self.min_reversal < 1.0:
            raise ValueError(f"min_reversal must be in [0, 1), got {self.min_reversal}")
        t = self.repel_target_mm
        if (t is not None and not t > 0) or not (self.repel_push_mm > 0 and self.repel_max_du > 0):
            raise ValueError(
                "repel_target_mm must be > 0 or None, repel_push_mm and repel_max_du > 0, got "
                f"{t}, {self.repel_push_mm}, {self.repel_max_du}"
            )
        if not (self.min_du > 0 and self.direction_memory >= 0):
            raise ValueError(
                f"min_du must be > 0 and direction_memory >= 0, got {self.min_du}, {self.direction_memory}"
            )


class TipJacobianCorrection:
    """B (3, 6) m per command unit: what the measured tip response adds to the learned Jacobian."""

    def __init__(self, config: NullSpaceConfig):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.correction = np.zeros((TIP_DIM, N_INPUTS))
        self._sent: tuple[np.ndarray, np.ndarray] | None = None  # (tip m, Δu) of the last step sent

    def corrected(self, jp: np.ndarray, tip: np.ndarray | None) -> np.ndarray:
        """J + B after the update with the response to the last step (tip (3,) m measured now)."""
        c = self.config
        if self._sent is not None and tip is not None and c.jacobian_gain > 0:
            tip_then, du = self._sent
            nn = float(du @ du)
            if float(np.abs(du).max()) >= c.min_du:
                residual = (tip - tip_then) - (jp + self.correction) @ du
                self.correction = self.correction + c.jacobian_gain * np.outer(residual, du) / nn
        self.correction = self.correction * c.decay
        self._sent = None
        corrected = jp + self.correction
        if c.min_singular_fraction is None:
            return corrected
        floor = c.min_singular_fraction * float(np.linalg.svd(jp, compute_uv=False)[-1])
        u, sv, vt = np.linalg.svd(corrected, full_matrices=False)
        return corrected if sv[-1] >= floor else (u * np.maximum(sv, floor)) @ vt

    def sent(self, tip: np.ndarray | None, du: np.ndarray) -> None:
        """Record the step sent from the measured tip (None: no tip, no update next period)."""
        self._sent = None if tip is None else (np.asarray(tip, dtype=np.float64), np.asarray(du, dtype=np.float64))


class ReversalGate:
    """Per input, the direction of its last nonzero command change; a change that reverses it by less
    than `min_reversal` is not sent (module docstring, step 7)."""

    def __init__(self, min_reversal: float):
        self.min_reversal = float(min_reversal)
        self.reset()

    def reset(self) -> None:
        self.direction = np.zeros(N_INPUTS)  # -1, 0 (never moved), +1

    def __call__(self, u: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The command to send instead of `action` (6,) from the held command u (6,)."""
        du = np.asarray(action, dtype=np.float64) - u
        small_reversal = (np.sign(du) * self.direction < 0) & (np.abs(du) < self.min_reversal)
        du = np.where(small_reversal, 0.0, du)
        self.direction = np.where(du != 0.0, np.sign(du), self.direction)
        return u + du


class ChatterGuard:
    """Bounds the runs of consecutive periods whose command change reverses some input's change of
    the period before (module docstring, step 8): the run that harness/metrics.py's
    `chatter_periods` measures, with every nonzero reversal counted."""

    def __init__(self, max_run: int | None):
        self.max_run = max_run
        self.reset()

    def reset(self) -> None:
        self.last_du = np.zeros(N_INPUTS)  # the change sent last period
        self.run = 0  # consecutive periods, up to the last, that reversed some input
        self.held = 0  # periods this episode in which the guard held some input
        self.acted = False  # the last call held some input

    def __call__(self, u: np.ndarray, action: np.ndarray, active: bool) -> np.ndarray:
        """The command to send instead of `action` (6,) from the held command u (6,). Every period
        is seen (the run is counted whether or not `active`); only `active` periods are changed."""
        du = np.asarray(action, dtype=np.float64) - u
        reverses = np.sign(du) * np.sign(self.last_du) < 0
        self.acted = bool(active and self.max_run is not None and self.run >= self.max_run and reverses.any())
        if self.acted:
            du = np.where(reverses, 0.0, du)
            reverses = np.zeros(N_INPUTS, dtype=bool)
            self.held += 1
        self.run = self.run + 1 if reverses.any() else 0
        self.last_du = du
        return u + du


def _parabola_argmin(j0: float, jh: float, j1: float) -> float:
    """Minimizer over [0, 1] of the parabola through (0, j0), (½, jh), (1, j1)."""
    curvature = j1 - 2.0 * jh + j0
    if curvature <= 0:
        return float(j1 < j0)
    return float(np.clip((3.0 * j0 + j1 - 4.0 * jh) / (4.0 * curvature), 0.0, 1.0))


def line_search(costs, d: np.ndarray, two_sided: bool):
    """The body step along d (6,): (direction, α ∈ [0, 1], what `costs` gave for its ramps).
    `costs(directions (2, 6))` returns (J (K,), predicted shapes, clearances) with rows HYBRID (the
    tip plan alone), HOLD, then the ramps along ½ and 1 times each direction. α minimizes the
    parabola through the costs at 0, ½ and 1 (`_parabola_argmin`). With `two_sided`, where that
    step is under ¼ the same is done along −d, which is taken when its step is at least ¼ and one
    of its ramps costs less than the tip plan alone."""
    out = costs(np.stack([0.5 * d, d]))
    alpha = _parabola_argmin(out[0][HYBRID], out[0][2], out[0][3])
    if two_sided and alpha < 0.25:
        back = costs(np.stack([-0.5 * d, -d]))
        j = back[0]
        alpha_back = _parabola_argmin(j[HYBRID], j[2], j[3])
        if alpha_back >= 0.25 and min(j[2], j[3]) < out[0][HYBRID]:
            return -d, alpha_back, back
    return d, alpha, out


def _headroom(ns: NullSpaceConfig, tip_error_m: float) -> float:
    """The body step's factor for the tip's error (module docstring, step 6); 1 without a headroom."""
    if ns.tip_headroom_m is None:
        return 1.0
    return max(1.0 - tip_error_m / ns.tip_headroom_m, ns.min_step_fraction)


def repel_step(
    ctrl, shape: np.ndarray, js: np.ndarray, null: np.ndarray, scene: dict, target_mm: float, push_mm: float
) -> tuple[np.ndarray, float]:
    """(body step (6,), clearance mm): the command change in the tip null space `null` (6, 6) that
    moves the backbone point nearest the obstacle's sweep straight away from it by `push_mm` (at
    most up to `target_mm`), to first order on the shape Jacobian `js` (24, 6) px per unit (module
    docstring, step 3a); zero where the measured shape (24,) px is at least `target_mm` clear.
    The sweep: the segment from the obstacle's centre to where it is `MpcConfig.sweep_periods` on."""
    c = ctrl.mpc
    eps = 1e-2  # command units: the triangulation's finite difference
    shapes = np.concatenate([shape[None], shape[None] + eps * js.T])[None, :, None]  # (1, 7, 1, 24)
    pts = clearance.backbone_points_3d(shapes, ctrl.base_px, scene)[0, :, 0]  # (7, P, 3) m
    centre = np.asarray(scene["centre_m"], dtype=np.float64)
    sweep = c.sweep_periods * np.asarray(scene["velocity_m"], dtype=np.float64)
    off = geometry.segment_offsets(pts[0] - centre, np.zeros(3), sweep)  # (P, 3) m from the nearest sweep point
    dist = np.linalg.norm(off, axis=1)
    i = int(np.argmin(dist))
    clear_mm = (float(dist[i]) - scene["radius_m"] - c.robot_radius_m) * 1e3
    if clear_mm >= target_mm or dist[i] < 1e-9:
        return np.zeros(N_INPUTS), clear_mm
    jac = (pts[1:, i] - pts[0, i]).T / eps  # (3, 6) m per unit: the point's one-period response
    g = null @ (jac.T @ (off[i] / dist[i]))  # clearance gain per unit command, in the null space
    gain = float(np.linalg.norm(g))
    if gain < 1e-9:
        return np.zeros(N_INPUTS), clear_mm
    push_m = min(push_mm, target_mm - clear_mm) * 1e-3
    return push_m / gain * g / gain, clear_mm


def descend(
    ctrl,
    obs: ControllerInput,
    u: np.ndarray,
    hold: np.ndarray,
    jp: np.ndarray,
    obstacle,
    scene: dict,
    js: np.ndarray | None = None,
) -> np.ndarray:
    """node_mpc's command around a moving obstacle (module docstring); `ctrl` is the PredictiveController."""
    c, ns = ctrl.mpc, ctrl.null_space
    cap = c.body_step_cap if c.body_step_cap is not None else c.max_du_per_step
    lim = c.max_du_per_step
    tip = ctrl._state(obs)[1]
    ctrl._recent_tip_errors.append(measured_errors(obs, use_shape=False)[1])  # m; 0 without a tip or its reference
    jp = ctrl._tip_jacobian.corrected(jp, tip)
    _, v_p = ctrl.task_velocities(obs)
    if v_p is not None and tip_in_deadband(obs, ctrl._hold.config):
        v_p = np.zeros(TIP_DIM)
    u_tip = u if v_p is None else ctrl.integrate(u, damped_pinv(jp, ctrl.config.pinv_damping_tip_m) @ v_p)
    steps = np.arange(1, c.horizon + 1)[:, None]
    tip_plan = mpc_candidates.feasible(u, (u + steps * (u_tip - u))[None], lim)[0]
    basis = np.linalg.svd(jp)[2][TIP_DIM:]  # (3, 6) orthonormal rows spanning the null space
    ramp = steps * cap  # (H, 1)

    def costs(directions: np.ndarray):
        """Costs (K,), mean predicted shapes (K, H, 24) and clearances (K, H) of [tip plan, hold, ramps]."""
        ramps = tip_plan[None] + ramp[None] * directions[:, None, :]
        plans = mpc_candidates.feasible(u, np.concatenate([np.stack([tip_plan, hold]), ramps]), lim)
        j, ys, s = ctrl._score(obs, plans, obstacle, scene)  # rows HYBRID (the tip plan here) and HOLD first
        return j, ys.mean(0), s

    j, ys, s = costs(np.concatenate([basis, -basis]))
    g = (j[2 : 2 + TIP_DIM] - j[2 + TIP_DIM :]) / 2.0
    d = -(g @ basis)
    if ctrl._body_direction is not None and float(np.abs(d).max()) > 0:
        d = d / float(np.abs(d).max()) + ns.direction_memory * (basis.T @ (basis @ ctrl._body_direction))
    norm = float(np.abs(d).max())
    alpha, plan_shape, clear = 0.0, ys[HYBRID], s[HYBRID]
    if norm > 0:
        d = d / norm
        d, alpha, (jl, ys_l, s_l) = line_search(costs, d, ns.two_sided)
        alpha *= _headroom(ns, max(ctrl._recent_tip_errors))
        k = HYBRID if alpha < 0.25 else (2 if alpha < 0.75 else 3)  # the probed plan nearest the step sent
        plan_shape, clear = ys_l[k], s_l[k]
    ctrl._body_direction = d if norm > 0 else None
    ctrl._plan = ctrl._best = tip_plan
    body = alpha * cap * d if norm > 0 else np.zeros(N_INPUTS)
    if ns.repel_target_mm is not None and js is not None and "centre_m" in scene:
        shape = ctrl._state(obs)[0]
        push, _ = repel_step(ctrl, shape, js, basis.T @ basis, scene, ns.repel_target_mm, ns.repel_push_mm)
        push = mpc_candidates.scaled_to_cap(push, ns.repel_max_du)
        body = mpc_candidates.scaled_to_cap(body + _headroom(ns, max(ctrl._recent_tip_errors)) * push, cap)
    action = ctrl._reversal(u, mpc_candidates.rate_limited(u, u_tip + body, lim))
    ctrl._tip_jacobian.sent(tip, action - u)
    # plan_shape_px (H, 24): the predicted shapes of the probed plan nearest the step sent
    ctrl._note_plan(
        True,
        float(clear.min()),
        scene,
        cost=float(j[HYBRID]),
        body_step=float(np.abs(body).max()),
        plan_shape_px=plan_shape,
    )
    return action
