"""Sampling-based model-predictive geometry-aware control on the learned self-models (`node_mpc`).

Every control period, K command sequences U = (u_0 … u_{H−1}) over H periods are rolled out
through the shape and tip NODE ensembles in one batched RK4 solve (`PairSolver.rollout`), each
ensemble member integrating its own trajectory, and scored:

    J(U) = Σ_k [ w_s ρ(ē_s,k / σ_s) + w_p ρ(‖x̂_p,k − x_p^d(t_k)‖ / σ_p) + B(s_k) ]
           + w_Δ Σ_k ‖Δu_k‖² + w_ΔΔ Σ_k ‖Δu_k − Δu_{k−1}‖² [+ A(s)],   ρ(x) = √(1 + x²) − 1

- The rollouts take `rollout_rk4_steps` RK4 steps per period (1), where the models were trained
  with and the hybrid law's Jacobians use 2: half the planning step's time, predictions within
  about 2 % of the predicted change (docs/decisions.md §5).
- Predictions in "delta" form (`prediction`): the measured state plus the plan's predicted change
  against holding the current command, x̃_k(U) = x + x̂_k(U) − x̂_k(hold). The models' absolute
  one-period predictions carry a bias of the order of their held-out error (mm for the tip) that
  an optimizer would exploit; their differences are what the Jacobian-based law relies on too.
- ē_s,k: root-mean-square control-point error (px) of the ensemble-mean predicted shape against the
  reference, which is extrapolated with its rate, x^d(t_k) = x^d + (k + 1) Δt ẋ^d. The pseudo-Huber
  ρ grows linearly far from the reference, so a distant goal cannot outweigh safety.
- s_k and B (control/clearance.py): the pessimistic clearance between the predicted robot and the
  obstacle, in the images (px, one clear view proves no contact) or in 3D (mm, below); the barrier
  grows inside `clearance_margin_px` and refuses plans predicted closer than `hard_margin_px`.
- Static obstacle with calibrated cameras (`static_clearance="epipolar"`): s_k is
  `clearance.epipolar_clearance` (mm): the larger of the image bound and the 3D distance of each
  predicted curve matched to itself by epipolar geometry, with `static_margin_mm` and
  `static_hard_mm`; the obstacle triangulated from its last unoccluded sightings. Where a view has
  seen it only partly hidden by the robot (`partial_sightings`), its least hidden sighting stands
  in: the obstacle's size is the other view's, and its radius grows by the farthest the visible
  part's centroid can lie from the centre (`obstacle_track.centroid_bias_px`, over the image
  scale); without this such an instance had no 3D scene and no detour (docs/decisions.md §10q). Two overlapping
  views do not mean contact, and the obstacle witnesses pass where both views overlap. While a
  view's encoding is held (`shape_held`: the shape is stale there) only the image bound counts.
  The approach is rate-limited (A(s), for the image clearance too): inside the margin a plan may
  close at most `approach_rate` of its clearance above the hard margin per period (a discrete-time
  control-barrier condition, penalized with `approach_weight`: `clearance.approach_penalty`).
  Step error: the models under-predict a large step's motion near the obstacle (measured in
  docs/decisions.md §10m), so every plan's first-step clearance is lowered by `step_error_mm` per
  unit of its largest command change before the barrier, the approach rate and the hard margin
  judge it (and before the check that sends the hybrid law as it is): a robust form of the
  condition, for the one step that is sent before the next measurement.
  Three dead-end remedies: while the planner has held the command (largest change under `stuck_du`)
  with the shape more than `stuck_shape_px` off, the soft margin relaxes linearly to
  `stuck_margin_mm` over `stuck_relax_periods`; from `ramp_stuck_periods` such periods on, the tip
  term's weight is `stuck_tip_factor` times its own (0: the shape alone, which fixes the pose and
  so the tip; where the tip is on its reference in another pose, every plan that changes the pose
  moves the tip away first and holding would stay cheapest); and after `DetourConfig.stuck_periods`
  such periods a command-space detour is searched on the models and followed while it stays
  predicted clear (control/detour.py).
- Moving obstacle: its image centre is extrapolated with the velocity of its last two observations.
  Once it has moved (its unoccluded image centre 2 px from its reference; control/obstacle_track.py,
  latched for the episode) and the cameras are calibrated (`camera_matrices` in the input, the
  simulator's), two things change (`clearance_space="3d"`, `body_step_cap`):
  * the clearance is measured in 3D (the predicted curves and the obstacle triangulated), less
    `robot_radius_m`, with `clearance_margin_mm` and `hard_margin_mm`: two overlapping views do not
    mean contact (docs/decisions.md §10a), and a 20 mm margin starts the body moving early and slowly;
    the obstacle is extrapolated with the least-squares slope of its triangulated centres over the
    last `velocity_periods` periods (a triangulation jump of 1 mm in one period, extrapolated over
    the horizon, would otherwise move the predicted obstacle by 10 mm); and the obstacle of each
    step is the capsule its extrapolated centre sweeps over the next `sweep_periods` periods, so
    that a body in the obstacle's path is judged by where the obstacle is going and gives way to
    the side, not ahead of it along its path until it is cornered (docs/decisions.md §10n);
  * the command sent (`moving_body="descent"`, control/null_space.py) is the tip law's step on a
    tip Jacobian corrected online from the measured response (Broyden), plus a body step in that
    Jacobian's null space down the predicted cost (central differences of ramped plans, with the
    last direction's memory), at most `body_step_cap` per period and shorter where the tip is off
    its reference (`NullSpaceConfig.tip_headroom_m`); the MPPI below is not run. The
    hybrid law is not sent even when predicted clear: its shape term would pull the body back at
    the rate limit. The tip is held by feedback every period, as the paper's self-motion task
    intends. (`moving_body="plan"`: the best MPPI plan's first step projected onto the null space
    and capped, the tip law's step added.)

Candidates (control/mpc_candidates.py), feasible by construction (|Δu| ≤ `max_du_per_step`, |u| ≤
1): the hybrid law's plan, the held command, the warm start, the `detour_candidates`, the
`staged_candidates`, in the periods the planner is stuck (`_stuck` ≥ `ramp_stuck_periods`; after its
first step it lives on as WARM) the ramp (`ramp_rate` per period straight to the law's Gauss-Newton
goal u + u̇/λ_s, then held), and MPPI random plans (`noise_std`, `null_space_fraction`) around the
mean plan. After each of `iterations` rounds the mean plan becomes the exp(−(J − J_min)/λ)-weighted
mean of the plans without a predicted contact (λ = `temperature` × their median cost spread). The
command sent is the first step of the lowest-cost plan. Far from the obstacle (HYBRID's predicted
s_k ≥ m over the whole horizon), and whenever no obstacle has been seen, the hybrid law's command is
sent as it is (`hybrid_when_clear`): node_mpc equals the paper's law (control/hybrid.py) wherever
the obstacle does not matter, but for the hold, the stall probe and the stall balance at a static
reference (below). Whatever path computed it (planner, detour, descent, probe, hold), the command
sent passes one last guard (`mpc_candidates.rate_limited`): at most `max_du_per_step` from the held
command on every axis, within [−1, 1].
The check rolls out HYBRID and HOLD alone, or, while the last period planned, is read from the
batch's HYBRID row (one solve instead of two; the random plans drawn for it are given back, so the
results do not depend on which).

At a static reference in a static scene, once reached, the command is held (`HoldConfig`,
control/hold.py: an in-position band below the bars), before anything above is computed; where
the law stalls outside the bars there, the robot's response is first probed input by input and the
learned Jacobians corrected by what was measured (`ProbeConfig`, control/probe.py: with the probe
commands predicted clear of the margin, at most twice per static phase; also where the law hunts
near its reference without settling), and then its tip weight is
rebalanced against the shape's by their distances to the bars (control/hold.py "Stall balance").

Readings taken: the obstacle's image radius comes from the encoder (`obstacle_radius_px`); a view
where the obstacle was never seen counts as clear; a view where it was seen and is now hidden keeps
its last position (as in control/obstacle.py). Why each of these choices, with measurements:
docs/decisions.md.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from continuum_bench.contracts import N_INPUTS, N_VIEWS, SHAPE_DIM, TIP_DIM, ControllerInput, input_array
from continuum_bench.control import clearance, detour, mpc_candidates, null_space
from continuum_bench.control.clearance import CONTACT_COST
from continuum_bench.control.hold import HoldConfig, InPositionHold, StallBalance, measured_errors, shape_is_stale
from continuum_bench.control.hybrid import HybridConfig, HybridController
from continuum_bench.control.jacobians import damped_pinv
from continuum_bench.control.mpc_candidates import HOLD, HYBRID, SEGMENT_SUBSETS
from continuum_bench.control.obstacle import curve_weights
from continuum_bench.control.obstacle_track import ObstacleTrack, centroid_bias_px
from continuum_bench.control.probe import ProbeConfig, StallProbe
from continuum_bench.envs import bezier
from continuum_bench.envs.reconstruction import image_scale_px_per_m, triangulate
from continuum_bench.selfmodel.node import SelfModels

PREDICTIONS = ("delta", "absolute")  # MpcConfig.prediction: see the module docstring
CLEARANCE_SPACES = ("image", "3d")  # MpcConfig.clearance_space: see the module docstring
STATIC_CLEARANCES = ("epipolar", "image")  # MpcConfig.static_clearance: see the module docstring
MOVING_BODIES = ("descent", "plan")  # MpcConfig.moving_body: see the module docstring
PROGRESS_PX = 1.0  # the shape error's best must fall this much for a planning period to count as progress


@dataclass(frozen=True, kw_only=True)
class MpcConfig:
    """Gains and budget of the predictive controller (see the module docstring for the cost)."""

    horizon: int = 10  # H control periods
    rollout_rk4_steps: int | None = 1  # RK4 steps per period in the plans' rollouts; None: the models' own (2)
    samples: int = 32  # K sequences per iteration (21 fixed candidates, 22 with the ramp; the rest random)
    iterations: int = 1
    noise_std: float = 0.07  # std of the per-period command-change perturbation
    temperature: float = 0.1  # MPPI λ as a fraction of the samples' cost spread
    shape_weight: float = 1.0
    shape_weight_near_obstacle: float = 1.0  # w_s while the obstacle matters (docs/decisions.md §10a)
    shape_scale_px: float = 2.0  # σ_s
    tip_weight: float = 10.0
    tip_scale_m: float = 2e-3  # σ_p
    du_weight: float = 0.5  # w_Δ per unit command change squared
    ddu_weight: float = 20.0  # w_ΔΔ on changes of the command change (against chatter), incl. the last one sent
    barrier_weight: float = 200.0  # w_B
    clearance_margin_px: float = 6.0  # m: the barrier starts this far from contact (px in the image)
    hard_margin_px: float = 2.0  # plans predicted closer than this are refused (covers the prediction error)
    risk_std: float = 1.0  # κ of mean − κ std
    robot_half_width_px: float = 2.5
    curve_points: int = 30  # points on the discretized predicted curve (both views)
    # largest command change per period (as HybridConfig.max_du_per_step), inside the simulated servos' own
    # rate limit (350 °/s over ±60°: 0.29 per 0.05 s period)
    max_du_per_step: float = 0.15
    hybrid_when_clear: bool = True
    detour_candidates: bool = True  # 2m ramp candidates besides the random samples (mpc_candidates.detours)
    staged_candidates: bool = True  # the hybrid law on one or two segments only (mpc_candidates.staged)
    ramp_rate: float | None = 0.03  # the ramp to the law's goal per period (mpc_candidates.ramp); None: no ramp
    ramp_stuck_periods: int = 3  # ... offered in the periods the planner has been stuck at least this long
    null_space_fraction: float = 0.9  # perturbations that move the body but not (to first order) the tip
    prediction: str = "delta"  # "delta": measured state + the plan's predicted change against holding u
    # a moving obstacle (module docstring, "Moving obstacle")
    clearance_space: str = "3d"  # "3d": triangulated clearance where the cameras are calibrated; "image": never
    clearance_margin_mm: float = 20.0  # m of the barrier in 3D, mm between the surfaces
    hard_margin_mm: float = 7.0  # plans predicted closer in 3D are refused (covers the reconstruction error)
    robot_radius_m: float = 0.009  # the spacer disks' radius (assets/robot.xml)
    sweep_periods: int = 30  # each step's obstacle: the capsule its centre sweeps over this many more periods
    velocity_periods: int = 4  # the 3D velocity: least-squares slope over this many periods (1: the last two centres)
    reconstruction_points: int = 6  # view-1 samples per Bézier segment of the triangulated curves
    # a static obstacle with calibrated cameras (module docstring, "Static obstacle")
    static_clearance: str = "epipolar"  # "epipolar": the image bound or the curves' own epipolar 3D bound; "image"
    static_margin_mm: float = 15.0  # m of the barrier, mm between the surfaces
    static_hard_mm: float = 3.0  # plans predicted closer are refused
    # static obstacle: a plan's first-step clearance is lowered by this many mm per unit of its largest
    # command change (the models' one-period error on large steps; module docstring, "Step error"); 0: off
    step_error_mm: float = 40.0
    partial_sightings: bool = True  # a view that has seen the static obstacle only partly hidden: 3D all the same
    approach_rate: float | None = 0.3  # γ: share of its clearance above the hard margin a plan may close per period
    approach_weight: float = 100.0  # per (mm or px)² of faster approach (clearance.approach_penalty)
    stuck_relax_periods: int = 20  # stuck (no command motion, shape off): margin relaxes over this many periods
    stuck_margin_mm: float = 6.0  # ... down to this
    stuck_du: float = 0.01  # a period counts as stuck below this largest command change
    stuck_shape_px: float = 3.0  # ... while the shape error (largest control-point error) is above this
    stuck_tip_factor: float = 0.0  # static obstacle, stuck ≥ ramp_stuck_periods: the tip term's weight × this
    body_step_cap: float | None = 0.05  # the tip-null-space body step's cap per period; None: the rate limit
    moving_body: str = "descent"  # moving obstacle: "descent" (control/null_space.py) or "plan" (module docstring)
    seed: int = 0

    def __post_init__(self):
        ints = {k: getattr(self, k) for k in ("horizon", "samples", "iterations", "curve_points", "velocity_periods")}
        if any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in ints.values()):
            raise ValueError(
                f"horizon, samples, iterations, curve_points and velocity_periods must be integers >= 1, got {ints}"
            )
        n = self.rollout_rk4_steps
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"rollout_rk4_steps must be an integer >= 1 or None, got {n!r}")
        for name in ("ramp_stuck_periods", "sweep_periods"):
            r = getattr(self, name)
            if isinstance(r, bool) or not isinstance(r, int) or r < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {r!r}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        if self.static_clearance not in STATIC_CLEARANCES:
            raise ValueError(f"static_clearance must be one of {STATIC_CLEARANCES}, got {self.static_clearance!r}")
        if self.moving_body not in MOVING_BODIES:
            raise ValueError(f"moving_body must be one of {MOVING_BODIES}, got {self.moving_body!r}")
        if self.clearance_space not in CLEARANCE_SPACES:
            raise ValueError(f"clearance_space must be one of {CLEARANCE_SPACES}, got {self.clearance_space!r}")
        fixed = 3 + (2 * N_INPUTS if self.detour_candidates else 0)
        fixed += len(SEGMENT_SUBSETS) if self.staged_candidates else 0
        fixed += 1 if self.ramp_rate is not None else 0
        if self.samples <= fixed:
            raise ValueError(
                f"samples must exceed the fixed candidates (3, 12 detours, 6 staged, 1 ramp: {fixed} here) "
                "by at least one"
            )
        if self.ramp_rate is not None and not 0 < self.ramp_rate <= self.max_du_per_step:
            raise ValueError(f"ramp_rate must be in (0, max_du_per_step] or None, got {self.ramp_rate}")
        positive = ("shape_scale_px", "tip_scale_m", "clearance_margin_px", "max_du_per_step", "temperature")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.approach_rate is not None and not 0 < self.approach_rate <= 1:
            raise ValueError(f"approach_rate must be in (0, 1] or None, got {self.approach_rate}")
        for name in (
            "approach_weight",
            "step_error_mm",
            "noise_std",
            "shape_weight",
            "shape_weight_near_obstacle",
            "tip_weight",
            "stuck_tip_factor",
            "ddu_weight",
            "du_weight",
            "barrier_weight",
            "risk_std",
            "robot_half_width_px",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def _pseudo_huber(x: np.ndarray) -> np.ndarray:
    """√(1 + x²) − 1: x²/2 near the reference, |x| far from it (so a far reference cannot outweigh safety)."""
    return np.sqrt(1.0 + x * x) - 1.0


class PredictiveController(HybridController):
    """node_mpc: MPPI over the learned shape and tip ensembles with a two-view clearance barrier."""

    name = "node_mpc"

    def __init__(
        self,
        models: SelfModels,
        base_px: np.ndarray,
        config: HybridConfig = HybridConfig(),
        mpc: MpcConfig = MpcConfig(),
        control_dt_s: float | None = None,
        detours: detour.DetourConfig = detour.DetourConfig(),
        null_space_config: null_space.NullSpaceConfig = null_space.NullSpaceConfig(),
        hold: HoldConfig = HoldConfig(),
        probe: ProbeConfig = ProbeConfig(),
    ):
        super().__init__(models, config, control_dt_s)
        if models is not None and models.pair() is None:
            raise ValueError("node_mpc needs shape and tip self-models of the same architecture (PairSolver)")
        self.base_px = np.asarray(base_px, dtype=np.float64).reshape(N_VIEWS, 2)
        self.mpc = mpc
        self.detours = detours
        self.null_space = null_space_config
        self._tip_jacobian = null_space.TipJacobianCorrection(null_space_config)
        self._reversal = null_space.ReversalGate(null_space_config.min_reversal)  # (control/null_space.py)
        self._chatter = null_space.ChatterGuard(null_space_config.max_reversal_run)
        self._weights = curve_weights(mpc.curve_points)  # (P, 7)
        self._track = ObstacleTrack()  # the obstacle's image centre, velocity, radius and motion latch
        self._hold = InPositionHold(hold, config.use_shape, config.use_tip)  # at a static reference (control/hold.py)
        stacked_both = config.combine == "stacked" and config.use_shape and config.use_tip
        self._balance = StallBalance(hold, config.tip_weight_px_per_m, stacked_both)  # the stalled law's tip weight
        self._probe = StallProbe(probe)  # the stalled law's Jacobians, measured (control/probe.py)
        if probe.enabled and probe.probe_du > mpc.max_du_per_step:
            raise ValueError(
                f"ProbeConfig.probe_du ({probe.probe_du}) exceeds the rate limit MpcConfig.max_du_per_step "
                f"({mpc.max_du_per_step}): lower it"
            )
        if config.max_du_per_step > mpc.max_du_per_step:
            raise ValueError(
                f"HybridConfig.max_du_per_step ({config.max_du_per_step}) exceeds MpcConfig.max_du_per_step "
                f"({mpc.max_du_per_step}): the last rate guard would clip the law's command; lower it"
            )
        if mpc.ramp_rate is not None and not config.lambda_s > 0:
            raise ValueError(
                f"the ramp candidate needs HybridConfig.lambda_s > 0 (its goal is u + u̇/λ_s), got {config.lambda_s}"
            )
        self.reset()

    def reset(self) -> None:
        super().reset()
        self._rng = np.random.default_rng(self.mpc.seed)
        self._plan: np.ndarray | None = None  # (H, 6) MPPI mean plan: the centre of the next samples
        self._best: np.ndarray | None = None  # (H, 6) the best plan sent last period: the next WARM candidate
        self._last_du = np.zeros(N_INPUTS)  # the command change sent last period
        self._detour: np.ndarray | None = None  # (T, 6) the detour being followed (control/detour.py)
        self._detour_wait = 0  # periods before the next detour search
        self._detour_failed = False  # the last detour search found no path (a probe may start)
        self._stuck = 0  # consecutive periods of planning without command motion while the shape is off
        self._no_progress = 0  # consecutive planning periods without the shape error's best falling 1 px
        self._best_shape_px = np.inf  # ... that best (largest control-point error, px)
        self._body_direction: np.ndarray | None = None  # (6,) last body direction (control/null_space.py)
        self._recent_tip_errors = deque(maxlen=self.null_space.headroom_periods)  # m (control/null_space.py)
        self._tip_jacobian.reset()
        self._reversal.reset()
        self._chatter.reset()
        self._track.reset()
        self._hold.reset()
        self._balance.reset()
        self._probe.reset()

    def _obstacle(self, obs: ControllerInput) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(centre (2, 2) px, velocity (2, 2) px per period, radius (2,) px); NaN where never seen."""
        return self._track.update(obs)

    # -- candidates (control/mpc_candidates.py) ------------------------------------------
    def _structured(
        self, obs: ControllerInput, u: np.ndarray, du: np.ndarray, js: np.ndarray, jp: np.ndarray
    ) -> list[np.ndarray]:
        """The fixed candidates after HYBRID, HOLD and WARM: the detours, the staged plans and, while
        the planner is stuck (`ramp_stuck_periods`), the ramp. `du`: the hybrid law's rate (1/s)."""
        c = self.mpc

        velocities = self.task_velocities(obs)

        def step(mask: np.ndarray) -> np.ndarray:  # the hybrid law on the masked inputs only
            du, _ = self.hybrid_rate(obs, js * mask, jp * mask, velocities=velocities, with_terms=False)
            return self.integrate(u, du * mask)

        u_hybrid = self.integrate(u, du)
        out = mpc_candidates.detours(u, u_hybrid, c.horizon, c.max_du_per_step) if c.detour_candidates else []
        out += mpc_candidates.staged(u, c.horizon, step) if c.staged_candidates else []
        if c.ramp_rate is not None and self._stuck >= c.ramp_stuck_periods:  # the goal: u̇/λ_s, J†e when static
            out.append(mpc_candidates.ramp(u, u + du / self.config.lambda_s, c.horizon, c.ramp_rate))
        return out

    # -- cost --------------------------------------------------------------------------------
    def _clearance(
        self, shapes: np.ndarray, centre: np.ndarray, velocity: np.ndarray, radius: np.ndarray
    ) -> np.ndarray:
        """Safety measure s (K, H) px: max over views of the pessimistic curve-obstacle clearance."""
        c = self.mpc
        return clearance.image_clearance(
            shapes, self.base_px, self._weights, centre, velocity, radius, c.robot_half_width_px, c.risk_std
        )

    def _clearance_3d(self, shapes: np.ndarray, scene: dict) -> np.ndarray:
        """Safety measure s (K, H) mm: pessimistic 3D distance between the triangulated predicted
        backbone and the obstacle sphere (control/clearance.py)."""
        c = self.mpc
        return clearance.clearance_3d(shapes, self.base_px, scene, c.robot_radius_m, c.risk_std, c.sweep_periods)

    def _scene_3d(self, obs: ControllerInput, obstacle) -> dict | None:
        """What the 3D clearance needs this period (`clearance.scene_3d`), or None (image clearance)
        without calibrated cameras, before the obstacle has moved, or with it unseen in a view."""
        cams = obs.get("camera_matrices")
        centre_px, _, radius_px = obstacle
        stale = shape_is_stale(obs)  # a stale view: only the image bound is trusted
        if cams is not None and not self._track.moved and self.mpc.static_clearance == "epipolar" and not stale:
            return self._scene_static(np.asarray(cams, dtype=np.float64))
        if self.mpc.clearance_space != "3d" or cams is None or not self._track.moved:
            return None
        if not (np.isfinite(centre_px).all() and np.isfinite(radius_px).all()):
            return None
        shape, _, _ = self._state(obs)
        scene = clearance.scene_3d(
            shape, cams, self.base_px, centre_px, radius_px, self._track.centres_m, self.mpc.reconstruction_points
        )
        self._track.note_centre_m(scene["centre_m"], self.mpc.velocity_periods)
        return scene

    def _scene_static(self, cams: np.ndarray) -> dict | None:
        """The static obstacle in 3D (`clearance.epipolar_clearance`), triangulated from its last
        unoccluded sightings, or, where one view has only seen it partly hidden, from that view's
        least hidden one with the radius grown by its centroid's bound (`MpcConfig.partial_sightings`);
        None (image clearance) until both views have seen it (one of them whole)."""
        centre_px, radius_px = self._track.unoccluded()
        partial = ~np.isfinite(centre_px).all(axis=1)
        if partial.any() and not partial.all() and self.mpc.partial_sightings:  # the size needs one whole view
            centre_px[partial] = self._track.least_hidden_px()[partial]
        if not (np.isfinite(centre_px).all() and np.isfinite(radius_px).all()):
            return None
        centre = triangulate(centre_px[:1], centre_px[1:], cams)[0]
        scale = np.array([image_scale_px_per_m(cams[v], centre) * 1e-3 for v in range(N_VIEWS)])
        if not partial.any():
            radius_m = float(np.mean(radius_px / scale)) * 1e-3
        else:
            # the obstacle's size from the unhidden view, and the partly hidden view's centroid error
            full_px = self._track.size_m * 1e3 * scale
            if not np.isfinite(full_px).all():
                return None
            bias_mm = np.where(partial, centroid_bias_px(radius_px, full_px), 0.0) / scale
            radius_m = (self._track.size_m * 1e3 + float(bias_mm.max())) * 1e-3
        return {"kind": "static", "cameras": cams, "centre_m": centre, "radius_m": radius_m, "scale_px_per_mm": scale}

    def _safety(self, shapes: np.ndarray, obstacle, scene: dict | None) -> np.ndarray:
        """s (K, H): the 3D clearance (mm) where `scene` is known, else the image clearance (px)."""
        if scene is None:
            return self._clearance(shapes, *obstacle)
        if scene.get("kind") == "static":
            c = self.mpc
            return clearance.epipolar_clearance(
                shapes,
                self.base_px,
                self._weights,
                scene,
                c.robot_half_width_px,
                c.robot_radius_m,
                c.risk_std,
                c.static_margin_mm,
            )
        return self._clearance_3d(shapes, scene)

    def _plan_safety(self, obs: ControllerInput, plans: np.ndarray, ys: np.ndarray, obstacle, scene: dict | None):
        """s (K, H) of (K, H, 6) plans from their predicted shapes ys (E, K, H, 24): `_safety`, with
        the first step's clearance lowered by `step_error_mm` per unit of its largest command change
        around a static obstacle (epipolar clearance, mm; module docstring, "Step error")."""
        s = self._safety(ys, obstacle, scene)
        if self.mpc.step_error_mm > 0 and self._space(scene) == "epipolar":
            _, _, u = self._state(obs)
            s = s.copy()
            s[:, 0] -= self.mpc.step_error_mm * np.abs(plans[:, 0] - u).max(-1)
        return s

    @staticmethod
    def _space(scene: dict | None) -> str:
        """What `_safety` measured: "image" (px), "epipolar" (mm, static obstacle) or "3d" (mm, moving)."""
        return "image" if scene is None else ("epipolar" if scene.get("kind") == "static" else "3d")

    def _margins(self, scene: dict | None) -> tuple[float, float]:
        """(barrier margin, hard margin) in the units of `_safety`."""
        c = self.mpc
        if scene is None:
            return c.clearance_margin_px, c.hard_margin_px
        if scene.get("kind") == "static":  # the soft margin relaxes while the planner is stuck
            relax = min(1.0, self._stuck / c.stuck_relax_periods) if c.stuck_relax_periods > 0 else 0.0
            margin = c.static_margin_mm - relax * (c.static_margin_mm - c.stuck_margin_mm)
            return margin, c.static_hard_mm
        return c.clearance_margin_mm, c.hard_margin_mm

    def _barrier(self, s: np.ndarray, scene: dict | None = None) -> np.ndarray:
        """B(s) per step: quadratic inside the margin; a predicted contact (s < 0) outweighs any tracking gain."""
        margin, hard = self._margins(scene)
        return clearance.barrier(s, self.mpc.barrier_weight, margin, hard)

    def _predict_plans(self, obs: ControllerInput, plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's raw predictions (E, K, H, 24) px and (E, K, H, 3) m; subclasses bring other models."""
        shape, tip, u = self._state(obs)
        tip_in = tip if tip is not None else np.zeros(TIP_DIM)
        with torch.no_grad():
            ys, yp = self.models.pair().rollout(
                torch.as_tensor(shape, dtype=torch.float32),
                torch.as_tensor(tip_in, dtype=torch.float32),
                torch.as_tensor(plans, dtype=torch.float32),
                torch.as_tensor(u, dtype=torch.float32),
                rk4_steps=self.mpc.rollout_rk4_steps,
            )
        return ys.numpy().astype(np.float64), yp.numpy().astype(np.float64)

    def _rollout(self, obs: ControllerInput, plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every member's predicted shapes (E, K, H, 24) and tips (E, K, H, 3) for (K, H, 6) plans."""
        shape, tip, _ = self._state(obs)
        tip_in = tip if tip is not None else np.zeros(TIP_DIM)
        ys, yp = self._predict_plans(obs, plans)
        if self.mpc.prediction == "delta":  # plans[HOLD] holds u: its prediction is the models' drift at rest
            ys = ys - ys[:, HOLD : HOLD + 1] + shape
            yp = yp - yp[:, HOLD : HOLD + 1] + tip_in
        return ys, yp

    def _tracking_costs(self, obs: ControllerInput, plans: np.ndarray, ys: np.ndarray, yp: np.ndarray):
        """(shape term (K,) without its weight, tip + command-change terms (K,))."""
        c = self.mpc
        _, tip, u = self._state(obs)
        mean_s, mean_p = ys.mean(0), yp.mean(0)  # (K, H, ·)
        t = (np.arange(1, c.horizon + 1) * self.control_dt_s)[:, None]
        shape_term = np.zeros(len(plans))
        other = np.zeros(len(plans))
        if self.config.use_shape and obs.get("shape_ref") is not None:
            rate = input_array(obs, "shape_ref_rate", SHAPE_DIM, np.zeros(SHAPE_DIM))
            ref = input_array(obs, "shape_ref", SHAPE_DIM) + t * rate
            err = bezier.split_shape_vector(mean_s - ref[None])  # (K, H, 2, 6, 2)
            rms = np.sqrt((err**2).sum(-1).mean((-1, -2)))  # (K, H) px
            shape_term = _pseudo_huber(rms / c.shape_scale_px).sum(-1)
        if self.config.use_tip and tip is not None and obs.get("tip_ref") is not None:
            rate = input_array(obs, "tip_ref_rate", TIP_DIM, np.zeros(TIP_DIM))
            ref = input_array(obs, "tip_ref", TIP_DIM) + t * rate
            dist = np.linalg.norm(mean_p - ref[None], axis=-1)  # (K, H) m
            other += self._tip_weight() * _pseudo_huber(dist / c.tip_scale_m).sum(-1)
        du = np.diff(np.concatenate([np.broadcast_to(u, (len(plans), 1, N_INPUTS)), plans], axis=1), axis=1)
        other += c.du_weight * (du**2).sum((-1, -2))
        ddu = np.diff(np.concatenate([np.broadcast_to(self._last_du, (len(plans), 1, N_INPUTS)), du], axis=1), axis=1)
        other += c.ddu_weight * (ddu**2).sum((-1, -2))
        return shape_term, other

    def _tip_weight(self) -> float:
        """The tip term's weight in the cost: `tip_weight`, times `stuck_tip_factor` while the planner
        is stuck at a static obstacle (module docstring, "Static obstacle")."""
        c = self.mpc
        stuck = not self._track.moved and self._stuck >= c.ramp_stuck_periods
        return c.tip_weight * (c.stuck_tip_factor if stuck else 1.0)

    def _score(self, obs: ControllerInput, plans: np.ndarray, obstacle, scene: dict | None):
        """J (K,), every member's predicted shapes (E, K, H, 24) and s (K, H) of (K, H, 6) plans
        (row HOLD the held command: the delta predictions need it)."""
        ys, yp = self._rollout(obs, plans)
        s = self._plan_safety(obs, plans, ys, obstacle, scene)
        shape_term, other = self._tracking_costs(obs, plans, ys, yp)
        cost = self.mpc.shape_weight_near_obstacle * shape_term + other + self._barrier(s, scene).sum(-1)
        return cost + self._approach(obs, s, obstacle, scene), ys, s

    def _approach(self, obs: ControllerInput, s: np.ndarray, obstacle, scene: dict | None) -> np.ndarray | float:
        """(K,) `clearance.approach_penalty` of the plans' clearances s (K, H) around a static obstacle
        (image or epipolar clearance); 0 once it moves (3D clearance) or with `approach_rate` None.
        Row HOLD of s is the held command's: with delta predictions, the measured shape's clearance."""
        c = self.mpc
        if c.approach_rate is None or self._space(scene) == "3d":
            return 0.0
        if c.prediction == "delta":  # the held plan's prediction is the measured shape itself
            s_now = float(s[HOLD, 0])
        else:
            shape, _, _ = self._state(obs)
            s_now = float(self._safety(shape[None, None, None], obstacle, scene)[0, 0])
        margin, hard = self._margins(scene)
        return clearance.approach_penalty(s, s_now, margin, hard, c.approach_rate, c.approach_weight)

    # -- control -----------------------------------------------------------------------------
    def hybrid_rate(
        self, obs: dict, js: np.ndarray, jp: np.ndarray, tip_weight_px_per_m: float | None = None, **kwargs
    ) -> tuple[np.ndarray, dict]:
        """The hybrid law's rate (control/hybrid.py) with the stall balance's tip weight (control/hold.py)."""
        w = self._balance.weight if tip_weight_px_per_m is None else tip_weight_px_per_m
        return super().hybrid_rate(obs, js, jp, w, **kwargs)

    def predict(self, obs: ControllerInput, state=None, episode_start=None, deterministic: bool = True):
        """SB3-style (action, state): the first command of the best predicted plan (module docstring)."""
        _, _, u = self._state(obs)
        action = mpc_candidates.rate_limited(u, self._decide(obs), self.mpc.max_du_per_step)
        action = self._chatter(u, action, active=self._track.moved)  # around a moving obstacle (control/null_space.py)
        if self._chatter.acted:
            self.last_terms = {**self.last_terms, "guard": True}
        self._last_du = action - u
        self._note_progress(obs)
        law_sent = not (self.last_terms.get("avoid") or self.last_terms.get("hold") or self.last_terms.get("probe"))
        self._balance.note(obs, self._last_du, law_sent, allowed=not self._track.moved)
        self._probe.note(obs, law_sent)
        return action.astype(np.float32), state

    def _note_progress(self, obs: ControllerInput) -> None:
        """Count the periods the planner has held the command with the shape off its reference, and
        those it has planned without its shape error's best falling by `PROGRESS_PX`."""
        c = self.mpc
        err = measured_errors(obs)[0] if obs.get("shape_ref") is not None else 0.0
        off = obs.get("shape_ref") is not None and err > c.stuck_shape_px
        planning = bool(self.last_terms.get("avoid"))
        still = float(np.abs(self._last_du).max()) < c.stuck_du
        self._stuck = self._stuck + 1 if (planning and off and still) else 0
        if planning and off and err > self._best_shape_px - PROGRESS_PX:
            self._no_progress += 1
        else:
            self._no_progress, self._best_shape_px = 0, (err if planning and off else np.inf)

    def _hybrid_clear(
        self, hybrid_plan: np.ndarray, u_hybrid: np.ndarray, s: np.ndarray, ys: np.ndarray, scene
    ) -> np.ndarray:
        """Send the hybrid law's command: its plan (row HYBRID of s, clearances (K, H); ys the
        ensemble's predicted shapes (E, K, H, 24)) is predicted clear of the margin."""
        self._plan = self._best = hybrid_plan
        # plan_shape_px (H, 24): the checked plan's predicted shapes (figures draw them)
        self._note_plan(
            False,
            float(s[HYBRID].min()),
            scene,
            plan_shape_px=ys[:, HYBRID].mean(0),
            clearance_next=float(s[HYBRID, 0]),
            clearance_now=float(s[HOLD, 0]),
        )
        return u_hybrid

    def _note_plan(self, avoid: bool, clearance: float, scene: dict | None, **extra) -> None:
        """Record in `last_terms` what this period's planning decided: whether it avoided (planned),
        the sent plan's predicted clearance over the horizon (px, or mm in 3D: `clearance_space`;
        where given, after its first period as judged, `clearance_next`, and the held command's,
        `clearance_now`: the measured shape's with delta predictions), the margins it
        kept (`margins`: soft, hard, in the same units) and `extra` terms."""
        self.last_terms = {
            **self.last_terms,
            "avoid": avoid,
            "mpc": True,
            "clearance": clearance,
            "clearance_space": self._space(scene),
            "margins": self._margins(scene),
            **extra,
        }

    def _probe_command(self, obs: ControllerInput, u: np.ndarray, obstacle, static_scene: bool) -> np.ndarray | None:
        """This period's stall-probe command (control/probe.py), or None: no probe running or due.
        A probe starts once the stall balance has found the law stalled, the law has hunted near
        its reference (`ProbeConfig.unsettled_periods`) or, in a static scene, the last detour
        search found no path (a local correction), with the probe commands predicted clear of the
        obstacle's margin; it replaces the balance, which starts counting again when the probe ends."""
        p = self._probe
        if not static_scene:  # a failed search around a static obstacle says nothing once it moves
            self._detour_failed = False
        if p.track(obs, allowed=static_scene):  # a new static reference: the stall is counted afresh
            self._balance.reset()
        if not p.probing:
            stalled = self._balance.active or p.unsettled
            after_detour = self._detour_failed and static_scene and p.config.after_failed_detour
            if not ((stalled or after_detour) and p.can_start(obs) and self._probes_clear(obs, u, obstacle)):
                return None
            p.start(u, local=not stalled)
            self._balance.reset()
            self._detour_failed = False
        command = p.step(obs)
        if command is None:  # the probe has ended: the learned Jacobians at u0 give the correction
            p.finish(np.vstack(self.jacobians(obs)))
        return command

    def _probes_clear(self, obs: ControllerInput, u: np.ndarray, obstacle) -> bool:
        """True when every probe command, held over the horizon, is predicted clear of the soft
        margin in force (`_margins`: relaxed while the planner is stuck), or no obstacle has been
        seen. Checked every period while the law has stalled and no probe runs (one 8-plan solve)."""
        if not np.isfinite(obstacle[0]).all(axis=1).any():
            return True
        hold = np.repeat(u[None], self.mpc.horizon, axis=0)
        plans = np.concatenate([np.stack([hold, hold]), self._probe.plans(u, self.mpc.horizon)])  # rows HYBRID, HOLD
        scene = self._scene_3d(obs, obstacle)
        ys, _ = self._rollout(obs, plans)
        s = self._plan_safety(obs, plans, ys, obstacle, scene)
        return bool(s[2:].min() >= self._margins(scene)[0])

    def _decide(self, obs: ControllerInput) -> np.ndarray:
        c = self.mpc
        _, _, u = self._state(obs)
        obstacle = self._obstacle(obs)
        static_scene = not self._track.moved
        self._balance.tip_weight(obs, allowed=static_scene, holding=self._hold.holding)
        probe = self._probe_command(obs, u, obstacle, static_scene)
        if probe is not None:
            self._plan = self._best = self._detour = None
            self.last_terms = {"avoid": False, "mpc": False, "probe": True}
            return probe
        if self._hold.update(obs, allowed=static_scene):  # at a static reference, in a static scene
            self._plan = self._best = self._detour = None
            self.last_terms = {"avoid": False, "mpc": False, "hold": True}
            return u.copy()
        js, jp = self._probe.corrected(*self.jacobians(obs), u)
        du, terms = self.hybrid_rate(obs, js, jp)
        planning = bool(self.last_terms.get("avoid"))  # the last period planned (read before it is replaced)
        self.last_terms = {**terms, "avoid": False}
        u_hybrid = self.integrate(u, du)
        tip_null = np.eye(N_INPUTS) - damped_pinv(jp, self.config.pinv_damping_tip_m) @ jp
        u_tip = self.integrate(u, terms["du_p"])
        # the hybrid law's command, continued at the same rate (how the paper's law keeps moving)
        steps = np.arange(1, c.horizon + 1)[:, None]
        lim = c.max_du_per_step
        hybrid_plan = mpc_candidates.feasible(u, (u + steps * (u_hybrid - u))[None], lim)[0]
        tip_plan = mpc_candidates.feasible(u, (u + steps * (u_tip - u))[None], lim)[0]
        if not np.isfinite(obstacle[0]).all(axis=1).any():  # no obstacle known in either view
            self._plan = self._best = hybrid_plan
            self.last_terms = {**self.last_terms, "avoid": False, "mpc": False}
            return u_hybrid
        hold = np.repeat(u[None], c.horizon, axis=0)
        shift = (lambda p: np.concatenate([p[1:], p[-1:]])) if c.horizon > 1 else (lambda p: p)
        mean = hybrid_plan if self._plan is None else shift(self._plan)
        warm = hybrid_plan if self._best is None else shift(self._best)
        scene = self._scene_3d(obs, obstacle)
        if self.detours.enabled and scene is not None and scene.get("kind") == "static":
            action = detour.follow(self, obs, obstacle, scene)
            if action is not None:
                return action
        if scene is not None and scene.get("kind") != "static" and c.moving_body == "descent":
            return null_space.descend(self, obs, u, hold, jp, obstacle, scene, js=js)
        # the hybrid law's plan alone first: far from the obstacle nothing else is needed; while the
        # last period planned, the check is made on the batch's HYBRID row instead (one solve fewer)
        if c.hybrid_when_clear and not planning:
            plans = np.stack([hybrid_plan, hold])
            ys, _ = self._rollout(obs, plans)
            s = self._plan_safety(obs, plans, ys, obstacle, scene)
            if s[HYBRID].min() >= self._margins(scene)[0]:
                return self._hybrid_clear(hybrid_plan, u_hybrid, s, ys, scene)
        structured = self._structured(obs, u, du, js, jp)
        best_cost, best_plan, best_pred, s_best = np.inf, None, None, None
        for it in range(c.iterations):
            fixed = [hybrid_plan, hold, warm, *structured]  # rows HYBRID, HOLD, WARM first
            n, std = c.samples - len(fixed), c.noise_std / (1 + it)
            rng_state = self._rng.bit_generator.state  # only periods that plan consume random plans
            plans = mpc_candidates.with_random_plans(
                self._rng, u, mean, fixed, n, std, tip_null, tip_plan, c.null_space_fraction, lim
            )
            cost, ys, s = self._score(obs, plans, obstacle, scene)
            if it == 0 and c.hybrid_when_clear and planning and s[HYBRID].min() >= self._margins(scene)[0]:
                self._rng.bit_generator.state = rng_state
                return self._hybrid_clear(hybrid_plan, u_hybrid, s, ys, scene)
            i = int(np.argmin(cost))
            if cost[i] < best_cost:
                best_cost, best_plan, best_pred, s_best = float(cost[i]), plans[i], ys[:, i].mean(0), s[i]
            # MPPI mean over the plans without a predicted contact (their costs set the temperature)
            ok = cost < CONTACT_COST
            if ok.any():
                spread = max(float(np.median(cost[ok]) - cost[ok].min()), 1e-9)
                w = np.where(ok, np.exp(-(cost - cost[i]) / (c.temperature * spread)), 0.0)
                mean = (w[:, None, None] * plans).sum(0) / w.sum()
            else:
                mean = plans[i]
        self._best = best_plan
        self._plan = mpc_candidates.feasible(u, mean[None], lim)[0]
        # plan_shape_px (H, 24): the sent plan's predicted shapes (figures draw them)
        self._note_plan(
            True,
            float(s_best.min()),
            scene,
            cost=best_cost,
            plan_shape_px=best_pred,
            clearance_next=float(s_best[0]),
            clearance_now=float(s[HOLD, 0]),
        )
        if c.body_step_cap is None or scene is None or scene.get("kind") == "static":
            return best_plan[0]
        body = mpc_candidates.scaled_to_cap(tip_null @ (best_plan[0] - u), c.body_step_cap)
        return np.clip(u_tip + body, -1.0, 1.0)
