"""The per-call timing loop the benchmarks share."""

from __future__ import annotations

import time
from collections.abc import Callable


def best_mean_us(fn: Callable[[], object], repeats: int, inner: int) -> float:
    """Best of ``repeats`` means over ``inner`` calls of ``fn``, microseconds (after one warm-up call).

    The best mean is the figure least disturbed by a shared machine; the inner loop amortizes the clock.
    """
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t0) / inner)
    return best * 1e6
