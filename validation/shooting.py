"""Multiple shooting for the Cosserat rod of validation/cosserat.py (its docstring states the model).

`Problem` cuts the rod at its stations, holds the unknowns (each piece's start state), integrates
all pieces with batched fixed-step RK4, evaluates the continuity and tip residuals and solves them
with SciPy's MINPACK hybrj on a finite-difference Jacobian (one batched integration per column
set: an unknown moves only its own piece).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize


def _hat(u: np.ndarray) -> np.ndarray:
    """Skew matrices (..., 3, 3) of vectors (..., 3)."""
    z = np.zeros(u.shape[:-1])
    return np.stack(
        [
            np.stack([z, -u[..., 2], u[..., 1]], -1),
            np.stack([u[..., 2], z, -u[..., 0]], -1),
            np.stack([-u[..., 1], u[..., 0], z], -1),
        ],
        axis=-2,
    )


def _expm(theta: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3) (Rodrigues)."""
    angle = np.linalg.norm(theta, axis=-1)[..., None, None]
    K = _hat(theta)
    small = angle < 1e-8
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 1.0 - angle**2 / 6, np.sin(safe) / safe)
    b = np.where(small, 0.5 - angle**2 / 24, (1 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


class Problem:
    """One load case cut into pieces: the unknowns, the batched RK4 and the residuals."""

    def __init__(self, rod, gravity, loads, tendons, routing, max_step_m):
        self.rod, self.tendons, self.routing, self.loads = rod, tendons, routing, list(loads)
        L = rod.length_m
        self.K = rod.stiffness_diag
        self.f = rod.line_density_kg_m * np.asarray(gravity, dtype=float)
        self.p0 = np.asarray(rod.base_position_m, dtype=float)
        self.R0 = np.asarray(rod.base_rotation, dtype=float)
        cuts = {0.0, L, *(load.arc_length_m for load in self.loads), *(t.end_m for t in tendons)}
        if routing == "disks":
            for t in tendons:
                cuts.update(t.disks_m)
        cuts = sorted(cuts)
        fine = [cuts[0]]
        for a, b in zip(cuts[:-1], cuts[1:]):  # pieces at most L/12 long
            n = max(1, math.ceil((b - a) / (L / 12) - 1e-9))
            fine.extend(a + (b - a) * np.arange(1, n + 1) / n)
        self.stations = np.array(fine)
        self.n_pieces = len(self.stations) - 1
        self.lengths = np.diff(self.stations)
        self.n_steps = max(1, math.ceil(self.lengths.max() / max_step_m - 1e-9))
        # continuous routing: tension and offset of every tendon in every piece (0 where it ended)
        self.r_all = np.array([[t.offset_m[0], t.offset_m[1], 0.0] for t in tendons]).reshape(-1, 3)
        mid = (self.stations[:-1] + self.stations[1:]) / 2
        self.T_piece = np.array([[t.tension_n if t.end_m > m else 0.0 for t in tendons] for m in mid])
        self.T_piece = self.T_piece.reshape(self.n_pieces, len(tendons))
        self.station_index = {round(float(s), 12): j for j, s in enumerate(self.stations)}
        self.scale = 1.0
        self.force_scale = max(
            1.0,
            float(np.abs(self.f).sum() * L),
            *(float(np.abs(load.force_n).sum()) for load in self.loads),
            *(float(np.abs(load.moment_nm).sum()) / L for load in self.loads),
            *(t.tension_n for t in tendons),
        )

    # ---- unknowns ---------------------------------------------------------------------------
    def unpack(self, x: np.ndarray):
        """Start states of the pieces for unknowns x (B, n): p (B, P, 3), R (B, P, 3, 3), N, M."""
        B, P = x.shape[0], self.n_pieces
        rest = x[:, 6:].reshape(B, P - 1, 12)
        p = np.concatenate([np.broadcast_to(self.p0, (B, 1, 3)), rest[:, :, 0:3]], axis=1)
        theta = np.concatenate([np.zeros((B, 1, 3)), rest[:, :, 3:6]], axis=1)
        N = np.concatenate([x[:, None, 0:3], rest[:, :, 6:9]], axis=1)
        M = np.concatenate([x[:, None, 3:6], rest[:, :, 9:12]], axis=1)
        return p, self.R0 @ _expm(theta), N, M

    def straight_guess(self) -> np.ndarray:
        """Unknowns of the straight rod whose N, M balance the loads distal of each piece start."""
        P = self.n_pieces
        d3 = self.R0[:, 2]
        p = self.p0 + self.stations[:, None] * d3
        R = np.broadcast_to(self.R0, (P + 1, 3, 3))
        N, M = self.balance(p, R)
        rest = np.concatenate([p[1:P], np.zeros((P - 1, 3)), N[1:P], M[1:P]], axis=1)
        return np.concatenate([N[0], M[0], rest.ravel()])

    def balance(self, p: np.ndarray, R: np.ndarray):
        """N, M (P+1, 3) at every station of the shape (p, R at the stations) from the loads distal
        of it (each piece's distributed weight lumped at its middle)."""
        S = len(self.stations)
        weights = self.f * self.scale * self.lengths[:, None]  # weight of each piece, at its middle
        mids = (p[1:] + p[:-1]) / 2
        point_F, point_x, point_M = [], [], []
        for j in range(1, S):
            F, C = self.jump(j, p, R)
            point_F.append(F)
            point_x.append(p[j])
            point_M.append(C)
        N = np.zeros((S, 3))
        M = np.zeros((S, 3))
        for j in range(S):
            for k in range(j, S - 1):
                N[j] += weights[k] + point_F[k]
                M[j] += np.cross(mids[k] - p[j], weights[k]) + np.cross(point_x[k] - p[j], point_F[k]) + point_M[k]
        return N, M

    # ---- loads at stations ------------------------------------------------------------------
    def jump(self, j: int, p: np.ndarray, R: np.ndarray):
        """Point force F and couple C (about p_j) at station j, for station poses p (.., S, 3),
        R (.., S, 3, 3): the point loads and, for routing "disks", the tendons' pull on the disk."""
        s = self.stations[j]
        F = np.zeros(p.shape[:-2] + (3,))
        C = np.zeros_like(F)
        for load in self.loads:
            if abs(load.arc_length_m - s) < 1e-12:
                F = F + self.scale * np.asarray(load.force_n)
                C = C + self.scale * np.asarray(load.moment_nm)
        if self.routing != "disks":
            return F, C
        for t, r in zip(self.tendons, self.r_all):
            if t.tension_n <= 0 or not any(abs(d - s) < 1e-12 for d in t.disks_m):
                continue
            holes = [0.0, *t.disks_m]
            k = next(i for i, d in enumerate(holes) if abs(d - s) < 1e-12)
            here = p[..., j, :] + np.einsum("...ij,j->...i", R[..., j, :, :], r)
            pull = np.zeros_like(F)
            for other in [holes[k - 1]] + ([holes[k + 1]] if k + 1 < len(holes) else []):
                i = self.station_index[round(float(other), 12)]
                there = p[..., i, :] + np.einsum("...ij,j->...i", R[..., i, :, :], r)
                d = there - here
                pull = pull + d / np.linalg.norm(d, axis=-1, keepdims=True)
            force = self.scale * t.tension_n * pull
            F = F + force
            C = C + np.cross(here - p[..., j, :], force)
        return F, C

    # ---- integration ------------------------------------------------------------------------
    def _rhs(self, R, M, N, T):
        m_body = np.einsum("...ji,...j->...i", R, M)
        u = m_body / self.K
        if self.routing == "continuous" and T.any():
            r = self.r_all
            for _ in range(8):  # R^T M = K u + Σ T_i r_i × t̂_i(u)
                w = np.array([0.0, 0.0, 1.0]) + np.cross(u[..., None, :], r)
                t_hat = w / np.linalg.norm(w, axis=-1, keepdims=True)
                m_tendon = np.einsum("...a,...ak->...k", T, np.cross(r, t_hat))
                u_next = (m_body - m_tendon) / self.K
                done = np.max(np.abs(u_next - u)) < 1e-14
                u = u_next
                if done:
                    break
        dp = R[..., :, 2]
        return dp, R @ _hat(u), np.broadcast_to(-self.f * self.scale, N.shape), -np.cross(dp, N)

    def integrate(self, p, R, N, M, keep: bool = False, pieces: np.ndarray | None = None):
        """RK4 over the pieces. Without `pieces` the states are batched as (B, P, ...) (piece k in
        column k); with `pieces` (B,) each state row is one trajectory on that piece. Returns the
        end states, and with keep the states after every step (steps+1, ...)."""
        if pieces is None:
            h = (self.lengths / self.n_steps)[None, :, None]
            T = self.T_piece[None] * self.scale
        else:
            h = (self.lengths[pieces] / self.n_steps)[:, None]
            T = self.T_piece[pieces] * self.scale
        y = [p, R, N, M]

        def f(state):
            return list(self._rhs(state[1], state[3], state[2], T))

        def add(state, k, c):
            return [
                state[0] + c * h * k[0],
                state[1] + c * h[..., None] * k[1],
                state[2] + c * h * k[2],
                state[3] + c * h * k[3],
            ]

        path = [y] if keep else None
        for _ in range(self.n_steps):
            k1 = f(y)
            k2 = f(add(y, k1, 0.5))
            k3 = f(add(y, k2, 0.5))
            k4 = f(add(y, k3, 1.0))
            incr = [a + 2 * b + 2 * c + d for a, b, c, d in zip(k1, k2, k3, k4)]
            y = add(y, incr, 1.0 / 6.0)
            if keep:
                path.append(y)
        return y, path

    def residual(self, x: np.ndarray, ends=None) -> np.ndarray:
        """Scaled residuals (B, n) for unknowns x (B, n); `ends`: the pieces' end states if known."""
        p, R, N, M = self.unpack(x)
        pe, Re, Ne, Me = ends if ends is not None else self.integrate(p, R, N, M)[0]
        P = self.n_pieces
        # station poses: starts of the pieces, then the tip as integrated
        ps = np.concatenate([p, pe[:, -1:]], axis=1)
        Rs = np.concatenate([R, Re[:, -1:]], axis=1)
        L, Fs = self.rod.length_m, self.force_scale
        out = []
        for k in range(P):
            F, C = self.jump(k + 1, ps, Rs)
            if k < P - 1:
                A = np.swapaxes(Re[:, k], -1, -2) @ R[:, k + 1]
                rot = 0.5 * np.stack([A[:, 2, 1] - A[:, 1, 2], A[:, 0, 2] - A[:, 2, 0], A[:, 1, 0] - A[:, 0, 1]], -1)
                out += [
                    (pe[:, k] - p[:, k + 1]) / L,
                    rot,
                    (Ne[:, k] - F - N[:, k + 1]) / Fs,
                    (Me[:, k] - C - M[:, k + 1]) / (Fs * L),
                ]
            else:
                out += [(Ne[:, k] - F) / Fs, (Me[:, k] - C) / (Fs * L)]
        return np.concatenate(out, axis=1)

    def piece_of_unknown(self) -> np.ndarray:
        """Index of the piece whose start state each unknown belongs to (n,)."""
        return np.concatenate([np.zeros(6, dtype=int), np.repeat(np.arange(1, self.n_pieces), 12)])

    def solve(self, x0: np.ndarray) -> tuple[np.ndarray, bool]:
        owner = self.piece_of_unknown()
        rows = np.arange(owner.size)

        def fun(x):
            # an unknown moves only its own piece: integrate that piece once per column
            eps = 1e-7 * (1.0 + np.abs(x))
            batch = np.vstack([x, x + np.diag(eps)])
            p, R, N, M = self.unpack(batch)
            base = self.integrate(p[:1], R[:1], N[:1], M[:1])[0]
            moved = self.integrate(
                p[1 + rows, owner], R[1 + rows, owner], N[1 + rows, owner], M[1 + rows, owner], pieces=owner
            )[0]
            ends = []
            for b, m in zip(base, moved):
                e = np.repeat(b, len(batch), axis=0)
                e[1 + rows, owner] = m
                ends.append(e)
            res = self.residual(batch, ends)
            return res[0], (res[1:] - res[0]).T / eps

        sol = optimize.root(fun, x0, jac=True, method="hybr", options={"xtol": 1e-12})
        return sol.x, bool(np.max(np.abs(self.residual(sol.x[None]))) < 1e-9)
