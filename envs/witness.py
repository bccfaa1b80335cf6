"""Witnesses: command sequences, found on the simulator, that solve an obstacle or self-motion instance.

A witness is the proof that a task instance is physically solvable, and the upper bound every
controller is judged against. It is searched when the instance is built, in a projected-mode env
(true physics, no rendering), and kept only if its replay meets the witness bars (`WitnessConfig`):
- obstacle: no contact at any period, smallest 3D clearance ≥ `min_clearance_m` (5 mm), and at the
  end within the regulation bars of the reference pose (≤ 2 px in both views, ≤ 1.5 mm tip);
- self-motion: no contact at any period, and the true tip within `drift_tol_m` (3 mm) of where it
  was at the first period, at every period.

Searches (both open-loop results; the physics is deterministic, so a command sequence replays
exactly, in any observation mode):
- obstacle (`obstacle_witness`): detours in command space. A candidate is a piecewise-linear
  command path from the start through one or two waypoints to the reference command, each leg
  `leg_periods` long, then held. Waypoints, tried in order: the segment-staged paths (the three
  segments' reference commands applied one segment at a time, in all 6 orders), 6 waypoints half
  way to the reference with one segment bent `detour_u` against or beyond its reference direction,
  then `n_random_waypoints` random waypoints around the half-way command from the passed
  generator. A candidate is abandoned at its first period under the clearance bar; the first one
  whose whole episode replays within the bars is the witness.
- self-motion (`self_motion_witness`): a closed-loop null-space walk on the simulator, recorded.
  Whenever the body is short of its target clearance or the tip is off by more than 0.3 × the
  drift bar, the one-period Jacobians of the tip and of every backbone point are measured by
  central differences from a saved simulator state (as envs/oracle.py does); the command moves
  the body point nearest the obstacle's remaining sweep away from it, in the null space of the tip
  Jacobian, until the clearance to the sweep reaches `target_clearance_m`, and corrects the tip
  toward its start. Nothing the controller under test sees is used, but the witness knows the
  obstacle's whole future path: it is a planner with perfect foresight and a perfect model.

The bars' reference pose is measured in the same env: the robot settled at the reference command
from the straight pose (projected shape, true tip). The image-mode reference of the task is the
encoder's reading of that pose (the obstacle task's with the obstacle in place, envs/task_instance.py
`static_reference`); it differs from the projected one by the encoder's error, which is the
controller's problem, not the task's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from itertools import permutations
from typing import TYPE_CHECKING

import numpy as np

from continuum_bench.contracts import N_INPUTS, N_SEGMENTS
from continuum_bench.envs import bezier, geometry
from continuum_bench.envs.oracle import central_differences, measure

if TYPE_CHECKING:
    from continuum_bench.envs.env import TendonRobotEnv


@dataclass(frozen=True, kw_only=True)
class WitnessConfig:
    min_clearance_m: float = 5e-3  # obstacle: smallest 3D clearance at every period
    shape_tol_px: float = 2.0  # obstacle: final shape error, both views
    tip_tol_m: float = 1.5e-3  # obstacle: final tip error
    drift_tol_m: float = 3e-3  # self-motion: tip distance from its start, every period
    leg_periods: int = 30  # obstacle detour: periods per straight leg in command space
    n_random_waypoints: int = 24  # obstacle detour: random waypoints after the structured ones
    detour_u: float = 0.6  # obstacle detour: size of the structured and random waypoint offsets
    target_clearance_m: float = 0.012  # self-motion: clearance to the remaining sweep to reach
    tip_gain: float = 0.5  # self-motion: fraction of the tip error corrected per period
    push_m_per_period: float = 2e-3  # self-motion: largest predicted clearance gain per period
    max_du_per_period: float = 0.05  # self-motion: largest command change per period and axis
    fd_delta_u: float = 0.02  # self-motion: central-difference step of the Jacobians


@dataclass(frozen=True)
class WitnessMetrics:
    """What a witness replay achieved (projected env, true physics)."""

    contact: bool
    min_clearance_m: float
    final_shape_err_px: tuple[float, float]  # per view, against the settled reference pose
    final_tip_err_m: float
    tip_drift_max_m: float  # largest distance of the true tip from its first-period position
    candidates: int  # command sequences simulated to find it

    def as_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Witness:
    u: np.ndarray  # (T, 6) the command of every control period
    metrics: WitnessMetrics


def reset_options(initial_u: np.ndarray | None, obstacle_path_m: np.ndarray | None, settle_steps: int) -> dict:
    """The env reset options an episode starts from (the runner and the witness replay share them)."""
    options: dict = {}
    if initial_u is not None:
        options.update(initial_u=initial_u, settle_steps=settle_steps)
    if obstacle_path_m is not None:
        options["obstacle_m"] = obstacle_path_m[0]
    return options


def shape_error_px(shape: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
    """Per view, the largest control-point distance (px) between two shape vectors (24,)."""
    d = np.linalg.norm(bezier.split_shape_vector(shape) - bezier.split_shape_vector(ref), axis=-1).max(-1)
    return float(d[0]), float(d[1])


def reference_pose(env: TendonRobotEnv, reference_u: np.ndarray, settle_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(projected shape (24,) px, true tip (3,) m) of the robot settled at reference_u from straight."""
    env.reset(options={"initial_u": reference_u, "settle_steps": settle_steps})
    return measure(env.backend)


