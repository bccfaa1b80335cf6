"""The self-models' vector field and the fixed-step RK4 that integrates it over one control period.

Model (for E ensemble members e at once):

    dx/dτ = std_Δ ⊙ net_e(z, u, τ[, u_prev]),   z = (x − mean_x) / std_x,   τ = (t − t0) / (t+ − t0) ∈ [0, 1]

x is the state (shape x_s (24,) px or tip x_p (3,) m), u (6,) the command held over [t0, t+],
u_prev (6,) the command held over the period before t0 (only for a field built with n_prev > 0).
net_e is a tanh MLP with per-member weights W_l of shape (E, in, out) (`VectorField`); inputs and
states carry the member axis first, (E, B, ·). Time is normalized, so the net sees the same range
for any control period.

Normalization: mean_x and std_x are the training states' mean and standard deviation, std_Δ that
of the one-period changes x(t+) − x(t0) (buffers set by `NodeModel.set_normalization`). They are
folded into the first and last layers' weights (`VectorField.folded`), so a solve sees plain
affine layers. u and u_prev are constants of a solve and enter the first layer's bias only
(`VectorField.hold`).

Solvers (`SOLVERS`, `integrate`):
- "rk4": `rk4`, the scheme and grid of torchdiffeq's fixed-grid "rk4", i.e. the 3/8 rule
  (`rk4_alt_step_func`) with `n_steps` equal steps on [0, 1]:

      k1 = f(τ, y),  k2 = f(τ + h/3, y + h k1/3),  k3 = f(τ + 2h/3, y + h (k2 − k1/3)),
      k4 = f(τ + h, y + h (k1 − k2 + k3)),         y ← y + h (k1 + 3 k2 + 3 k3 + k4) / 8,

  without torchdiffeq's per-call bookkeeping;
- "torchdiffeq": `torchdiffeq.odeint(method="rk4", step_size=1/n_steps)`.
The two agree to float32 round-off (tests/test_selfmodel.py). Training uses "torchdiffeq" and
control-time solves "rk4" by default (`NodeConfig.solver`, `train_solver`); why:
docs/decisions.md §5.

Logistic form (`VectorField.logistic`, then `rate` with torch.sigmoid): tanh(a) = 2σ(2a) − 1, so the same net is
evaluated with the logistic σ in place of tanh once the weights absorb the affine maps: the first
layer's and every hidden layer's pre-activation doubled (a hidden layer also shifted by its input's
−1, W ↦ 4W, b ↦ 2(b − 1ᵀW)), the last layer W ↦ 2W, b ↦ b − 1ᵀW. It equals the tanh form to
float32 round-off and is about a third cheaper on CPU, where torch's float32 tanh costs about three
times its σ (docs/decisions.md §5); `PairSolver.rollout` (the predictive controller's plans) uses it.

`VectorField.rate_with_tangent` also returns the derivative of the field along u,
∂f/∂x · S + ∂f/∂u for S = ∂x/∂u, so that integrating (x, S) with the same RK4 steps gives the
exact Jacobian of the discrete solve (`NodeModel.jacobian_forward`).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torchdiffeq import odeint

SOLVERS = ("rk4", "torchdiffeq")  # "rk4": `rk4` below; "torchdiffeq": torchdiffeq.odeint(method="rk4")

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
        k3 = f(
            t0 + dt * _TWO_THIRDS,
            tuple(torch.add(a, torch.add(b, c, alpha=-_THIRD), alpha=dt) for a, b, c in zip(y, k2, k1)),
        )
        k4 = f(t1, tuple(torch.add(a, (b1 - b2).add_(b3), alpha=dt) for a, b1, b2, b3 in zip(y, k1, k2, k3)))
        y = tuple(
            torch.add(a, torch.add(b1, b2 + b3, alpha=3.0).add_(b4), alpha=dt * 0.125)
            for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4)
        )
    return y[0] if single else y


class VectorField(nn.Module):
    """f_e(τ, x) for a held command u, for E ensemble members at once: tanh MLPs on (z, u, τ[, u_prev]).

    Layer l of member e is h ↦ h @ W_l[e] + b_l[e] with W_l of shape (E, in, out); inputs and
    states carry the member axis first, (E, B, ·). With `n_prev` > 0 the first layer also takes
    the previous command u_prev (n_prev numbers), a constant over the solve like u.
    """

    def __init__(self, n_x: int, n_u: int, hidden: int, n_hidden_layers: int, n_ensemble: int = 1, n_prev: int = 0):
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
        return (
            wx / self.x_std[:, None],
            b0,
            w0[:, n_x + n_u : n_x + n_u + 1],
            w0[:, n_x : n_x + n_u],
            hid,
            self.weights[-1] * self.delta_std,
            self.biases[-1] * self.delta_std,
            wprev,
        )

    @staticmethod
    def hold(folded: tuple, u: torch.Tensor, u_prev: torch.Tensor | None = None) -> tuple:
        """The per-solve constants for held commands u ((B, n_u) or (E, B, n_u)): c = u @ Wu + b0
        (+ u_prev @ Wprev for a field that takes the previous command; u_prev broadcasts against u)."""
        wz, b0, wt, wu, hid, wl, bl, wprev = folded
        c = torch.matmul(u, wu) + b0
        if wprev is not None:
            if u_prev is None:
                raise ValueError(
                    "this self-model also takes the previous command (NodeConfig.prev_u_input); "
                    "pass u_prev, the command held over the period before t0"
                )
            c = c + torch.matmul(u_prev, wprev)
        return wz, c, wt, wu, hid, wl, bl

    def held(self, u: torch.Tensor, u_prev: torch.Tensor | None = None) -> tuple:
        return self.hold(self.folded(), u, u_prev)

    @staticmethod
    def rate(p: tuple, t, x: torch.Tensor, activation=torch.tanh) -> torch.Tensor:
        """dx/dτ (E, B, n_x) at states x (E, B, n_x), for the constants p of `hold`.

        `activation`: torch.tanh for the weights of `folded`, torch.sigmoid for those of `logistic`
        (the same dx/dτ to float32 round-off; module docstring, "Logistic form")."""
        wz, c, wt, _, hid, wl, bl = p
        h = activation(torch.baddbmm(torch.add(c, wt, alpha=float(t)), x, wz))
        for w, b in hid:
            h = activation(torch.baddbmm(b, h, w))
        return torch.baddbmm(bl, h, wl)

    @staticmethod
    def logistic(folded: tuple) -> tuple:
        """The weights of `folded` for `rate` with torch.sigmoid (module docstring, "Logistic form").

        `hold` takes them."""
        wz, b0, wt, wu, hid, wl, bl, wprev = folded
        hid = [(4.0 * w, 2.0 * (b - w.sum(-2, keepdim=True))) for w, b in hid]
        wprev = None if wprev is None else 2.0 * wprev
        return 2.0 * wz, 2.0 * b0, 2.0 * wt, 2.0 * wu, hid, 2.0 * wl, bl - wl.sum(-2, keepdim=True), wprev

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


def integrate(func, y0, n_steps: int, solver: str, t_span: torch.Tensor):
    """y(1) of dy/dτ = func(τ, y) from y(0) = y0 in `n_steps` RK4 steps with `solver` (SOLVERS).

    `y0` is a tensor or a tuple of tensors; `t_span` is the tensor [0, 1] torchdiffeq needs.

    Raises:
        ValueError: unknown solver.
    """
    if solver == "rk4":
        return rk4(func, y0, n_steps)
    if solver != "torchdiffeq":
        raise ValueError(f"unknown solver {solver!r}; use one of {SOLVERS}")
    out = odeint(func, y0, t_span, method="rk4", options={"step_size": 1.0 / n_steps})
    return tuple(o[-1] for o in out) if isinstance(y0, tuple) else out[-1]
