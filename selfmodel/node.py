"""Neural-ODE self-models of the shape and the tip (the paper's "Data-Driven Self-Modeling").

    dx/dt = f_NN(x, u, t),  x(t0) given,  u held over [t0, t+],
    x̂(t+) = ODES(f_NN, x(t0), u(t0), [t0, t+])          (torchdiffeq, fixed-step RK4)

The shape model has x = x_s ∈ R^24 (px), the tip model x = x_p ∈ R^3 (m). Time is normalized to
τ = (t - t0) / (t+ - t0) ∈ [0, 1], so the net sees the same time range for any control period.

Normalization: the net sees z = (x - mean_x) / std_x, u (already in [-1, 1]) and τ, and returns
the rate in units of std_Δ (the spread of one-period changes): dx/dτ = std_Δ ⊙ net(z, u, τ). The
loss is the paper's ‖x̂(t+) - x(t+)‖, measured in those per-coordinate units (so pixels and metres
both matter) and averaged over the batch.

Derivatives of the prediction with respect to u (the Jacobians of control/) come in three ways:
`jacobian_fd` (the paper's central differences, all 2m perturbed solves in one batched solve),
`jacobian_forward` (exact: the sensitivity S = ∂x/∂u integrated with x by the same RK4 steps,
which is the derivative of the discrete solve; the MLP's Jacobian-vector products are written out
below), and `jacobian_func` (exact: torch.func.jacrev through the torchdiffeq solve; generic but
slower on a CPU because of per-operation overhead). Tests hold the three together.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torchdiffeq import odeint

from continuum_bench.envs.backend import N_INPUTS
from continuum_bench.selfmodel.bezier import SHAPE_DIM

CHECKPOINT_SCHEMA = "continuum_bench.selfmodel"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, of another schema, or does not match the code."""


@dataclass(frozen=True, kw_only=True)
class NodeConfig:
    hidden: int = 64
    n_hidden_layers: int = 2
    rk4_steps: int = 2  # fixed RK4 steps over one control period
    epochs: int = 1500  # full-batch Adam iterations
    lr: float = 3e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.15  # the last part of every episode is held out (contiguous, for rollouts)
    seed: int = 0


