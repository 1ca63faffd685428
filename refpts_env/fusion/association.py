"""One-to-one association on sparse gated costs (Eq. 2): optimal (Hungarian) or greedy.

Costs come as candidate pairs ``(rows, cols, cost)`` that already passed the gate, typically
from a KD-tree radius query, so nothing dense of size ``n_rows x n_cols`` is ever built.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

_EMPTY = np.zeros(0, dtype=np.int64)
_DENSE_MAX = 40_000  # sub-problems up to this many cells go to the dense solver
_UNION_FIND_MAX = 256  # gating graphs up to this many edges: components by a Python union-find


def assign(
    rows: np.ndarray,
    cols: np.ndarray,
    cost: np.ndarray,
    n_rows: int,
    n_cols: int,
    method: Literal["hungarian", "greedy"] = "hungarian",
) -> tuple[np.ndarray, np.ndarray]:
    """Solve the gated one-to-one assignment.

    Hungarian: the minimum total cost where leaving a row unmatched costs more than any gated pair,
    i.e. the most pairs first, then the smallest summed cost (LAPJVsp on a sparse matrix augmented
    with one private "unmatched" column per row). Greedy: repeatedly take the cheapest remaining pair
    (ties broken by row, then column) -- computed in vectorized rounds of mutually cheapest pairs,
    which yields exactly the sequential greedy result.

    Args:
        rows, cols, cost: (P,) candidate pairs that passed the gate and their finite costs.
        n_rows, n_cols: sizes of the two sets.
        method: ``hungarian`` or ``greedy``.

    Returns:
        ``(r, c)`` int64 arrays of matched pairs, sorted by row.
    """
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    cost = np.asarray(cost, dtype=np.float64)
    if not (rows.shape == cols.shape == cost.shape) or rows.ndim != 1:
        raise ValueError(
            f"rows, cols, cost must be equal-length 1-D arrays, got {rows.shape}, {cols.shape}, {cost.shape}"
        )
    if rows.size == 0:
        return _EMPTY, _EMPTY
    if not np.all(np.isfinite(cost)):
        raise ValueError("association costs must be finite")
    if rows.min() < 0 or rows.max() >= n_rows or cols.min() < 0 or cols.max() >= n_cols:
        raise ValueError("association pair index out of range")
    if method == "greedy":
        return _greedy(rows, cols, cost)
    if method != "hungarian":
        raise ValueError(f"assignment must be 'hungarian' or 'greedy', got {method!r}")
    return _hungarian(rows, cols, cost, n_rows, n_cols)


def _hungarian(
    rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, n_rows: int, n_cols: int
) -> tuple[np.ndarray, np.ndarray]:
    # Independent sub-problems = connected components of the gating graph. Most are a lone pair or a
    # star (one point near several): their optimum is simply the cheapest edge. Only the rest (at
    # least two rows and two columns) needs a real assignment solver.
    deg_r = np.bincount(rows, minlength=n_rows)
    deg_c = np.bincount(cols, minlength=n_cols)
    lone = (deg_r[rows] == 1) & (deg_c[cols] == 1)
    out_r = [rows[lone]]
    out_c = [cols[lone]]
    rest = np.flatnonzero(~lone)
    if rest.size:
        rr, rc, rcost = rows[rest], cols[rest], cost[rest]
        comp = _components(rr, n_rows + rc, n_rows + n_cols)
        e_comp = comp[rr]
        n_comp = int(comp.max()) + 1
        n_rows_c = np.bincount(e_comp, weights=None, minlength=n_comp)  # edges per component
        star_r = np.bincount(comp[rr], weights=(deg_r[rr] == n_rows_c[e_comp]), minlength=n_comp) > 0
        star_c = np.bincount(comp[rr], weights=(deg_c[rc] == n_rows_c[e_comp]), minlength=n_comp) > 0
        simple = (star_r | star_c)[e_comp]  # one row owns all edges, or one column does
        o = np.flatnonzero(simple)
        if o.size:
            # Cheapest edge per star; ties go to the earlier edge (stable sort).
            lo = float(rcost.min())
            key = e_comp[o] * (float(rcost.max()) - lo + 1.0) + (rcost[o] - lo)
            o = o[np.argsort(key, kind="stable")]
            first = np.r_[True, e_comp[o][1:] != e_comp[o][:-1]]
            out_r.append(rr[o[first]])
            out_c.append(rc[o[first]])
        hard = np.flatnonzero(~simple)
        if hard.size:
            hr, hc = _lapjvsp(rr[hard], rc[hard], rcost[hard])
            out_r.append(hr)
            out_c.append(hc)
    r = np.concatenate(out_r)
    c = np.concatenate(out_c)
    srt = np.argsort(r, kind="stable")
    return r[srt], c[srt]


def _components(a: np.ndarray, b: np.ndarray, n_nodes: int) -> np.ndarray:
    """Connected-component label of each of ``n_nodes`` nodes of the undirected graph with edges ``(a, b)``.

    Labels equal scipy's ``connected_components(..., directed=False)``: components numbered in order of
    their smallest node (isolated nodes included). Small graphs (the common case: a few gated pairs) use a
    union-find whose root is the smallest node, about 20x cheaper than building a sparse matrix.
    """
    if a.size > _UNION_FIND_MAX:
        graph = coo_matrix((np.ones(a.size), (a, b)), shape=(n_nodes, n_nodes)).tocsr()
        return connected_components(graph, directed=False)[1]
    parent = list(range(n_nodes))
    for u, v in zip(a.tolist(), b.tolist(), strict=True):
        while parent[u] != u:
            u = parent[u]
        while parent[v] != v:
            v = parent[v]
        if u < v:
            parent[v] = u
        elif v < u:
            parent[u] = v
    root = np.array(parent, dtype=np.int64)
    while True:  # path compression, vectorized: every node to the smallest node of its component
        nxt = root[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    start = root == np.arange(n_nodes)
    return (np.cumsum(start) - 1)[root].astype(np.int32)


def _lapjvsp(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ur, r_inv = np.unique(rows, return_inverse=True)
    uc, c_inv = np.unique(cols, return_inverse=True)
    k = ur.size
    if k * uc.size <= _DENSE_MAX:
        # Small remainder: dense solver; a gated-out entry costs more than all real pairs together,
        # so the optimum has the most real pairs, then the least cost (same as the dummy columns).
        big = 2.0 + float(np.abs(cost).sum()) * 2.0
        dense = np.full((k, uc.size), big)
        dense[r_inv, c_inv] = cost
        mr, mc = linear_sum_assignment(dense)
        real = dense[mr, mc] < big
        return ur[mr[real]], uc[mc[real]]
    # Costs shifted to >= 1 (LAPJVsp treats zeros as missing edges); a private dummy column per row
    # costs more than any real pair, so every row has a full matching and real pairs are preferred.
    span = float(cost.max() - cost.min())
    shifted = cost - cost.min() + 1.0
    dummy = np.full(k, 2.0 + span * (k + 1))
    vals = np.concatenate([shifted, dummy])
    ri = np.concatenate([r_inv, np.arange(k)])
    ci = np.concatenate([c_inv, uc.size + np.arange(k)])
    mat = coo_matrix((vals, (ri, ci)), shape=(k, uc.size + k)).tocsr()
    mr, mc = min_weight_full_bipartite_matching(mat)
    real = mc < uc.size
    return ur[mr[real]], uc[mc[real]]


def _greedy(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((cols, rows, cost))
    rows, cols = rows[order], cols[order]  # now rank == position
    out_r: list[np.ndarray] = []
    out_c: list[np.ndarray] = []
    while rows.size:
        # First occurrence per row / per column in rank order = that row's / column's cheapest pair.
        _, fr = np.unique(rows, return_index=True)
        _, fc = np.unique(cols, return_index=True)
        best_of_row = np.zeros(rows.size, bool)
        best_of_row[fr] = True
        best_of_col = np.zeros(rows.size, bool)
        best_of_col[fc] = True
        take = best_of_row & best_of_col  # mutually cheapest: sequential greedy would take these too
        tr, tc = rows[take], cols[take]
        out_r.append(tr)
        out_c.append(tc)
        keep = ~(np.isin(rows, tr) | np.isin(cols, tc))
        rows, cols = rows[keep], cols[keep]
    r = np.concatenate(out_r)
    c = np.concatenate(out_c)
    s = np.argsort(r, kind="stable")
    return r[s], c[s]


def radius_pairs(a_xy: np.ndarray, b_xy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All pairs ``(i, j)`` with ``|a_i - b_j| < radius`` and their distances, via KD-trees.

    Returns:
        ``(i, j, d)`` with ``i`` indexing ``a_xy`` and ``j`` indexing ``b_xy`` (sorted by i, then j).
    """
    if len(a_xy) == 0 or len(b_xy) == 0:
        return _EMPTY, _EMPTY, np.zeros(0)
    ta = cKDTree(a_xy)
    tb = cKDTree(b_xy)
    sdm = ta.sparse_distance_matrix(tb, radius, output_type="ndarray")
    i = sdm["i"].astype(np.int64)
    j = sdm["j"].astype(np.int64)
    d = sdm["v"].astype(np.float64)
    strict = d < radius  # Eq. 2 is a strict inequality; the tree's bound is inclusive
    i, j, d = i[strict], j[strict], d[strict]
    o = np.lexsort((j, i))
    return i[o], j[o], d[o]
