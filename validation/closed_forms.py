"""Closed-form solutions of a clamped elastic rod, to check the Cosserat reference against.

All for a straight, weightless rod of length L and bending stiffness EI clamped at s = 0 along its
tangent; positions are (axial, transverse) of the tip in the plane of bending (m).

    end_moment_tip     couple M about an axis normal to the rod: a circular arc of curvature
                       κ = M / EI, tip (sin κL / κ, (1 - cos κL) / κ).
    small_force_tip    transverse tip force F ≪ EI/L²: Euler-Bernoulli δ = F L³ / (3 EI).
    elastica_tip       transverse tip force of any size (Euler's elastica, the load keeps its
                       direction): with α² = F L² / EI and ψ0 the tip angle,
                           α √2 = ∫_0^ψ0 dψ / √(sin ψ0 − sin ψ),
                           axial / L = √(2 sin ψ0) / α,
                           transverse / L = (1 / (α √2)) ∫_0^ψ0 sin ψ dψ / √(sin ψ0 − sin ψ),
                       the integrals by adaptive quadrature after ψ = ψ0 − w² (no singularity).
    tendon_curvature   one tendon at offset r with tension T, routed parallel to the backbone,
                       no other load: a circular arc of curvature κ = T r / EI.
    first_bending_frequency_hz
                       clamped-free Euler-Bernoulli beam: f1 = (1.8751² / 2π) √(EI / (ρ A L⁴)).
"""

from __future__ import annotations

import math

from scipy import integrate, optimize

BETA1_L = 1.8751040687  # first root of cos(x) cosh(x) = -1 (clamped-free beam)


def end_moment_tip(length_m: float, ei_nm2: float, moment_nm: float) -> tuple[float, float]:
    """Tip (axial, transverse) in m of a circular arc κ = M / EI."""
    kappa = moment_nm / ei_nm2
    if abs(kappa) < 1e-12:
        return length_m, 0.0
    return math.sin(kappa * length_m) / kappa, (1.0 - math.cos(kappa * length_m)) / kappa


def small_force_tip(length_m: float, ei_nm2: float, force_n: float) -> float:
    """Transverse tip deflection (m) of linear beam theory, F L³ / (3 EI)."""
    return force_n * length_m**3 / (3.0 * ei_nm2)


def _quad(fn, psi0: float) -> float:
    def integrand(w: float) -> float:
        # sin ψ0 − sin(ψ0 − w²) = 2 cos(ψ0 − w²/2) sin(w²/2), written so that w → 0 stays finite
        half = w * w / 2.0
        sin_ratio = 0.5 * (math.sin(half) / half if half > 0 else 1.0)  # sin(w²/2) / w²
        return 2.0 * fn(psi0 - w * w) / math.sqrt(2.0 * math.cos(psi0 - half) * sin_ratio)

    value, _ = integrate.quad(integrand, 0.0, math.sqrt(psi0), epsabs=1e-11, epsrel=1e-9, limit=200)
    return value


def elastica_tip(length_m: float, ei_nm2: float, force_n: float) -> tuple[float, float, float]:
    """Tip (axial, transverse) in m and tip angle ψ0 (rad) of the elastica under a tip force.

    Raises:
        ValueError: force not > 0 (use `small_force_tip` near zero).
    """
    if not force_n > 0:
        raise ValueError(f"force_n must be > 0, got {force_n!r}")
    alpha = math.sqrt(force_n * length_m**2 / ei_nm2)
    psi0 = optimize.brentq(
        lambda p: _quad(lambda _: 1.0, p) - alpha * math.sqrt(2.0), 1e-9, math.pi / 2 - 1e-9, xtol=1e-15
    )
    axial = length_m * math.sqrt(2.0 * math.sin(psi0)) / alpha
    transverse = length_m * _quad(math.sin, psi0) / (alpha * math.sqrt(2.0))
    return axial, transverse, psi0


def tendon_curvature(ei_nm2: float, tension_n: float, offset_m: float) -> float:
    """Curvature (1/m) of a rod bent by one parallel tendon, T r / EI."""
    return tension_n * offset_m / ei_nm2


def first_bending_frequency_hz(length_m: float, ei_nm2: float, line_density_kg_m: float) -> float:
    """First bending natural frequency (Hz) of a clamped-free Euler-Bernoulli beam."""
    return BETA1_L**2 / (2.0 * math.pi) * math.sqrt(ei_nm2 / (line_density_kg_m * length_m**4))
