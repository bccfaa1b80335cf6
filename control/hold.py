"""In-position hold for node_mpc: once a static reference is reached, stop commanding.

Near its reference the learned-Jacobian law keeps acting on measurement noise (tracker ~0.35 mm,
encoder ~0.3 px), and where the models' Jacobian is wrong enough that loop is unstable along some
command direction: the robot walks off a reference it has reached (docs/decisions.md §10e). A servo's
in-position band removes both: after `settle_periods` consecutive periods with the measured errors
inside the hold band (largest control-point error of either view ≤ `shape_px`, tip ≤ `tip_m`), the
command is held, provided the robot has arrived there: some earlier period of the episode was outside
the release band (a task that starts at its reference, as self-motion does, is left to the law); it is
released when the mean measured error over the last `settle_periods`
periods leaves the release band (`release_shape_px`, `release_tip_m`), and the law resumes.

Only for static references (zero reference rates) and a static scene: the caller disengages it while
the obstacle moves. A term whose reference or measurement is absent is not checked.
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

    def __post_init__(self):
        if isinstance(self.settle_periods, bool) or not isinstance(self.settle_periods, int) or self.settle_periods < 1:
            raise ValueError(f"settle_periods must be an integer >= 1, got {self.settle_periods!r}")
        if not (0 < self.shape_px <= self.release_shape_px and 0 < self.tip_m <= self.release_tip_m):
            raise ValueError(
                "the hold bands must be positive and inside the release bands, got "
                f"shape {self.shape_px} / {self.release_shape_px} px, tip {self.tip_m} / {self.release_tip_m} m"
            )


def static_reference(obs: ControllerInput) -> bool:
    """True when the observation has a reference and both reference rates are zero (or absent)."""
    if obs.get("shape_ref") is None and obs.get("tip_ref") is None:
        return False
    for key, dim in (("shape_ref_rate", SHAPE_DIM), ("tip_ref_rate", TIP_DIM)):
        rate = input_array(obs, key, dim, np.zeros(dim))
        if np.any(rate != 0.0):
            return False
    return True


def measured_errors(obs: ControllerInput) -> tuple[float, float]:
    """(largest control-point error of either view px, tip error m); 0 for a term that is absent."""
    shape_err = tip_err = 0.0
    shape, ref = input_array(obs, "shape", SHAPE_DIM), input_array(obs, "shape_ref", SHAPE_DIM)
    if shape is not None and ref is not None:
        shape_err = float(np.linalg.norm(bezier.split_shape_vector(shape - ref), axis=-1).max())
    tip, tip_ref = input_array(obs, "tip", TIP_DIM), input_array(obs, "tip_ref", TIP_DIM)
    if tip is not None and tip_ref is not None:
        tip_err = float(np.linalg.norm(tip - tip_ref))
    return shape_err, tip_err


class InPositionHold:
    """The hold's state over an episode: `update(obs, allowed)` says whether to hold this period."""

    def __init__(self, config: HoldConfig = HoldConfig()):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self._errors: deque[tuple[float, float]] = deque(maxlen=self.config.settle_periods)
        self._away = False  # some period of the episode was outside the release band
        self.holding = False

    def update(self, obs: ControllerInput, allowed: bool = True) -> bool:
        """Record this period's measured errors; True to hold the command. `allowed=False` (a moving
        scene, a moving reference) releases the hold and forgets the window."""
        c = self.config
        if not (c.enabled and allowed and static_reference(obs)):
            self.reset()
            return False
        shape_err, tip_err = measured_errors(obs)
        self._away = self._away or shape_err > c.release_shape_px or tip_err > c.release_tip_m
        self._errors.append((shape_err, tip_err))
        e = np.asarray(self._errors)
        if self.holding:
            mean_shape, mean_tip = e.mean(axis=0)
            self.holding = bool(mean_shape <= c.release_shape_px and mean_tip <= c.release_tip_m)
            if not self.holding:
                self._errors.clear()
        else:
            full = self._away and len(self._errors) == c.settle_periods
            self.holding = bool(full and (e[:, 0] <= c.shape_px).all() and (e[:, 1] <= c.tip_m).all())
        return self.holding
