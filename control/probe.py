"""node_mpc at a static reference: where the law stalls outside the bars, probe the robot's response.

Where the learned Jacobians are wrong (e.g. at the edge of the exploration data), the hybrid law's
fixed point lies where the *learned* J maps the error to no command change, outside the bars,
while the simulator's Jacobian in the same law converges (docs/decisions.md §10f). Once the law
has stalled (control/hold.py `StallBalance.active`: `HoldConfig.stall_periods` periods in which the
law's own command moved less than `stall_du` with the errors outside the release band), the caller
starts a probe of the robot at its present command u0 (`StallProbe.start`). For each input j in
turn, u0 + δ_j e_j is held `settle_periods` periods, and the change of the measured y = [shape;
tip] (27,) over them, divided by δ_j, is column j of a measured Jacobian; then u0 is held again
`settle_periods` periods. δ_j = −`probe_du` · sign(u0_j) (toward the middle of the command range;
+`probe_du` at 0). A probe takes 2 · 6 · `settle_periods` periods (24 by default, 1.2 s). A robot
that has not settled within `settle_periods` reads less than its full response, and the part of one
input's return still under way enters the next input's column. A column whose measurement is
missing or stale (a view's encoding held, `shape_held`) keeps the learned one.

A second trigger (`unsettled_periods`): a law that hunts near its reference instead of stalling
(its command keeps moving, so the stall detector never fires, and the hold never engages) is
probed too, once its own command has been sent `unsettled_periods` consecutive periods with the
measured errors near the static reference (largest control-point error ≤ `unsettled_shape_px`,
tip ≤ `unsettled_tip_m`); a period of the planner, the hold or a probe, or one farther off,
restarts the count (`note`).

A third trigger (`after_failed_detour`): around a static obstacle, node_mpc's detour search
(control/detour.py) found no path predicted clear that ends closer to the reference. There the
planner holds far from its reference, often with a segment at its command bound, where the learned
Jacobians are least trustworthy; the probe's correction then enters the law, the planner's
structured candidates and the next search's goal command, but only within `local_radius_u` of the
command it was measured at: the way out leads far from that pose, where a correction measured
there made the law near the reference worse. The caller consumes the trigger when the probe
starts.

When it ends, C = J_measured − J_learned(u0) corrects the learned Jacobians for the rest of the
static phase (`corrected`): J(u) = J_learned(u) + C, the measured response at u0 and the model's
variation around it. At most `max_probes` probes per static phase. A new reference, a reference
that moves, or a scene that moves (the caller's `allowed`) forgets the correction and the count.

The caller checks that the probe commands are predicted clear of the obstacle before it starts one
(control/mpc.py); this module keeps the probe's state only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM, ControllerInput, input_array
from continuum_bench.control.hold import measured_errors, reference_is_static, shape_is_stale

MEASURED_DIM = SHAPE_DIM + TIP_DIM  # y = [shape (24,) px; tip (3,) m]


@dataclass(frozen=True, kw_only=True)
class ProbeConfig:
    """The stall probe (module docstring); `enabled=False` never probes. Its first trigger is the
    stall balance's stall detector, which `HoldConfig(enabled=False)` or `HoldConfig(balance=False)`
    turns off; the second (`unsettled_periods`) is its own."""

    enabled: bool = True
    probe_du: float = 0.05  # |δ_j|, command units
    settle_periods: int = 2  # periods each probe command (and the return to u0) is held
    max_probes: int = 2  # per static phase
    # a second trigger, for a law that hunts near its reference instead of stalling (module docstring)
    unsettled_periods: int | None = 40  # consecutive law periods near the reference without the hold; None: off
    unsettled_shape_px: float = 6.0  # "near": largest control-point error at most this ...
    unsettled_tip_m: float = 4.5e-3  # ... and tip error at most this
    # a third trigger: node_mpc's detour search around a static obstacle found no path (control/detour.py);
    # its correction applies only within `local_radius_u` (largest input difference) of where it was measured
    after_failed_detour: bool = True
    local_radius_u: float = 0.5

    def __post_init__(self):
        if not 0 < self.probe_du <= 0.5:
            raise ValueError(f"probe_du must be in (0, 0.5], got {self.probe_du}")
        for name in ("settle_periods", "max_probes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        v = self.unsettled_periods
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise ValueError(f"unsettled_periods must be an integer >= 1 or None, got {v!r}")
        if not self.local_radius_u > 0:
            raise ValueError(f"local_radius_u must be > 0, got {self.local_radius_u}")
        if not (self.unsettled_shape_px > 0 and self.unsettled_tip_m > 0):
            raise ValueError(
                "unsettled_shape_px and unsettled_tip_m must be > 0, got "
                f"{self.unsettled_shape_px}, {self.unsettled_tip_m}"
            )


def measured_vector(obs: ControllerInput) -> np.ndarray | None:
    """y = [shape px; tip m] (27,), or None without a shape or a tip measurement."""
    shape, tip = input_array(obs, "shape", SHAPE_DIM), input_array(obs, "tip", TIP_DIM)
    if shape is None or tip is None:
        return None
    return np.concatenate([shape, tip])


class StallProbe:
    """The probe's state over an episode (module docstring)."""

    def __init__(self, config: ProbeConfig = ProbeConfig()):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.correction: np.ndarray | None = None  # C (27, 6): px and m per command unit
        self.correction_u0: np.ndarray | None = None  # (6,) where C was measured
        self.local = False  # C applies near correction_u0 only (a probe after a failed detour search)
        self._starting_local = False  # the running probe's correction will be local
        self.count = 0  # probes started in this static phase
        self._reference: np.ndarray | None = None  # the static phase's reference
        self._u0: np.ndarray | None = None  # the command probed around; None: not probing
        self._k = 0  # periods into the probe
        self._y0: np.ndarray | None = None  # y before the present input's probe
        self._measured = np.zeros((MEASURED_DIM, N_INPUTS))
        self._valid = np.zeros(N_INPUTS, dtype=bool)  # the columns measured from fresh encodings
        self._unsettled = 0  # consecutive periods the law ran near the reference without the hold

    @property
    def probing(self) -> bool:
        return self._u0 is not None

    def deltas(self, u0: np.ndarray) -> np.ndarray:
        """δ (6,): the probe step of each input (toward the middle of the range)."""
        return np.where(np.asarray(u0) > 0, -self.config.probe_du, self.config.probe_du)

    def plans(self, u0: np.ndarray, horizon: int) -> np.ndarray:
        """(6, horizon, 6): each probe command held over the horizon (for the caller's clearance check)."""
        commands = np.asarray(u0, dtype=np.float64)[None] + np.diag(self.deltas(u0))
        return np.repeat(commands[:, None, :], horizon, axis=1)

    def track(self, obs: ControllerInput, allowed: bool) -> bool:
        """Forget the correction and the count where the static phase ended: a moving or new
        reference, or `allowed=False` (a moving scene). True when a new static phase starts this
        period (the caller restarts its stall detector then)."""
        refs = [
            x for x in (input_array(obs, "shape_ref", SHAPE_DIM), input_array(obs, "tip_ref", TIP_DIM)) if x is not None
        ]
        if not (self.config.enabled and allowed and refs and reference_is_static(obs)):
            self.reset()
            return False
        key = np.concatenate(refs)
        if self._reference is None or not np.array_equal(key, self._reference):
            self.reset()
            self._reference = key
            return True
        return False

    def note(self, obs: ControllerInput, law_sent: bool) -> None:
        """Count the periods in which the law's own command was sent (`law_sent`: not the planner's,
        the hold's or a probe's) with the measured errors near a static reference
        (`unsettled_shape_px`, `unsettled_tip_m`); any other period restarts the count."""
        c = self.config
        if c.unsettled_periods is None or self.probing:
            return
        shape_err, tip_err = measured_errors(obs)
        near = shape_err <= c.unsettled_shape_px and tip_err <= c.unsettled_tip_m
        self._unsettled = self._unsettled + 1 if (law_sent and near and reference_is_static(obs)) else 0

    @property
    def unsettled(self) -> bool:
        """True once the law has run `unsettled_periods` periods near its reference without settling."""
        n = self.config.unsettled_periods
        return n is not None and self._unsettled >= n

    def can_start(self, obs: ControllerInput) -> bool:
        """True when a probe may start now: enabled, probes left, shape and tip measured."""
        c = self.config
        return c.enabled and not self.probing and self.count < c.max_probes and measured_vector(obs) is not None

    def start(self, u0: np.ndarray, local: bool = False) -> None:
        """Begin a probe around the command u0 (6,); `step` gives its commands. `local`: its
        correction will apply within `local_radius_u` of u0 only (module docstring)."""
        self._u0 = np.asarray(u0, dtype=np.float64).copy()
        self._starting_local = bool(local)
        self._k = 0
        self._measured = np.zeros((MEASURED_DIM, N_INPUTS))
        self._valid = np.zeros(N_INPUTS, dtype=bool)
        self._unsettled = 0
        self.count += 1

    def step(self, obs: ControllerInput) -> np.ndarray | None:
        """This period's probe command (6,), or None when the probe has just ended; then
        `finish(j_learned)` must be called with the learned Jacobian (27, 6) at the present obs."""
        s = self.config.settle_periods
        y = measured_vector(obs)
        j, phase = divmod(self._k, 2 * s)
        if j >= N_INPUTS:
            return None
        delta = self.deltas(self._u0)[j]
        fresh = y is not None and not shape_is_stale(obs)
        if phase == 0:
            self._y0 = y if fresh else None
        if phase == s and fresh and self._y0 is not None:
            self._measured[:, j] = (y - self._y0) / delta
            self._valid[j] = True
        self._k += 1
        command = self._u0.copy()
        if phase < s:
            command[j] += delta
        return command

    def finish(self, j_learned: np.ndarray) -> None:
        """End the probe: C = J_measured − J_learned(u0) (27, 6), zero in the columns whose
        measurement was missing or stale (a view's encoding held, `shape_held`)."""
        self.correction = np.where(self._valid[None], self._measured - np.asarray(j_learned, dtype=np.float64), 0.0)
        self.correction_u0, self.local = self._u0, self._starting_local
        self._u0 = None

    def corrected(self, js: np.ndarray, jp: np.ndarray, u: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(J_s + C_s (24, 6) px, J_p + C_p (3, 6) m per command unit) for the Jacobians at the
        command u (6,), or the inputs unchanged without a correction, or where a local correction
        was measured more than `local_radius_u` from u (u None: everywhere)."""
        if self.correction is None:
            return js, jp
        if (
            self.local
            and u is not None
            and np.abs(np.asarray(u) - self.correction_u0).max() > self.config.local_radius_u
        ):
            return js, jp
        return js + self.correction[:SHAPE_DIM], jp + self.correction[SHAPE_DIM:]
