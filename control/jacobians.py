"""Jacobians of the learned one-period prediction x̂(t+) = ODES(f, x(t), u, [t, t+]) with respect to u.

J = ∂x̂(t+)/∂u, (n_x, 6): px (shape, n_x = 24) or m (tip, n_x = 3) per unit of normalized command.
It is the Jacobian of the one-period prediction, i.e. how far the robot moves within one control
period per unit of command, not the static shape-to-command sensitivity. It is taken at the held
command: u = obs["u"] and, for self-models that take the previous command, u_prev = u held fixed.

Modes (`mode=`):
- "fd": the paper's central differences, Ĵ^(j) = (x̂(u + Δu e_j) − x̂(u − Δu e_j)) / (2Δu),
  Δu = `delta_u`; all 2m perturbed solves (of all ensemble members, and of the shape and the tip
  model together) batched into one solve.
- "exact": the exact derivative of the same discrete solve by forward sensitivities (the
  sensitivity ∂x/∂u integrated with x by the same RK4 steps; see selfmodel/node.py), again one
  solve for both models.
- "func": the exact derivative by torch.func.jacrev through the torchdiffeq solve (generic, the
  slowest on a CPU; the reference the tests compare the other two with).

The self-models are ensembles (selfmodel/node.py); every mode differentiates the members' mean.
The three modes agree (tested); why there are three, and the fused solve: docs/decisions.md §4-§6.
"""

from __future__ import annotations

import numpy as np
import torch

from continuum_bench.selfmodel.node import NodeModel, SelfModels

JACOBIAN_MODES = ("fd", "exact", "func")


def model_jacobian(
    model: NodeModel,
    x: np.ndarray,
    u: np.ndarray,
    mode: str = "fd",
    delta_u: float = 1e-2,
    u_prev: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The one-period prediction and its Jacobian with respect to u for one state.

    Args:
        model: a shape or tip self-model.
        x: (n_x,) state x(t): px (shape) or m (tip).
        u: (6,) held command, normalized.
        mode: "fd", "exact" or "func" (module docstring).
        delta_u: central-difference step for "fd", normalized command units.
        u_prev: (6,) command held over the period before (used by models that take it); default u
            itself, i.e. the command is being held (the controller's linearization point).

    Returns:
        (x̂(t+) (n_x,), J (n_x, 6)) as float64 arrays, in the units of x and of x per unit command.

    Raises:
        ValueError: unknown mode.
    """
    xt = torch.as_tensor(np.asarray(x, dtype=np.float32))
    ut = torch.as_tensor(np.asarray(u, dtype=np.float32))
    upt = ut if u_prev is None else torch.as_tensor(np.asarray(u_prev, dtype=np.float32))
    if mode == "fd":
        pred, jac = model.jacobian_fd(xt, ut, delta_u, u_prev=upt)
    elif mode == "exact":
        pred, jac = model.jacobian_forward(xt, ut, u_prev=upt)
    elif mode == "func":
        pred, jac = model.jacobian_func(xt, ut, u_prev=upt)
    else:
        raise ValueError(f"unknown Jacobian mode {mode!r}; use one of {JACOBIAN_MODES}")
    return pred.numpy().astype(np.float64), jac.numpy().astype(np.float64)


def selfmodel_jacobians(
    models: SelfModels,
    shape: np.ndarray,
    tip: np.ndarray,
    u: np.ndarray,
    mode: str = "fd",
    delta_u: float = 1e-2,
    fused: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Shape Jacobian Ĵ_s (24, 6) px and tip Jacobian Ĵ_p (3, 6) m per unit command at the current state.

    Args:
        models: the shape and tip self-models.
        shape: (24,) px, the current shape vector.
        tip: (3,) m, the current tip position.
        u: (6,) the command held over the period that just ended (the env's obs["u"]). The
            Jacobians are taken at u, with u_prev = u for models that take the previous command
            (NodeConfig.prev_u_input).
        mode: "fd", "exact" or "func".
        delta_u: central-difference step for "fd", normalized command units.
        fused: for "fd" and "exact", solve both models in one batched solve (selfmodel/node.py
            `PairSolver`; the same numbers as two solves to float32 round-off). Models of different
            architectures are solved separately.

    Returns:
        (Ĵ_s, Ĵ_p) as float64 arrays.

    Raises:
        ValueError: unknown mode.
    """
    pair = models.pair() if fused and mode in ("fd", "exact") else None
    if pair is None:
        _, js = model_jacobian(models.shape, shape, u, mode, delta_u)
        _, jp = model_jacobian(models.tip, tip, u, mode, delta_u)
        return js, jp
    xs = torch.as_tensor(np.asarray(shape, dtype=np.float32))
    xp = torch.as_tensor(np.asarray(tip, dtype=np.float32))
    ut = torch.as_tensor(np.asarray(u, dtype=np.float32))
    if mode == "fd":
        (_, js), (_, jp) = pair.jacobian_fd(xs, xp, ut, delta_u, u_prev=ut)
    else:
        (_, js), (_, jp) = pair.jacobian_forward(xs, xp, ut, u_prev=ut)
    return js.numpy().astype(np.float64), jp.numpy().astype(np.float64)


def damped_pinv(jac: np.ndarray, damping: float) -> np.ndarray:
    """Damped pseudo-inverse J^T (J J^T + μ² I)^-1 (= (J^T J + μ² I)^-1 J^T), (n, m) for J (m, n).

    Equal to the pseudo-inverse away from singularities, bounded near them; `damping` μ has the
    units of J.
    """
    m, n = jac.shape
    if m >= n:
        return np.linalg.solve(jac.T @ jac + damping**2 * np.eye(n), jac.T)
    return jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(m), np.eye(m))
