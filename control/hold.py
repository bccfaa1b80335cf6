"""node_mpc at a static reference: an in-position hold, and a rebalanced law where it stalls.

Near its reference the learned-Jacobian law keeps acting on measurement noise (tracker ~0.35 mm,
encoder ~0.3 px), and where the models' Jacobian is wrong enough that loop is unstable along some
command direction: the robot walks off a reference it has reached (docs/decisions.md §10e). A servo's
in-position band removes both: after `settle_periods` consecutive periods with the measured errors
inside the hold band (largest control-point error of either view ≤ `shape_px`, tip ≤ `tip_m`), the
command is held; a task that starts at its reference (self-motion) is held from its first period
when that period's errors are inside the release band. The hold is released when the mean measured
error over the last `settle_periods` periods leaves the release band (`release_shape_px`,
`release_tip_m`), and the law resumes.

Tip dead-band (`tip_deadband_m`). Where the law controls the tip alone toward a static reference
(self-motion once the obstacle moves and the hold is off: control/null_space.py), the tip term is
zero while the measured tip error is inside the dead-band, as a servo's in-position band is. Without
it the tip law answers the tracker's noise every period and the command reverses direction on some
input in nearly every period (docs/decisions.md §10i); outside the band the law acts in full (no
offset is subtracted), so its response to a real error is the same. It applies whatever the scene
does (`tip_in_deadband`).

Stall balance (`StallBalance`). The stacked law (control/hybrid.py) weighs the tip rows against
the shape rows with a fixed w (`HybridConfig.tip_weight_px_per_m`, 500 px/m); where its learned
Jacobians are wrong its fixed point can lie outside the bars in one term while the other is well
inside (e.g. 1.3 px, 3.7 mm). After
`stall_periods` consecutive periods in which the law's command (not the planner's) moved less than
`stall_du` with the measured errors outside the release band, the weight is rebalanced every
period by the terms' distances to their bars, r_s = shape / `bar_shape_px`, r_p = tip / `bar_tip_m`:
w ← clip(w (r_p / r_s)^`balance_exponent`, `tip_weight_range`), which moves the law's compromise
toward the term further out of its bar (an online minimax of the two). It needs both terms (shape
and tip, each with its reference and measurement) and the stacked law. The weight returns to the
config's once the hold engages, the reference or the scene moves, or the episode ends.

Only for static references (zero reference rates) and a static scene: the caller disengages both
once the obstacle has moved (for the rest of the episode: the motion is latched). A term whose
reference or measurement is absent, or that the law does not control (`use_shape`, `use_tip`), is
not checked.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from continuum_bench.contracts import SHAPE_DIM, TIP_DIM, ControllerInput, input_array
from continuum_bench.envs import bezier


@dataclass(frozen=True, kw_only=True)
class HoldConfig:
    """Bands of the in-position hold (module docstring); `enabled=False` never holds."""

    enabled: bool = True
    shape_px: float = 1.0  # hold band: largest control-point error, either view
    tip_m: float = 1.0e-3  # hold band: tip error
    release_shape_px: float = 1.5  # release band (mean over the window), below the 2 px bar
    release_tip_m: float = 1.25e-3  # release band (mean over the window), below the 1.5 mm bar
    settle_periods: int = 3  # consecutive periods in the hold band before holding; the release window
    # tip dead-band (module docstring): a tip-only law at a static tip reference commands no tip
    # correction while the measured tip error is below this; 0 disables it
    tip_deadband_m: float = 0.75e-3
    # stall balance (module docstring)
    balance: bool = True
    stall_periods: int = 10  # consecutive stalled periods of the law before rebalancing
    stall_du: float = 0.01  # a period counts as stalled below this largest command change
    bar_shape_px: float = 2.0  # the bars the balance measures against (harness/metrics.py BARS)
    bar_tip_m: float = 1.5e-3
    balance_exponent: float = 0.25  # > 0: the weight's step per period is (r_p / r_s) to this power
    tip_weight_range: tuple[float, float] = (125.0, 8000.0)  # px/m

    def __post_init__(self):
        for name in ("settle_periods", "stall_periods"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        lo, hi = self.tip_weight_range
        positive = (self.stall_du, self.bar_shape_px, self.bar_tip_m, self.balance_exponent)
        if not (all(v > 0 for v in positive) and 0 < lo <= hi):
            raise ValueError(
                "stall_du, bar_shape_px, bar_tip_m, balance_exponent must be > 0 and tip_weight_range an "
                f"increasing pair > 0, got {positive}, {self.tip_weight_range}"
            )
        if not 0.0 <= self.tip_deadband_m < self.bar_tip_m:
            raise ValueError(f"tip_deadband_m must be in [0, bar_tip_m = {self.bar_tip_m}), got {self.tip_deadband_m}")
        if not (0 < self.shape_px <= self.release_shape_px and 0 < self.tip_m <= self.release_tip_m):
            raise ValueError(
                "the hold bands must be positive and inside the release bands, got "
                f"shape {self.shape_px} / {self.release_shape_px} px, tip {self.tip_m} / {self.release_tip_m} m"
            )


def reference_is_static(obs: ControllerInput) -> bool:
    """True when the observation has a reference and both reference rates are zero (or absent)."""
    if obs.get("shape_ref") is None and obs.get("tip_ref") is None:
        return False
    for key, dim in (("shape_ref_rate", SHAPE_DIM), ("tip_ref_rate", TIP_DIM)):
        rate = input_array(obs, key, dim, np.zeros(dim))
        if np.any(rate != 0.0):
            return False
    return True


def measured_errors(obs: ControllerInput, use_shape: bool = True, use_tip: bool = True) -> tuple[float, float]:
    """(largest control-point error of either view px, tip error m); 0 for a term that is absent
    (its reference or measurement) or not used."""
    shape_err = tip_err = 0.0
    shape, ref = input_array(obs, "shape", SHAPE_DIM), input_array(obs, "shape_ref", SHAPE_DIM)
    if use_shape and shape is not None and ref is not None:
        shape_err = float(np.linalg.norm(bezier.split_shape_vector(shape - ref), axis=-1).max())
    tip, tip_ref = input_array(obs, "tip", TIP_DIM), input_array(obs, "tip_ref", TIP_DIM)
    if use_tip and tip is not None and tip_ref is not None:
        tip_err = float(np.linalg.norm(tip - tip_ref))
    return shape_err, tip_err


def tip_in_deadband(obs: ControllerInput, config: HoldConfig) -> bool:
    """True when a tip-only law should command no tip correction this period (module docstring,
    "Tip dead-band"): the reference is static and the measured tip error below `config.tip_deadband_m`."""
    if not (config.enabled and config.tip_deadband_m > 0 and reference_is_static(obs)):
        return False
    if input_array(obs, "tip", TIP_DIM) is None:  # measured_errors reads an absent tip as 0 m
        return False
    return measured_errors(obs, use_shape=False)[1] < config.tip_deadband_m


def shape_is_stale(obs: ControllerInput) -> bool:
    """True when some view's shape is a held (stale) encoding this period (`shape_held`)."""
    held = obs.get("shape_held")
    return held is not None and bool(np.any(held))


