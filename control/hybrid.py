"""The Jacobian-based shape-position hybrid controller on the learned self-models.

Task rates, from the references at the current time (envs/tasks.py) and e = x^d − x:

    v_s = g ẋ_s^d + λ_s e_s   (24,) px/s,      v_p = g ẋ_p^d + λ_p e_p   (3,) m/s

with g = `feedforward_gain` (1 in the paper's law). Ĵ_s (24, 6) px and Ĵ_p (3, 6) m per unit
command are the Jacobians of the one-period predictions (control/jacobians.py); † is the damped
pseudo-inverse J^T (J J^T + μ² I)^-1 (`damped_pinv`; μ_s = `pinv_damping_shape_px`,
μ_p = `pinv_damping_tip_m`).

Combination of the two tasks (`HybridConfig.combine`):

- "stacked" (default; λ_s = λ_p = 8 /s): one damped least-squares solve of both tasks,

      u̇ = argmin ‖Ĵ_s u̇ − v_s‖² + w² ‖Ĵ_p u̇ − v_p‖² + μ_s² ‖u̇‖² = [Ĵ_s; w Ĵ_p]† [v_s; w v_p],

  w = `tip_weight_px_per_m` (500 px/m = μ_s/μ_p). For shape and tip references recorded from one
  motion of the robot it moves at the reference rate.
- "sum": the paper's law as written, u̇ = u̇_s + u̇_p = Ĵ_s† v_s + Ĵ_p† v_p. `law_config("paper")`
  (`continuum-bench eval --law paper`) runs it with λ = 4 /s.

The sum moves up to twice as fast as consistent references; docs/decisions.md §7 gives the
reasoning and the measurements. In obstacle-avoidance mode (control/obstacle.py) the shape term is
replaced by the escape term, u̇ = u̇_o + u̇_p, whichever `combine` is set.

Discrete time: u_{k+1} = clip(u_k + clip(Δt·u̇, ±`max_du_per_step`), −1, 1), Δt the control period
(docs/decisions.md §8). The clip to [−1, 1] loses what a saturated input was to contribute, and the
others do not make up for it (`saturation="clip"`, the paper's law); with `saturation="active_set"`
an input at its bound whose rate points further out is removed from the least-squares solve and
the law solved again on the others, as IK solvers treat joint limits.

Input of `predict(obs)` (arrays only, `ControllerInput`): `shape` (24,) px, `tip` (3,) m, `u` (6,)
and the task's `shape_ref` (24,) px, `shape_ref_rate` (24,) px/s, `tip_ref` (3,) m, `tip_ref_rate`
(3,) m/s (rates default to zero). A task term is off when its reference is absent. A missing tip
measurement raises ValueError unless `require_tip=False`, which turns the position term off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM, ControllerInput, input_array
from continuum_bench.control.jacobians import JACOBIAN_MODES, damped_pinv, selfmodel_jacobians
from continuum_bench.selfmodel.node import SelfModels

COMBINE = ("sum", "stacked")
SATURATIONS = ("clip", "active_set")  # HybridConfig.saturation: see the module docstring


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
    saturation: str = "clip"  # "clip": each axis clipped to [-1, 1] | "active_set": saturated axes leave the solve

    def __post_init__(self):
        if self.jacobian not in JACOBIAN_MODES:
            raise ValueError(f"jacobian must be one of {JACOBIAN_MODES}, got {self.jacobian!r}")
        if self.lambda_s < 0 or self.lambda_p < 0 or self.max_du_per_step <= 0:
            raise ValueError("gains must be >= 0 and max_du_per_step > 0")
        if self.combine not in COMBINE:
            raise ValueError(f"combine must be one of {COMBINE}, got {self.combine!r}")
        if self.tip_weight_px_per_m <= 0:
            raise ValueError("tip_weight_px_per_m must be > 0")
        if self.saturation not in SATURATIONS:
            raise ValueError(f"saturation must be one of {SATURATIONS}, got {self.saturation!r}")


LAWS = {  # named HybridConfig presets (`continuum-bench eval --law`)
    "stacked": {},  # the defaults: one least-squares solve of both tasks, λ = 8 /s
    "paper": {"combine": "sum", "lambda_s": 4.0, "lambda_p": 4.0},  # u̇ = u̇_s + u̇_p as the paper writes it
}


def law_config(law: str = "stacked", **overrides) -> HybridConfig:
    """The HybridConfig of a named law (LAWS), with further fields overridden."""
    if law not in LAWS:
        raise ValueError(f"unknown law {law!r}; use one of {tuple(LAWS)}")
    return HybridConfig(**{**LAWS[law], **overrides})


class HybridController:
    """The hybrid shape-position law on the learned self-models (stacked, or the paper's u̇_s + u̇_p)."""

    name = "node_hybrid"
    needs_images = False
    needs_shape_reference = False
    checkpoint: dict | None = None  # no weights of its own (the self-models are recorded by the harness)

    def __init__(
        self, models: SelfModels | None, config: HybridConfig = HybridConfig(), control_dt_s: float | None = None
    ):
        if models is None and control_dt_s is None:
            raise ValueError("control_dt_s is needed when no self-models are given")
        self.models = models  # None for subclasses that bring their own Jacobians (baselines/reference.py)
        self.config = config
        self.control_dt_s = float(control_dt_s or models.control_dt_s)
        self.last_terms: dict = {}

    def reset(self) -> None:
        self.last_terms = {}

    def _state(self, obs: dict):
        shape = input_array(obs, "shape", SHAPE_DIM)
        u = input_array(obs, "u", N_INPUTS)
        tip = input_array(obs, "tip", TIP_DIM)
        if shape is None or u is None:
            raise ValueError(f"the observation needs 'shape' ({SHAPE_DIM},) and 'u' ({N_INPUTS},)")
        if tip is None and self.config.use_tip and self.config.require_tip:
            raise ValueError(
                "position control needs a tip measurement (obs['tip']); connect a tip tracker "
                "or use HybridConfig(use_tip=False)"
            )
        return shape, tip, u

    def task_velocities(self, obs: dict) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The desired task rates v_s = ẋ_s^d + λ_s e_s (px/s) and v_p = ẋ_p^d + λ_p e_p (m/s); None where off."""
        c = self.config
        shape, tip, _ = self._state(obs)
        v_s = v_p = None
        if c.use_shape and obs.get("shape_ref") is not None:
            ref = input_array(obs, "shape_ref", SHAPE_DIM)
            rate = input_array(obs, "shape_ref_rate", SHAPE_DIM, np.zeros(SHAPE_DIM))
            v_s = c.feedforward_gain * rate + c.lambda_s * (ref - shape)
        if c.use_tip and tip is not None and obs.get("tip_ref") is not None:
            ref = input_array(obs, "tip_ref", TIP_DIM)
            rate = input_array(obs, "tip_ref_rate", TIP_DIM, np.zeros(TIP_DIM))
            v_p = c.feedforward_gain * rate + c.lambda_p * (ref - tip)
        return v_s, v_p

    def hybrid_rate(
        self,
        obs: dict,
        js: np.ndarray,
        jp: np.ndarray,
        tip_weight_px_per_m: float | None = None,
        *,
        velocities: tuple | None = None,
        with_terms: bool = True,
    ) -> tuple[np.ndarray, dict]:
        """The shape-position command rate by `config.combine`, and the terms for `last_terms`:
        du_s and du_p, the paper's shape and position controllers' rates (each on its own).
        `tip_weight_px_per_m` replaces the config's weight of the tip rows ("stacked") when given;
        `velocities` is `task_velocities(obs)` where the caller has it already; with `with_terms`
        False the terms are {} unless "sum" needs them (the rate is the same). With
        `saturation="active_set"` an input at its bound whose rate pushes it further out is taken
        out of the solve (its Jacobian columns zeroed, its rate 0) and the others are solved again,
        until no such input is left (module docstring, "Discrete time")."""
        v = self.task_velocities(obs) if velocities is None else velocities
        du, terms = self._solve(obs, js, jp, tip_weight_px_per_m, v, with_terms)
        if self.config.saturation != "active_set":
            return du, terms
        u = input_array(obs, "u", N_INPUTS)
        free = np.ones(N_INPUTS)
        for _ in range(N_INPUTS):
            out = (free > 0) & (np.abs(u) >= 1.0 - 1e-6) & (np.sign(du) == np.sign(u)) & (du != 0)
            if not out.any():
                break
            free[out] = 0.0
            du, terms = self._solve(obs, js * free, jp * free, tip_weight_px_per_m, v, with_terms)
        return du, terms

    def _solve(
        self,
        obs: dict,
        js: np.ndarray,
        jp: np.ndarray,
        tip_weight_px_per_m: float | None,
        velocities: tuple,
        with_terms: bool,
    ) -> tuple[np.ndarray, dict]:
        """One solve of the law (`hybrid_rate`) on the Jacobians as given."""
        c = self.config
        v_s, v_p = velocities
        terms = {}
        if with_terms or c.combine == "sum":
            du_s = np.zeros(N_INPUTS) if v_s is None else damped_pinv(js, c.pinv_damping_shape_px) @ v_s
            du_p = np.zeros(N_INPUTS) if v_p is None else damped_pinv(jp, c.pinv_damping_tip_m) @ v_p
            terms = {"du_s": du_s, "du_p": du_p}
        if c.combine == "sum":
            return du_s + du_p, terms
        w = c.tip_weight_px_per_m if tip_weight_px_per_m is None else tip_weight_px_per_m
        rows = ([js] if v_s is not None else []) + ([w * jp] if v_p is not None else [])
        rhs = ([v_s] if v_s is not None else []) + ([w * v_p] if v_p is not None else [])
        if not rows:
            return np.zeros(N_INPUTS), terms
        return damped_pinv(np.vstack(rows), c.pinv_damping_shape_px) @ np.concatenate(rhs), terms

    def jacobians(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        shape, tip, u = self._state(obs)
        tip_in = tip if tip is not None else np.zeros(TIP_DIM)
        return selfmodel_jacobians(self.models, shape, tip_in, u, self.config.jacobian, self.config.delta_u)

    def rate(self, obs: dict) -> np.ndarray:
        js, jp = self.jacobians(obs)
        du, terms = self.hybrid_rate(obs, js, jp)
        self.last_terms = {**terms, "avoid": False}
        return du

    def integrate(self, u: np.ndarray, rate: np.ndarray) -> np.ndarray:
        step = np.clip(rate * self.control_dt_s, -self.config.max_du_per_step, self.config.max_du_per_step)
        return np.clip(u + step, -1.0, 1.0)

    def predict(self, obs: ControllerInput, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style: (action, state). The action is the next absolute command u ∈ [-1, 1]^6."""
        _, _, u = self._state(obs)
        return self.integrate(u, self.rate(obs)).astype(np.float32), state
