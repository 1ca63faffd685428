"""One-to-one association on sparse gated costs (Eq. 2): optimal (Hungarian) or greedy.

Costs come as candidate pairs ``(rows, cols, cost)`` that already passed the gate, typically
from :func:`radius_pairs`, so nothing dense of size ``n_rows x n_cols`` is ever built.

Both halves are tuned for the per-call overhead that dominates at fusion sizes (hundreds to a few
thousand points, most pairs isolated): the radius query uses a uniform grid or a sorted sweep
instead of building KD-trees, and the assignment solves the trivial components (lone pairs, stars,
unambiguous blocks of up to 3 x 3) directly, calling a general solver only for what is left. Results
are those of the original formulation (KD-tree query; one LAPJVsp / dense solver call on every
non-trivial component).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching
from scipy.spatial import cKDTree

_EMPTY = np.zeros(0, dtype=np.int64)
#: Pairs found by an index: query rows, indexed rows, distances, coordinate differences (or None).
_Found = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]
_DENSE_MAX = 40_000  # sub-problems up to this many cells go to the dense solver
_SMALL_MAX = 96  # gating graphs up to this many pairs: classified in plain Python
_DENSE_CHEAP = 10_000  # below this many cells the dense solver beats reading off 2x2 blocks
_LABEL_MAX = 256  # hard pairs up to which small components are labelled and enumerated
_BRUTE_MAX = 8192  # radius queries up to this many point pairs: all distances, no grid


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
            whose pairs are valid and distinct by construction (e.g. from :func:`radius_pairs`) may
            skip it.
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
        if not np.all(np.isfinite(cost)):
            raise ValueError("association costs must be finite")
        if rows.min() < 0 or rows.max() >= n_rows or cols.min() < 0 or cols.max() >= n_cols:
            raise ValueError("association pair index out of range")
    if method == "greedy":
        return _greedy(rows, cols, cost)
    if method != "hungarian":
        raise ValueError(f"assignment must be 'hungarian' or 'greedy', got {method!r}")
    return _hungarian(rows, cols, cost, n_rows, n_cols, distinct=not check, by_index=ties == "index")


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
    if rows.size <= _SMALL_MAX:
        return _hungarian_small(rows, cols, cost, n_rows, n_cols, by_index)
    deg_r = np.bincount(rows, minlength=n_rows)
    deg_c = np.bincount(cols, minlength=n_cols)
    dr, dc = deg_r[rows], deg_c[cols]
    r1 = dr == 1
    c1 = dc == 1
    if r1.all() and c1.all():  # every pair is its own component
        return _by_row([rows], [cols], n_rows)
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
    lone = r1 & c1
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


def _hungarian_small(
    rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, n_rows: int, n_cols: int, by_index: bool
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_hungarian` for a few pairs: lone pairs vectorized, the rest in plain Python.

    With tens of pairs, the ~40 numpy calls of the fully vectorized version cost more than loops
    over the few pairs that are not lone.
    """
    deg_r = np.bincount(rows, minlength=n_rows)
    deg_c = np.bincount(cols, minlength=n_cols)
    lone = (deg_r[rows] == 1) & (deg_c[cols] == 1)
    rest = (~lone).nonzero()[0]
    if rest.size == 0:
        return _by_row([rows], [cols], n_rows)
    r_l, c_l, x_l = rows[rest].tolist(), cols[rest].tolist(), cost[rest].tolist()
    dr_l, dc_l = deg_r[rows[rest]].tolist(), deg_c[cols[rest]].tolist()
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
        # Repeated pairs (only possible between nodes of several pairs) steer the solver's path.
        dups = len(both) > 1 and len(set(both)) < len(both)
        decided = None if dups else _small_blocks(hard, r_l, c_l, x_l)
        if decided is None:
            h = rest[hard]
            hr, hc = _solve_hard(rows[h], cols[h], cost[h], n_rows, n_cols, dups)
            decided = dict(zip(hr.tolist(), hc.tolist(), strict=True))
        match.update(decided)
    mr = np.array(list(match), np.int64)
    mc = np.array(list(match.values()), np.int64)
    return _by_row([rows[lone], mr], [cols[lone], mc], n_rows)


