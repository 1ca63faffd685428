"""Compiled (numba) kernel of the ego's clear-view test (:meth:`refpts_env.fusion.trust.EgoView.visible`).

Imported lazily through :func:`refpts_env.kernels.trust_kernels`; without numba the numpy path runs. Point
by point it does the numpy path's operations (the side rays' offsets, :func:`~refpts_env.fusion.trust.
ray_hits`' crossing test, :func:`~refpts_env.fusion.trust.near_matrix`'s gate for the edges of an own
detection near the point), each rounded once (no fastmath, no fused multiply-add), stopping at the first
blocking edge: the same booleans (``tests/test_fusion_fastpaths.py`` compares them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_EPS = 1e-9


@njit(cache=True, error_model="numpy")
def blocked(
    p: np.ndarray,
    rng: np.ndarray,
    half_width: float,
    a: np.ndarray,
    b: np.ndarray,
    owner: np.ndarray,
    own_xy: np.ndarray,
    gate: float,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """``out[i]``: a ray from the origin to point ``p[i]`` or to either side of it (``half_width`` across,
    ``rng[i]`` its range) crosses an edge ``a[k] -> b[k]`` whose owner (an own detection, -1: the map)
    is not within ``gate`` of the point."""
    g2 = gate * gate
    n_k = a.shape[0]
    for i in range(p.shape[0]):
        px, py = p[i, 0], p[i, 1]
        den_r = rng[i] if rng[i] >= _EPS else _EPS  # np.maximum(rng, eps) (rng is finite here)
        sx, sy = -py / den_r * half_width, px / den_r * half_width
        hit = False
        for k in range(n_k):
            ax, ay = a[k, 0], a[k, 1]
            dx, dy = b[k, 0] - ax, b[k, 1] - ay
            num_t = ax * dy - ay * dx
            crosses = False
            for side in range(3):
                if side == 0:
                    tx, ty = px, py
                elif side == 1:
                    tx, ty = px + sx, py + sy
                else:
                    tx, ty = px - sx, py - sy
                den = tx * dy - ty * dx
                t = num_t / den
                u = (ax * ty - ay * tx) / den
                if abs(den) > _EPS and t > _EPS and t < 1.0 - 1e-6 and u >= 0.0 and u <= 1.0:
                    crosses = True
                    break
            if not crosses:
                continue
            o = owner[k]
            if o >= 0:
                ex, ey = px - own_xy[o, 0], py - own_xy[o, 1]
                if ex * ex + ey * ey < g2:  # the edge belongs to the point's own detection
                    continue
            hit = True
            break
        out[i] = hit
