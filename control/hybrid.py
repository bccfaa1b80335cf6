"""The paper's Jacobian-based shape-position hybrid controller.

    u̇ = Ĵ_s† (ẋ_s^d + λ_s (x_s^d − x_s)) + Ĵ_p† (ẋ_p^d + λ_p (x_p^d − x_p))

with Ĵ_s, Ĵ_p the Jacobians of the learned one-period predictions (control/jacobians.py). The rate
is integrated over one control period, u_{k+1} = u_k + Δt·u̇, the change per period is capped
(`max_du_per_step`, below what the servos can follow in one period) and u is kept in [-1, 1].
The pseudo-inverses are damped least squares (`damped_pinv`), which equal the plain pseudo-inverse
away from singularities and stay bounded near them; the damping has the units of the Jacobian.

How the two terms are combined (`HybridConfig.combine`; a departure from the paper by default)
---------------------------------------------------------------------------------------------
The paper adds the shape controller's and the position controller's rates. Each term alone
already asks for the whole command rate that moves its task along its reference: when the shape
and tip references are consistent (both recorded from one motion of the robot, as in every task
here), Ĵ_s† ẋ_s^d ≈ u̇_ref and Ĵ_p† ẋ_p^d is u̇_ref's part in the tip Jacobian's row space, so the
sum drives the robot up to twice as fast as the reference. Measured in the ∞ tracking task with the
simulator's own one-period Jacobian (`OracleController`, projected observations): with "sum" the
robot runs two control periods *ahead* of the reference (the tip error is smallest, 1.1 mm, against
the reference shifted by −2 periods), mean tip error 7.1 mm, max 12.6 mm. The evident intent of
the ẋ^d terms is to move at the reference rate, so the default is "stacked": one damped least-
squares solve of both tasks together,

    u̇ = argmin ‖Ĵ_s u̇ − v_s‖² + w² ‖Ĵ_p u̇ − v_p‖² + μ_s² ‖u̇‖²,   v = ẋ^d + λ (x^d − x),

with w = `tip_weight_px_per_m` (500 px/m = μ_s/μ_p, so the damping is the one of the two separate
pseudo-inverses) — the rate that serves both tasks at once, u̇_ref itself for consistent references.
Solving once also halves the feedback gain the sum has where the two tasks agree, so λ_s = λ_p =
8 /s (the paper's law was run at 4 /s here) keeps the feedback about as strong as before. Measured
(each a `combine`, λ pair on the same references; regulation = 8 references per dataset seed,
pass ≤ 2 px and ≤ 1.5 mm at 10 s; tracking = mean / max tip error, ∞ path, learned self-models,
projected observations):
    "sum", λ 4:        regulation 8/8 and 7/8 pass (seed-0 / seed-1 self-models); tracking 7.4 / 10.8 mm
    "stacked", λ 4:    regulation 8/8 and 8/8;  tracking 2.25 / 4.9 mm, 0.7 periods behind
    "stacked", λ 8:    regulation 8/8 and 8/8;  tracking 1.19 / 2.8 mm, max shape error 0.9 / 0.7 px
`combine="sum"` with λ 4 is the paper's law as written. In obstacle avoidance mode the paper's
switching rule replaces the shape term by the escape term, u̇ = u̇_o + u̇_p, with either setting.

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


COMBINE = ("sum", "stacked")


@dataclass(frozen=True, kw_only=True)
class HybridConfig:
    lambda_s: float = 8.0  # 1/s, shape error decay rate (4 with combine="sum"; see the docstring)
    lambda_p: float = 8.0  # 1/s, tip error decay rate
    jacobian: str = "fd"  # "fd" | "exact" | "func" (control/jacobians.py)
    delta_u: float = 1e-2  # central-difference step (normalized command units)
    pinv_damping_shape_px: float = 1.0  # damping of Ĵ_s† (px per unit command)
    pinv_damping_tip_m: float = 2e-3  # damping of Ĵ_p† (m per unit command)
    max_du_per_step: float = 0.15  # largest command change per control period
    feedforward_gain: float = 1.0  # scale of the reference-rate terms ẋ^d (1: the paper's law)
    combine: str = "stacked"  # "stacked": one least-squares solve of both tasks | "sum": the paper's u̇_s + u̇_p
    tip_weight_px_per_m: float = 500.0  # "stacked": weight of tip rows against shape rows (= damping ratio)
    use_shape: bool = True
    use_tip: bool = True
    require_tip: bool = True

    def __post_init__(self):
        if self.jacobian not in MODES:
            raise ValueError(f"jacobian must be one of {MODES}, got {self.jacobian!r}")
        if self.lambda_s < 0 or self.lambda_p < 0 or self.max_du_per_step <= 0:
            raise ValueError("gains must be >= 0 and max_du_per_step > 0")
        if self.combine not in COMBINE:
            raise ValueError(f"combine must be one of {COMBINE}, got {self.combine!r}")
        if self.tip_weight_px_per_m <= 0:
            raise ValueError("tip_weight_px_per_m must be > 0")


LAWS = {  # named HybridConfig presets (`continuum-bench eval --law`)
    "stacked": {},  # the defaults: one least-squares solve of both tasks, λ = 8 /s
    "paper": {"combine": "sum", "lambda_s": 4.0, "lambda_p": 4.0},  # u̇ = u̇_s + u̇_p as the paper writes it
}


def law_config(law: str = "stacked", **overrides) -> HybridConfig:
    """The HybridConfig of a named law (LAWS), with further fields overridden."""
    if law not in LAWS:
        raise ValueError(f"unknown law {law!r}; use one of {tuple(LAWS)}")
    return HybridConfig(**{**LAWS[law], **overrides})


def _get(obs: dict, key: str, size: int, default=None) -> np.ndarray | None:
    if key not in obs or obs[key] is None:
        return default
    a = np.asarray(obs[key], dtype=np.float64).reshape(-1)
    if a.shape != (size,) or not np.isfinite(a).all():
        raise ValueError(f"obs[{key!r}] must be {size} finite numbers, got shape {a.shape}")
    return a


class HybridController:
    """The hybrid shape-position law on the learned self-models (stacked, or the paper's u̇_s + u̇_p)."""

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

    def task_velocities(self, obs: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The desired task rates v_s = ẋ_s^d + λ_s e_s (px/s) and v_p = ẋ_p^d + λ_p e_p (m/s); None where off."""
        c = self.config
        shape, tip, _ = self._state(obs)
        v_s = v_p = None
        if c.use_shape and "shape_ref" in obs:
            ref = _get(obs, "shape_ref", 24)
            rate = _get(obs, "shape_ref_rate", 24, np.zeros(24))
            v_s = c.feedforward_gain * rate + c.lambda_s * (ref - shape)
        if c.use_tip and tip is not None and "tip_ref" in obs:
            ref = _get(obs, "tip_ref", 3)
            rate = _get(obs, "tip_ref_rate", 3, np.zeros(3))
            v_p = c.feedforward_gain * rate + c.lambda_p * (ref - tip)
        return v_s, v_p

    def hybrid_rate(self, obs: dict, js: np.ndarray, jp: np.ndarray) -> tuple[np.ndarray, dict]:
        """The shape-position command rate by `config.combine`, and the terms for `last_terms`:
        du_s and du_p, the paper's shape and position controllers' rates (each on its own)."""
        c = self.config
        v_s, v_p = self.task_velocities(obs)
        du_s = np.zeros(6) if v_s is None else damped_pinv(js, c.pinv_damping_shape_px) @ v_s
        du_p = np.zeros(6) if v_p is None else damped_pinv(jp, c.pinv_damping_tip_m) @ v_p
        terms = {"du_s": du_s, "du_p": du_p}
        if c.combine == "sum":
            return du_s + du_p, terms
        w = c.tip_weight_px_per_m
        rows = ([js] if v_s is not None else []) + ([w * jp] if v_p is not None else [])
        rhs = ([v_s] if v_s is not None else []) + ([w * v_p] if v_p is not None else [])
        if not rows:
            return np.zeros(6), terms
        return damped_pinv(np.vstack(rows), c.pinv_damping_shape_px) @ np.concatenate(rhs), terms

    def jacobians(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        shape, tip, u = self._state(obs)
        tip_in = tip if tip is not None else np.zeros(3)
        return selfmodel_jacobians(self.models, shape, tip_in, u, self.config.jacobian, self.config.delta_u)

    def rate(self, obs: dict) -> np.ndarray:
        js, jp = self.jacobians(obs)
        du, terms = self.hybrid_rate(obs, js, jp)
        self.last_terms = {**terms, "avoid": False}
        return du

    def integrate(self, u: np.ndarray, rate: np.ndarray) -> np.ndarray:
        step = np.clip(rate * self.control_dt_s, -self.config.max_du_per_step, self.config.max_du_per_step)
        return np.clip(u + step, -1.0, 1.0)

    def predict(self, obs: dict, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style: (action, state). The action is the next absolute command u ∈ [-1, 1]^6."""
        _, _, u = self._state(obs)
        return self.integrate(u, self.rate(obs)).astype(np.float32), state
