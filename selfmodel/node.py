"""Neural-ODE self-models of the shape and the tip (the paper's "Data-Driven Self-Modeling").

    dx/dt = f_NN(x, u, t),  x(t0) given,  u held over [t0, t+],
    x̂(t+) = ODES(f_NN, x(t0), u(t0), [t0, t+])          (fixed-step RK4, `rk4_steps` steps)

The shape model has x = x_s ∈ R^24 (px), the tip model x = x_p ∈ R^3 (m). Time is normalized to
τ = (t - t0) / (t+ - t0) ∈ [0, 1], so the net sees the same time range for any control period.

Normalization: the net sees z = (x - mean_x) / std_x, u (already in [-1, 1]) and τ, and returns
the rate in units of std_Δ (the spread of one-period changes): dx/dτ = std_Δ ⊙ net(z, u, τ). The
loss is the paper's ‖x̂(t+) - x(t+)‖, measured in those per-coordinate units (so pixels and metres
both matter) and averaged over the batch. (The normalization is folded into the first and last
layer's weights at every solve, so the solve itself sees plain affine layers.)

Departures from the paper, and why
----------------------------------
- **An ensemble of wider NODEs per model (`NodeConfig.n_ensemble`, default 4; `hidden` 96, was
  64).** The paper trains one shape NODE and one tip NODE. Here each of them is E NODEs of the
  paper's form, trained from different random initializations on the same samples (same loss, each
  member its own loss), and the self-model's prediction is the members' mean, x̂(t+) = (1/E) Σ_e
  ODES(f_e, x(t0), u, [0, 1]). The controller differentiates that mean (the Jacobian of the mean =
  the mean of the members' Jacobians). Why: the one-period response of the simulated robot depends
  on state the model does not see (servo lag, body velocity), so one NODE fits its u-dependence with
  a large seed-to-seed variance, and the controller is sensitive to it: where the learned segment-3
  Jacobian columns disagree with the simulator's one-period Jacobian (cosine 0.75-0.9), the command
  drifts to its bounds. Measured on the seed-0 dataset, against the simulator's Jacobian at 48
  held-out states not taken from any task (min real eigenvalue of Ĵs†Js + Ĵp†Jp, which must stay > 0 for
  the hybrid law to converge; median / 10th percentile / min), and by the final errors of 8
  regulation references (pass = ≤ 2 px and ≤ 1.5 mm):
    single NODE, 64 units:       0.83 / -0.56 / -1.81,  3/8 pass, 3 references drift to the bounds
    5 NODEs, 64 units:           1.22 /  0.24 / -2.13,  3/8 (10 NODEs: 1.23 / 0.07 / -0.20, 5/8)
    10 NODEs, 32 units:          0.55 / -0.65 / -1.79,  0/8  (a smaller net is worse)
    4 NODEs, 96 units (default): 1.19 /  0.43 /  0.10,  6/8, the two misses at 1.8 mm and 1.5 mm
    5 NODEs, 128 units:          1.11 /  0.68 /  0.01,  6/8, but over the controller-step budget
  (the single NODE is the seed-0 checkpoint of the first implementation; all rows use the same data,
  control law and references.) Ensembling removes the drifts; the width removes most of the
  remaining bias (segment-3 columns are shrunk towards zero by a net that is too small). This is not
  yet reliable: on the seed-1 dataset the same default passes 3/8 (two drift; eigenvalue median /
  p10 / min 1.12 / -0.61 / -3.93) where one 64-unit NODE passes 4/8: the segment-3 shape columns
  stay too short (0.6-0.8 of the simulator's) with every width and ensemble size tried, which points
  at the model's inputs (no velocity or servo state), not at its variance (next item). All members live in one
  batched network (per-member weights along a leading ensemble axis, `torch.baddbmm`), so training,
  the 2m perturbed solves of the finite differences and the sensitivity solve of all members are
  each one RK4 solve. `n_ensemble=1` is the paper's single NODE.
- **The previous command as an input (`NodeConfig.prev_u_input`, default on).** The paper's
  f_NN(x, u, t) sees the state and the held command only. The simulated robot's servos are
  rate-limited and its body has velocity, so the response over [t0, t+] also depends on what was
  commanded before t0, which the image-based state x does not show. Here each NODE is
  f_NN(x, u, t; u_prev) with u_prev the command held over the period before t0 (in the data: the
  previous sample's u, `Dataset.u_prev`; at control time: obs["u"], the command being held). It is
  a constant of the solve like u, so it enters the first layer's bias and costs nothing per RK4
  stage. The controller's Jacobians are ∂x̂/∂u at u = u_prev = obs["u"] (u_prev held fixed).
  Measured on the same data, law and 8 regulation references as above (default 4 × 96 ensemble;
  pass = ≤ 2 px and ≤ 1.5 mm at 10 s), without → with u_prev:
    seed-0 dataset: held-out one-step shape 1.46 → 1.11 px, tip 8.98 → 5.74 mm;  5/8 → 8/8 pass
    seed-1 dataset: held-out one-step shape 2.10 → 1.41 px, tip 13.9 → 7.90 mm;  3/8 → 7/8 pass
  (the one seed-1 miss diverges to 8.2 px / 21.7 mm). The 20-step open-loop tip rollout gets worse
  on seed 0 (6.2 → 9.6 mm) and better on seed 1 (16.4 → 14.8 mm); the shape rollout improves on
  both. It is not the paper's model, so `prev_u_input=False` gives the paper's f_NN(x, u, t).
- **One solve for both models at control time.** `PairSolver` stacks the tip model's members
  (zero-padded to the shape's state size) after the shape model's, so the controller's two
  Jacobians per step are one RK4 solve (control/jacobians.py uses it for "fd" and "exact").
- **The solver.** The issue asks for torchdiffeq. Training integrates with torchdiffeq's fixed-grid
  "rk4" (`train_solver`). The control-time solves (`solver="rk4"`, the default) use `rk4()` below,
  a hand-written copy of the same scheme (torchdiffeq's rk4 is the 3/8 rule, `rk4_alt_step_func`,
  on the same grid), because torchdiffeq's per-solve overhead (~0.65 ms on this CPU) was a third of
  the controller's step. The two agree to float32 round-off (tests/test_selfmodel.py holds them to
  1e-6); `solver="torchdiffeq"` selects torchdiffeq everywhere.

Derivatives of the prediction with respect to u (the Jacobians of control/) come in three ways:
`jacobian_fd` (the paper's central differences, all 2m perturbed solves of all members in one
batched solve), `jacobian_forward` (exact: the sensitivity S = ∂x/∂u integrated with x by the same
RK4 steps, which is the derivative of the discrete solve; the MLP's Jacobian-vector products are
written out below), and `jacobian_func` (exact: torch.func.jacrev through the torchdiffeq solve;
generic but slower on a CPU because of per-operation overhead, and the reference the tests compare
the other two with). Tests hold the three together.
"""

