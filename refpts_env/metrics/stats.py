"""Small statistics for comparing configurations over seeded episodes: paired bootstrap intervals.

Studies compare variants on the same seeds (the same traffic), so a claim is about the paired
differences ``b_k - a_k``. :func:`paired_bootstrap` resamples those differences (percentile
method) with a fixed generator, so the interval is reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Interval:
    """A mean difference and its bootstrap confidence interval.

    Attributes:
        mean: mean of the paired differences.
        lo: lower end of the interval.
        hi: upper end of the interval.
        n: number of pairs.
        level: confidence level, e.g. 0.95.
    """

    mean: float
    lo: float
    hi: float
    n: int
    level: float

    def __str__(self) -> str:
        return f"{self.mean:+.4f} [{self.lo:+.4f}, {self.hi:+.4f}] ({self.level:.0%}, n={self.n})"


def paired_bootstrap(
    a: np.ndarray | list[float],
    b: np.ndarray | list[float],
    level: float = 0.95,
    n_boot: int = 10_000,
    seed: int = 0,
) -> Interval:
    """Percentile bootstrap interval of ``mean(b - a)`` over paired samples (pair ``k`` = seed ``k``).

    Raises:
        ValueError: on unequal lengths, fewer than 2 pairs, non-finite values, or a level outside (0, 1).
    """
    x = np.asarray(a, dtype=np.float64).reshape(-1)
    y = np.asarray(b, dtype=np.float64).reshape(-1)
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"need two equal-length samples of >= 2 pairs, got {x.size} and {y.size}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("paired samples must be finite")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    d = y - x
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(n_boot, d.size))
    means = d[idx].mean(axis=1)
    tail = 0.5 * (1.0 - level)
    lo, hi = np.quantile(means, [tail, 1.0 - tail])
    return Interval(float(d.mean()), float(lo), float(hi), int(d.size), level)


__all__ = ["Interval", "paired_bootstrap"]
