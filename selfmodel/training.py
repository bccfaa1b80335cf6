"""Training and held-out evaluation of the shape and tip self-models (selfmodel/node.py).

Split: `dataset.split_indices` holds out the last `NodeConfig.val_fraction` of every exploration
episode, contiguous, so that open-loop rollouts can be checked on held-out data; the models are
fitted on the rest, and the normalization (selfmodel/ode.py) is taken from the training split.

Loss: the paper's ‖x̂(t+) − x(t+)‖ in normalized units, per ensemble member e,

    L_e = (1/N) Σ_i ‖(x̂_e(t+)_i − x(t+)_i) ⊘ std_Δ‖,

with std_Δ the per-coordinate spread of the one-period changes, so pixels and metres both count.
The members' losses are summed, so a member's gradient does not depend on the others; all
members are fitted together, one batched solve per iteration (`NodeConfig.train_solver`).
Full-batch Adam (`lr`, `weight_decay`) for `epochs` iterations, cosine decay to 2 % of `lr`.

Evaluation on the held-out split (`train_selfmodels`' report, per model):
- one-step error of the mean prediction from the recorded x(t0), u and u_prev: mean and 95th
  percentile, px per control point (shape) or mm (tip);
- the hold-still baseline x̂(t+) = x(t0), for scale;
- the 20-step open-loop rollout error: from every held-out start with 20 held-out samples of the
  same episode ahead, the model is fed its own predictions with the recorded commands, and the
  error after the 20th step is reported (mean over control points, px; or mm).

`train_selfmodels(ds, config)` returns (SelfModels, report); the report also goes into the
checkpoint metadata.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from continuum_bench.contracts import SHAPE_DIM
from continuum_bench.selfmodel.dataset import Dataset, split_indices
from continuum_bench.selfmodel.node import NodeConfig, NodeModel, SelfModels, checkpoint_meta


def _dataset_arrays(ds: Dataset, which: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if which == "shape":
        return ds.shape_t0.astype(np.float64), ds.u.astype(np.float64), ds.shape_t1.astype(np.float64)
    return ds.tip_t0.astype(np.float64), ds.u.astype(np.float64), ds.tip_t1.astype(np.float64)


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(a, dtype=torch.float32)


def train_model(
    ds: Dataset, which: str, config: NodeConfig = NodeConfig(), progress: bool = True
) -> tuple[NodeModel, dict]:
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
def one_step_errors(model: NodeModel, ds: Dataset, which: str, idx: np.ndarray) -> np.ndarray:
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
def rollout_errors(model: NodeModel, ds: Dataset, which: str, idx: np.ndarray, horizon: int = 20) -> np.ndarray:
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


def train_selfmodels(ds: Dataset, config: NodeConfig = NodeConfig(), progress: bool = True) -> tuple[SelfModels, dict]:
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
    meta = checkpoint_meta(config, ds.meta, ds.control_dt_s, report)
    return SelfModels(models["shape"], models["tip"], meta), report
