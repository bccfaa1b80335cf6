"""node_mpc's candidate command plans, all feasible by construction.

A plan is (H, 6) absolute commands over H control periods; a batch is (K, H, 6). Feasible means
|Δu| ≤ `max_du` per axis and period (the servo rate limit the hybrid law also respects) and
u ∈ [−1, 1] (`feasible` projects onto both, period by period from the current command u0).

Every batch starts with the fixed candidates, in rows `HYBRID` (the hybrid law's command continued
at the same rate), `HOLD` (the current command held) and `WARM` (the best plan of the last period
shifted by one period, the warm start); then, when enabled:
- `detours`: 2m two-phase plans, one input ramped up or down at the rate limit for a third of the
  horizon, then the hybrid law's motion: the sideways moves around an obstacle that random samples
  rarely find;
- `staged`: the hybrid law solved with the inputs of one or two segments only (`SEGMENT_SUBSETS`,
  6 plans), as the obstacle witnesses move one segment at a time;
- `ramp` (once the planner is stuck): a straight line to the linearized models' goal (the law's
  Gauss-Newton step) at a slow rate, then held: the middle way between HYBRID, whose constant rate
  runs far past the goal over the horizon, and HOLD;
and last the random plans (`with_random_plans`): MPPI-style random walks of the command change
around a mean plan, of which a fraction are projected onto the null space of the tip Jacobian and
centred on the position controller's own plan (body motions that leave the tip to the tip term).
"""

from __future__ import annotations

from collections.abc import Callable
from itertools import combinations

import numpy as np

from continuum_bench.contracts import N_INPUTS, N_SEGMENTS

HYBRID, HOLD, WARM = 0, 1, 2  # rows of the fixed candidates in every batch of plans
# The staged candidates move these segments only (0 = base segment): every non-empty proper subset.
SEGMENT_SUBSETS = tuple(c for n in range(1, N_SEGMENTS) for c in combinations(range(N_SEGMENTS), n))


def feasible(u0: np.ndarray, plans: np.ndarray, max_du: float) -> np.ndarray:
    """Project (K, H, 6) plans onto the rate limit `max_du` and the bounds, period by period from u0."""
    out = np.empty_like(plans)
    prev = np.broadcast_to(u0, plans[:, 0].shape)
    for k in range(plans.shape[1]):  # np.clip(x, lo, hi), written as the ufuncs it is (they are cheaper to call)
        step = np.minimum(np.maximum(plans[:, k] - prev, -max_du), max_du)
        prev = np.minimum(np.maximum(prev + step, -1.0), 1.0, out=out[:, k])
    return out


def rate_limited(u0: np.ndarray, command: np.ndarray, max_du: float) -> np.ndarray:
    """(6,) `command` moved at most `max_du` per axis from u0 and kept in [−1, 1]: the last guard
    on every command node_mpc sends, whichever of its paths computed it."""
    return np.clip(u0 + np.clip(command - u0, -max_du, max_du), -1.0, 1.0)


def scaled_to_cap(step: np.ndarray, cap: float) -> np.ndarray:
    """(6,) `step` scaled down, direction kept, so that its largest component is at most `cap`."""
    n = float(np.abs(step).max())
    return step * (cap / n) if n > cap else step


def with_random_plans(
    rng: np.random.Generator,
    u0: np.ndarray,
    mean: np.ndarray,
    fixed: list[np.ndarray],
    n: int,
    std: float,
    tip_null: np.ndarray,
    tip_plan: np.ndarray,
    null_space_fraction: float,
    max_du: float,
) -> np.ndarray:
    """The fixed candidates (rows HYBRID, HOLD, WARM, ...) and n random plans around `mean` (H, 6), all feasible.

    The random plans are cumulative sums of N(0, std²) command changes; `null_space_fraction` of
    them are projected onto the null space of the tip Jacobian (`tip_null`, 6 × 6) and centred on
    `tip_plan`, the position controller's own plan.
    """
    horizon = mean.shape[0]
    steps = rng.normal(0.0, std, (n, horizon, N_INPUTS))
    n_null = int(round(null_space_fraction * n))
    steps[:n_null] = steps[:n_null] @ tip_null.T
    steps = steps.cumsum(axis=1)
    centres = np.concatenate(
        [np.broadcast_to(tip_plan, (n_null, *mean.shape)), np.broadcast_to(mean, (n - n_null, *mean.shape))]
    )
    random = feasible(u0, centres + steps, max_du)
    return np.concatenate([feasible(u0, np.stack(fixed), max_du), random])


def detours(u: np.ndarray, u_hybrid: np.ndarray, horizon: int, max_du: float) -> list[np.ndarray]:
    """2m two-phase plans: one input ramped up or down at `max_du` per period for the first third of
    the horizon (a sideways move out of the obstacle's way), then the hybrid law's motion (its step
    `u_hybrid − u` per period) continued from there."""
    m = max(1, horizon // 3)
    k = np.arange(1, horizon + 1)
    out = []
    for j in range(N_INPUTS):
        for sign in (1.0, -1.0):
            plan = np.repeat(u[None], horizon, axis=0) + np.clip(k - m, 0, None)[:, None] * (u_hybrid - u)
            plan[:, j] = u[j] + sign * max_du * np.minimum(k, m) + np.clip(k - m, 0, None) * (u_hybrid[j] - u[j])
            out.append(plan)
    return out


def staged(u: np.ndarray, horizon: int, step: Callable[[np.ndarray], np.ndarray]) -> list[np.ndarray]:
    """One plan per `SEGMENT_SUBSETS` entry: `step(mask)` is the next command of the hybrid law solved
    with the masked inputs only (mask (6,): 1 on the subset's inputs, else 0), continued over the horizon."""
    steps = np.arange(1, horizon + 1)[:, None]
    out = []
    for segments in SEGMENT_SUBSETS:
        mask = np.zeros(N_INPUTS)
        for seg in segments:
            mask[2 * seg : 2 * seg + 2] = 1.0
        out.append(u + steps * (step(mask) - u))
    return out


def ramp(u: np.ndarray, goal: np.ndarray, horizon: int, rate: float) -> np.ndarray:
    """(H, 6): from u straight to `goal` at `rate` per period on the largest axis, then held there."""
    d = np.clip(goal, -1.0, 1.0) - u
    n = float(np.abs(d).max())
    k = np.arange(1, horizon + 1)[:, None]
    return u + d * (np.minimum(1.0, k * rate / n) if n > 0 else np.zeros_like(k, dtype=float))
