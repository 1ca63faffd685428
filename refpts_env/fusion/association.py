"""One-to-one association on sparse gated costs (Eq. 2): optimal (Hungarian) or greedy.

Costs come as candidate pairs ``(rows, cols, cost)`` that already passed the gate, typically from
:func:`refpts_env.fusion.neighbors.radius_pairs`, so nothing dense of size ``n_rows x n_cols`` is
ever built.

Tuned for the per-call overhead that dominates at fusion sizes (hundreds to a few thousand points,
most pairs isolated). The general path: lone pairs and stars (one point near several) are solved
directly (vectorized), and one solver call (dense, or LAPJVsp for large sub-problems) gets the rest.
Two fast paths read off components of two rows and two columns whose optimum is unambiguous: in
plain Python when only a few pairs are not lone (the clustering's small problems), vectorized
before LAPJVsp. Results are those of the general path. ``tests/test_association.py`` checks every
path against scipy; ``benchmarks/association.py`` times each fast path against the general one
(each pays at fusion sizes; the ones that did not were removed).
"""

from __future__ import annotations

from types import ModuleType
from typing import Literal

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching

from refpts_env.kernels import association_kernels

_EMPTY = np.zeros(0, dtype=np.int64)
_I64, _F64 = np.dtype(np.int64), np.dtype(np.float64)
_DENSE_MAX = 40_000  # sub-problems up to this many cells go to the dense solver
_TINY_MAX = 12  # up to this many pairs that are not lone, plain Python (~2.5 us a pair) beats numpy calls (~45 us)
_N_MAX = 2**62  # sizes the compiled check takes as int64 (larger ones: the numpy checks)
_STARS_MAX = 64  # up to this many pairs not lone, the compiled classification (quadratic in them) beats numpy's