from __future__ import annotations

import json
import math
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torchdiffeq import odeint

from continuum_bench.envs.backend import N_INPUTS
from continuum_bench.selfmodel.bezier import SHAPE_DIM

CHECKPOINT_SCHEMA = "continuum_bench.selfmodel"
CHECKPOINT_VERSION = 3  # 3: prev_u_input; 2: ensemble weights (E, in, out) per layer; 1: single nn.Linear MLPs
SOLVERS = ("rk4", "torchdiffeq")


class CheckpointError(ValueError):
    """A checkpoint is missing, of another schema, or does not match the code."""


@dataclass(frozen=True, kw_only=True)
class NodeConfig:
    hidden: int = 96  # tanh units per hidden layer (64 before the ensemble; see the docstring)
    n_hidden_layers: int = 2
    rk4_steps: int = 2  # fixed RK4 steps over one control period
    n_ensemble: int = 4  # NODEs per model, averaged (1 = the paper's single NODE); see the docstring
    epochs: int = 1500  # full-batch Adam iterations
    lr: float = 3e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.15  # the last part of every episode is held out (contiguous, for rollouts)
    seed: int = 0
    prev_u_input: bool = True  # the net also sees the command held over the period before t0 (docstring)
    solver: str = "rk4"  # control-time solves: "rk4" (rk4() below) | "torchdiffeq"
    train_solver: str = "torchdiffeq"  # the training solve (same scheme; see the docstring)

    def __post_init__(self):
        if self.solver not in SOLVERS or self.train_solver not in SOLVERS:
            raise ValueError(f"solver and train_solver must be one of {SOLVERS}")
        if min(self.hidden, self.n_hidden_layers, self.rk4_steps, self.n_ensemble, self.epochs) < 1:
            raise ValueError("hidden, n_hidden_layers, rk4_steps, n_ensemble and epochs must be >= 1")


