"""Compiled (numba) kernel of the association's most common case (:func:`refpts_env.fusion.association.assign`).

Imported lazily through :func:`refpts_env.kernels.association_kernels`; without numba the numpy path runs.
When every gated pair is a lone pair (its row and its column have no other pair), the optimum, Hungarian
or greedy, is every pair: this kernel recognises that case from the degrees, as the numpy path does, and
returns the pairs sorted by row (``tests/test_association.py`` compares them).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def lone_matching(
    rows: np.ndarray, cols: np.ndarray, n_rows: int, n_cols: int
) -> tuple[bool, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """``(True, r, c)``: every pair is lone; its pairs sorted by row. ``(False, ., .)``: some is not."""
    deg_r = np.zeros(n_rows, np.int64)
    deg_c = np.zeros(n_cols, np.int64)
    p = rows.shape[0]
    for e in range(p):
        if rows[e] < 0 or rows[e] >= n_rows or cols[e] < 0 or cols[e] >= n_cols:
            return False, rows[:0], cols[:0]  # (unchecked callers: the numpy path says what it says)
        deg_r[rows[e]] += 1
        deg_c[cols[e]] += 1
    for e in range(p):
        if deg_r[rows[e]] != 1 or deg_c[cols[e]] != 1:
            return False, rows[:0], cols[:0]
    match = np.full(n_rows, -1, np.int64)
    for e in range(p):
        match[rows[e]] = cols[e]
    r = np.empty(p, np.int64)
    c = np.empty(p, np.int64)
    k = 0
    for i in range(n_rows):
        if match[i] >= 0:
            r[k] = i
            c[k] = match[i]
            k += 1
    return True, r, c
