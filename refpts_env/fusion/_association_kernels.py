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


@njit(cache=True, error_model="numpy")
def stars(
    r: np.ndarray, c: np.ndarray, x: np.ndarray, dr: np.ndarray, dc: np.ndarray, n_rows: int, by_index: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:  # pragma: no cover - compiled
    """The stars among a few pairs that are not lone (``_hungarian_few``'s classification, pair by pair in the
    same order): ``(star rows, star cols, hard, dups)``.

    A pair belongs to its row's star when every column of its row has that row alone, else to its column's
    star when every row of its column has that column alone, else it is hard. Each star keeps its cheapest
    pair (ties: the earlier pair, or with ``by_index`` the smaller ``(row, col)``). ``hard``: the hard pairs'
    positions; ``dups``: two pairs with both ends of degree two or more repeat each other.

    Args:
        r, c, x: the pairs' rows, columns and costs; dr, dc: each pair's row and column degree (over all pairs).
        n_rows: rows of the problem (column stars are numbered after the rows).
    """
    p = r.shape[0]
    # Distinct rows of each pair's column and distinct columns of each pair's row (first occurrences).
    first = np.ones(p, np.bool_)
    for e in range(p):
        for f in range(e):
            if r[f] == r[e] and c[f] == c[e]:
                first[e] = False
                break
    rows_of_col = np.zeros(p, np.int64)  # per pair: distinct rows in its column
    cols_of_row = np.zeros(p, np.int64)
    for e in range(p):
        for f in range(p):
            if first[f]:
                if c[f] == c[e]:
                    rows_of_col[e] += 1
                if r[f] == r[e]:
                    cols_of_row[e] += 1
    sid = np.empty(p, np.int64)
    hard = np.empty(p, np.int64)
    n_hard = 0
    for e in range(p):
        row_star = True  # every column of r[e] has r[e] alone
        for f in range(p):
            if r[f] == r[e] and rows_of_col[f] != 1:
                row_star = False
                break
        if row_star:
            sid[e] = r[e]
            continue
        col_star = True
        for f in range(p):
            if c[f] == c[e] and cols_of_row[f] != 1:
                col_star = False
                break
        if col_star:
            sid[e] = n_rows + c[e]
        else:
            sid[e] = -1
            hard[n_hard] = e
            n_hard += 1
    # The cheapest pair of each star, in order of the stars' first pairs.
    best = np.full(p, -1, np.int64)
    n_best = 0
    for e in range(p):
        if sid[e] < 0:
            continue
        k = -1
        for q in range(n_best):
            if sid[best[q]] == sid[e]:
                k = q
                break
        if k < 0:
            best[n_best] = e
            n_best += 1
            continue
        b = best[k]
        if x[e] < x[b] or (by_index and x[e] == x[b] and (r[e] < r[b] or (r[e] == r[b] and c[e] < c[b]))):
            best[k] = e
    sr = np.empty(n_best, np.int64)
    sc = np.empty(n_best, np.int64)
    for q in range(n_best):
        sr[q] = r[best[q]]
        sc[q] = c[best[q]]
    # Repeated pairs among those with both ends of degree two or more (only they can repeat in a hard part).
    dups = False
    n_both = 0
    for e in range(p):
        if dr[e] > 1 and dc[e] > 1:
            n_both += 1
            for f in range(e):
                if dr[f] > 1 and dc[f] > 1 and r[f] == r[e] and c[f] == c[e]:
                    dups = True
    return sr, sc, hard[:n_hard].copy(), dups and n_both > 1
