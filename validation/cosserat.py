"""Cosserat-rod statics of a tendon-driven rod: the independent reference for `validate physics`.

Model (Rucker & Webster, "Statics and dynamics of continuum robots with general tendon routing
and external loading", IEEE T-RO 27(6), 2011), for an inextensible, unshearable rod of length L
clamped at s = 0, with body frame R(s) = [d1 d2 d3] (d3 the tangent) and position p(s):

    p' = R e3,   R' = R û,   m_rod = R K u,   K = diag(EI, EI, GJ)   (straight in its rest state)

Tendons are held at a constant body-frame offset r_i (the cable holes) and carry tension T_i. The
equilibrium is written for the rod together with the tendon pieces distal of a cut at s: its
internal force N and moment M (about p(s)) are the sums of the *external* loads distal of s,

    N' = -f,   M' = -p' × N,   N(L+) = 0,   M(L+) = 0,

with f the distributed weight (line density · g) and jumps N(s_k+) = N(s_k-) - F_k, M(s_k+) =
M(s_k-) - M_k at point loads (forces F_k at p(s_k), couples M_k). The rod's own moment follows
from the tendons crossing the cut (`routing`):

    "continuous"  the tendon runs parallel to the backbone at r_i (Rucker & Webster's
                  routing), so at s it pulls along t_i = R (e3 + u × r_i) / |e3 + u × r_i| and
                  R^T M = K u + Σ_i T_i r_i × (R^T t_i), solved for u by fixed-point iteration
                  (converges when T r² ≪ EI, true for every robot here: T r²/EI < 0.1).
    "disks"       the tendon runs straight from hole to hole of discrete spacer disks at the arc
                  lengths `Tendon.disks_m` (the routing the simulated robot has): it is external to
                  the rod and acts only at the disks, with the point force
                  T (ĥ_prev + ĥ_next) at hole h = p + R r_i (ĥ: unit vectors to the neighbouring
                  holes; the first neighbour is the hole in the clamp at s = 0, the anchor disk has
                  only ĥ_prev). The forces depend on the shape through the hole positions, which
                  are unknowns of the solve (below), so the routing is solved fully coupled.

Solution: multiple shooting. The rod is cut at its stations (point loads, disks, tendon ends,
and at most L/12 apart); the unknowns are each piece's start state (p, R as a rotation vector
about the straight pose, N, M; the clamp fixes the first p and R), the residuals the continuity
of p, R, N, M across every station (with the point loads' jumps; the disk forces computed from
the unknown hole positions, so the routing "disks" is solved fully coupled) and the free tip.
SciPy's `optimize.root` (MINPACK hybrj) solves them with a finite-difference Jacobian whose
columns are integrated in one batch; each piece is integrated with fixed-step RK4 (step ≤ L/160:
the curvature varies on the scale of a segment, the integration error is below 1e-6 of L). Loads
are ramped in when the full load does not converge.
Units: SI (m, N, N·m, kg); vectors in the world frame unless named body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from continuum_bench.validation.shooting import Problem

ROUTINGS = ("continuous", "disks")


@dataclass(frozen=True, kw_only=True)
class CosseratRod:
    """An elastic rod clamped at its base.

    Attributes:
        length_m: arc length L.
        bending_stiffness_nm2: E·I (N·m²).
        torsional_stiffness_nm2: G·J (N·m²).
        line_density_kg_m: mass per length of the distributed part (rod, sleeve), kg/m.
        base_position_m: p(0), world (3,).
        base_rotation: R(0), rows of a rotation matrix (3×3): its columns are d1, d2, d3 (tangent).

    Raises:
        ValueError: a non-positive length or stiffness, a negative density, a non-rotation base.
    """

    length_m: float
    bending_stiffness_nm2: float
    torsional_stiffness_nm2: float
    line_density_kg_m: float = 0.0
    base_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_rotation: tuple[tuple[float, ...], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def __post_init__(self) -> None:
        for name in ("length_m", "bending_stiffness_nm2", "torsional_stiffness_nm2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.line_density_kg_m) and self.line_density_kg_m >= 0):
            raise ValueError(f"line_density_kg_m must be a finite number >= 0, got {self.line_density_kg_m!r}")
        rot = np.asarray(self.base_rotation, dtype=float)
        if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-9) or np.linalg.det(rot) < 0:
            raise ValueError("base_rotation must be a 3×3 rotation matrix (rows)")

    @property
    def stiffness_diag(self) -> np.ndarray:
        """diag(K) = (EI, EI, GJ), N·m²."""
        return np.array([self.bending_stiffness_nm2, self.bending_stiffness_nm2, self.torsional_stiffness_nm2])


@dataclass(frozen=True, kw_only=True)
class PointLoad:
    """A force (N) at p(s) and a couple (N·m), both world frame, at arc length s (0 < s ≤ L)."""

    arc_length_m: float
    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    moment_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class Tendon:
    """A cable at body-frame offset (x, y) = `offset_m` (m) from the backbone, anchored at `end_m`.

    `disks_m`: arc lengths of the holes it runs through for routing "disks" (ascending, the last
    equal to `end_m`); unused by routing "continuous".
    """

    offset_m: tuple[float, float]
    end_m: float
    tension_n: float
    disks_m: tuple[float, ...] = ()


@dataclass(frozen=True)
class CosseratSolution:
    """Backbone of the equilibrium at the stations `arc_length_m` (K,): positions (K, 3) m,
    rotations (K, 3, 3) (columns d1 d2 d3), the largest scaled residual of the solve (≤ 1e-9),
    and the base values (N(0), M(0)) (N, N·m; the rod's own force and moment at the clamp for
    routing "disks", rod and tendons together for "continuous")."""

    arc_length_m: np.ndarray
    positions_m: np.ndarray
    rotations: np.ndarray
    residual: float
    base_wrench: np.ndarray

    def position_at(self, s_m: np.ndarray) -> np.ndarray:
        """Positions (n, 3) at arc lengths s (linear between the fine stations)."""
        s_m = np.asarray(s_m, dtype=float)
        return np.stack([np.interp(s_m, self.arc_length_m, self.positions_m[:, k]) for k in range(3)], axis=-1)


def solve_statics(
    rod: CosseratRod,
    *,
    gravity_m_s2: tuple[float, float, float] = (0.0, 0.0, -9.81),
    loads: tuple[PointLoad, ...] = (),
    tendons: tuple[Tendon, ...] = (),
    routing: str = "continuous",
    max_step_m: float | None = None,
) -> CosseratSolution:
    """Static equilibrium of `rod` under gravity, point loads and tendon tensions.

    Args:
        rod: the rod and its clamp.
        gravity_m_s2: gravity (world, m/s²); the distributed weight is line density · g.
        loads: point forces and couples (e.g. the disks' weight).
        tendons: cables and their tensions (N, ≥ 0).
        routing: "continuous" or "disks" (module docstring).
        max_step_m: RK4 step bound (default L/160).

    Returns:
        The equilibrium at every RK4 step.

    Raises:
        ValueError: an unknown routing, a load outside (0, L], a negative tension, disks that do
            not end at the tendon's anchor.
        RuntimeError: no equilibrium found, even with the loads ramped in over 64 steps.
    """
    if routing not in ROUTINGS:
        raise ValueError(f"routing must be one of {ROUTINGS}, got {routing!r}")
    L = rod.length_m
    for load in loads:
        if not 0 < load.arc_length_m <= L + 1e-12:
            raise ValueError(f"point load at s = {load.arc_length_m} m is outside (0, {L}] m")
    for t in tendons:
        if not t.tension_n >= 0 or not 0 < t.end_m <= L + 1e-12:
            raise ValueError(f"tendon needs tension >= 0 and 0 < end_m <= L, got {t}")
        if routing == "disks" and (not t.disks_m or abs(t.disks_m[-1] - t.end_m) > 1e-12):
            raise ValueError("routing 'disks' needs each tendon's disks_m to end at its end_m")
    prob = Problem(rod, gravity_m_s2, loads, tendons, routing, max_step_m or L / 160)
    x = _solve_ramped(prob)
    p, R, N, M = prob.unpack(x[None])
    _, path = prob.integrate(p, R, N, M, keep=True)
    pos = np.stack([state[0][0] for state in path])  # (steps+1, P, 3)
    rot = np.stack([state[1][0] for state in path])
    s = prob.stations[:-1][None, :] + np.arange(prob.n_steps + 1)[:, None] * (prob.lengths / prob.n_steps)[None, :]
    order = np.argsort(s.T.ravel(), kind="stable")
    s_all, pos_all, rot_all = (
        s.T.ravel()[order],
        pos.transpose(1, 0, 2).reshape(-1, 3)[order],
        rot.transpose(1, 0, 2, 3).reshape(-1, 3, 3)[order],
    )
    keep = np.concatenate([[True], np.diff(s_all) > 1e-12])
    residual = float(np.max(np.abs(prob.residual(x[None]))))
    return CosseratSolution(s_all[keep], pos_all[keep], rot_all[keep], residual, x[:6].copy())


def _solve_ramped(prob: Problem) -> np.ndarray:
    prob.scale = 1.0
    x, ok = prob.solve(prob.straight_guess())
    if ok:
        return x
    for n in (4, 16, 64):
        prob.scale = 1.0 / n
        x = prob.straight_guess()
        for k in range(1, n + 1):
            prob.scale = k / n
            x, ok = prob.solve(x)
            if not ok:
                break
        if ok:
            return x
    raise RuntimeError("Cosserat shooting did not converge (loads ramped in up to 64 steps)")