def replay(
    env: TendonRobotEnv,
    u_seq: np.ndarray,
    initial_u: np.ndarray | None,
    obstacle_path_m: np.ndarray,
    reference: tuple[np.ndarray, np.ndarray] | None,
    settle_steps: int,
    stop_below_m: float | None = None,
    candidates: int = 1,
) -> WitnessMetrics | None:
    """Play u_seq (T, 6) from the episode's start in a projected env and measure it.

    Args:
        reference: (shape, tip) the final errors are measured against; None: zeros reported.
        stop_below_m: abandon the replay (return None) at the first period whose clearance is
            below this (a search's early exit).
    """
    env.reset(options=reset_options(initial_u, obstacle_path_m, settle_steps))
    b = env.backend
    contact, clear, tip0, drift = False, np.inf, None, 0.0
    for k, u in enumerate(u_seq):
        if k > 0:
            b.set_obstacle(obstacle_path_m[k])
        b.apply(u)
        c = b.min_clearance_m()
        contact = contact or b.contact()
        clear = min(clear, c)
        tip = b.true_tip_m()
        tip0 = tip if tip0 is None else tip0
        drift = max(drift, float(np.linalg.norm(tip - tip0)))
        if stop_below_m is not None and (c < stop_below_m or contact):
            return None
    shape, tip = measure(b)
    if reference is None:
        err_px, err_m = (0.0, 0.0), 0.0
    else:
        err_px, err_m = shape_error_px(shape, reference[0]), float(np.linalg.norm(tip - reference[1]))
    return WitnessMetrics(
        contact=bool(contact),
        min_clearance_m=float(clear),
        final_shape_err_px=err_px,
        final_tip_err_m=err_m,
        tip_drift_max_m=drift,
        candidates=candidates,
    )


def obstacle_ok(m: WitnessMetrics, cfg: WitnessConfig) -> bool:
    return (
        not m.contact
        and m.min_clearance_m >= cfg.min_clearance_m
        and max(m.final_shape_err_px) <= cfg.shape_tol_px
        and m.final_tip_err_m <= cfg.tip_tol_m
    )


def self_motion_ok(m: WitnessMetrics, cfg: WitnessConfig) -> bool:
    return not m.contact and m.tip_drift_max_m <= cfg.drift_tol_m


# The witness bars of each task (`WitnessMetrics`, `WitnessConfig`) -> within them.
WITNESS_BARS = {"obstacle": obstacle_ok, "self_motion": self_motion_ok}


def _legs(points: list[np.ndarray], leg_periods: int, n_steps: int) -> np.ndarray:
    """Piecewise-linear command path through points (the first is the start), then held."""
    out = []
    for a, b in zip(points[:-1], points[1:]):
        s = np.arange(1, leg_periods + 1)[:, None] / leg_periods
        out.append(a + (b - a) * s)
    seq = np.concatenate(out)
    hold = np.repeat(points[-1][None], max(n_steps - len(seq), 0), axis=0)
    return np.clip(np.concatenate([seq, hold])[:n_steps], -1.0, 1.0)


def detour_waypoints(u_ref: np.ndarray, rng: np.random.Generator, cfg: WitnessConfig) -> list[list[np.ndarray]]:
    """Candidate waypoint lists (without start and end), structured ones first."""
    out: list[list[np.ndarray]] = []
    for order in permutations(range(N_SEGMENTS)):  # one segment at a time
        u, pts = np.zeros(N_INPUTS), []
        for s in order[:-1]:
            u = u.copy()
            u[2 * s : 2 * s + 2] = u_ref[2 * s : 2 * s + 2]
            pts.append(u)
        out.append(pts)
    for s in range(N_SEGMENTS):  # one segment against, or beyond, its reference direction
        for sign in (1.0, -1.0):
            w = 0.5 * u_ref.copy()
            w[2 * s : 2 * s + 2] = -sign * cfg.detour_u * np.sign(u_ref[2 * s : 2 * s + 2] + 1e-9)
            out.append([w])
    for _ in range(cfg.n_random_waypoints):
        out.append([np.clip(0.5 * u_ref + rng.uniform(-cfg.detour_u, cfg.detour_u, N_INPUTS), -1, 1)])
    return out


