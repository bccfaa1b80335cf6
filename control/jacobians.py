"""Jacobians of the learned one-period prediction x̂(t+) = ODES(f, x(t), u, [t, t+]) with respect to u.

The paper estimates column j by central differences, Ĵ^(j) = (x⁺ − x⁻) / (2Δu). The Jacobian is
of the one-period prediction, so its size is how far the robot moves within one control period
per unit of command (px or m per unit u), not the static shape-to-command sensitivity.

Modes (`mode=`):
- "fd": the paper's central differences, all 2m perturbed solves (of all ensemble members, and of
  the shape and the tip model together) batched into one solve.
- "exact": the exact derivative of the same discrete solve by forward sensitivities (the
  sensitivity ∂x/∂u integrated with x by the same RK4 steps; see selfmodel/node.py), again one
  solve for both models.
- "func": the exact derivative by torch.func.jacrev through the torchdiffeq solve (generic, the
  slowest on a CPU; the reference the tests compare the other two with).

The self-models are ensembles (selfmodel/node.py); every mode differentiates the members' mean.
"""

from __future__ import annotations

import numpy as np
import torch

from continuum_bench.selfmodel.node import NodeModel, SelfModels

MODES = ("fd", "exact", "func")


def model_jacobian(model: NodeModel, x: np.ndarray, u: np.ndarray, mode: str = "fd",
                   delta_u: float = 1e-2, u_prev: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(x̂(t+), J) for one state, as float64 arrays: J has shape (n_x, 6).

    `u_prev` is the command held over the period before (needed by models that take it; default:
    u itself, i.e. the command is being held, which is the controller's linearization point)."""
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
        raise ValueError(f"unknown Jacobian mode {mode!r}; use one of {MODES}")
    return pred.numpy().astype(np.float64), jac.numpy().astype(np.float64)


def selfmodel_jacobians(models: SelfModels, shape: np.ndarray, tip: np.ndarray, u: np.ndarray,
                        mode: str = "fd", delta_u: float = 1e-2, fused: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Shape Jacobian Ĵ_s (24, 6) and tip Jacobian Ĵ_p (3, 6) at the current state.

    With `fused` (the default) "fd" and "exact" solve both models in one batched solve
    (selfmodel/node.py `PairSolver`; same numbers as two solves to float32 round-off).

    The Jacobians are taken at the held command: the next command u_new = u, and for models that
    also take the previous command (NodeConfig.prev_u_input) u_prev = u, the command held over the
    period that just ended (the env's obs["u"]).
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
    """J^T (J J^T + μ² I)^-1 (= (J^T J + μ² I)^-1 J^T): the pseudo-inverse, kept bounded near singularities."""
    m, n = jac.shape
    if m >= n:
        return np.linalg.solve(jac.T @ jac + damping**2 * np.eye(n), jac.T)
    return jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(m), np.eye(m))
