"""The simulator's own one-period Jacobians, for the oracle reference controller (issue 4).

`SimulatorJacobian(backend)(u)` returns (J_s (24, 6) px per unit command, J_p (3, 6) m per unit
command): central differences of the one-period response x(t+) | x(t), u held, computed on a copy
of the MuJoCo state, so the robot itself is not disturbed. It is the same quantity the learned
self-models are differentiated for (control/jacobians.py), but exact up to the difference step: the
upper bound of the Jacobian approach. The shape is taken from the projected backbone (the render-free
path, noise-free); the tip from the simulated tip site (noise-free).

This lives in envs/ because it needs the simulator; the controller that uses it
(baselines/reference.py) sees only the callable and arrays.
"""

from __future__ import annotations

import mujoco
import numpy as np

from continuum_bench.envs.backend import N_INPUTS
from continuum_bench.envs.projection import projected_control_points
from continuum_bench.selfmodel import bezier


class SimulatorJacobian:
    """Callable u -> (J_s, J_p) by 2m perturbed one-period simulations on a copy of the state."""

    def __init__(self, backend, delta_u: float = 0.02, hold_periods: int = 1):
        if not hasattr(backend, "model") or not hasattr(backend, "data") or backend.ground_truth() is None:
            raise ValueError("the oracle Jacobian needs the MuJoCo backend (simulator state to copy)")
        if not 0.0 < delta_u <= 0.2:
            raise ValueError(f"delta_u must be in (0, 0.2], got {delta_u}")
        if hold_periods < 1:
            raise ValueError(f"hold_periods must be >= 1, got {hold_periods}")
        self.backend = backend
        self.delta_u = float(delta_u)
        self.hold_periods = int(hold_periods)  # 1: the one-period Jacobian; more: toward the static one
        self._saved = mujoco.MjData(backend.model)
        self.n_calls = 0

    def _response(self) -> np.ndarray:
        gt = self.backend.ground_truth()
        cps = [projected_control_points(gt["backbone_m"], gt["camera_matrix"][v]) for v in self.backend.views]
        return np.concatenate([bezier.shape_vector(cps), self.backend.true_tip_m()])

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = np.asarray(u, dtype=np.float64).reshape(-1)
        if u.shape != (N_INPUTS,) or not np.isfinite(u).all():
            raise ValueError(f"u must be {N_INPUTS} finite numbers, got shape {u.shape}")
        b, m = self.backend, self.backend.model
        mujoco.mj_copyData(self._saved, m, b.data)
        servo_saved = b.servo_u.copy()
        broken_saved = b._broken
        cols = np.zeros((bezier.SHAPE_DIM + 3, N_INPUTS))
        try:
            for j in range(N_INPUTS):
                hi, lo = min(u[j] + self.delta_u, 1.0), max(u[j] - self.delta_u, -1.0)
                out = []
                for val in (hi, lo):
                    uu = u.copy()
                    uu[j] = val
                    for _ in range(self.hold_periods):
                        b.apply(uu)
                    out.append(self._response())
                    mujoco.mj_copyData(b.data, m, self._saved)
                    b.servo_u = servo_saved.copy()
                cols[:, j] = (out[0] - out[1]) / (hi - lo)
        finally:
            mujoco.mj_copyData(b.data, m, self._saved)
            b.servo_u = servo_saved
            b._broken = broken_saved  # a perturbed step that failed must not poison the real robot
            mujoco.mj_forward(m, b.data)
        self.n_calls += 1
        return cols[: bezier.SHAPE_DIM], cols[bezier.SHAPE_DIM :]
