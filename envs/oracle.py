"""The simulator's own one-period Jacobians, for the oracle reference controller.

`SimulatorJacobian(backend, delta_u=0.02, hold_periods=1)(u)` returns (J_s (24, 6) px per unit
command, J_p (3, 6) m per unit command), column j by central differences

    J^(j) = (y(u + Δu e_j) − y(u − Δu e_j)) / (2Δu),   y = [x_s; x_p] after `hold_periods` periods,

from the current simulator state (the MuJoCo data and the servo positions), which is copied before
and restored after every perturbed run, so the robot itself is not disturbed. A perturbed command
is clipped to [−1, 1] and the difference divided by the clipped span. The shape comes from the
projected backbone (the render-free path), the tip from the simulated tip site, both noise-free.
With `hold_periods=1` this is the quantity the learned self-models are differentiated for
(control/jacobians.py), exact up to the difference step: the upper bound of the Jacobian approach.

Raises ValueError for a backend without simulator state, `delta_u` outside (0, 0.2],
`hold_periods` < 1, or a `u` that is not 6 finite numbers.

This lives in envs/ because it needs the simulator; the controller that uses it
(baselines/reference.py) sees only the callable and arrays.
"""

from __future__ import annotations

import numpy as np

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM
from continuum_bench.envs import bezier
from continuum_bench.envs.backend import SimBackend, is_sim_backend
from continuum_bench.envs.projection import projected_control_points


def measure(backend: SimBackend) -> tuple[np.ndarray, np.ndarray]:
    """The noise-free response: projected shape vector (24,) px and true tip (3,) m."""
    gt = backend.ground_truth()
    cps = [projected_control_points(gt["backbone_m"], gt["camera_matrix"][v]) for v in backend.views]
    return bezier.shape_vector(cps), backend.true_tip_m()


class SimulatorJacobian:
    """Callable u -> (J_s, J_p) by 2m perturbed one-period simulations from a saved simulator state."""

    def __init__(self, backend: SimBackend, delta_u: float = 0.02, hold_periods: int = 1):
        if not is_sim_backend(backend):
            raise ValueError(
                "the oracle Jacobian needs the MuJoCo backend (a SimBackend: simulator state to save and restore)"
            )
        if not 0.0 < delta_u <= 0.2:
            raise ValueError(f"delta_u must be in (0, 0.2], got {delta_u}")
        if hold_periods < 1:
            raise ValueError(f"hold_periods must be >= 1, got {hold_periods}")
        self.backend = backend
        self.delta_u = float(delta_u)
        self.hold_periods = int(hold_periods)  # 1: the one-period Jacobian; more: toward the static one
        self.n_calls = 0

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J_s (24, 6) px per unit command, J_p (3, 6) m per unit command) at the held command u (6,).

        The backend is returned exactly to its state before the call, also when a trial step fails.

        Raises:
            ValueError: u is not 6 finite numbers.
        """
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        if u.shape != (N_INPUTS,) or not np.isfinite(u).all():
            raise ValueError(f"u must be {N_INPUTS} finite numbers, got shape {u.shape}")
        cols = central_differences(
            self.backend, u, lambda b: np.concatenate(measure(b)), self.delta_u, self.hold_periods
        )
        self.n_calls += 1
        return cols[:SHAPE_DIM], cols[SHAPE_DIM:]


def central_differences(
    backend: SimBackend, u: np.ndarray, measure_fn, delta_u: float, hold_periods: int = 1
) -> np.ndarray:
    """d measure_fn / du (m, 6) at the held command u (6,), by 2·6 perturbed runs from the current state.

    Each run holds the perturbed command (clipped to [−1, 1]) for `hold_periods` periods and calls
    `measure_fn(backend) -> (m,)`; the difference is divided by the clipped span. The backend is
    returned exactly to its state before the call, also when a trial step fails.
    """
    saved = backend.save_state()
    cols = []
    try:
        for j in range(N_INPUTS):
            hi, lo = min(u[j] + delta_u, 1.0), max(u[j] - delta_u, -1.0)
            out = []
            for val in (hi, lo):
                uu = u.copy()
                uu[j] = val
                for _ in range(hold_periods):
                    backend.apply(uu)
                out.append(np.asarray(measure_fn(backend), dtype=np.float64).reshape(-1))
                backend.restore_state(saved, recompute=False)
            cols.append((out[0] - out[1]) / (hi - lo))
    finally:
        backend.restore_state(saved)  # a perturbed step that failed must not poison the real robot
    return np.stack(cols, axis=1)


class SimulatorRollout:
    """Callable plans (K, H, 6) -> (shapes (1, K, H, 24) px, tips (1, K, H, 3) m) on the simulator.

    Every plan is played from the current simulator state (saved once and restored after each
    plan and at the end, so the robot itself is not disturbed): the projected, noise-free shape and
    the true tip at the end of every period. The `oracle_mpc` model: K·H simulated periods a call.
    """

    def __init__(self, backend: SimBackend):
        if not is_sim_backend(backend):
            raise ValueError("the simulator rollout needs the MuJoCo backend (a SimBackend)")
        self.backend = backend

    def __call__(self, plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        plans = np.asarray(plans, dtype=np.float64)
        if plans.ndim != 3 or plans.shape[-1] != N_INPUTS or not np.isfinite(plans).all():
            raise ValueError(f"plans must be finite (K, H, {N_INPUTS}), got shape {plans.shape}")
        b = self.backend
        k, h, _ = plans.shape
        shapes, tips = np.zeros((1, k, h, SHAPE_DIM)), np.zeros((1, k, h, TIP_DIM))
        saved = b.save_state()
        try:
            for i in range(k):
                for j in range(h):
                    b.apply(np.clip(plans[i, j], -1.0, 1.0))
                    shapes[0, i, j], tips[0, i, j] = measure(b)
                b.restore_state(saved, recompute=False)
        finally:
            b.restore_state(saved)
        return shapes, tips