_THIRD, _TWO_THIRDS = 1.0 / 3.0, 2.0 / 3.0


def rk4(func, y0, n_steps: int):
    """Integrate dy/dτ = func(τ, y) over τ ∈ [0, 1] in `n_steps` equal steps; return y(1).

    The scheme and grid of torchdiffeq's fixed-grid "rk4" (the 3/8 rule of `rk4_alt_step_func`),
    without its per-call bookkeeping. `y0` is a tensor or a tuple of tensors (then func returns a
    tuple too). τ is passed as a Python float.
    """
    single = not isinstance(y0, tuple)
    f = (lambda t, s: (func(t, s[0]),)) if single else func
    y = (y0,) if single else y0
    dt = 1.0 / n_steps
    for i in range(n_steps):
        t0 = i * dt
        t1 = 1.0 if i == n_steps - 1 else (i + 1) * dt
        k1 = f(t0, y)
        k2 = f(t0 + dt * _THIRD, tuple(torch.add(a, b, alpha=dt * _THIRD) for a, b in zip(y, k1)))
        k3 = f(t0 + dt * _TWO_THIRDS,
               tuple(torch.add(a, torch.add(b, c, alpha=-_THIRD), alpha=dt) for a, b, c in zip(y, k2, k1)))
        k4 = f(t1, tuple(torch.add(a, (b1 - b2).add_(b3), alpha=dt) for a, b1, b2, b3 in zip(y, k1, k2, k3)))
        y = tuple(torch.add(a, torch.add(b1, b2 + b3, alpha=3.0).add_(b4), alpha=dt * 0.125)
                  for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4))
    return y[0] if single else y