def both_terms(obs: ControllerInput) -> bool:
    """True when the shape and the tip are both measured and both have a reference."""
    keys = (("shape", SHAPE_DIM), ("shape_ref", SHAPE_DIM), ("tip", TIP_DIM), ("tip_ref", TIP_DIM))
    return all(input_array(obs, key, dim) is not None for key, dim in keys)


class InPositionHold:
    """The hold's state over an episode: `update(obs, allowed)` says whether to hold this period.
    `use_shape`, `use_tip`: the terms the law controls (`HybridConfig`); only those are checked."""

    def __init__(self, config: HoldConfig = HoldConfig(), use_shape: bool = True, use_tip: bool = True):
        self.config = config
        self.terms = (use_shape, use_tip)
        self.reset()

    def reset(self) -> None:
        self._errors: deque[tuple[float, float]] = deque(maxlen=self.config.settle_periods)
        self.holding = False
        self._first = True  # the next update is the first since the reference became static

    def update(self, obs: ControllerInput, allowed: bool = True) -> bool:
        """Record this period's measured errors; True to hold the command. `allowed=False` (a moving
        scene, a moving reference) releases the hold and forgets the window."""
        c = self.config
        if not (c.enabled and allowed and reference_is_static(obs)):
            self.reset()
            return False
        shape_err, tip_err = measured_errors(obs, *self.terms)
        self._errors.append((shape_err, tip_err))
        e = np.asarray(self._errors)
        first, self._first = self._first, False
        if first and shape_err <= c.release_shape_px and tip_err <= c.release_tip_m:
            self.holding = True  # it starts at its reference: in position already
        elif self.holding:
            mean_shape, mean_tip = e.mean(axis=0)
            self.holding = bool(mean_shape <= c.release_shape_px and mean_tip <= c.release_tip_m)
            if not self.holding:
                self._errors.clear()
        else:
            full = len(self._errors) == c.settle_periods
            self.holding = bool(full and (e[:, 0] <= c.shape_px).all() and (e[:, 1] <= c.tip_m).all())
        return self.holding


class StallBalance:
    """The stall balance's state over an episode (module docstring): `tip_weight(obs, ...)` before
    the law runs, `note(obs, du, ...)` after the command is chosen. `applies=False` (a law that is
    not the stacked one, or that leaves a term out) keeps the default weight."""

    def __init__(self, config: HoldConfig, default_tip_weight_px_per_m: float, applies: bool = True):
        self.config = config
        self.default = float(default_tip_weight_px_per_m)
        self.applies = applies
        self.reset()

    def _on(self, obs: ControllerInput, allowed: bool) -> bool:
        c = self.config
        return c.enabled and c.balance and self.applies and allowed and reference_is_static(obs) and both_terms(obs)

    def reset(self) -> None:
        self.weight = self.default
        self.active = False
        self._stalled = 0

    def tip_weight(self, obs: ControllerInput, allowed: bool, holding: bool) -> float:
        """This period's weight of the tip rows, px/m (the default unless the law has stalled)."""
        c = self.config
        if not self._on(obs, allowed) or holding:
            self.reset()
        elif self.active:
            shape_err, tip_err = measured_errors(obs)
            ratio = max(tip_err / c.bar_tip_m, 1e-3) / max(shape_err / c.bar_shape_px, 1e-3)
            self.weight = float(np.clip(self.weight * ratio**c.balance_exponent, *c.tip_weight_range))
        return self.weight

    def note(self, obs: ControllerInput, du: np.ndarray, law_sent: bool, allowed: bool) -> None:
        """Count the period as stalled: the law's command (`law_sent`) moved less than `stall_du`
        with the measured errors outside the release band; activate after `stall_periods`."""
        c = self.config
        shape_err, tip_err = measured_errors(obs)
        outside = shape_err > c.release_shape_px or tip_err > c.release_tip_m
        if self._on(obs, allowed) and outside and law_sent and float(np.abs(du).max()) < c.stall_du:
            self._stalled += 1
        elif not self.active:
            self._stalled = 0
        if self._stalled >= c.stall_periods:
            self.active = True
