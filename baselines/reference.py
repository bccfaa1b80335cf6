"""Reference controllers for the comparison: the simulator oracle and a model-free Broyden law.

Both are `ObstacleAwareController`s: they run the hybrid law of the `HybridConfig` they are given
(control/hybrid.py; default the stacked least-squares law, λ = 8 /s; `law_config("paper")` gives
the paper's sum) with the escape term and switching rule of control/obstacle.py. Only the source
of the Jacobians J_s (24, 6) px and J_p (3, 6) m per unit command differs:

- `OracleController`: the simulator's own one-period Jacobians, from a callable
  `jacobian_fn(u) -> (J_s, J_p)` (envs/oracle.py `SimulatorJacobian`: central differences on a
  copy of the MuJoCo state, 2m = 12 extra one-period simulations per control step). The controller
  never sees the simulator. It is the upper bound of the Jacobian approach: the paper's method
  with a perfect self-model.
- `BroydenController`, after Yip & Camarillo (IEEE T-RO 2014, "Model-less feedback control of
  continuum manipulators in constrained environments"): no model, no training. For the first
  6 (1 + `probe_settle_steps`) control periods of an episode it probes the Jacobian of
  y = [x_s; x_p] (27,) one input at a time: command u0 + δ_j e_j for one period, take column j =
  Δy / δ_j, return to u0 for `probe_settle_steps` periods. |δ_j| = `probe_du`, signed toward the
  middle of the command range. Then, every control step, Broyden's rank-one update

      Ĵ ← Ĵ + γ (Δy − Ĵ Δu) Δuᵀ / (Δuᵀ Δu),   γ = `update_gain`,

  applied only when ‖Δu‖ ≥ `min_update_du` (below that, image noise dominates Δy). Reading taken:
  Δy is the change between consecutive observations and Δu the change of the held command, so Ĵ
  is the one-period Jacobian (not the static one), like the self-models' and the oracle's.

Measurements: docs/decisions.md §17.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, ControllerInput, input_array
from continuum_bench.control.hold import HoldConfig
from continuum_bench.control.hybrid import HybridConfig
from continuum_bench.control.mpc import MpcConfig, PredictiveController
from continuum_bench.control.obstacle import ObstacleAwareController, ObstacleConfig
from continuum_bench.control.probe import ProbeConfig


class OracleController(ObstacleAwareController):
    """The hybrid law with the simulator's exact one-period Jacobians."""

    name = "oracle"

    def __init__(
        self,
        jacobian_fn,
        base_px: np.ndarray,
        config: HybridConfig = HybridConfig(),
        obstacle: ObstacleConfig = ObstacleConfig(),
        control_dt_s: float = 0.05,
    ):
        super().__init__(None, base_px, config, obstacle, control_dt_s)
        self.jacobian_fn = jacobian_fn

    def jacobians(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        _, _, u = self._state(obs)
        js, jp = self.jacobian_fn(u)
        return np.asarray(js, np.float64), np.asarray(jp, np.float64)


@dataclass(frozen=True, kw_only=True)
class BroydenConfig:
    probe_du: float = 0.1  # size of each probing step (normalized command)
    probe_settle_steps: int = 2  # periods back at u0 after each probe, before the next one
    update_gain: float = 0.3  # γ of the rank-one update (0: never update)
    min_update_du: float = 0.01  # smallest ‖Δu‖ that triggers an update

    def __post_init__(self):
        if not 0.0 < self.probe_du <= 0.5:
            raise ValueError(f"probe_du must be in (0, 0.5], got {self.probe_du}")
        if self.probe_settle_steps < 1 or not 0.0 <= self.update_gain <= 1.0 or self.min_update_du <= 0:
            raise ValueError("need probe_settle_steps >= 1, 0 <= update_gain <= 1, min_update_du > 0")


class BroydenController(ObstacleAwareController):
    """Model-free: probed, then Broyden-updated Jacobian of [shape; tip] in the hybrid law."""

    name = "broyden"

    def __init__(
        self,
        base_px: np.ndarray,
        config: HybridConfig = HybridConfig(),
        broyden: BroydenConfig = BroydenConfig(),
        obstacle: ObstacleConfig = ObstacleConfig(),
        control_dt_s: float = 0.05,
    ):
        super().__init__(None, base_px, config, obstacle, control_dt_s)
        self.broyden = broyden
        self.reset()

    def reset(self) -> None:
        super().reset()
        self.jacobian = np.zeros((SHAPE_DIM + 3, N_INPUTS))
        self._k = 0  # control steps since reset
        self._u0: np.ndarray | None = None
        self._y_before: np.ndarray | None = None
        self._prev: tuple[np.ndarray, np.ndarray] | None = None  # (y, u) of the previous step
        self.n_updates = 0

    @property
    def probing(self) -> bool:
        return self._k < N_INPUTS * (1 + self.broyden.probe_settle_steps)

    def _y(self, obs: dict) -> np.ndarray:
        shape, tip, _ = self._state(obs)
        return np.concatenate([shape, tip if tip is not None else np.zeros(3)])

    def _probe_delta(self, j: int) -> float:
        return -self.broyden.probe_du if self._u0[j] > 0 else self.broyden.probe_du

    def _probe_action(self, y: np.ndarray) -> np.ndarray:
        period = 1 + self.broyden.probe_settle_steps
        j, phase = divmod(self._k, period)
        if phase == 1 and self._y_before is not None:  # one period after the probe command went out
            self.jacobian[:, j] = (y - self._y_before) / self._probe_delta(j)
        if phase == 0:  # about to probe input j from a settled u0
            self._y_before = y
            u = self._u0.copy()
            u[j] += self._probe_delta(j)
            return u
        return self._u0.copy()

    def jacobians(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        return self.jacobian[:SHAPE_DIM].copy(), self.jacobian[SHAPE_DIM:].copy()

    def _update(self, y: np.ndarray, u: np.ndarray) -> None:
        if self._prev is None or self.broyden.update_gain == 0.0:
            return
        y_prev, u_prev = self._prev
        du = u - u_prev
        nn = float(du @ du)
        if np.sqrt(nn) < self.broyden.min_update_du:
            return
        dy = y - y_prev
        self.jacobian += self.broyden.update_gain * np.outer(dy - self.jacobian @ du, du) / nn
        self.n_updates += 1

    def predict(self, obs: ControllerInput, state=None, episode_start=None, deterministic: bool = True):
        y = self._y(obs)
        u = input_array(obs, "u", N_INPUTS)
        if self._u0 is None:
            self._u0 = u.copy()
        if self.probing:
            action = self._probe_action(y)
            self.last_terms = {"avoid": False, "probing": True}
        else:
            if self._k == N_INPUTS * (1 + self.broyden.probe_settle_steps):
                self._prev = None  # no update across the end of probing
            self._update(y, u)
            action = self.integrate(u, self.rate(obs))
        self._prev = (y, u)
        self._k += 1
        return np.clip(action, -1.0, 1.0).astype(np.float32), state


class OraclePredictiveController(PredictiveController):
    """oracle_mpc: the node_mpc planner with the simulator as its model (rollouts and Jacobians).

    It is given callables, never the simulator: `rollout_fn(plans) -> (shapes, tips)`
    (envs/oracle.py `SimulatorRollout`) and `jacobian_fn(u) -> (J_s, J_p)` (`SimulatorJacobian`).
    Its predictions are exact, so they are used as they are (`MpcConfig.prediction = "absolute"`).
    The in-position hold and the stall balance (control/hold.py, `hold`) apply as in node_mpc; the
    stall probe (control/probe.py) does not: its Jacobians are the simulator's already.
    Slow: K·H simulated periods per step.
    """

    name = "oracle_mpc"

    def __init__(
        self,
        jacobian_fn,
        rollout_fn,
        base_px: np.ndarray,
        config: HybridConfig = HybridConfig(),
        mpc: MpcConfig = MpcConfig(prediction="absolute"),
        control_dt_s: float = 0.05,
        hold: HoldConfig = HoldConfig(),
    ):
        self.jacobian_fn = jacobian_fn
        self.rollout_fn = rollout_fn
        super().__init__(None, base_px, config, mpc, control_dt_s, hold=hold, probe=ProbeConfig(enabled=False))

    def jacobians(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        _, _, u = self._state(obs)
        js, jp = self.jacobian_fn(u)
        return np.asarray(js, np.float64), np.asarray(jp, np.float64)

    def _predict_plans(self, obs, plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.rollout_fn(plans)
