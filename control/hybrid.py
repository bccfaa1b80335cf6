"""The paper's Jacobian-based shape-position hybrid controller.

    u̇ = Ĵ_s† (ẋ_s^d + λ_s (x_s^d − x_s)) + Ĵ_p† (ẋ_p^d + λ_p (x_p^d − x_p))

with Ĵ_s, Ĵ_p the Jacobians of the learned one-period predictions (control/jacobians.py). The rate
is integrated over one control period, u_{k+1} = u_k + Δt·u̇, the change per period is capped
(`max_du_per_step`, below what the servos can follow in one period) and u is kept in [-1, 1].
The pseudo-inverses are damped least squares (`damped_pinv`), which equal the plain pseudo-inverse
away from singularities and stay bounded near them; the damping has the units of the Jacobian.

Controllers see arrays only. `predict(obs)` takes the env observation (`shape`, `tip`, `u`)
extended by the task with the references: `shape_ref` (24,), `shape_ref_rate` (24,) px/s,
`tip_ref` (3,), `tip_ref_rate` (3,) m/s (rates default to zero). A missing `tip_ref` or tip
measurement turns the position term off only if `require_tip=False`; by default it is an error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from continuum_bench.control.jacobians import MODES, damped_pinv, selfmodel_jacobians
from continuum_bench.selfmodel.node import SelfModels


@dataclass(frozen=True, kw_only=True)
class HybridConfig:
    lambda_s: float = 4.0  # 1/s, shape error decay rate
    lambda_p: float = 4.0  # 1/s, tip error decay rate
    jacobian: str = "fd"  # "fd" | "exact" | "func" (control/jacobians.py)
    delta_u: float = 1e-2  # central-difference step (normalized command units)
    pinv_damping_shape_px: float = 1.0  # damping of Ĵ_s† (px per unit command)
    pinv_damping_tip_m: float = 2e-3  # damping of Ĵ_p† (m per unit command)
    max_du_per_step: float = 0.15  # largest command change per control period
    feedforward_gain: float = 1.0  # scale of the reference-rate terms ẋ^d (1: the paper's law)
    use_shape: bool = True
    use_tip: bool = True
    require_tip: bool = True

    def __post_init__(self):
        if self.jacobian not in MODES:
            raise ValueError(f"jacobian must be one of {MODES}, got {self.jacobian!r}")
        if self.lambda_s < 0 or self.lambda_p < 0 or self.max_du_per_step <= 0:
            raise ValueError("gains must be >= 0 and max_du_per_step > 0")


def _get(obs: dict, key: str, size: int, default=None) -> np.ndarray | None:
    if key not in obs or obs[key] is None:
        return default
    a = np.asarray(obs[key], dtype=np.float64).reshape(-1)
    if a.shape != (size,) or not np.isfinite(a).all():
        raise ValueError(f"obs[{key!r}] must be {size} finite numbers, got shape {a.shape}")
    return a


class HybridController:
    """u̇ = u̇_s + u̇_p from the learned self-models (the paper's eq. for the hybrid controller)."""

    name = "node"

    def __init__(self, models: SelfModels | None, config: HybridConfig = HybridConfig(),
                 control_dt_s: float | None = None):
        if models is None and control_dt_s is None:
            raise ValueError("control_dt_s is needed when no self-models are given")
        self.models = models  # None for subclasses that bring their own Jacobians (baselines/reference.py)
        self.config = config
        self.control_dt_s = float(control_dt_s or models.control_dt_s)
        self.last_terms: dict = {}

    def reset(self) -> None:
        self.last_terms = {}

    def _state(self, obs: dict):
        shape = _get(obs, "shape", 24)
        u = _get(obs, "u", 6)
        tip = _get(obs, "tip", 3)
        if shape is None or u is None:
            raise ValueError("obs needs 'shape' (24,) and 'u' (6,)")
        if tip is None and self.config.use_tip and self.config.require_tip:
            raise ValueError("position control needs a tip measurement (obs['tip']); connect a tip tracker "
                             "or use HybridConfig(use_tip=False)")
        return shape, tip, u

    def shape_position_rates(self, obs: dict, js: np.ndarray, jp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u̇_s, u̇_p) of the paper's shape and position controllers."""
        c = self.config
        shape, tip, _ = self._state(obs)
        du_s = np.zeros(6)
        du_p = np.zeros(6)
        if c.use_shape and "shape_ref" in obs:
            ref = _get(obs, "shape_ref", 24)
            rate = _get(obs, "shape_ref_rate", 24, np.zeros(24))
            du_s = damped_pinv(js, c.pinv_damping_shape_px) @ (c.feedforward_gain * rate + c.lambda_s * (ref - shape))
        if c.use_tip and tip is not None and "tip_ref" in obs:
            ref = _get(obs, "tip_ref", 3)
            rate = _get(obs, "tip_ref_rate", 3, np.zeros(3))
            du_p = damped_pinv(jp, c.pinv_damping_tip_m) @ (c.feedforward_gain * rate + c.lambda_p * (ref - tip))
        return du_s, du_p

    def jacobians(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        shape, tip, u = self._state(obs)
        tip_in = tip if tip is not None else np.zeros(3)
        return selfmodel_jacobians(self.models, shape, tip_in, u, self.config.jacobian, self.config.delta_u)

    def rate(self, obs: dict) -> np.ndarray:
        js, jp = self.jacobians(obs)
        du_s, du_p = self.shape_position_rates(obs, js, jp)
        self.last_terms = {"du_s": du_s, "du_p": du_p, "avoid": False}
        return du_s + du_p

    def integrate(self, u: np.ndarray, rate: np.ndarray) -> np.ndarray:
        step = np.clip(rate * self.control_dt_s, -self.config.max_du_per_step, self.config.max_du_per_step)
        return np.clip(u + step, -1.0, 1.0)

    def predict(self, obs: dict, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style: (action, state). The action is the next absolute command u ∈ [-1, 1]^6."""
        _, _, u = self._state(obs)
        return self.integrate(u, self.rate(obs)).astype(np.float32), state
