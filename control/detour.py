"""node_mpc's way out of a dead end: a command-space detour around a static obstacle, planned on the learned models.

A receding-horizon planner with a short horizon stops in front of an obstacle that lies on the
straight path to its goal: every plan that makes progress within the horizon comes too close, and
holding is cheapest. The obstacle witnesses (envs/witness.py) show what solves these instances on
the simulator: a piecewise-linear command path through one waypoint, often moving one segment at a
time. `DetourPlanner` searches such paths on the learned self-models once the planner is stuck:

0. When: once the planner has held its command `stuck_periods` periods with the shape off its
   reference (the controller's stuck count); optionally (`no_progress_periods`, off by default:
   docs/decisions.md §10q) also once it has planned that many periods without its shape error's
   best falling by 1 px, which catches a planner that holds, steps out and steps back, resetting
   the stuck count every few periods.
1. Goal command: the hybrid law (control/hybrid.py) run in closed loop on the models' own
   predictions, without the obstacle, for `goal_iterations` periods from the current state; its
   last command is where the models expect the reference pose (`goal_command`).
2. Candidates (`candidate_paths`): from the current command u through a waypoint w to the goal g,
   each leg `leg_periods` long, then g held for `hold_periods`. Waypoints: the segment-staged ones
   (u with the goal's commands on one or two segments, `SEGMENT_SUBSETS`), the half-way command
   with one segment bent by ±`offset_u` across its own path, and `n_random` random ones around the
   half-way command (the controller's generator).
3. Every candidate is rolled out on the models in one batch; one whose pessimistic clearance stays
   above the hard margin over the whole path and whose predicted final shape error is the smallest
   (and below the current one) is followed.
4. Following (`follow`): every period the rest of the path is checked again from the measured
   state over the controller's horizon; the path is dropped when that check fails or when it
   ends, and the planner takes over again. A period in which the planner sent the command (one
   without the 3D scene does not consult the detour) leaves the rest of the path out of the rate
   limit's reach; it is then continued from the present command at the rate limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from continuum_bench.contracts import N_INPUTS, N_SEGMENTS
from continuum_bench.control import mpc_candidates
from continuum_bench.control.mpc_candidates import HOLD, SEGMENT_SUBSETS
from continuum_bench.envs import bezier


@dataclass(frozen=True, kw_only=True)
class DetourConfig:
    """When and how node_mpc searches a detour (module docstring)."""

    enabled: bool = True
    stuck_periods: int = 10  # the planner has held this many periods with the shape off: search
    retry_periods: int = 20  # after a search without a feasible path, wait this long for the next
    goal_iterations: int = 40  # closed-loop periods of the hybrid law on the models (goal command)
    leg_periods: int = 12  # periods per leg (u -> waypoint, waypoint -> goal)
    hold_periods: int = 6  # the goal held at the end of a candidate
    offset_u: float = 0.6  # size of the bent and random waypoint offsets, command units
    n_random: int = 12
    no_progress_periods: int | None = None  # ... or planned this many periods without the shape error falling 1 px

    def __post_init__(self):
        for name in ("stuck_periods", "retry_periods", "goal_iterations", "leg_periods", "hold_periods"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        n = self.no_progress_periods
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise ValueError(f"no_progress_periods must be an integer >= 1 or None, got {n!r}")
        if not self.offset_u > 0 or self.n_random < 0:
            raise ValueError(f"offset_u must be > 0 and n_random >= 0, got {self.offset_u}, {self.n_random}")


def waypoints(u: np.ndarray, goal: np.ndarray, cfg: DetourConfig, rng: np.random.Generator) -> np.ndarray:
    """(W, 6) waypoint commands between u and goal (module docstring, step 2), within [-1, 1]."""
    out = []
    for segments in SEGMENT_SUBSETS:
        w = u.copy()
        for seg in segments:
            w[2 * seg : 2 * seg + 2] = goal[2 * seg : 2 * seg + 2]
        out.append(w)
    mid = 0.5 * (u + goal)
    for seg in range(N_SEGMENTS):
        d = goal[2 * seg : 2 * seg + 2] - u[2 * seg : 2 * seg + 2]
        n = float(np.linalg.norm(d))
        across = np.array([-d[1], d[0]]) / n if n > 1e-6 else np.array([1.0, 0.0])
        for sign in (1.0, -1.0):
            w = mid.copy()
            w[2 * seg : 2 * seg + 2] += sign * cfg.offset_u * across
            out.append(w)
    if cfg.n_random:
        out.extend(mid + rng.normal(0.0, 0.5 * cfg.offset_u, (cfg.n_random, N_INPUTS)))
    return np.clip(np.asarray(out), -1.0, 1.0)


def candidate_paths(u: np.ndarray, goal: np.ndarray, ways: np.ndarray, cfg: DetourConfig, max_du: float) -> np.ndarray:
    """(W, 2 leg + hold, 6) command paths u -> waypoint -> goal, then the goal held; rate-limited."""
    leg = np.arange(1, cfg.leg_periods + 1)[:, None] / cfg.leg_periods  # (L, 1) in (0, 1]
    paths = []
    for w in ways:
        first = u + leg * (w - u)
        second = w + leg * (goal - w)
        paths.append(np.concatenate([first, second, np.repeat(goal[None], cfg.hold_periods, axis=0)]))
    return mpc_candidates.feasible(u, np.asarray(paths), max_du)


def goal_command(ctrl, obs: dict, iterations: int) -> np.ndarray:
    """(6,) the command at which the models expect the reference pose: `ctrl`'s hybrid law
    (`jacobians`, `hybrid_rate`, `integrate`) run `iterations` periods in closed loop on its own
    one-period predictions (`_predict_plans`, ensemble mean), without the obstacle."""
    shape, tip, u = ctrl._state(obs)
    x_s = np.asarray(shape, dtype=np.float64)
    x_p = np.zeros(3) if tip is None else np.asarray(tip, dtype=np.float64)
    for _ in range(iterations):
        o = {**obs, "shape": x_s, "tip": None if tip is None else x_p, "u": u}
        js, jp = ctrl._probe.corrected(*ctrl.jacobians(o), u)
        du, _ = ctrl.hybrid_rate(o, js, jp)
        nxt = ctrl.integrate(u, du)
        ys, yp = ctrl._predict_plans(o, nxt[None, None])
        x_s, x_p, u = ys.mean(0)[0, 0], yp.mean(0)[0, 0], nxt
    return u


def follow(ctrl, obs: dict, obstacle, scene: dict) -> np.ndarray | None:
    """node_mpc's (`ctrl`, a PredictiveController) detour step: the next command of the detour it
    follows while the rest of it stays predicted clear (over its horizon, above the hard margin);
    searches one (`search`) once the planner has been stuck `DetourConfig.stuck_periods`; None:
    the planner decides this period. Keeps the detour and the retry wait on `ctrl`."""
    d, c = ctrl.detours, ctrl.mpc
    _, _, u = ctrl._state(obs)
    if ctrl._detour is None:
        ctrl._detour_wait = max(0, ctrl._detour_wait - 1)
        stalled = ctrl._stuck >= d.stuck_periods or (
            d.no_progress_periods is not None and ctrl._no_progress >= d.no_progress_periods
        )
        if not stalled or ctrl._detour_wait > 0:
            return None
        ctrl._detour = search(ctrl, obs, obstacle, scene)
        if ctrl._detour is None:
            ctrl._detour_wait, ctrl._detour_failed = d.retry_periods, True
            return None
    if float(np.abs(ctrl._detour[0] - u).max()) > c.max_du_per_step + 1e-9:
        # another path sent the last command (a period without the 3D scene does not consult the
        # detour): the rest of the detour is continued from where the command is now
        ctrl._detour = mpc_candidates.feasible(u, ctrl._detour[None], c.max_du_per_step)[0]
    window = ctrl._detour[: c.horizon]
    if len(window) < c.horizon:
        window = np.concatenate([window, np.repeat(window[-1:], c.horizon - len(window), axis=0)])
    hold = np.repeat(u[None], c.horizon, axis=0)
    plans = np.stack([window, hold])
    ys, _ = ctrl._rollout(obs, plans)
    s = ctrl._plan_safety(obs, plans, ys, obstacle, scene)[0]
    if s.min() < ctrl._margins(scene)[1]:
        ctrl._detour, ctrl._detour_wait = None, d.retry_periods
        return None
    action, ctrl._detour = ctrl._detour[0], (ctrl._detour[1:] if len(ctrl._detour) > 1 else None)
    ctrl._note_plan(True, float(s.min()), scene, detour=True, plan_shape_px=ys[:, 0].mean(0))
    return action


def rms_px(diff: np.ndarray) -> np.ndarray:
    """Root-mean-square control-point distance (px) of shape-vector differences (..., 24) -> (...)."""
    return np.sqrt((bezier.split_shape_vector(diff) ** 2).sum(-1).mean((-1, -2)))


def search(ctrl, obs: dict, obstacle, scene: dict) -> np.ndarray | None:
    """(T, 6) the candidate detour (module docstring) predicted clear over its whole length with
    the smallest predicted final shape error, if that is at least 1 px below the current one; None
    otherwise or without a shape reference."""
    d = ctrl.detours
    shape, _, u = ctrl._state(obs)
    ref = obs.get("shape_ref")
    if ref is None:
        return None
    goal = goal_command(ctrl, obs, d.goal_iterations)
    paths = candidate_paths(u, goal, waypoints(u, goal, d, ctrl._rng), d, ctrl.mpc.max_du_per_step)
    hold = np.repeat(u[None, None], paths.shape[1], axis=1)
    plans = np.concatenate([paths[:1], hold, paths[1:]])  # HOLD in row 1, as `_rollout` expects
    ys, _ = ctrl._rollout(obs, plans)
    s = ctrl._plan_safety(obs, plans, ys, obstacle, scene)
    err = rms_px(ys.mean(0)[:, -1] - ref)  # (K,) px
    ok = (s.min(-1) >= ctrl._margins(scene)[1]) & (err < float(rms_px(shape - ref)) - 1.0)
    ok[HOLD] = False
    if not ok.any():
        return None
    return plans[int(np.argmin(np.where(ok, err, np.inf)))]