def obstacle_witness(
    env: TendonRobotEnv,
    u_ref: np.ndarray,
    obstacle_path_m: np.ndarray,
    rng: np.random.Generator,
    settle_steps: int,
    cfg: WitnessConfig = WitnessConfig(),
) -> Witness | None:
    """A detour from the straight pose to u_ref past the obstacle (see the module docstring); None: none found.

    Raises:
        ValueError: the episode is shorter than three detour legs (too short to certify).
    """
    n_steps = len(obstacle_path_m)
    if n_steps < 3 * cfg.leg_periods:
        raise ValueError(
            f"an obstacle episode of {n_steps} periods is too short for a detour and its settling "
            f"(3 x WitnessConfig.leg_periods = {3 * cfg.leg_periods}); lengthen obstacle_duration_s or "
            "shorten leg_periods"
        )
    reference = reference_pose(env, u_ref, settle_steps)
    tried = 0
    for pts in detour_waypoints(u_ref, rng, cfg):
        tried += 1
        u_seq = _legs([np.zeros(N_INPUTS), *pts, u_ref], cfg.leg_periods, n_steps)
        m = replay(env, u_seq, None, obstacle_path_m, reference, settle_steps, cfg.min_clearance_m, tried)
        if m is not None and obstacle_ok(m, cfg):
            return Witness(u=u_seq, metrics=m)
    return None


def _null_space(j_tip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pinv = np.linalg.pinv(j_tip, rcond=1e-3)
    return pinv, np.eye(N_INPUTS) - pinv @ j_tip


def self_motion_witness(
    env: TendonRobotEnv,
    initial_u: np.ndarray,
    obstacle_path_m: np.ndarray,
    body_radius_m: float,
    settle_steps: int,
    cfg: WitnessConfig = WitnessConfig(),
) -> Witness | None:
    """The recorded null-space walk out of the obstacle's sweep (see the module docstring); None: it failed.

    Args:
        body_radius_m: the robot's largest cross-section radius (the disks), for the clearance estimate.
    """
    n_steps = len(obstacle_path_m)
    env.reset(options=reset_options(initial_u, obstacle_path_m, settle_steps))
    b = env.backend
    r_obs = b.obstacle_radius_m
    tip_goal = b.true_tip_m()
    motion = obstacle_path_m[-1] - obstacle_path_m[0]
    motion = motion / max(float(np.linalg.norm(motion)), 1e-12)
    u = np.asarray(initial_u, dtype=np.float64).copy()
    seq, tip_first = [], None

    def response(bk) -> np.ndarray:
        return np.concatenate([bk.true_tip_m(), bk.backbone_m().reshape(-1)])

    for k in range(n_steps):
        if k > 0:
            b.set_obstacle(obstacle_path_m[k])
        bb = b.backbone_m()
        q = geometry.closest_on_segment(bb, obstacle_path_m[k], obstacle_path_m[-1])
        dist = np.linalg.norm(bb - q, axis=1)
        clear = float(dist.min()) - r_obs - body_radius_m
        tip_err = tip_goal - b.true_tip_m()
        if clear < cfg.target_clearance_m or np.linalg.norm(tip_err) > 0.3 * cfg.drift_tol_m:
            jac = central_differences(b, u, response, cfg.fd_delta_u)
            j_tip, j_bb = jac[:3], jac[3:].reshape(len(bb), 3, N_INPUTS)
            pinv, null = _null_space(j_tip)
            du = cfg.tip_gain * pinv @ tip_err
            if clear < cfg.target_clearance_m:
                i = int(np.argmin(dist))
                away = bb[i] - q[i]
                dirs = [away / np.linalg.norm(away)] if np.linalg.norm(away) > 1e-6 else []
                if not dirs:  # the body point is on the sweep's end: any direction off it will do
                    side = np.linalg.svd(motion[None])[2][1:]  # the two directions across the motion
                    dirs = [motion, *side, *(-side)]
                grads = [null @ (j_bb[i].T @ n) for n in dirs]
                g = max(grads, key=np.linalg.norm)
                gain = float(np.linalg.norm(g))  # clearance per unit step along g / |g|
                if gain > 1e-9:
                    step = min(cfg.push_m_per_period, cfg.target_clearance_m - clear) / gain
                    du += step * g / gain
            du = np.clip(du, -cfg.max_du_per_period, cfg.max_du_per_period)
            u = np.clip(u + du, -1.0, 1.0)
        seq.append(u.copy())
        b.apply(u)
        tip = b.true_tip_m()
        tip_first = tip if tip_first is None else tip_first
        if np.linalg.norm(tip - tip_first) > cfg.drift_tol_m:
            return None  # the walk lost the tip (the drift is measured from the first period): no witness
    u_seq = np.asarray(seq)
    m = replay(env, u_seq, initial_u, obstacle_path_m, None, settle_steps)
    return Witness(u=u_seq, metrics=m) if self_motion_ok(m, cfg) else None
