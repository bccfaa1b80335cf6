"""The self-models: shape and tip neural ODEs, each an ensemble mean, and their Jacobians.

    x̂(t+) = (1/E) Σ_e ODES(f_e, x(t0), u, [0, 1])          (f_e and the RK4 solve: selfmodel/ode.py)

`NodeModel` is one self-model: x = x_s (24,) px for the shape model, x = x_p (3,) m for the tip
model; u ∈ [-1, 1]^6 is held over the control period; with `NodeConfig.prev_u_input` the nets
also see u_prev (6,), the command held over the period before t0. E = `NodeConfig.n_ensemble`
members of `NodeConfig.hidden` tanh units per layer are trained from different initializations,
and the prediction is their mean. `NodeConfig(n_ensemble=1, prev_u_input=False)` is the paper's
single f_NN(x, u, t). The departures from the paper and their measurements: docs/decisions.md
§1-§5.

Jacobians J = ∂x̂(t+)/∂u (n_x, 6) of the mean prediction at one state, px or m per unit command,
with u_prev held fixed where the model takes it:
- `jacobian_fd`: the paper's central differences, Ĵ^(j) = (x̂(u + Δu e_j) − x̂(u − Δu e_j)) / (2Δu),
  all 2m perturbed solves of all members in one batched solve;
- `jacobian_forward`: exact, by forward sensitivities S = ∂x/∂u integrated with x through the same
  RK4 steps (the derivative of the discrete solve);
- `jacobian_func`: exact, by torch.func.jacrev through the torchdiffeq solve (generic; the
  reference the tests compare the other two with).
Each returns (x̂(t+) (n_x,), J). The three agree (tested).

`PairSolver` stacks the tip model's members, zero-padded to the shape model's state size, after
the shape model's members, so one solve gives both predictions and both Jacobians (`fd` and
`exact`); it equals two separate solves to float32 round-off. `SelfModels` is the pair the
controllers use, with the metadata that made it (`control_dt_s`, training report, dataset meta);
`SelfModels.pair()` is None when the two models differ in architecture.

Checkpoints (`save_selfmodels` / `load_selfmodels`, continuum_bench.checkpoint): both state dicts
plus JSON metadata (schema, version, NodeConfig, dataset meta, training report, sha256).
`load_selfmodels` raises `CheckpointError` for a missing, unreadable, altered or mismatched file.
Training: selfmodel/training.py.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from continuum_bench.checkpoint import CheckpointError, config_from_dict, load_torch, save_torch, tensors_digest
from continuum_bench.contracts import N_INPUTS, SHAPE_DIM, TIP_DIM
from continuum_bench.selfmodel.ode import SOLVERS, VectorField, integrate

CHECKPOINT_SCHEMA = "continuum_bench.selfmodel"
CHECKPOINT_VERSION = 4  # 4: sha256 in the metadata; 3: prev_u_input; 2: ensemble weights; 1: single MLPs
RETRAIN_HINT = "Train again with `continuum-bench train selfmodel` (eval retrains a cached one by itself)"


@dataclass(frozen=True, kw_only=True)
class NodeConfig:
    """Architecture, training and solver settings of one self-model (both models use the same)."""

    hidden: int = 96  # tanh units per hidden layer
    n_hidden_layers: int = 2
    rk4_steps: int = 2  # fixed RK4 steps over one control period
    n_ensemble: int = 4  # NODEs per model, averaged (1: the paper's single NODE)
    epochs: int = 1500  # full-batch Adam iterations
    lr: float = 3e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.15  # the last part of every episode is held out (contiguous, for rollouts)
    seed: int = 0
    prev_u_input: bool = True  # nets also see u_prev (False: the paper's f(x, u, t))
    solver: str = "rk4"  # control-time solves, one of ode.SOLVERS
    train_solver: str = "torchdiffeq"  # the training solve (same scheme)

    def __post_init__(self):
        if self.solver not in SOLVERS or self.train_solver not in SOLVERS:
            raise ValueError(f"solver and train_solver must be one of {SOLVERS}")
        if min(self.hidden, self.n_hidden_layers, self.rk4_steps, self.n_ensemble, self.epochs) < 1:
            raise ValueError("hidden, n_hidden_layers, rk4_steps, n_ensemble and epochs must be >= 1")


class NodeModel(nn.Module):
    """One self-model: the mean of E neural ODEs, x̂(t+) = mean_e ODES(f_e, x(t0), u, [0, 1])."""

    def __init__(self, n_x: int, config: NodeConfig = NodeConfig()):
        super().__init__()
        self.config = config
        self.field = VectorField(
            n_x,
            N_INPUTS,
            config.hidden,
            config.n_hidden_layers,
            config.n_ensemble,
            N_INPUTS if config.prev_u_input else 0,
        )
        self.register_buffer("t_span", torch.tensor([0.0, 1.0]))

    @property
    def n_x(self) -> int:
        return self.field.n_x

    @property
    def n_ensemble(self) -> int:
        return self.field.n_ensemble

    def _solve(self, func, y0, solver: str):
        return integrate(func, y0, self.config.rk4_steps, solver, self.t_span)

    @property
    def uses_prev_u(self) -> bool:
        """Whether the prediction also depends on u_prev, the command held over the period before t0."""
        return self.field.n_prev > 0

    def members(
        self, x0: torch.Tensor, u: torch.Tensor, solver: str | None = None, u_prev: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Every member's x̂(t+), (E, B, n_x), for x0 (B, n_x) or (E, B, n_x) and u (B, 6) or (E, B, 6).

        `u_prev` (same shapes as u, or broadcastable) is the command held before t0; it is needed by
        a model with `uses_prev_u` and ignored by one without."""
        if x0.dim() == 2:
            x0 = x0.expand(self.n_ensemble, *x0.shape)
        p = self.field.held(u, u_prev)
        return self._solve(lambda t, x: self.field.rate(p, t, x), x0, solver or self.config.solver)

    def forward(
        self, x0: torch.Tensor, u: torch.Tensor, solver: str | None = None, u_prev: torch.Tensor | None = None
    ) -> torch.Tensor:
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
    def jacobian_fd(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        delta_u: float = 1e-2,
        solver: str | None = None,
        u_prev: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The paper's central differences; all 2m perturbed solves of all members in one solve.

        Returns (x̂(t+), J). J is ∂x̂/∂u with u_prev (if the model takes it) held fixed."""
        m = u.shape[-1]
        eye = torch.eye(m, dtype=u.dtype)
        us = torch.cat([u + delta_u * eye, u - delta_u * eye, u[None]], dim=0)
        out = self.members(x.expand(2 * m + 1, self.n_x), us, solver, _row(u_prev)).mean(0)
        jac = (out[:m] - out[m : 2 * m]).T / (2 * delta_u)
        return out[-1], jac

    @torch.no_grad()
    def jacobian_forward(
        self, x: torch.Tensor, u: torch.Tensor, solver: str | None = None, u_prev: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact Jacobian of the discrete solve by forward sensitivities. Returns (x̂(t+), J)."""
        e, m = self.n_ensemble, u.shape[-1]
        p = self.field.held(u.reshape(1, 1, m), None if u_prev is None else u_prev.reshape(1, 1, m))
        x0 = x.reshape(1, 1, self.n_x).expand(e, 1, self.n_x)
        s0 = torch.zeros(e, m, self.n_x, dtype=x.dtype)
        xs, ss = self._solve(
            lambda t, y: self.field.rate_with_tangent(p, t, *y), (x0, s0), solver or self.config.solver
        )
        return xs.mean(0)[0], ss.mean(0).T

    def jacobian_func(
        self, x: torch.Tensor, u: torch.Tensor, u_prev: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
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
        if not self.compatible(shape, tip):
            raise ValueError("PairSolver needs two models of the same architecture and solver")
        self.shape, self.tip = shape, tip
        self._key = None
        self._folded = None
        self._logistic = None

    @staticmethod
    def compatible(shape: NodeModel, tip: NodeModel) -> bool:
        a, b = shape.config, tip.config
        return (a.hidden, a.n_hidden_layers, a.n_ensemble, a.rk4_steps, a.solver, a.prev_u_input) == (
            b.hidden,
            b.n_hidden_layers,
            b.n_ensemble,
            b.rk4_steps,
            b.solver,
            b.prev_u_input,
        )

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
            self._folded = (
                wz,
                torch.cat([s[1], t[1]]),
                torch.cat([s[2], t[2]]),
                torch.cat([s[3], t[3]]),
                hid,
                torch.cat([s[5], _pad_cols(t[5], n)]),
                torch.cat([s[6], _pad_cols(t[6], n)]),
                wprev,
            )
            self._logistic = VectorField.logistic(self._folded)
            self._key = key
        return self._folded

    def logistic(self) -> tuple:
        """`folded` in `VectorField.logistic` form (the predictive controller's rollouts, `rollout`)."""
        self.folded()
        return self._logistic

    def _x0(self, x_s: torch.Tensor, x_p: torch.Tensor, rows: int) -> torch.Tensor:
        e, n = self.shape.n_ensemble, self.shape.n_x
        return torch.cat(
            [x_s.reshape(1, 1, n).expand(e, rows, n), _pad_cols(x_p.reshape(1, 1, -1), n).expand(e, rows, n)]
        )

    def _split(self, y: torch.Tensor):
        e = self.shape.n_ensemble
        return y[:e].mean(0), y[e:, :, : self.tip.n_x].mean(0)

    @torch.no_grad()
    def rollout(
        self,
        x_s: torch.Tensor,
        x_p: torch.Tensor,
        u_seq: torch.Tensor,
        u_prev: torch.Tensor,
        rk4_steps: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every member's open-loop prediction of K command sequences over H periods, in one batch.

        Args:
            x_s: (24,) px, x_p: (3,) m: the current state.
            u_seq: (K, H, 6) commands, u_seq[:, k] held over period k.
            u_prev: (6,) the command held over the period before the first (obs["u"]).
            rk4_steps: RK4 steps per period; None: the models' own
                (`NodeConfig.rk4_steps`). Fewer steps are cheaper and less accurate (the predictive
                controller's reading: control/mpc.py, `MpcConfig.rollout_rk4_steps`).

        Returns:
            (shape (E, K, H, 24) px, tip (E, K, H, 3) m): each member's state at the end of every
            period, each member integrating its own trajectory (their spread is the ensemble's
            uncertainty).
        """
        k, h, m = u_seq.shape
        n_steps = self.shape.config.rk4_steps if rk4_steps is None else rk4_steps
        if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
            raise ValueError(f"rk4_steps must be an integer >= 1 or None, got {rk4_steps!r}")
        folded = self.logistic()
        x = self._x0(x_s, x_p, k)
        prev = u_prev.reshape(1, m).expand(k, m)
        e, out = self.shape.n_ensemble, []
        for step in range(h):
            p = VectorField.hold(folded, u_seq[:, step], prev if self.shape.uses_prev_u else None)
            rate = lambda t, y, p=p: VectorField.rate(p, t, y, torch.sigmoid)  # noqa: E731
            x = integrate(rate, x, n_steps, self.shape.config.solver, self.shape.t_span)
            out.append(x)
            prev = u_seq[:, step]
        y = torch.stack(out, dim=2)  # (2E, K, H, 24)
        return y[:e], y[e:, :, :, : self.tip.n_x]

    @torch.no_grad()
    def jacobian_fd(self, x_s, x_p, u, delta_u: float = 1e-2, u_prev=None):
        """((x̂_s, J_s), (x̂_p, J_p)) by central differences, like NodeModel.jacobian_fd."""
        m = u.shape[-1]
        eye = torch.eye(m, dtype=u.dtype)
        us = torch.cat([u + delta_u * eye, u - delta_u * eye, u[None]], dim=0)
        p = VectorField.hold(self.folded(), us, _row(u_prev))
        out = self.shape._solve(
            lambda t, x: VectorField.rate(p, t, x), self._x0(x_s, x_p, 2 * m + 1), self.shape.config.solver
        )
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
        xs, ss = self.shape._solve(
            lambda t, y: VectorField.rate_with_tangent(p, t, *y), (x0, s0), self.shape.config.solver
        )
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


def save_selfmodels(sm: SelfModels, path: str | Path) -> Path:
    """Write both models and their metadata to `path` (+ a .json sidecar), atomically. Returns the path.

    `sm.meta` gets the weights' `sha256`, as a loaded checkpoint's metadata has it.
    """
    parts = {"shape": sm.shape.state_dict(), "tip": sm.tip.state_dict()}
    path = save_torch(path, sm.meta, parts)
    sm.meta["sha256"] = tensors_digest(parts)
    return path


def load_selfmodels(path: str | Path) -> SelfModels:
    """The self-models of a checkpoint written by `save_selfmodels`.

    Raises:
        CheckpointError: missing, unreadable, another schema or version, altered or non-finite
            weights, or weights that do not match the stored NodeConfig.
    """
    meta, states = load_torch(
        path,
        schema=CHECKPOINT_SCHEMA,
        version=CHECKPOINT_VERSION,
        parts=("shape", "tip"),
        hint=RETRAIN_HINT,
        label="self-model",
    )
    config = config_from_dict(NodeConfig, meta.get("node_config"), where=f"{path}: node_config")
    models = []
    for which, n_x in (("shape", SHAPE_DIM), ("tip", TIP_DIM)):
        m = NodeModel(n_x, config)
        try:
            m.load_state_dict(states[which])
        except (KeyError, RuntimeError) as exc:
            raise CheckpointError(
                f"{path}: the {which} model does not match NodeConfig {config} ({exc}); {RETRAIN_HINT}"
            ) from exc
        models.append(m.eval())
    return SelfModels(models[0], models[1], meta)


def checkpoint_meta(config: NodeConfig, dataset_meta: dict, control_dt_s: float, report: dict) -> dict:
    """The metadata a self-model checkpoint carries (schema, config, data, report, versions)."""
    from dataclasses import asdict

    return {
        "schema": CHECKPOINT_SCHEMA,
        "schema_version": CHECKPOINT_VERSION,
        "node_config": asdict(config),
        "dataset_meta": dataset_meta,
        "control_dt_s": control_dt_s,
        "report": report,
        "versions": {"torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version()},
    }
