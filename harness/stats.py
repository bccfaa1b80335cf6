"""Statistics for benchmark claims: success rates with Wilson score intervals.

A benchmark claim is a rate over instances, k successes out of n, with a 95 % interval. The
Wilson score interval (Wilson 1927; recommended by Brown, Cai & DasGupta 2001 over the normal
approximation, which collapses to a point at k = 0 or k = n) is

    centre = (p̂ + z²/2n) / (1 + z²/n),   half-width = z √(p̂(1 − p̂)/n + z²/4n²) / (1 + z²/n),

with p̂ = k/n and z the two-sided normal quantile (1.959964 for 95 %).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Z_95 = 1.959963984540054  # two-sided 95 % standard normal quantile


@dataclass(frozen=True)
class Rate:
    """k successes of n with the Wilson interval [low, high] at confidence `confidence`."""

    successes: int
    trials: int
    low: float
    high: float
    confidence: float = 0.95

    @property
    def value(self) -> float | None:
        return self.successes / self.trials if self.trials else None

    def as_dict(self) -> dict:
        return {
            "successes": self.successes,
            "trials": self.trials,
            "rate": self.value,
            "ci95_low": self.low,
            "ci95_high": self.high,
        }

    def __str__(self) -> str:
        if not self.trials:
            return "0/0"
        return f"{self.successes}/{self.trials} ({100 * self.low:.0f}–{100 * self.high:.0f} %)"


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """(low, high) of the Wilson score interval; (0, 1) for no trials.

    Raises:
        ValueError: counts that are negative, not integers, or successes > trials.
    """
    for name, v in (("successes", successes), ("trials", trials)):
        if isinstance(v, bool) or int(v) != v or v < 0:
            raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
    if successes > trials:
        raise ValueError(f"successes ({successes}) cannot exceed trials ({trials})")
    if trials == 0:
        return 0.0, 1.0
    n, p = float(trials), successes / trials
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def success_rate(successes: int, trials: int) -> Rate:
    """The 95 % Wilson `Rate` of k successes in n trials."""
    low, high = wilson_interval(successes, trials)
    return Rate(int(successes), int(trials), low, high)