class VectorField(nn.Module):
    """f_e(τ, x) for a held command u, for E ensemble members at once: tanh MLPs on (z, u, τ[, u_prev]).

    Layer l of member e is h ↦ h @ W_l[e] + b_l[e] with W_l of shape (E, in, out); inputs and
    states carry the member axis first, (E, B, ·). With `n_prev` > 0 the first layer also takes
    the previous command u_prev (n_prev numbers), a constant over the solve like u.
    """

    def __init__(self, n_x: int, n_u: int, hidden: int, n_hidden_layers: int, n_ensemble: int = 1,
                 n_prev: int = 0):
        super().__init__()
        dims = [n_x + n_u + 1 + n_prev] + [hidden] * n_hidden_layers + [n_x]
        self.n_x, self.n_u, self.n_ensemble, self.n_prev = n_x, n_u, n_ensemble, n_prev
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            bound = 1.0 / math.sqrt(a)  # nn.Linear's default initialization, per member
            self.weights.append(nn.Parameter(torch.empty(n_ensemble, a, b).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n_ensemble, 1, b).uniform_(-bound, bound)))
        self.register_buffer("x_mean", torch.zeros(n_x))
        self.register_buffer("x_std", torch.ones(n_x))
        self.register_buffer("delta_std", torch.ones(n_x))

    def folded(self) -> tuple:
        """The weights as the solve uses them: (Wz, b0, wt, Wu, hidden [(W, b)], WL, bL, Wprev).

        The first layer is split into its x part (with the input normalization folded in: z @ W =
        x @ (W / std_x) − (mean_x / std_x) @ W), its u part, its τ row, its u_prev part (None
        without one) and its bias; the last layer has the output scale std_Δ folded in.
        Differentiable (training goes through it).
        """
        n_x, n_u = self.n_x, self.n_u
        w0 = self.weights[0]
        wx = w0[:, :n_x]
        b0 = self.biases[0] - torch.matmul(self.x_mean / self.x_std, wx)[:, None]
        hid = [(w, b) for w, b in zip(self.weights[1:-1], self.biases[1:-1])]
        wprev = w0[:, n_x + n_u + 1 :] if self.n_prev else None
        return (wx / self.x_std[:, None], b0, w0[:, n_x + n_u : n_x + n_u + 1], w0[:, n_x : n_x + n_u], hid,
                self.weights[-1] * self.delta_std, self.biases[-1] * self.delta_std, wprev)

    @staticmethod
    def hold(folded: tuple, u: torch.Tensor, u_prev: torch.Tensor | None = None) -> tuple:
        """The per-solve constants for held commands u ((B, n_u) or (E, B, n_u)): c = u @ Wu + b0
        (+ u_prev @ Wprev for a field that takes the previous command; u_prev broadcasts against u)."""
        wz, b0, wt, wu, hid, wl, bl, wprev = folded
        c = torch.matmul(u, wu) + b0
        if wprev is not None:
            if u_prev is None:
                raise ValueError("this self-model also takes the previous command (NodeConfig.prev_u_input); "
                                 "pass u_prev, the command held over the period before t0")
            c = c + torch.matmul(u_prev, wprev)
        return wz, c, wt, wu, hid, wl, bl

    def held(self, u: torch.Tensor, u_prev: torch.Tensor | None = None) -> tuple:
        return self.hold(self.folded(), u, u_prev)

    @staticmethod
    def rate(p: tuple, t, x: torch.Tensor) -> torch.Tensor:
        """dx/dτ (E, B, n_x) at states x (E, B, n_x), for the constants p of `hold`."""
        wz, c, wt, _, hid, wl, bl = p
        h = torch.tanh(torch.baddbmm(torch.add(c, wt, alpha=float(t)), x, wz))
        for w, b in hid:
            h = torch.tanh(torch.baddbmm(b, h, w))
        return torch.baddbmm(bl, h, wl)

    @staticmethod
    def rate_with_tangent(p: tuple, t, x: torch.Tensor, s: torch.Tensor):
        """f and its derivative along u: x (E, 1, n_x), s = ∂x/∂u as rows (E, n_u, n_x).

        Returns f (E, 1, n_x) and ∂f/∂x · s + ∂f/∂u as rows (E, n_u, n_x) (exact, by the chain rule).
        """
        wz, c, wt, wu, hid, wl, bl = p
        h = torch.tanh(torch.baddbmm(torch.add(c, wt, alpha=float(t)), x, wz))
        dh = torch.baddbmm(wu, s, wz).mul_(torch.addcmul(torch.ones_like(h), h, h, value=-1.0))
        for w, b in hid:
            h = torch.tanh(torch.baddbmm(b, h, w))
            dh = torch.bmm(dh, w).mul_(torch.addcmul(torch.ones_like(h), h, h, value=-1.0))
        return torch.baddbmm(bl, h, wl), torch.bmm(dh, wl)


