"""Compiled (numba) kernel of the small radius queries (:func:`refpts_env.fusion.neighbors._brute_pairs`).

Imported lazily through :func:`refpts_env.kernels.neighbor_kernels`; without numba the numpy path runs. Pair
by pair, in row-major order, it does the numpy path's operations, each rounded once (no fastmath): the
differences, ``du * du + dv * dv <= radius ** 2``, then ``sqrt`` (correctly rounded, as numpy's) below the
radius (``tests/test_association.py`` compares them).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def brute_pairs(
    ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, radius: float, r2: float
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Every pair ``(i, j)`` with ``|a_i - b_j| < radius``, sorted by i, then j (``r2`` is the caller's
    ``radius * radius``): ``(ij, dd)``, ``ij`` (2, P) int64 rows ``i`` and ``j``, ``dd`` (3, P) the distance and
    the differences ``a - b`` (two arrays handed back instead of five: each costs a boxing)."""
    na, nb = ax.shape[0], bx.shape[0]
    ij = np.empty((2, na * nb), np.int64)  # (at most _BRUTE_MAX pairs: small buffers)
    dd = np.empty((3, na * nb))
    k = 0
    for i in range(na):
        x, y = ax[i], ay[i]
        for j in range(nb):
            du = x - bx[j]
            dv = y - by[j]
            d2 = du * du + dv * dv
            if d2 <= r2:
                d = math.sqrt(d2)
                if d < radius:
                    ij[0, k], ij[1, k] = i, j
                    dd[0, k], dd[1, k], dd[2, k] = d, du, dv
                    k += 1
    return ij[:, :k].copy(), dd[:, :k].copy()
