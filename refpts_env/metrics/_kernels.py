"""Compiled (numba) kernels of the per-frame metrics: the lead's time to collision and the greedy match.

Imported lazily through :func:`refpts_env.kernels.metrics_kernels`; without numba the numpy paths run (the
kernels' references; ``tests/test_glue_equivalence.py`` compares them). Element by element the kernels do
the numpy paths' float64 operations in their order, each rounded once (no fastmath, no fused multiply-add);
cosines, sines and distances (``np.hypot``) come in from numpy.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def lead_ttc(
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    cr: np.ndarray,
    sr: np.ndarray,
    r: int,
    c: float,
    s: float,
    corridor_margin: float,
) -> float:  # pragma: no cover - compiled
    """``lead_ttc_from_world`` of row ``r`` given ``cr, sr = |cos|, |sin|`` of every row's yaw minus the ego's
    and ``c, s`` of the ego's yaw: the in-path rows' gaps, the first smallest (a NaN gap first, as
    ``argmin`` over every row, the others at inf), then its TTC (0 when the gap is closed, inf when not
    closing or no row is in the path)."""
    n = pos.shape[0]
    ms = -s
    ego_len, ego_wid = size[r, 0], size[r, 1]
    px, py = pos[r, 0], pos[r, 1]
    any_in = False
    best, best_gap = 0, np.inf
    for i in range(n):
        gap = np.inf  # rows out of the path (the ego's too), as np.where gives them
        if i != r:
            d0 = pos[i, 0] - px
            d1 = pos[i, 1] - py
            x = c * d0 + s * d1
            y = ms * d0 + c * d1
            olen, owid = size[i, 0], size[i, 1]
            lx = olen * cr[i] + owid * sr[i]
            wy = olen * sr[i] + owid * cr[i]
            if x > 0.0 and abs(y) < 0.5 * (ego_wid + wy) + corridor_margin:
                any_in = True
                gap = x - 0.5 * (ego_len + lx)
        # argmin over every row: the first NaN, else the first smallest.
        if np.isnan(gap):
            best, best_gap = i, gap
            break
        if i == 0 or gap < best_gap:
            best, best_gap = i, gap
    if not any_in:
        return np.inf
    closing = (c * vel[r, 0] + s * vel[r, 1]) - (c * vel[best, 0] + s * vel[best, 1])
    if best_gap <= 0.0:
        return 0.0
    if closing <= 0.0:
        return np.inf
    return best_gap / closing


@njit(cache=True, error_model="numpy")
def greedy_match(
    d: np.ndarray, dist_th: float, order: np.ndarray, gt_of_pred: np.ndarray, dist: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``match_frame``'s greedy loop: in ``order``, each prediction takes the nearest free ground truth
    closer than ``dist_th`` (the first on ties) into ``gt_of_pred`` and its distance into ``dist`` (-1 and
    the NaN stay where none is left)."""
    n_g = d.shape[1]
    taken = np.zeros(n_g, np.bool_)
    for i in order:
        j_best = -1
        d_best = np.inf
        for j in range(n_g):
            v = d[i, j]
            if not taken[j] and v < dist_th and v < d_best:
                j_best, d_best = j, v
        if j_best >= 0:
            gt_of_pred[i] = j_best
            dist[i] = d_best  # d[i, j_best], copied
            taken[j_best] = True