class NodeModel(nn.Module):
    """One self-model: the mean of E neural ODEs, x̂(t+) = mean_e ODES(f_e, x(t0), u, [0, 1])."""

    def __init__(self, n_x: int, config: NodeConfig = NodeConfig()):
        super().__init__()
        self.config = config
        self.field = VectorField(n_x, N_INPUTS, config.hidden, config.n_hidden_layers, config.n_ensemble,
                                 N_INPUTS if config.prev_u_input else 0)
        self.register_buffer("t_span", torch.tensor([0.0, 1.0]))

    @property
    def n_x(self) -> int:
        return self.field.n_x

    @property
    def n_ensemble(self) -> int:
        return self.field.n_ensemble

    def _solve(self, func, y0, solver: str):
        if solver == "rk4":
            return rk4(func, y0, self.config.rk4_steps)
        if solver != "torchdiffeq":
            raise ValueError(f"unknown solver {solver!r}; use one of {SOLVERS}")
        out = odeint(func, y0, self.t_span, method="rk4", options={"step_size": 1.0 / self.config.rk4_steps})
        return tuple(o[-1] for o in out) if isinstance(y0, tuple) else out[-1]

    @property
    def uses_prev_u(self) -> bool:
        """Whether the prediction also depends on u_prev, the command held over the period before t0."""
        return self.field.n_prev > 0

    def members(self, x0: torch.Tensor, u: torch.Tensor, solver: str | None = None,
                u_prev: torch.Tensor | None = None) -> torch.Tensor:
        """Every member's x̂(t+), (E, B, n_x), for x0 (B, n_x) or (E, B, n_x) and u (B, 6) or (E, B, 6).

        `u_prev` (same shapes as u, or broadcastable) is the command held before t0; it is needed by
        a model with `uses_prev_u` and ignored by one without."""
        if x0.dim() == 2:
            x0 = x0.expand(self.n_ensemble, *x0.shape)
        p = self.field.held(u, u_prev)
        return self._solve(lambda t, x: self.field.rate(p, t, x), x0, solver or self.config.solver)

    def forward(self, x0: torch.Tensor, u: torch.Tensor, solver: str | None = None,
                u_prev: torch.Tensor | None = None) -> torch.Tensor:
        """The mean prediction x̂(t+) for x0 (..., n_x), held commands u (..., 6) and (models with
        `uses_prev_u`) the commands u_prev (..., 6) held over the period before."""
        shapes = [x0.shape[:-1], u.shape[:-1]] + ([u_prev.shape[:-1]] if u_prev is not None else [])
        batch = torch.broadcast_shapes(*shapes)
        x = x0.expand(*batch, self.n_x).reshape(-1, self.n_x)
        uu = u.expand(*batch, u.shape[-1]).reshape(-1, u.shape[-1])
        up = None if u_prev is None else u_prev.expand(*batch, u_prev.shape[-1]).reshape(-1, u_prev.shape[-1])
        return self.members(x, uu, solver, up).mean(0).reshape(*batch, self.n_x)

    def set_normalization(self, x: np.ndarray, delta: np.ndarray) -> None:
        f = self.field
        f.x_mean.copy_(torch.as_tensor(x.mean(0), dtype=torch.float32))
        f.x_std.copy_(torch.as_tensor(np.maximum(x.std(0), 1e-6), dtype=torch.float32))
        f.delta_std.copy_(torch.as_tensor(np.maximum(delta.std(0), 1e-6), dtype=torch.float32))

    # -- Jacobians ∂x̂(t+)/∂u of the mean prediction at one state (x (n_x,), u (6,)) -------------
    @torch.no_grad()
    def jacobian_fd(self, x: torch.Tensor, u: torch.Tensor, delta_u: float = 1e-2,
                    solver: str | None = None, u_prev: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The paper's central differences; all 2m perturbed solves of all members in one solve.

        Returns (x̂(t+), J). J is ∂x̂/∂u with u_prev (if the model takes it) held fixed."""
        m = u.shape[-1]
        eye = torch.eye(m, dtype=u.dtype)
        us = torch.cat([u + delta_u * eye, u - delta_u * eye, u[None]], dim=0)
        out = self.members(x.expand(2 * m + 1, self.n_x), us, solver, _row(u_prev)).mean(0)
        jac = (out[:m] - out[m : 2 * m]).T / (2 * delta_u)
        return out[-1], jac

    @torch.no_grad()
    def jacobian_forward(self, x: torch.Tensor, u: torch.Tensor, solver: str | None = None,
                         u_prev: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact Jacobian of the discrete solve by forward sensitivities. Returns (x̂(t+), J)."""
        e, m = self.n_ensemble, u.shape[-1]
        p = self.field.held(u.reshape(1, 1, m), None if u_prev is None else u_prev.reshape(1, 1, m))
        x0 = x.reshape(1, 1, self.n_x).expand(e, 1, self.n_x)
        s0 = torch.zeros(e, m, self.n_x, dtype=x.dtype)
        xs, ss = self._solve(lambda t, y: self.field.rate_with_tangent(p, t, *y), (x0, s0),
                             solver or self.config.solver)
        return xs.mean(0)[0], ss.mean(0).T

    def jacobian_func(self, x: torch.Tensor, u: torch.Tensor,
                      u_prev: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact Jacobian by torch.func.jacrev through the torchdiffeq solve. Returns (x̂(t+), J)."""
        from torch.func import jacrev

        def f(uu):
            return self(x, uu, solver="torchdiffeq", u_prev=u_prev)

        with torch.no_grad():
            pred = f(u)
        jac = jacrev(f)(u)
        return pred, jac.detach()


def _row(u_prev: torch.Tensor | None) -> torch.Tensor | None:
    return None if u_prev is None else u_prev.reshape(1, -1)


def _dataset_arrays(ds, which: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if which == "shape":
        return ds.shape_t0.astype(np.float64), ds.u.astype(np.float64), ds.shape_t1.astype(np.float64)
    return ds.tip_t0.astype(np.float64), ds.u.astype(np.float64), ds.tip_t1.astype(np.float64)


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(a, dtype=torch.float32)


def split_indices(episode: np.ndarray, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Hold out the last `val_fraction` of every episode (contiguous, so rollouts can be checked)."""
    train, val = [], []
    for e in np.unique(episode):
        idx = np.flatnonzero(episode == e)
        n_val = int(round(len(idx) * val_fraction))
        train.append(idx[: len(idx) - n_val])
        val.append(idx[len(idx) - n_val :])
    return np.concatenate(train), np.concatenate(val)


def train_model(ds, which: str, config: NodeConfig = NodeConfig(), progress: bool = True) -> tuple[NodeModel, dict]:
    """Fit one model (which = "shape" | "tip") on the training split; return it and its history.

    All ensemble members are fitted together (one batched solve per iteration); each member's loss
    is the paper's ‖x̂ − x‖ of its own prediction, and the members' losses are summed, so a
    member's gradient does not depend on the others.
    """
    from tqdm import trange

    torch.manual_seed(config.seed)
    x0, u, x1 = _dataset_arrays(ds, which)
    tr, _ = split_indices(ds.episode, config.val_fraction)
    model = NodeModel(x0.shape[1], config)
    model.set_normalization(x0[tr], x1[tr] - x0[tr])
    X0, U, X1, UP = (_tensor(a[tr]) for a in (x0, u, x1, ds.u_prev))
    scale = model.field.delta_std
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.epochs, eta_min=config.lr * 0.02)
    losses = []
    t0, c0 = time.perf_counter(), time.process_time()
    bar = trange(config.epochs, desc=f"train {which} NODE x{config.n_ensemble}", unit="epoch", disable=not progress)
    for _ in bar:
        opt.zero_grad()
        pred = model.members(X0, U, config.train_solver, UP)  # (E, n, n_x)
        per_member = torch.linalg.vector_norm((pred - X1) / scale, dim=-1).mean(-1)  # the paper's ‖x̂ - x‖
        per_member.sum().backward()
        opt.step()
        sched.step()
        losses.append(float(per_member.detach().mean()))
        if len(losses) % 50 == 0:
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
    return model.eval(), {"loss": losses, "train_s": time.perf_counter() - t0, "train_cpu_s": time.process_time() - c0}


@torch.no_grad()
def one_step_errors(model: NodeModel, ds, which: str, idx: np.ndarray) -> np.ndarray:
    """Per-sample prediction errors on idx: per-point px (shape, (n, 12)) or m (tip, (n,))."""
    x0, u, x1 = _dataset_arrays(ds, which)
    pred = model(_tensor(x0[idx]), _tensor(u[idx]), u_prev=_tensor(ds.u_prev[idx])).numpy()
    return _point_errors(pred - x1[idx], which)


def _point_errors(diff: np.ndarray, which: str) -> np.ndarray:
    if which == "shape":
        half = SHAPE_DIM // 2
        return np.hypot(diff[..., :half], diff[..., half:])
    return np.linalg.norm(diff, axis=-1)


@torch.no_grad()
def rollout_errors(model: NodeModel, ds, which: str, idx: np.ndarray, horizon: int = 20) -> np.ndarray:
    """Open-loop rollouts of `horizon` steps from every held-out start with a full window ahead.

    Returns the error after `horizon` steps per window: mean point px (shape) or m (tip).
    """
    x0, u, x1 = _dataset_arrays(ds, which)
    idx_set = set(idx.tolist())
    starts = [i for i in idx if all((i + k) in idx_set and ds.episode[i + k] == ds.episode[i] for k in range(horizon))]
    if not starts:
        return np.zeros(0)
    starts = np.array(starts)
    x = _tensor(x0[starts])
    for k in range(horizon):  # within a window, the command held before step k is u of step k-1
        x = model(x, _tensor(u[starts + k]), u_prev=_tensor(ds.u_prev[starts + k]))
    err = _point_errors(x.numpy() - x1[starts + horizon - 1], which)
    return err.mean(-1) if which == "shape" else err


def _pad_cols(t: torch.Tensor, n: int) -> torch.Tensor:
    return torch.nn.functional.pad(t, (0, n - t.shape[-1]))


def _pad_rows(t: torch.Tensor, n: int) -> torch.Tensor:
    return torch.nn.functional.pad(t, (0, 0, 0, n - t.shape[-2]))


class PairSolver:
    """The shape and the tip model in one solve, for the controller's two Jacobians per step.

    Both models have the same architecture, so the tip model's members are padded to the shape's
    state size (zero input rows and zero output columns: the padded coordinates start at 0, stay 0
    and influence nothing) and stacked after the shape's members on the ensemble axis; one RK4
    solve of 2E members then gives both predictions and both Jacobians, which halves the per-step
    operator count. The result equals the two separate solves to float32 round-off (tested).
    The stacked weights are cached and rebuilt when any parameter or buffer changes.
    """

    def __init__(self, shape: NodeModel, tip: NodeModel):
        a, b = shape.config, tip.config
        if not self.compatible(shape, tip):
            raise ValueError("PairSolver needs two models of the same architecture and solver")
        self.shape, self.tip = shape, tip
        self._key = None
        self._folded = None

    @staticmethod
    def compatible(shape: NodeModel, tip: NodeModel) -> bool:
        a, b = shape.config, tip.config
        return (a.hidden, a.n_hidden_layers, a.n_ensemble, a.rk4_steps, a.solver, a.prev_u_input) == \
            (b.hidden, b.n_hidden_layers, b.n_ensemble, b.rk4_steps, b.solver, b.prev_u_input)

    def _tensors(self):
        return [*self.shape.parameters(), *self.shape.buffers(), *self.tip.parameters(), *self.tip.buffers()]

    @torch.no_grad()
    def folded(self) -> tuple:
        key = tuple((id(t), t._version) for t in self._tensors())
        if key != self._key:
            n = self.shape.n_x
            s, t = self.shape.field.folded(), self.tip.field.folded()
            wz = torch.cat([s[0], _pad_rows(t[0], n)])
            hid = [(torch.cat([ws, wt]), torch.cat([bs, bt])) for (ws, bs), (wt, bt) in zip(s[4], t[4])]
            wprev = None if s[7] is None else torch.cat([s[7], t[7]])
            self._folded = (wz, torch.cat([s[1], t[1]]), torch.cat([s[2], t[2]]), torch.cat([s[3], t[3]]), hid,
                            torch.cat([s[5], _pad_cols(t[5], n)]), torch.cat([s[6], _pad_cols(t[6], n)]), wprev)
            self._key = key
        return self._folded

    def _x0(self, x_s: torch.Tensor, x_p: torch.Tensor, rows: int) -> torch.Tensor:
        e, n = self.shape.n_ensemble, self.shape.n_x
        return torch.cat([x_s.reshape(1, 1, n).expand(e, rows, n),
                          _pad_cols(x_p.reshape(1, 1, -1), n).expand(e, rows, n)])

    def _split(self, y: torch.Tensor):
        e = self.shape.n_ensemble
        return y[:e].mean(0), y[e:, :, : self.tip.n_x].mean(0)

    @torch.no_grad()
    def jacobian_fd(self, x_s, x_p, u, delta_u: float = 1e-2, u_prev=None):
        """((x̂_s, J_s), (x̂_p, J_p)) by central differences, like NodeModel.jacobian_fd."""
        m = u.shape[-1]
        eye = torch.eye(m, dtype=u.dtype)
        us = torch.cat([u + delta_u * eye, u - delta_u * eye, u[None]], dim=0)
        p = VectorField.hold(self.folded(), us, _row(u_prev))
        out = self.shape._solve(lambda t, x: VectorField.rate(p, t, x), self._x0(x_s, x_p, 2 * m + 1),
                                self.shape.config.solver)
        res = []
        for o in self._split(out):
            res.append((o[-1], (o[:m] - o[m : 2 * m]).T / (2 * delta_u)))
        return tuple(res)

    @torch.no_grad()
    def jacobian_forward(self, x_s, x_p, u, u_prev=None):
        """((x̂_s, J_s), (x̂_p, J_p)) by forward sensitivities, like NodeModel.jacobian_forward."""
        m = u.shape[-1]
        p = VectorField.hold(self.folded(), u.reshape(1, 1, m), None if u_prev is None else u_prev.reshape(1, 1, m))
        x0 = self._x0(x_s, x_p, 1)
        s0 = torch.zeros(x0.shape[0], m, x0.shape[-1], dtype=x0.dtype)
        xs, ss = self.shape._solve(lambda t, y: VectorField.rate_with_tangent(p, t, *y), (x0, s0),
                                   self.shape.config.solver)
        (ps, pp), (js, jp) = self._split(xs), self._split(ss)
        return (ps[0], js.T), (pp[0], jp.T)


@dataclass
class SelfModels:
    """The pair the controllers use, with the metadata that made them."""

    shape: NodeModel
    tip: NodeModel
    meta: dict
    _pair: PairSolver | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def control_dt_s(self) -> float:
        return float(self.meta["control_dt_s"])

    def pair(self) -> PairSolver | None:
        """The fused shape+tip solver (None when the two models differ in architecture)."""
        if self._pair is None or self._pair.shape is not self.shape or self._pair.tip is not self.tip:
            self._pair = PairSolver(self.shape, self.tip) if PairSolver.compatible(self.shape, self.tip) else None
        return self._pair


def train_selfmodels(ds, config: NodeConfig = NodeConfig(), progress: bool = True) -> tuple[SelfModels, dict]:
    """Train both models and evaluate them on the held-out split. Returns (models, report)."""
    _, val = split_indices(ds.episode, config.val_fraction)
    report = {"n_train": int(len(ds) - len(val)), "n_val": int(len(val))}
    models = {}
    t0 = time.perf_counter()
    for which in ("shape", "tip"):
        model, hist = train_model(ds, which, config, progress)
        models[which] = model
        one = one_step_errors(model, ds, which, val)
        roll = rollout_errors(model, ds, which, val)
        # the do-nothing predictor x(t+) = x(t0), for scale
        x0, _, x1 = _dataset_arrays(ds, which)
        still = _point_errors(x0[val] - x1[val], which)
        unit, k = ("px", 1.0) if which == "shape" else ("mm", 1e3)
        report[which] = {
            f"one_step_mean_{unit}": float(one.mean() * k),
            f"one_step_p95_{unit}": float(np.percentile(one, 95) * k),
            f"hold_baseline_mean_{unit}": float(still.mean() * k),
            f"rollout20_mean_{unit}": float(roll.mean() * k) if len(roll) else None,
            "rollout_windows": int(len(roll)),
            "final_loss": hist["loss"][-1],
            "train_s": hist["train_s"],
            "train_cpu_s": hist["train_cpu_s"],  # CPU time of this process (wall time above is load-dependent)
            "n_ensemble": config.n_ensemble,
        }
    report["train_s_total"] = time.perf_counter() - t0
    meta = {
        "schema": CHECKPOINT_SCHEMA,
        "schema_version": CHECKPOINT_VERSION,
        "node_config": asdict(config),
        "dataset_meta": ds.meta,
        "control_dt_s": ds.control_dt_s,
        "report": report,
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version()},
    }
    return SelfModels(models["shape"], models["tip"], meta), report