def linear_sum_assignment(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``scipy.optimize.linear_sum_assignment``, imported on first use (scipy.optimize is half of the
    package's import time, and the dense solver serves only the rare hard components)."""
    from scipy.optimize import linear_sum_assignment as dense_solver

    return dense_solver(cost)


def assign(
    rows: np.ndarray,
    cols: np.ndarray,
    cost: np.ndarray,
    n_rows: int,
    n_cols: int,
    method: Literal["hungarian", "greedy"] = "hungarian",
    *,
    check: bool = True,
    ties: Literal["order", "index"] = "order",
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
        check: validate costs (finite) and indices (in range) and look for repeated pairs; callers
            whose pairs are valid and distinct by construction (e.g. from a radius query) may skip it.
        ties: among equally cheap pairs of a one-sided component, take the earlier one in the input
            (``order``) or the one with the smaller ``(row, col)`` (``index``: the result then does
            not depend on the order of the pairs; for pairs sorted by row, then column, both agree).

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
    if check:
        kernels = association_kernels()
        if kernels is not None and type(n_rows) is type(n_cols) is int and max(abs(n_rows), abs(n_cols)) < _N_MAX:
            bad = kernels.pair_check(rows, cols, cost, n_rows, n_cols)  # (one pass, not five reductions)
        else:
            bad = 0 if np.all(np.isfinite(cost)) else 1
            if not bad and (rows.min() < 0 or rows.max() >= n_rows or cols.min() < 0 or cols.max() >= n_cols):
                bad = 2
        if bad == 1:
            raise ValueError("association costs must be finite")
        if bad == 2:
            raise ValueError("association pair index out of range")
    if method == "greedy":
        return _greedy(rows, cols, cost)
    if method != "hungarian":
        raise ValueError(f"assignment must be 'hungarian' or 'greedy', got {method!r}")
    return _hungarian(rows, cols, cost, n_rows, n_cols, distinct=not check, by_index=ties == "index")


#: ``few_matching``'s limits: tiny, stars and dense sizes.
FEW_LIMITS = (_TINY_MAX, _STARS_MAX, _DENSE_MAX)


def dense_rest(
    kernels: ModuleType,
    rows: np.ndarray,
    cols: np.ndarray,
    cost: np.ndarray,
    n_rows: int,
    n_cols: int,
    k: int,
    hard: np.ndarray,
    match: np.ndarray,
    out_r: np.ndarray,
    out_c: np.ndarray,
) -> int:
    """After ``few_matching`` answered ``k``: where it is ``-2 - h``, the hard part (``hard[:h]``) to the dense
    solver, as ``_solve_hard`` gives it (``big``: numpy's sum), and the whole matching into ``out_r``,
    ``out_c``; returns the pairs matched (``k`` itself otherwise)."""
    if k >= -1:
        return k
    h = hard[: -2 - k]
    big = 2.0 + float(np.abs(cost[h]).sum()) * 2.0
    mat, ur, uc = kernels.dense_cost(rows, cols, cost, h, n_rows, n_cols, big)
    mr, mc = linear_sum_assignment(mat)
    return kernels.dense_finish(mat, mr, mc, ur, uc, big, match, out_r, out_c)


def _hungarian(
    rows: np.ndarray,
    cols: np.ndarray,
    cost: np.ndarray,
    n_rows: int,
    n_cols: int,
    *,
    distinct: bool = False,
    by_index: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    # Independent sub-problems = connected components of the gating graph. Most are a lone pair or a
    # star (one point near several): their optimum is simply the cheapest edge. Only the rest (at
    # least two rows and two columns) needs a real assignment solver. Stars are recognised from degrees
    # alone, without labelling components: a row's edges form a whole component iff each of its columns
    # has no other row (likewise for a column).
    kernels = association_kernels()
    if kernels is not None and rows.dtype == cols.dtype == _I64 and cost.dtype == _F64:
        # Every pair lone (the usual case), or up to _STARS_MAX not lone: the numpy path's lone pairs, stars
        # and unambiguous 2 x 2 blocks in one compiled pass; a hard rest goes to the same dense solver call.
        p = rows.size
        out_r, out_c, hard = np.empty(p, np.int64), np.empty(p, np.int64), np.empty(p, np.int64)
        match = np.empty(n_rows, np.int64)
        k = kernels.few_matching(rows, cols, cost, n_rows, n_cols, by_index, *FEW_LIMITS, match, hard, out_r, out_c)
        k = dense_rest(kernels, rows, cols, cost, n_rows, n_cols, k, hard, match, out_r, out_c)
        if k >= 0:
            return out_r[:k], out_c[:k]
    elif kernels is not None:  # every pair lone, recognised and gathered in one compiled pass
        lone_only, r, c = kernels.lone_matching(rows, cols, n_rows, n_cols)
        if lone_only:
            return r, c
    deg_r = np.bincount(rows, minlength=n_rows)
    deg_c = np.bincount(cols, minlength=n_cols)
    dr, dc = deg_r[rows], deg_c[cols]
    r1 = dr == 1
    c1 = dc == 1
    lone = r1 & c1
    rest = (~lone).nonzero()[0]
    if rest.size == 0:  # every pair is its own component
        return _by_row([rows], [cols], n_rows)
    if rest.size <= _TINY_MAX:
        return _hungarian_few(rows, cols, cost, lone, rest, dr, dc, n_rows, n_cols, by_index)
    c_one, r_one = c1, r1  # column with edges from one row only / row with edges to one column only
    dups = False
    if not distinct:
        both = (~r1 & ~c1).nonzero()[0]  # a repeated pair has both ends of degree 2 or more
        if both.size > 1:
            key = np.sort(rows[both] * n_cols + cols[both])
            dups = bool((key[1:] == key[:-1]).any())
        if dups:  # degrees overcount neighbours
            c_one = _single(cols, rows, n_cols, n_rows)
            r_one = _single(rows, cols, n_rows, n_cols)
    row_star = np.bincount(rows[c_one], minlength=n_rows)[rows] == dr
    col_star = np.bincount(cols[r_one], minlength=n_cols)[cols] == dc
    star = (row_star | col_star) & ~lone
    out_r = [rows[lone]]
    out_c = [cols[lone]]
    o = star.nonzero()[0]
    if o.size:
        # Cheapest edge per star; ties go to the earlier edge. Star id: the centre row, or the centre
        # column offset past the rows.
        sid = np.where(row_star[o], rows[o], n_rows + cols[o])
        o = o[np.lexsort((cols[o], rows[o], cost[o], sid) if by_index else (o, cost[o], sid))]
        sid = np.where(row_star[o], rows[o], n_rows + cols[o])
        first = np.ones(o.size, bool)
        first[1:] = sid[1:] != sid[:-1]
        out_r.append(rows[o[first]])
        out_c.append(cols[o[first]])
    hard = (~(lone | star)).nonzero()[0]
    if hard.size:
        hr, hc = _solve_hard(rows[hard], cols[hard], cost[hard], n_rows, n_cols, dups)
        out_r.append(hr)
        out_c.append(hc)
    return _by_row(out_r, out_c, n_rows)


def _hungarian_few(
    rows: np.ndarray,
    cols: np.ndarray,
    cost: np.ndarray,
    lone: np.ndarray,
    rest: np.ndarray,
    dr: np.ndarray,
    dc: np.ndarray,
    n_rows: int,
    n_cols: int,
    by_index: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_hungarian` when only a few pairs (``rest``) are not lone: stars told apart in plain Python.

    ``dr``, ``dc``: each pair's row and column degree. The same stars, tie rules and hard
    components as the vectorized classification, without its ~20 numpy calls.
    """
    kernels = association_kernels()
    if kernels is not None:  # the same classification, compiled; the hard pairs as below
        sr, sc, hard_k, dups_k = kernels.stars(rows[rest], cols[rest], cost[rest], dr[rest], dc[rest], n_rows, by_index)
        if hard_k.size == 0:
            return _by_row([rows[lone], sr], [cols[lone], sc], n_rows)
        h = rest[hard_k]
        done = None if dups_k else _tiny_blocks(rows[h].tolist(), cols[h].tolist(), cost[h].tolist())
        if done is None:
            hr, hc = _solve_hard(rows[h], cols[h], cost[h], n_rows, n_cols, dups_k, tiny=False)
        else:
            hr, hc = np.array(done[0], np.int64), np.array(done[1], np.int64)
        return _by_row([rows[lone], sr, hr], [cols[lone], sc, hc], n_rows)
    r_l, c_l, x_l = rows[rest].tolist(), cols[rest].tolist(), cost[rest].tolist()
    dr_l, dc_l = dr[rest].tolist(), dc[rest].tolist()
    # Distinct rows of each column / columns of each row (complete: the other pairs are lone).
    rows_of: dict[int, set[int]] = {}
    cols_of: dict[int, set[int]] = {}
    for r, c in zip(r_l, c_l, strict=True):
        rows_of.setdefault(c, set()).add(r)
        cols_of.setdefault(r, set()).add(c)
    best: dict[int, int] = {}  # star id -> its cheapest pair so far (the earlier one on ties)
    hard: list[int] = []
    both: list[tuple[int, int]] = []
    for e, (r, c) in enumerate(zip(r_l, c_l, strict=True)):
        if dr_l[e] > 1 and dc_l[e] > 1:
            both.append((r, c))
        if all(len(rows_of[cc]) == 1 for cc in cols_of[r]):  # the row's pairs are its component
            sid = r
        elif all(len(cols_of[rr]) == 1 for rr in rows_of[c]):
            sid = n_rows + c
        else:
            hard.append(e)
            continue
        b = best.get(sid)
        if b is None or x_l[e] < x_l[b] or (by_index and x_l[e] == x_l[b] and (r, c) < (r_l[b], c_l[b])):
            best[sid] = e
    match = {r_l[e]: c_l[e] for e in best.values()}
    if hard:
        dups = len(both) > 1 and len(set(both)) < len(both)  # (only possible between nodes of several pairs)
        done = None if dups else _tiny_blocks([r_l[e] for e in hard], [c_l[e] for e in hard], [x_l[e] for e in hard])
        if done is None:
            h = rest[hard]
            hr, hc = _solve_hard(rows[h], cols[h], cost[h], n_rows, n_cols, dups, tiny=False)
            done = (hr.tolist(), hc.tolist())
        match.update(zip(*done, strict=True))
    mr = np.array(list(match), np.int64)
    mc = np.array(list(match.values()), np.int64)
    return _by_row([rows[lone], mr], [cols[lone], mc], n_rows)


def _by_row(rs: list[np.ndarray], cs: list[np.ndarray], n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Matched pairs (each row at most once) gathered from parts, sorted by row."""
    match = np.full(n_rows, -1, np.int64)
    for r, c in zip(rs, cs, strict=True):
        match[r] = c
    r = (match >= 0).nonzero()[0]
    return r, match[r]


def _single(a: np.ndarray, b: np.ndarray, n_a: int, n_b: int) -> np.ndarray:
    """Per pair: whether all pairs of its ``a`` node share one ``b`` node."""
    lo = np.full(n_a, n_b)
    hi = np.full(n_a, -1)
    np.minimum.at(lo, a, b)
    np.maximum.at(hi, a, b)
    return lo[a] == hi[a]


def _compress(idx: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(idx, return_inverse=True)`` for indices in ``[0, n)``; by marking unless n is large."""
    if n > 16 * idx.size + 64:
        return np.unique(idx, return_inverse=True)
    seen = np.zeros(n, bool)
    seen[idx] = True
    return seen.nonzero()[0], (seen.cumsum() - 1)[idx]


def _solve_hard(
    rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, n_rows: int, n_cols: int, dups: bool, *, tiny: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Optimal assignment of the components that are neither lone pairs nor stars.

    The reference is one solver call on all of them together: the dense solver when small, else
    LAPJVsp with private dummy columns. A component of two rows and two columns has an unambiguous
    optimum the solver necessarily returns when it is a path (a single largest matching) or a full
    block whose two matchings differ by clearly more than rounding. A few hard pairs that are all
    such blocks (the usual case when clustering one sender's leftovers) are read off in plain Python
    (unless ``tiny`` is off: the caller tried already).
    Before LAPJVsp, which treats components independently (it augments row by row along edges only),
    such blocks are read off vectorized and the rest is solved with the shifted costs and dummy costs
    of the joint call. The dense solver couples all entries, so it gets the whole problem.
    """
    hr = np.bincount(rows, minlength=n_rows)
    hc = np.bincount(cols, minlength=n_cols)
    if tiny and rows.size <= _TINY_MAX and not dups and hr.max() <= 2 and hc.max() <= 2:  # (2x2 blocks: degrees <= 2)
        done = _tiny_blocks(rows.tolist(), cols.tolist(), cost.tolist())
        if done is not None:
            return np.array(done[0], np.int64), np.array(done[1], np.int64)
    k, u = int(np.count_nonzero(hr)), int(np.count_nonzero(hc))
    lo_cost = float(cost.min())
    span = float(cost.max()) - lo_cost
    if k * u > _DENSE_MAX:
        if not dups:
            dummy = 2.0 + span * (k + 1)
            big = 2.0 + float(np.abs(cost).sum()) * 2.0
            done = _two_by_two(rows, cols, cost, hr, hc, 1e-9 * (1.0 + span + max(dummy, big)))
            if done is not None:
                take, decided = done
                rest = (~decided).nonzero()[0]
                if rest.size == 0:
                    return rows[take], cols[take]
                mr, mc = _lapjvsp(rows[rest], cols[rest], cost[rest], n_rows, n_cols, lo_cost, span, k)
                return np.concatenate([rows[take], mr]), np.concatenate([cols[take], mc])
        return _lapjvsp(rows, cols, cost, n_rows, n_cols, lo_cost, span, k, dups=dups)
    ur, r_inv = _compress(rows, n_rows)
    uc, c_inv = _compress(cols, n_cols)
    # A gated-out entry costs more than all real pairs together, so the optimum has the most real
    # pairs, then the least cost (same as the dummy columns).
    big = 2.0 + float(np.abs(cost).sum()) * 2.0
    mat = np.full((k, u), big)
    mat.ravel()[r_inv * u + c_inv] = cost
    mr, mc = linear_sum_assignment(mat)
    real = mat.ravel()[mr * u + mc] < big
    return ur[mr[real]], uc[mc[real]]


def _tiny_blocks(r_l: list[int], c_l: list[int], x_l: list[float]) -> tuple[list[int], list[int]] | None:
    """The optimum of a few hard pairs when their components are all unambiguous 2x2 blocks, else None.

    Args:
        r_l, c_l, x_l: rows, columns and costs of the pairs (no repeated pairs; every component has
            at least two rows and two columns).

    Returns:
        ``(rows, cols)`` of the matched pairs.
    """
    by_row: dict[int, list[int]] = {}
    by_col: dict[int, list[int]] = {}
    for e, (r, c) in enumerate(zip(r_l, c_l, strict=True)):
        by_row.setdefault(r, []).append(e)
        by_col.setdefault(c, []).append(e)
    if len(by_row) != len(by_col) or len(by_row) % 2:
        return None
    span = max(x_l) - min(x_l)
    k = len(by_row)
    # The margin of _solve_hard for these pairs alone: far above the rounding of the summed costs.
    tol = 1e-9 * (1.0 + span + max(2.0 + span * (k + 1), 2.0 + 2.0 * sum(abs(x) for x in x_l)))
    out_r: list[int] = []
    out_c: list[int] = []
    seen: set[int] = set()
    for r in by_row:
        if r in seen:
            continue
        # The component: at most two rows and two columns, so two expansions from a row close it.
        rs = {r_l[e] for c in {c_l[e] for e in by_row[r]} for e in by_col[c]}
        cs = {c_l[e] for rr in rs for e in by_row[rr]}
        if len(rs) != 2 or len(cs) != 2 or any(r_l[e] not in rs for c in cs for e in by_col[c]):
            return None
        seen |= rs
        (r1, r2), (c1, c2) = sorted(rs), sorted(cs)
        cost = {(r_l[e], c_l[e]): x_l[e] for rr in rs for e in by_row[rr]}
        if len(cost) == 4:
            diag = cost[r1, c1] + cost[r2, c2]
            anti = cost[r1, c2] + cost[r2, c1]
            if abs(diag - anti) <= tol:
                return None
            pairs = [(r1, c1), (r2, c2)] if diag < anti else [(r1, c2), (r2, c1)]
        else:  # a path of three pairs: its one matching of two pairs leaves out the middle pair
            pairs = [rc for rc in cost if not (len(by_row[rc[0]]) == 2 and len(by_col[rc[1]]) == 2)]
        for a, b in pairs:
            out_r.append(a)
            out_c.append(b)
    return out_r, out_c


def _two_by_two(
    ri: np.ndarray, ci: np.ndarray, cost: np.ndarray, hr: np.ndarray, hc: np.ndarray, tol: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """Components of exactly two rows and two columns, found from degrees alone, solved where unambiguous.

    A path (three pairs) has a single largest matching; a full block's two matchings must differ by
    more than ``tol`` (a margin far above the rounding of the summed costs).

    Args:
        ri, ci: row and column of each pair (no repeated pairs, any order); cost: their costs.
        hr, hc: pairs per row and per column (``bincount`` of ``ri`` and ``ci``).
        tol: cost margin below which a full block's two matchings count as tied.

    Returns:
        ``(taken, decided)``: indices of the pairs taken, and per pair whether its component was
        decided here; None when there is no such component.
    """
    dr, dc = hr[ri], hc[ci]
    mid = ((dr == 2) & (dc == 2)).nonzero()[0]  # candidate corners/middles: both ends of degree 2
    if mid.size == 0:
        return None
    row_sum = np.bincount(ri, weights=ci, minlength=hr.size)  # sums of a row's columns / a column's rows
    col_sum = np.bincount(ci, weights=ri, minlength=hc.size)
    # Each row's first and last pair (a row of degree 2: its two pairs), in any input order.
    e_all = np.arange(ri.size)
    lo = np.full(hr.size, ri.size)
    hi = np.full(hr.size, -1)
    np.minimum.at(lo, ri, e_all)
    np.maximum.at(hi, ri, e_all)
    r, c = ri[mid], ci[mid]
    r2 = (col_sum[c] - r).astype(np.int64)  # the column's other row
    c2 = (row_sum[r] - c).astype(np.int64)  # the row's other column
    e_rc2 = lo[r] + hi[r] - mid  # the row's other pair
    # Full block: the other row has degree 2 and the same two columns (so both columns have degree 2).
    full = (hr[r2] == 2) & (hc[c2] == 2) & (row_sum[r2] == c + c2) & (r < r2) & (c < c2)
    # Path r_a - c - r - c_y: the column's other row and the row's other column have degree 1.
    path = (hr[r2] == 1) & (hc[c2] == 1)
    if not (full.any() or path.any()):
        return None
    decided = np.zeros(ri.size, bool)
    taken = []
    f = full.nonzero()[0]
    if f.size:
        e11, e12 = mid[f], e_rc2[f]
        a, b = lo[r2[f]], hi[r2[f]]  # the other row's two pairs: (r2, c) and (r2, c2)
        at_c = ci[a] == c[f]
        e21, e22 = np.where(at_c, a, b), np.where(at_c, b, a)
        diag = cost[e11] + cost[e22]
        anti = cost[e12] + cost[e21]
        ok = np.abs(diag - anti) > tol
        e11, e12, e21, e22, use_diag = e11[ok], e12[ok], e21[ok], e22[ok], (diag < anti)[ok]
        for e in (e11, e12, e21, e22):
            decided[e] = True
        taken += [np.where(use_diag, e11, e12), np.where(use_diag, e22, e21)]
    p = path.nonzero()[0]
    if p.size:
        e_mid, e_side = mid[p], e_rc2[p]
        e_other = lo[r2[p]]  # the other row's only pair
        for e in (e_mid, e_side, e_other):
            decided[e] = True
        taken += [e_side, e_other]
    return np.concatenate(taken) if taken else _EMPTY, decided


def _lapjvsp(
    ri: np.ndarray,
    ci: np.ndarray,
    cost: np.ndarray,
    n_r: int,
    n_c: int,
    lo_cost: float,
    span: float,
    k_all: int,
    *,
    dups: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """LAPJVsp on pairs ``(ri, ci)`` in ``[0, n_r) x [0, n_c)``; returns the matched pairs.

    ``lo_cost``, ``span`` and ``k_all`` (rows) are those of the joint problem the pairs belong to,
    which fix the shifted and dummy costs.
    """
    sr, ri = _compress(ri, n_r)
    sc, ci = _compress(ci, n_c)
    k, u = sr.size, sc.size
    # Costs shifted to >= 1 (LAPJVsp treats zeros as missing edges); a private dummy column per row
    # costs more than any real pair, so every row has a full matching and real pairs are preferred.
    shifted = cost - lo_cost + 1.0
    dummy = 2.0 + span * (k_all + 1)
    p = ri.size
    key = ri * u + ci
    if dups:  # repeated pairs: let scipy sum them, as it always did
        vals = np.concatenate([shifted, np.full(k, dummy)])
        mat = coo_matrix(
            (vals, (np.concatenate([ri, np.arange(k)]), np.concatenate([ci, u + np.arange(k)]))), shape=(k, u + k)
        ).tocsr()
    else:
        # The canonical CSR matrix that coo_matrix(...).tocsr() gives, built directly: each row's
        # pairs by column, then its dummy (the conversion costs more than the matching itself).
        if (key[1:] <= key[:-1]).any():
            o = key.argsort()
            ri, ci, shifted = ri[o], ci[o], shifted[o]
        indptr = np.zeros(k + 1, np.int32)
        np.cumsum(np.bincount(ri, minlength=k) + 1, out=indptr[1:])
        at = np.arange(p) + ri  # pairs before it, plus one dummy per earlier row
        last = indptr[1:] - 1
        data = np.empty(p + k)
        data[at] = shifted
        data[last] = dummy
        indices = np.empty(p + k, np.int32)
        indices[at] = ci
        indices[last] = u + np.arange(k)
        mat = csr_matrix((data, indices, indptr), shape=(k, u + k))
    mr, mc = min_weight_full_bipartite_matching(mat)
    real = mc < u
    mr, mc = mr[real], mc[real]
    return sr[mr], sc[mc]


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