class VectorField(nn.Module):
    """f(τ, x) for a held command u: an MLP on (normalized x, u, τ) with tanh hidden layers."""

    def __init__(self, n_x: int, n_u: int, hidden: int, n_hidden_layers: int):
        super().__init__()
        dims = [n_x + n_u + 1] + [hidden] * n_hidden_layers + [n_x]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.n_x, self.n_u = n_x, n_u
        self.register_buffer("x_mean", torch.zeros(n_x))
        self.register_buffer("x_std", torch.ones(n_x))
        self.register_buffer("delta_std", torch.ones(n_x))
        self.u: torch.Tensor | None = None  # the held command, set by the solver wrapper

    def _inputs(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        z = (x - self.x_mean) / self.x_std
        u = self.u.expand(*x.shape[:-1], self.n_u)
        tau = t.to(x.dtype).expand(*x.shape[:-1], 1)
        return torch.cat([z, u, tau], dim=-1)

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        h = self._inputs(t, x)
        for layer in self.layers[:-1]:
            h = torch.tanh(layer(h))
        return self.layers[-1](h) * self.delta_std

    def forward_with_tangent(self, t, x, tx, tu):
        """f and its directional derivatives: tx (B, n_x, k) = ∂x/∂u, tu (n_u, k) = ∂u/∂u.

        Returns f (B, n_x) and df (B, n_x, k) = ∂f/∂x · tx + ∂f/∂u · tu (exact, by the chain rule).
        """
        h = self._inputs(t, x)
        th = torch.cat([tx / self.x_std[:, None], tu.expand(x.shape[0], -1, -1),
                        torch.zeros(x.shape[0], 1, tx.shape[-1], dtype=x.dtype)], dim=1)
        for layer in self.layers[:-1]:
            h = torch.tanh(layer(h))
            th = (layer.weight @ th) * (1.0 - h * h)[..., None]
        last = self.layers[-1]
        return last(h) * self.delta_std, (last.weight @ th) * self.delta_std[:, None]


class _Augmented(nn.Module):
    """The state and its sensitivity integrated together (for jacobian_forward)."""

    def __init__(self, field: VectorField):
        super().__init__()
        self.field = field
        self.tu = torch.eye(field.n_u)

    def forward(self, t, state):
        x, s = state
        return self.field.forward_with_tangent(t, x, s, self.tu)


class NodeModel(nn.Module):
    """One neural-ODE self-model: x(t+) = ODES(f, x(t0), u, [0, 1])."""

    def __init__(self, n_x: int, config: NodeConfig = NodeConfig()):
        super().__init__()
        self.config = config
        self.field = VectorField(n_x, N_INPUTS, config.hidden, config.n_hidden_layers)
        self.register_buffer("t_span", torch.tensor([0.0, 1.0]))

    @property
    def n_x(self) -> int:
        return self.field.n_x

    def _solve(self, func, x0):
        return odeint(func, x0, self.t_span, method="rk4",
                      options={"step_size": 1.0 / self.config.rk4_steps})

    def forward(self, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """x̂(t+) for x0 (..., n_x) and held commands u (..., 6)."""
        self.field.u = u
        return self._solve(self.field, x0)[-1]

    def set_normalization(self, x: np.ndarray, delta: np.ndarray) -> None:
        f = self.field
        f.x_mean.copy_(torch.as_tensor(x.mean(0), dtype=torch.float32))
        f.x_std.copy_(torch.as_tensor(np.maximum(x.std(0), 1e-6), dtype=torch.float32))
        f.delta_std.copy_(torch.as_tensor(np.maximum(delta.std(0), 1e-6), dtype=torch.float32))

    # -- Jacobians ∂x̂(t+)/∂u at one state (x (n_x,), u (6,)) ---------------------------------
    @torch.no_grad()
    def jacobian_fd(self, x: torch.Tensor, u: torch.Tensor, delta_u: float = 1e-2) -> tuple[torch.Tensor, torch.Tensor]:
        """The paper's central differences, all 2m perturbed solves batched. Returns (x̂(t+), J)."""
        m = u.shape[-1]
        eye = torch.eye(m, dtype=u.dtype)
        us = torch.cat([u + delta_u * eye, u - delta_u * eye, u[None]], dim=0)
        out = self(x.expand(2 * m + 1, -1), us)
        jac = (out[:m] - out[m : 2 * m]).T / (2 * delta_u)
        return out[-1], jac

    @torch.no_grad()
    def jacobian_forward(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact Jacobian of the discrete solve by forward sensitivities. Returns (x̂(t+), J)."""
        self.field.u = u
        aug = _Augmented(self.field)
        s0 = torch.zeros(1, self.n_x, u.shape[-1], dtype=x.dtype)
        xs, ss = self._solve(aug, (x[None], s0))
        return xs[-1, 0], ss[-1, 0]

    def jacobian_func(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Exact Jacobian by torch.func.jacrev through the torchdiffeq solve. Returns (x̂(t+), J)."""
        from torch.func import jacrev

        with torch.no_grad():
            pred = self(x, u)
        jac = jacrev(lambda uu: self(x, uu))(u)
        return pred, jac.detach()


def _dataset_arrays(ds, which: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if which == "shape":
        return ds.shape_t0.astype(np.float64), ds.u.astype(np.float64), ds.shape_t1.astype(np.float64)
    return ds.tip_t0.astype(np.float64), ds.u.astype(np.float64), ds.tip_t1.astype(np.float64)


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
    """Fit one model (which = "shape" | "tip") on the training split; return it and its history."""
    from tqdm import trange

    torch.manual_seed(config.seed)
    x0, u, x1 = _dataset_arrays(ds, which)
    tr, _ = split_indices(ds.episode, config.val_fraction)
    model = NodeModel(x0.shape[1], config)
    model.set_normalization(x0[tr], x1[tr] - x0[tr])
    X0, U, X1 = (torch.as_tensor(a[tr], dtype=torch.float32) for a in (x0, u, x1))
    scale = model.field.delta_std
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.epochs, eta_min=config.lr * 0.02)
    losses = []
    t0 = time.perf_counter()
    bar = trange(config.epochs, desc=f"train {which} NODE", unit="epoch", disable=not progress)
    for _ in bar:
        opt.zero_grad()
        pred = model(X0, U)
        loss = torch.linalg.vector_norm((pred - X1) / scale, dim=-1).mean()  # the paper's ‖x̂ - x‖
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if len(losses) % 50 == 0:
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
    return model.eval(), {"loss": losses, "train_s": time.perf_counter() - t0}


@torch.no_grad()
def one_step_errors(model: NodeModel, ds, which: str, idx: np.ndarray) -> np.ndarray:
    """Per-sample prediction errors on idx: per-point px (shape, (n, 12)) or m (tip, (n,))."""
    x0, u, x1 = _dataset_arrays(ds, which)
    pred = model(torch.as_tensor(x0[idx], dtype=torch.float32), torch.as_tensor(u[idx], dtype=torch.float32)).numpy()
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
    x = torch.as_tensor(x0[starts], dtype=torch.float32)
    for k in range(horizon):
        x = model(x, torch.as_tensor(u[starts + k], dtype=torch.float32))
    err = _point_errors(x.numpy() - x1[starts + horizon - 1], which)
    return err.mean(-1) if which == "shape" else err


@dataclass
class SelfModels:
    """The pair the controllers use, with the metadata that made them."""

    shape: NodeModel
    tip: NodeModel
    meta: dict

    @property
    def control_dt_s(self) -> float:
        return float(self.meta["control_dt_s"])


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
    config = NodeConfig(**meta["node_config"])
    models = []
    for which, n_x in (("shape", SHAPE_DIM), ("tip", 3)):
        m = NodeModel(n_x, config)
        try:
            m.load_state_dict(blob[which])
        except (KeyError, RuntimeError) as exc:
            raise CheckpointError(f"{path}: the {which} model does not match NodeConfig {config} ({exc})") from exc
        models.append(m.eval())
    return SelfModels(models[0], models[1], meta)