def save_selfmodels(sm: SelfModels, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"meta_json": json.dumps(sm.meta), "shape": sm.shape.state_dict(), "tip": sm.tip.state_dict()}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    path.with_suffix(".json").write_text(json.dumps(sm.meta, indent=2))
    return path


def load_selfmodels(path: str | Path) -> SelfModels:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint; train one with `continuum-bench train selfmodel`")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc})") from exc
    if not isinstance(blob, dict) or "meta_json" not in blob:
        raise CheckpointError(f"{path}: not a continuum_bench self-model checkpoint")
    meta = json.loads(blob["meta_json"])
    if meta.get("schema") != CHECKPOINT_SCHEMA or meta.get("schema_version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: schema {meta.get('schema')!r} version {meta.get('schema_version')!r}; this code reads "
            f"{CHECKPOINT_SCHEMA!r} version {CHECKPOINT_VERSION}. Train again with `continuum-bench train selfmodel`."
        )
    try:
        config = NodeConfig(**meta["node_config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: its NodeConfig does not match this code ({exc}); train again") from exc
    models = []
    for which, n_x in (("shape", SHAPE_DIM), ("tip", 3)):
        m = NodeModel(n_x, config)
        try:
            m.load_state_dict(blob[which])
        except (KeyError, RuntimeError) as exc:
            raise CheckpointError(f"{path}: the {which} model does not match NodeConfig {config} ({exc})") from exc
        models.append(m.eval())
    return SelfModels(models[0], models[1], meta)
