"""Statistics for benchmark claims: success rates with Wilson score intervals, paired bootstrap differences.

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


@dataclass(frozen=True)
class PairedDifference:
    """The mean of paired differences a − b over n pairs, with a percentile bootstrap interval."""

    mean: float
    low: float
    high: float
    n: int
    confidence: float = 0.95

    def as_dict(self) -> dict:
        return {"mean": self.mean, "ci_low": self.low, "ci_high": self.high, "pairs": self.n}


def paired_bootstrap(a, b, n_resamples: int = 10_000, confidence: float = 0.95, seed: int = 0) -> PairedDifference:
    """Mean paired difference mean(a − b) with its percentile bootstrap interval.

    The pairs (a_i, b_i) are the same instance under two controllers; the n differences
    d_i = a_i − b_i are resampled with replacement `n_resamples` times (numpy's default generator
    seeded with `seed`, so the interval is reproducible), and the interval is the (1 − c)/2 and
    (1 + c)/2 quantiles of the resampled means (numpy's linear interpolation). Success
    indicators (0/1) give the paired difference of success rates.

    Args:
        a, b: (n,) numbers, pair i in position i.

    Raises:
        ValueError: a and b of different lengths, no pairs, non-finite values, or a confidence
            outside (0, 1).
    """
    import numpy as np

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired samples must be two 1-D arrays of one length, got shapes {a.shape} and {b.shape}")
    if len(a) == 0:
        raise ValueError("paired_bootstrap needs at least one pair")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("paired samples must be finite")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    d = a - b
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(n_resamples, len(d)))].mean(axis=1)
    low, high = np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2])
    return PairedDifference(float(d.mean()), float(low), float(high), int(len(d)), confidence)