def _small_blocks(hard: list[int], r_l: list[int], c_l: list[int], x_l: list[float]) -> dict[int, int] | None:
    """The optimum of hard components that are all 2x2 and unambiguous (see :func:`_small_components`), else None."""
    by_row: dict[int, list[int]] = {}
    by_col: dict[int, list[int]] = {}
    for e in hard:
        by_row.setdefault(r_l[e], []).append(e)
        by_col.setdefault(c_l[e], []).append(e)
    if len(by_row) != len(by_col) or len(by_row) % 2:
        return None
    xs = [x_l[e] for e in hard]
    span = max(xs) - min(xs)
    k = len(by_row)
    tol = 1e-9 * (1.0 + span + max(2.0 + span * (k + 1), 2.0 + 2.0 * sum(abs(x) for x in xs)))
    out: dict[int, int] = {}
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
        r1, r2 = sorted(rs)
        c1, c2 = sorted(cs)
        cost = {(r_l[e], c_l[e]): x_l[e] for rr in rs for e in by_row[rr]}
        if len(cost) == 4:
            diag = cost[r1, c1] + cost[r2, c2]
            anti = cost[r1, c2] + cost[r2, c1]
            if abs(diag - anti) <= tol:
                return None
            pairs = [(r1, c1), (r2, c2)] if diag < anti else [(r1, c2), (r2, c1)]
        elif len(cost) == 3:  # a path: its one matching of two pairs leaves out the middle pair
            pairs = [rc for rc in cost if not (len(by_row[rc[0]]) == 2 and len(by_col[rc[1]]) == 2)]
        else:
            return None
        out.update(pairs)
    return out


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
    rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, n_rows: int, n_cols: int, dups: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Optimal assignment of the components that are neither lone pairs nor stars.

    The reference is one solver call on all of them together: LAPJVsp with private dummy columns, or
    the dense solver when small. Most such components are two rows and two columns; their optimum
    is read off directly when it is unambiguous (a path has a single largest matching; a full 2x2
    block's two matchings differ by clearly more than rounding), which both solvers necessarily
    return. LAPJVsp treats components independently (it augments row by row along edges only), so
    the remaining components are solved with the same shifted costs and dummy costs as in the joint
    call; the dense solver couples all entries, so unless every component is decided it gets the
    whole problem as before.
    """
    hr = np.bincount(rows, minlength=n_rows)
    hc = np.bincount(cols, minlength=n_cols)
    k, u = int(np.count_nonzero(hr)), int(np.count_nonzero(hc))
    dense = k * u <= _DENSE_MAX
    lo_cost = float(cost.min())
    span = float(cost.max()) - lo_cost
    dummy = 2.0 + span * (k + 1)
    big = 2.0 + float(np.abs(cost).sum()) * 2.0
    if not dups and k * u > _DENSE_CHEAP:
        tol = 1e-9 * (1.0 + span + max(dummy, big))
        done = _two_by_two(rows, cols, cost, hr, hc, tol)  # cheap: from degrees alone
        take, decided = (_EMPTY, np.zeros(cost.size, bool)) if done is None else done
        rest = (~decided).nonzero()[0]
        if 0 < rest.size <= _LABEL_MAX:  # what is left is usually a few 3x3 blocks
            more = _small_components(rows[rest], cols[rest], cost[rest], tol)
            if more is not None:
                take = np.concatenate([take, rest[more[0]]])
                rest = rest[~more[1]]
        if rest.size == 0:
            return rows[take], cols[take]
        if not dense:
            mr, mc = _lapjvsp(rows[rest], cols[rest], cost[rest], n_rows, n_cols, lo_cost, span, k)
            return np.concatenate([rows[take], mr]), np.concatenate([cols[take], mc])
    ur, r_inv = _compress(rows, n_rows)
    uc, c_inv = _compress(cols, n_cols)
    if dense:
        # A gated-out entry costs more than all real pairs together, so the optimum has the most
        # real pairs, then the least cost (same as the dummy columns).
        mat = np.full((k, u), big)
        mat.ravel()[r_inv * u + c_inv] = cost
        mr, mc = linear_sum_assignment(mat)
        real = mat.ravel()[mr * u + mc] < big
        return ur[mr[real]], uc[mc[real]]
    mr, mc = _lapjvsp(r_inv, c_inv, cost, k, u, lo_cost, span, k, dups=dups, compact=True)
    return ur[mr], uc[mc]


def _two_by_two(
    ri: np.ndarray, ci: np.ndarray, cost: np.ndarray, hr: np.ndarray, hc: np.ndarray, tol: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """Components of exactly two rows and two columns, found from degrees alone, solved where unambiguous.

    A path (three pairs) has a single largest matching; a full block's two matchings must differ by
    more than ``tol`` (see :func:`_small_components`).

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


def _matchings(n: int) -> tuple[np.ndarray, np.ndarray]:
    """All matchings of an n x n block: (M, n) flat cell indices (``n * n`` = unused slot), (M,) sizes."""
    pats: list[list[int]] = [[]]
    for _ in range(n):
        pats = [[*p, c] for p in pats for c in [-1, *range(n)] if c < 0 or c not in p]
    cells = np.array([[r * n + c if c >= 0 else n * n for r, c in enumerate(p)] for p in pats])
    return cells, np.array([sum(c >= 0 for c in p) for p in pats])


_M3_CELLS, _M3_SIZE = _matchings(3)


def _small_components(
    ri: np.ndarray, ci: np.ndarray, cost: np.ndarray, tol: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """Components of at most 3 rows and 3 columns, solved by enumerating their matchings.

    A component is decided when one largest matching is cheaper than every other one of that size
    by more than ``tol``: then it is the unique optimum, which any exact solver returns (a path of
    two rows and two columns has a single largest matching; a full 2x2 block has two). Meant for a
    few hundred pairs at most (the components are found in plain Python).

    Args:
        ri, ci: row and column of each pair (no repeated pairs); cost: their costs.
        tol: cost margin below which two matchings count as tied.

    Returns:
        ``(taken, decided)``: indices of the pairs taken, and per pair whether its component was
        decided here; None when none was.
    """
    r_l, c_l = ri.tolist(), ci.tolist()
    by_r: dict[int, list[int]] = {}
    by_c: dict[int, list[int]] = {}
    for e, r in enumerate(r_l):
        by_r.setdefault(r, []).append(e)
        by_c.setdefault(c_l[e], []).append(e)
    blk: list[int] = []  # per pair of a small component: the component, its cell (row * 3 + col), the pair
    cell: list[int] = []
    edge: list[int] = []
    nb = 0
    seen: set[int] = set()
    for r0 in by_r:  # each component, grown breadth-first from its first row
        if r0 in seen:
            continue
        seen.add(r0)
        rs, cs, es = [r0], [], []
        c_seen: set[int] = set()
        i = 0
        while i < len(rs):
            for e in by_r[rs[i]]:
                es.append(e)
                c = c_l[e]
                if c not in c_seen:
                    c_seen.add(c)
                    cs.append(c)
                    for e2 in by_c[c]:
                        if r_l[e2] not in seen:
                            seen.add(r_l[e2])
                            rs.append(r_l[e2])
            i += 1
        if len(rs) > 3 or len(cs) > 3:
            continue
        rmap = {r: k for k, r in enumerate(sorted(rs))}
        cmap = {c: k for k, c in enumerate(sorted(cs))}
        for e in es:
            blk.append(nb)
            cell.append(rmap[r_l[e]] * 3 + cmap[c_l[e]])
            edge.append(e)
        nb += 1
    if not nb:
        return None
    b_a, at_a, e_a = np.array(blk), np.array(blk) * 10 + np.array(cell), np.array(edge)
    flat = np.full((nb, 10), np.inf)  # 3 x 3 costs; cell 9: an unused slot, costing nothing
    flat[:, 9] = 0.0
    flat.ravel()[at_a] = cost[e_a]
    total = flat[:, _M3_CELLS].sum(axis=2)  # (components, matchings); inf where a pair is missing
    size = np.where(np.isfinite(total), _M3_SIZE, -1)
    total = np.where(size == size.max(axis=1, keepdims=True), total, np.inf)  # largest matchings only
    two = np.sort(total, axis=1)[:, :2]
    ok = ~(two[:, 1] - two[:, 0] <= tol)  # a unique optimum (no second one: inf - x > tol)
    if not ok.any():
        return None
    at = np.full((nb, 10), -1)
    at.ravel()[at_a] = e_a
    best = _M3_CELLS[np.argmin(total[ok], axis=1)]
    chosen = at[ok.nonzero()[0][:, None], best].ravel()
    decided = np.zeros(ri.size, bool)
    decided[e_a[ok[b_a]]] = True
    return chosen[chosen >= 0], decided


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
    compact: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """LAPJVsp on pairs ``(ri, ci)`` in ``[0, n_r) x [0, n_c)``; returns the matched pairs.

    ``lo_cost``, ``span`` and ``k_all`` (rows) are those of the joint problem the pairs belong to,
    which fix the shifted and dummy costs. ``compact``: every row and column index occurs.
    """
    if compact:
        sr, sc = None, None
        k, u = n_r, n_c
    else:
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
    return (mr, mc) if sr is None or sc is None else (sr[mr], sc[mc])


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
    """All pairs ``(i, j)`` with ``|a_i - b_j| < radius`` and their distances.

    A uniform grid over the larger set, queried with the smaller one, finds the candidates (cells at
    least ``radius`` wide, so a point's neighbours lie in its own and the 8 adjacent cells); KD-trees
    serve inputs the grid would handle badly (non-finite values, extreme coordinates, dense clumps).
    Distances are ``sqrt(dx * dx + dy * dy)`` and a pair is kept when its squared distance is at most
    ``radius**2`` and its distance below ``radius``, exactly as the KD-tree path computes them, so
    both give identical results.

    Returns:
        ``(i, j, d)`` with ``i`` indexing ``a_xy`` and ``j`` indexing ``b_xy`` (sorted by i, then j).
    """
    if len(a_xy) == 0 or len(b_xy) == 0:
        return _EMPTY, _EMPTY, np.zeros(0)
    a_xy = np.asarray(a_xy, dtype=np.float64)
    b_xy = np.asarray(b_xy, dtype=np.float64)
    if a_xy.ndim != 2 or b_xy.ndim != 2 or a_xy.shape[1] != 2 or b_xy.shape[1] != 2:
        return _kdtree_pairs(a_xy, b_xy, radius)
    return radius_pairs_xy(a_xy[:, 0], a_xy[:, 1], b_xy[:, 0], b_xy[:, 1], radius)


def radius_pairs_xy(
    ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, radius: float, *, sort: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`radius_pairs` on coordinates given as 1-D float64 columns (views are fine).

    Hot paths keep x and y apart: gathering rows of an (N, 2) array is several times slower in
    numpy than gathering two 1-D columns.

    Args:
        sort: order the pairs by ``i``, then ``j``; False leaves them in any order (cheaper; pass
            ``ties="index"`` to :func:`assign` to keep its results independent of the order).
    """
    i, j, d, _, _ = _pairs(ax, ay, bx, by, radius, sort=sort, diffs=False)
    return i, j, d


def radius_pairs_diff(
    ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`radius_pairs_xy` in any order, plus each pair's coordinate differences ``(u, v)``.

    ``(u, v)`` is ``(x_a - x_b, y_a - y_b)`` up to sign and order, so ``np.hypot(u, v)`` is exactly
    ``np.hypot`` of the difference, without gathering the coordinates again.
    """
    i, j, d, u, v = _pairs(ax, ay, bx, by, radius, sort=False, diffs=True)
    return i, j, d, u, v  # type: ignore[return-value]


def _pairs(
    ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray, radius: float, *, sort: bool, diffs: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    na, nb = ax.size, bx.size
    if na == 0 or nb == 0:
        return _EMPTY, _EMPTY, np.zeros(0), np.zeros(0), np.zeros(0)
    radius = float(radius)
    if not 0.0 < radius < np.inf or na * nb <= _BRUTE_MAX:
        found = None
    else:
        # Index the larger set, query with the smaller one.
        swap = na > nb
        found = _indexed_pairs(bx, by, ax, ay, radius, diffs) if swap else _indexed_pairs(ax, ay, bx, by, radius, diffs)
    if found is None:
        if 0.0 < radius < np.inf and na * nb <= _BRUTE_MAX:
            du = ax[:, None] - bx
            dv = ay[:, None] - by
            d2 = (du * du + dv * dv).ravel()
            k = (d2 <= radius * radius).nonzero()[0]  # row-major: sorted by i, then j
            d = np.sqrt(d2[k])
            keep = d < radius
            k = k[keep]
            i, j, d = k // nb, k % nb, d[keep]
        else:
            i, j, d = _kdtree_pairs(np.column_stack([ax, ay]), np.column_stack([bx, by]), radius)
        if not diffs:
            return i, j, d, None, None
        return i, j, d, ax[i] - bx[j], ay[i] - by[j]
    iq, ig, d, u, v = found
    i, j = (ig, iq) if swap else (iq, ig)
    if sort:
        o = (i * nb + j).argsort()  # unique keys
        i, j, d = i[o], j[o], d[o]
        if diffs:
            u, v = u[o], v[o]  # type: ignore[index]
    return i, j, d, u, v


def _indexed_pairs(
    qx: np.ndarray, qy: np.ndarray, gx: np.ndarray, gy: np.ndarray, radius: float, diffs: bool
) -> _Found | None:
    """Pairs (query index, indexed point, distance) within ``radius``, unsorted; None: use the KD-tree.

    Candidates come from a sweep along the longer axis (sorted coordinates, one window per query)
    when the windows are nearly empty, else from a uniform grid; both are then filtered exactly.
    """
    x0, x1, y0, y1 = gx.min(), gx.max(), gy.min(), gy.max()
    if not np.isfinite(x1 - x0 + y1 - y0 + qx.sum() + qy.sum()):
        return None
    w = radius * (1.0 + 1e-6)  # margin: rounding must never drop a neighbour from a window or cell
    if max(-x0, x1, -y0, y1) > w * 1e8:  # (the largest magnitude: x0 <= x1, y0 <= y1)
        return None  # coordinates too large for that margin
    sx, sy = float(x1 - x0), float(y1 - y0)
    along = max(sx, sy)
    if qx.size * gx.size * min(1.0, 2.0 * w / max(along, 1e-300)) <= 2.0 * (qx.size + gx.size) + 256:
        if sx >= sy:
            found = _sweep_pairs(qx, qy, gx, gy, radius, w, diffs)
        else:
            found = _sweep_pairs(qy, qx, gy, gx, radius, w, diffs)
        if found is not None:
            return found
    return _grid_pairs(qx, qy, gx, gy, radius, w, float(x0), float(y0), sx, sy, diffs)


def _sweep_pairs(
    qa: np.ndarray, qb: np.ndarray, ga: np.ndarray, gb: np.ndarray, radius: float, w: float, diffs: bool
) -> _Found | None:
    """Candidates from windows ``|qa - ga| <= w`` along one axis (``b`` is the other); None: too many."""
    order = ga.argsort()
    sa = ga[order]
    s0 = sa.searchsorted(qa - w, "left")
    cnt = sa.searchsorted(qa + w, "right") - s0
    ends = cnt.cumsum()
    total = int(ends[-1])
    if total > 16 * (qa.size + ga.size) + 1024:
        return None
    iq = np.arange(qa.size).repeat(cnt)
    ig = order[np.arange(total) + (s0 - (ends - cnt)).repeat(cnt)]
    return _exact(qa, qb, ga, gb, iq, ig, radius, diffs)


def _exact(
    qa: np.ndarray,
    qb: np.ndarray,
    ga: np.ndarray,
    gb: np.ndarray,
    iq: np.ndarray,
    ig: np.ndarray,
    radius: float,
    diffs: bool,
) -> _Found:
    """The candidate pairs within ``radius``, with the KD-tree's arithmetic and bounds."""
    da = qa[iq] - ga[ig]
    db = qb[iq] - gb[ig]
    d2 = da * da + db * db
    k = (d2 <= radius * radius).nonzero()[0]
    d = np.sqrt(d2[k])
    keep = d < radius
    k = k[keep]
    if not diffs:
        return iq[k], ig[k], d[keep], None, None
    return iq[k], ig[k], d[keep], da[k], db[k]


def _grid_pairs(
    qx: np.ndarray,
    qy: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    radius: float,
    w: float,
    x0: float,
    y0: float,
    sx: float,
    sy: float,
    diffs: bool,
) -> _Found | None:
    """Candidates from a uniform grid over ``g`` (bounding box ``x0, y0, sx, sy``); None: use the KD-tree.

    Cells are at least ``2 w`` wide, so the disc of radius ``w`` around a query lies in the 2 x 2
    cells around the cell corner nearest to it.
    """
    cell = 2.0 * w
    cap = 2 * gx.size + 64  # table entries: about as many as points (empty cells cost too)
    if (sx / cell + 3.0) * (sy / cell + 3.0) > cap:
        cell = max(cell, float(np.sqrt(sx * sy / cap)), (sx + sy) / (0.5 * cap))
    nx = int(sx / cell) + 1
    ny = int(sy / cell) + 1
    # Cell table padded by one empty cell on every side, so every 2x2 block is inside it;
    # ``start[k]`` = grid points in cells before k (x-major), ``order`` lists them cell by cell.
    stride = ny + 2
    ix = np.minimum((gx - x0) / cell, nx - 1).astype(np.int64)
    iy = np.minimum((gy - y0) / cell, ny - 1).astype(np.int64)
    key = (ix + 1) * stride + (iy + 1)
    order = key.argsort()
    start = np.zeros((nx + 2) * stride + 1, np.int64)
    np.cumsum(np.bincount(key, minlength=(nx + 2) * stride), out=start[1:])
    # The block's lower-left cell, padded: floor(f - 1/2) + 1. Queries outside the grid are clamped
    # to its border: extra candidates, never missed ones.
    bx = ((qx - x0) / cell + 0.5).clip(0.0, nx).astype(np.int64)
    by = ((qy - y0) / cell + 0.5).clip(0.0, ny).astype(np.int64)
    k0 = (bx * stride + by)[:, None] + np.array([0, stride])  # two x-strips of two cells each
    s0 = start[k0].ravel()
    cnt = start[k0 + 2].ravel() - s0
    ends = cnt.cumsum()
    total = int(ends[-1])
    if total > 32 * (qx.size + gx.size) + 4096:
        return None  # clumped points in coarse cells: the tree is faster
    iq = (np.arange(2 * qx.size) // 2).repeat(cnt)
    ig = order[np.arange(total) + (s0 - (ends - cnt)).repeat(cnt)]
    return _exact(qx, qy, gx, gy, iq, ig, radius, diffs)


def _kdtree_pairs(a_xy: np.ndarray, b_xy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
