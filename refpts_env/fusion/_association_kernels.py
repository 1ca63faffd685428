"""Compiled (numba) kernel of the association's most common case (:func:`refpts_env.fusion.association.assign`).

Imported lazily through :func:`refpts_env.kernels.association_kernels`; without numba the numpy path runs.
When every gated pair is a lone pair (its row and its column have no other pair), the optimum, Hungarian
or greedy, is every pair: this kernel recognises that case from the degrees, as the numpy path does, and
returns the pairs sorted by row (``tests/test_association.py`` compares them). :func:`few_matching` does that
and, for a few pairs that are not lone, ``_hungarian_few``'s stars and 2 x 2 blocks in the same call (the
Hungarian path's common cases in one kernel call instead of three and ~25 numpy calls). :func:`pair_check` is
``assign``'s input check (finite costs, indices in range) in one pass. :func:`pair_gate` is step 3's gate of
the candidate pairs (:func:`~refpts_env.fusion.refpts.gate_pairs`, the numpy code's element operations in its
order); :func:`gate_matching` gates and matches step 3's pairs in one call (:func:`pair_gate`, the senders'
blocks of ego columns, :func:`few_matching`); :func:`near_matching` does step 3 of small inputs from the
positions (the radius query's distances, then :func:`gate_matching`). :func:`motion_pairs` and
:func:`motion_finish` are check (b) of :func:`~refpts_env.fusion.plausibility.motion_violation` around its
association (here, with :func:`few_matching`, so that one call does the common cases: numba's cache does not
see changes in a kernel of another module that a kernel calls). For the same reason the clustering's
:func:`size_gate` and :func:`commit` are here: :func:`join_commit` does one sender's size gate, matching and
commit in one call.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def _sorted_pairs(match: np.ndarray, n: int, out_r: np.ndarray, out_c: np.ndarray) -> int:  # pragma: no cover
    """The matched pairs of ``match[:n]`` (row -> column or -1), sorted by row, into ``out_r``, ``out_c``.

    Returns their number."""
    k = 0
    for i in range(n):
        if match[i] >= 0:
            out_r[k] = i
            out_c[k] = match[i]
            k += 1
    return k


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
    _sorted_pairs(match, n_rows, r, c)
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


@njit(cache=True, error_model="numpy")
def _tiny_blocks(r: np.ndarray, c: np.ndarray, x: np.ndarray, match: np.ndarray) -> bool:  # pragma: no cover - compiled
    """``association._tiny_blocks`` on a few hard pairs (no repeated pairs), the matched pairs written into
    ``match`` (row -> column); False (``match`` partly written) where it returns None."""
    p = r.shape[0]
    for e in range(p):
        if x[e] != x[e]:
            return False  # (NaN: Python's max and min depend on the order; the Python path decides)
    n_r = 0
    n_c = 0
    for e in range(p):
        new_r = True
        new_c = True
        for f in range(e):
            if r[f] == r[e]:
                new_r = False
            if c[f] == c[e]:
                new_c = False
        n_r += new_r
        n_c += new_c
    if n_r != n_c or n_r % 2:
        return False
    lo = x[0]
    hi = x[0]
    s = 0.0
    for e in range(p):
        lo = min(lo, x[e])
        hi = max(hi, x[e])
        s += abs(x[e])  # (Python's sum: left to right)
    span = hi - lo
    tol = 1e-9 * (1.0 + span + max(2.0 + span * (n_r + 1), 2.0 + 2.0 * s))
    seen = np.zeros(p, np.bool_)  # per pair: its row's component is done
    in_rs = np.zeros(p, np.bool_)
    for e0 in range(p):  # rows in order of their first pair
        if seen[e0]:
            continue
        row = r[e0]
        # rs: the rows of the row's columns; cs: the columns of those rows.
        rs0 = -1
        rs1 = -1
        n_rs = 0
        for f in range(p):
            on = False
            for e in range(p):
                if r[e] == row and c[e] == c[f]:
                    on = True
                    break
            if on and r[f] != rs0 and r[f] != rs1:
                if n_rs == 0:
                    rs0 = r[f]
                elif n_rs == 1:
                    rs1 = r[f]
                n_rs += 1
        if n_rs != 2:
            return False
        cs0 = -1
        cs1 = -1
        n_cs = 0
        for f in range(p):
            in_rs[f] = r[f] == rs0 or r[f] == rs1
            if in_rs[f] and c[f] != cs0 and c[f] != cs1:
                if n_cs == 0:
                    cs0 = c[f]
                elif n_cs == 1:
                    cs1 = c[f]
                n_cs += 1
        if n_cs != 2:
            return False
        for f in range(p):
            if (c[f] == cs0 or c[f] == cs1) and not in_rs[f]:
                return False
        for f in range(p):
            if in_rs[f]:
                seen[f] = True
        r1, r2 = min(rs0, rs1), max(rs0, rs1)
        c1, c2 = min(cs0, cs1), max(cs0, cs1)
        n_in = 0
        x11 = x12 = x21 = x22 = 0.0
        for f in range(p):
            if in_rs[f]:
                n_in += 1
                if r[f] == r1:
                    if c[f] == c1:
                        x11 = x[f]
                    else:
                        x12 = x[f]
                elif c[f] == c1:
                    x21 = x[f]
                else:
                    x22 = x[f]
        if n_in == 4:
            diag = x11 + x22
            anti = x12 + x21
            if abs(diag - anti) <= tol:
                return False
            if diag < anti:
                match[r1] = c1
                match[r2] = c2
            else:
                match[r1] = c2
                match[r2] = c1
        else:  # a path of three pairs: its one matching of two pairs leaves out the middle pair
            for f in range(p):
                if not in_rs[f]:
                    continue
                d_r = 0
                d_c = 0
                for e in range(p):
                    d_r += r[e] == r[f]
                    d_c += c[e] == c[f]
                if not (d_r == 2 and d_c == 2):
                    match[r[f]] = c[f]
    return True


@njit(cache=True, error_model="numpy")
def few_matching(
    rows: np.ndarray,
    cols: np.ndarray,
    cost: np.ndarray,
    n_rows: int,
    n_cols: int,
    by_index: bool,
    tiny_max: int,
    stars_max: int,
    dense_max: int,
    match: np.ndarray,
    hard_out: np.ndarray,
    out_r: np.ndarray,
    out_c: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """``association._hungarian`` up to its dense solver: :func:`lone_matching`, the stars (:func:`stars`, the
    classification of ``_hungarian_few`` and of the vectorized path alike) and the hard part's unambiguous
    2 x 2 blocks (``_tiny_blocks``) in one call.

    Returns the number of matched pairs written into ``out_r``, ``out_c`` (at least ``rows.size`` long, sorted
    by row); or ``-2 - h`` where the hard part needs the dense solver: its ``h`` pairs' positions are in
    ``hard_out[:h]`` and the other parts' matching in ``match`` (``n_rows``: row -> column or -1), for
    :func:`dense_cost` and :func:`dense_finish`; or -1 where the Python path must decide (indices out of
    range, more than ``stars_max`` pairs not lone, NaN costs beyond a few pairs or in the hard part, repeated
    hard pairs, a hard part beyond ``dense_max`` cells).
    """
    p = rows.shape[0]
    deg_r = np.zeros(n_rows, np.int64)
    deg_c = np.zeros(n_cols, np.int64)
    for e in range(p):
        if rows[e] < 0 or rows[e] >= n_rows or cols[e] < 0 or cols[e] >= n_cols:
            return -1
        deg_r[rows[e]] += 1
        deg_c[cols[e]] += 1
    n_rest = 0
    nan = False
    for e in range(p):
        if deg_r[rows[e]] != 1 or deg_c[cols[e]] != 1:
            n_rest += 1
            nan |= cost[e] != cost[e]
    if n_rest > stars_max or (n_rest > tiny_max and nan):  # (the vectorized path's lexsort orders NaN its way)
        return -1
    match[:] = -1
    for e in range(p):  # the lone pairs (_by_row's first part)
        if deg_r[rows[e]] == 1 and deg_c[cols[e]] == 1:
            match[rows[e]] = cols[e]
    if n_rest:
        at = np.empty(n_rest, np.int64)
        rr = np.empty(n_rest, np.int64)
        cc = np.empty(n_rest, np.int64)
        xx = np.empty(n_rest)
        dr = np.empty(n_rest, np.int64)
        dc = np.empty(n_rest, np.int64)
        k = 0
        for e in range(p):
            if deg_r[rows[e]] != 1 or deg_c[cols[e]] != 1:
                at[k], rr[k], cc[k], xx[k] = e, rows[e], cols[e], cost[e]
                dr[k], dc[k] = deg_r[rows[e]], deg_c[cols[e]]
                k += 1
        sr, sc, hard, dups = stars(rr, cc, xx, dr, dc, n_rows, by_index)
        for q in range(sr.shape[0]):
            match[sr[q]] = sc[q]
        h = hard.shape[0]
        if h:
            if dups:
                return -1
            if h <= tiny_max:  # (a 2 x 2 block or path has degrees <= 2: _solve_hard's other conditions hold)
                tried = match.copy()
                if _tiny_blocks(rr[hard], cc[hard], xx[hard], tried):
                    match[:] = tried
                    h = 0
            if h:
                seen_r = np.zeros(n_rows, np.bool_)
                seen_c = np.zeros(n_cols, np.bool_)
                n_r = 0
                n_c = 0
                for q in range(h):
                    e = hard[q]
                    if xx[e] != xx[e]:
                        return -1  # (the dense solver rejects the matrix: the Python path raises its error)
                    hard_out[q] = at[e]
                    n_r += not seen_r[rr[e]]
                    n_c += not seen_c[cc[e]]
                    seen_r[rr[e]] = True
                    seen_c[cc[e]] = True
                if n_r * n_c > dense_max:
                    return -1
                return -2 - h
    return _sorted_pairs(match, n_rows, out_r, out_c)


@njit(cache=True, error_model="numpy")
def dense_cost(
    rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, hard: np.ndarray, n_rows: int, n_cols: int, big: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """``_solve_hard``'s dense matrix of the hard pairs ``hard`` (distinct pairs): ``(mat, ur, uc)``, the rows'
    and columns' sorted distinct indices and the (len(ur), len(uc)) costs, ``big`` where no pair is."""
    r_at = np.full(n_rows, -1, np.int64)
    c_at = np.full(n_cols, -1, np.int64)
    for q in range(hard.shape[0]):
        r_at[rows[hard[q]]] = 0
        c_at[cols[hard[q]]] = 0
    k = 0
    for i in range(n_rows):
        if r_at[i] == 0:
            r_at[i] = k
            k += 1
    u = 0
    for j in range(n_cols):
        if c_at[j] == 0:
            c_at[j] = u
            u += 1
    ur = np.empty(k, np.int64)
    uc = np.empty(u, np.int64)
    for i in range(n_rows):
        if r_at[i] >= 0:
            ur[r_at[i]] = i
    for j in range(n_cols):
        if c_at[j] >= 0:
            uc[c_at[j]] = j
    mat = np.full((k, u), big)
    for q in range(hard.shape[0]):
        e = hard[q]
        mat[r_at[rows[e]], c_at[cols[e]]] = cost[e]
    return mat, ur, uc


@njit(cache=True, error_model="numpy")
def dense_finish(
    mat: np.ndarray,
    mr: np.ndarray,
    mc: np.ndarray,
    ur: np.ndarray,
    uc: np.ndarray,
    big: float,
    match: np.ndarray,
    out_r: np.ndarray,
    out_c: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """The dense solver's real pairs (cost below ``big``) added to ``match``, then all matched pairs sorted by row
    into ``out_r``, ``out_c``; returns their number."""
    for q in range(mr.shape[0]):
        if mat[mr[q], mc[q]] < big:
            match[ur[mr[q]]] = uc[mc[q]]
    return _sorted_pairs(match, match.shape[0], out_r, out_c)


@njit(cache=True, error_model="numpy")
def pair_check(
    rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, n_rows: int, n_cols: int
) -> int:  # pragma: no cover - compiled
    """``assign``'s input checks in one pass: 1 where a cost is not finite (checked first, as ``assign`` does),
    2 where an index is out of range, else 0."""
    for e in range(cost.shape[0]):
        if not np.isfinite(cost[e]):
            return 1
    for e in range(rows.shape[0]):
        if rows[e] < 0 or rows[e] >= n_rows or cols[e] < 0 or cols[e] >= n_cols:
            return 2
    return 0


@njit(cache=True, error_model="numpy")
def pair_gate(
    i: np.ndarray,
    j: np.ndarray,
    d: np.ndarray,
    tau: float,
    penalize: bool,
    la0: np.ndarray,
    la1: np.ndarray,
    lb0: np.ndarray,
    lb1: np.ndarray,
    weight: float,
    log_ratio: float,
    use: np.ndarray,
    use_all: bool,
    out_i: np.ndarray,
    out_j: np.ndarray,
    out_d: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """Step 3's gate of the pairs ``(i, j)`` at distance ``d``
    (:func:`~refpts_env.fusion.refpts.gate_pairs`): pairs closer than ``tau``; with ``penalize``, the size
    penalty of :func:`~refpts_env.fusion.candidates.size_penalty` (``la*[i]`` against ``lb*[j]``) added to
    the distance where the sender point's size is real (``use_all`` or ``use[i]``), implausible sizes
    dropped. The pairs kept, in order, go to ``out_i``, ``out_j``, ``out_d``; returns their count."""
    k = 0
    for e in range(i.shape[0]):
        c = d[e]
        if not c < tau:
            continue
        a = i[e]
        b = j[e]
        if penalize and (use_all or use[a]):
            d0 = abs(la0[a] - lb0[b])
            d1 = abs(la1[a] - lb1[b])
            if not (d0 <= log_ratio and d1 <= log_ratio):
                continue
            c = c + weight * ((d0 + d1) / 2.0)
        out_i[k] = a
        out_j[k] = b
        out_d[k] = c
        k += 1
    return k


@njit(cache=True, error_model="numpy")
def gate_matching(
    i: np.ndarray,
    j: np.ndarray,
    d: np.ndarray,
    gate: tuple[float, bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, np.ndarray, bool],
    gidx: np.ndarray,
    n_own: int,
    n_g: int,
    limits: tuple[int, int, int],
    out_i: np.ndarray,
    out_j: np.ndarray,
    out_d: np.ndarray,
    match: np.ndarray,
    hard_out: np.ndarray,
    out_r: np.ndarray,
    out_c: np.ndarray,
) -> tuple[int, int]:  # pragma: no cover - compiled
    """Step 3's association (``RefPtsFusion._associate`` after the distances) in one call: :func:`pair_gate`
    (``gate``: its parameters from ``tau`` to ``use_all``) into ``out_i``, ``out_j``, ``out_d``; each sender's own
    copy of the ego columns (``out_j`` becomes ``j + gidx[i] * n_own``); then :func:`few_matching` of the gated
    pairs, ties by index (``limits``: its ``tiny_max``, ``stars_max``, ``dense_max``), its matched columns back
    to ego rows (``% n_own``).

    Returns:
        ``(p, k)``: the pairs kept and :func:`few_matching`'s answer (``k`` >= 0: ``out_c`` holds ego rows;
        ``-2 - h``: the hard part for the dense solver, columns still the senders' blocks; -1: Python decides).
    """
    tau, penalize, la0, la1, lb0, lb1, weight, log_ratio, use, use_all = gate
    p = pair_gate(i, j, d, tau, penalize, la0, la1, lb0, lb1, weight, log_ratio, use, use_all, out_i, out_j, out_d)
    for e in range(p):
        out_j[e] += gidx[out_i[e]] * n_own
    tiny_max, stars_max, dense_max = limits
    k = few_matching(
        out_i[:p], out_j[:p], out_d[:p], match.shape[0], n_own * n_g, True, tiny_max, stars_max, dense_max,
        match, hard_out, out_r, out_c,
    )  # fmt: skip
    for e in range(max(k, 0)):
        out_c[e] = out_c[e] % n_own
    return p, k


@njit(cache=True, error_model="numpy")
def _lags(age: np.ndarray) -> bool:  # pragma: no cover - compiled
    """``age.max() > 0.0`` of a non-empty array (numpy's maximum propagates NaN: False where one is NaN)."""
    lag = False
    for a in age:
        if a != a:
            return False
        lag |= a > 0.0
    return lag


@njit(cache=True, error_model="numpy")
def near_matching(
    s_pos: np.ndarray,
    e_pos: np.ndarray,
    s_age: np.ndarray,
    e_age: np.ndarray,
    gate: tuple[float, bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, np.ndarray, bool],
    gidx: np.ndarray,
    n_g: int,
    limits: tuple[int, int, int],
    out_i: np.ndarray,
    out_j: np.ndarray,
    out_d: np.ndarray,
    match: np.ndarray,
    hard_out: np.ndarray,
    out_r: np.ndarray,
    out_c: np.ndarray,
) -> tuple[bool, int, int, int]:  # pragma: no cover - compiled
    """Step 3 (``RefPtsFusion._associate``) of small inputs without lag in one call: the pairs of
    :func:`~refpts_env.fusion.neighbors.radius_pairs_diff`'s all-distances path at ``tau`` (``gate[0]``) in its
    row-major order, each pair's ``np.hypot`` of its coordinate differences, then :func:`gate_matching`.

    Args:
        s_pos, e_pos: (M, >=2) sender and (N, >=2) ego positions (columns 0 and 1 are x and y), M, N > 0.
        s_age, e_age: their ages: where some point lags (``age.max() > 0``) nothing else is done.

    Returns:
        ``(lag, q, p, k)``: ``lag``, then the pairs found (``q``) and :func:`gate_matching`'s ``(p, k)``.
    """
    if _lags(s_age) or _lags(e_age):
        return True, 0, 0, -1
    na, nb = s_pos.shape[0], e_pos.shape[0]
    radius = gate[0]
    r2 = radius * radius
    i = np.empty(na * nb, np.int64)
    j = np.empty(na * nb, np.int64)
    d = np.empty(na * nb)
    q = 0
    for a in range(na):
        x, y = s_pos[a, 0], s_pos[a, 1]
        for b in range(nb):
            du = x - e_pos[b, 0]
            dv = y - e_pos[b, 1]
            d2 = du * du + dv * dv
            if d2 <= r2 and np.sqrt(d2) < radius:  # (the radius query's test, then the distance of Eq. 2)
                i[q], j[q], d[q] = a, b, np.hypot(du, dv)
                q += 1
    if q == 0:
        return False, 0, 0, -1
    p, k = gate_matching(
        i[:q], j[:q], d[:q], gate, gidx, nb, n_g, limits, out_i, out_j, out_d, match, hard_out, out_r, out_c
    )
    return False, q, p, k


@njit(cache=True, error_model="numpy")
def _motion_finish(
    cxy: np.ndarray,
    cv: np.ndarray,
    pxy: np.ndarray,
    pv: np.ndarray,
    rng: np.ndarray,
    r: np.ndarray,
    c: np.ndarray,
    n_pairs: int,
    par: np.ndarray,
    bad: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """``bad[r] |= outside | (acc > vel_tol)``: :func:`~refpts_env.fusion.plausibility.motion_violation`'s
    tests of the associated pairs ``(r, c)``, element by element in its order of operations."""
    dt, tol, range_frac, cross_frac, vel_tol, ox, oy = par[0], par[4], par[5], par[6], par[7], par[10], par[11]
    for q in range(n_pairs):
        a = r[q]
        b = c[q]
        vnx, vny = cv[a, 0], cv[a, 1]
        vpx, vpy = pv[b, 0], pv[b, 1]
        xr, yr = cxy[a, 0], cxy[a, 1]
        ex = xr - (pxy[b, 0] + 0.5 * (vpx + vnx) * dt)
        ey = yr - (pxy[b, 1] + 0.5 * (vpy + vny) * dt)
        lx, ly = xr - ox, yr - oy
        rg = rng[a]
        den = rg if (rg > 1e-9 or rg != rg) else 1e-9  # np.maximum(rng, 1e-9)
        ux, uy = lx / den, ly / den
        along = ex * ux + ey * uy
        across = ex * uy - ey * ux
        qa = along / (tol + range_frac * rg)
        qc = across / (tol + cross_frac * rg)
        outside = qa * qa + qc * qc > 1.0
        dvx, dvy = vnx - vpx, vny - vpy
        acc = np.sqrt(dvx * dvx + dvy * dvy)
        if outside or acc > vel_tol:
            bad[a] = True


@njit(cache=True, error_model="numpy")
def motion_pairs(
    cxy: np.ndarray,
    cv: np.ndarray,
    pxy: np.ndarray,
    pv: np.ndarray,
    rng: np.ndarray,
    par: np.ndarray,
    limits: tuple[int, int, int],
) -> tuple:  # pragma: no cover - compiled
    """Check (b) of one sender's report against its previous one, up to the association.

    The speed test of the current velocities (``cv``, if ``par[9]``), then (if ``par[8]``) the gated pairs
    of :func:`~refpts_env.fusion.neighbors.radius_pairs_xy` between the current positions and the previous
    ones predicted by ``dt``, as its all-distances path computes them (sorted by row, then column). When
    every pair is alone in its row and column, the association takes them all, and the pairs' tests
    (:func:`_motion_finish`) are done here too; so they are with the Hungarian association (``par[12]``)
    where :func:`few_matching` settles it (``association._hungarian``'s first step: the same matching).

    Args:
        cxy, cv: (N, 2) the current report's positions and velocities; pxy, pv: the previous report's.
        rng: (N,) ``hypot`` of the current positions from the sender's origin (with the full check).
        par: dt, radius, the speed limit's two bounds, tol, range_tol_frac, cross_tol_frac, vel_tol, full
            check (0/1), current velocities (0/1), the origin's x and y, Hungarian association (0/1).
        limits: :func:`few_matching`'s ``tiny_max``, ``stars_max``, ``dense_max``.

    Returns:
        ``(bad, near, i, j, d, done)``: the speed test (and with ``done`` the whole check); ``near``: a speed
        needs ``hypot`` (use numpy); the pairs and their distances.
    """
    n = cxy.shape[0]
    m = pxy.shape[0]
    dt, radius, v_hi, v_lo = par[0], par[1], par[2], par[3]
    bad = np.zeros(n, np.bool_)
    near = False
    if par[9] != 0.0:
        for a in range(n):
            v2 = cv[a, 0] * cv[a, 0] + cv[a, 1] * cv[a, 1]
            if v2 > v_hi:
                bad[a] = True
            elif v2 >= v_lo:
                near = True
    if par[8] == 0.0 or near:
        e = np.zeros(0, np.int64)
        return bad, near, e, e, np.zeros(0), True
    qx = np.empty(m)
    qy = np.empty(m)
    for b in range(m):
        qx[b] = pxy[b, 0] + pv[b, 0] * dt
        qy[b] = pxy[b, 1] + pv[b, 1] * dt
    r2 = radius * radius
    i = np.empty(n * m, np.int64)
    j = np.empty(n * m, np.int64)
    d = np.empty(n * m)
    deg_r = np.zeros(n, np.int64)
    deg_c = np.zeros(m, np.int64)
    k = 0
    for a in range(n):
        x, y = cxy[a, 0], cxy[a, 1]
        for b in range(m):
            du = x - qx[b]
            dv = y - qy[b]
            d2 = du * du + dv * dv
            if d2 <= r2:
                dist = np.sqrt(d2)
                if dist < radius:
                    i[k] = a
                    j[k] = b
                    d[k] = dist
                    deg_r[a] += 1
                    deg_c[b] += 1
                    k += 1
    lone = k > 0
    for q in range(k):
        if deg_r[i[q]] != 1 or deg_c[j[q]] != 1:
            lone = False
            break
    if lone:
        _motion_finish(cxy, cv, pxy, pv, rng, i, j, k, par, bad)
    elif k > 0 and par[12] != 0.0:
        # (not done: the caller's _hungarian runs few_matching again, then the dense solver or numpy)
        lone = _matched_finish(cxy, cv, pxy, pv, rng, i[:k], j[:k], d[:k], par, limits, bad)
    return bad, False, i[:k], j[:k], d[:k], lone or k == 0


@njit(cache=True, error_model="numpy")
def _matched_finish(
    cxy: np.ndarray,
    cv: np.ndarray,
    pxy: np.ndarray,
    pv: np.ndarray,
    rng: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    d: np.ndarray,
    par: np.ndarray,
    limits: tuple[int, int, int],
    bad: np.ndarray,
) -> bool:  # pragma: no cover - compiled
    """:func:`few_matching` of the pairs ``(i, j)`` (ties by index) and, where it settles them, the matched
    pairs' tests (:func:`_motion_finish`); False (``bad`` untouched) where it leaves them to the caller."""
    k = i.shape[0]
    out_r, out_c, hard = np.empty(k, np.int64), np.empty(k, np.int64), np.empty(k, np.int64)
    match = np.empty(cxy.shape[0], np.int64)
    tiny_max, stars_max, dense_max = limits
    km = few_matching(
        i, j, d, cxy.shape[0], pxy.shape[0], True, tiny_max, stars_max, dense_max, match, hard, out_r, out_c
    )
    if km < 0:
        return False
    _motion_finish(cxy, cv, pxy, pv, rng, out_r, out_c, km, par, bad)
    return True


@njit(cache=True, error_model="numpy")
def motion_finish(
    cxy: np.ndarray,
    cv: np.ndarray,
    pxy: np.ndarray,
    pv: np.ndarray,
    rng: np.ndarray,
    r: np.ndarray,
    c: np.ndarray,
    par: np.ndarray,
    bad: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """:func:`motion_pairs`' last step for pairs ``(r, c)`` chosen by the association (``bad`` updated)."""
    _motion_finish(cxy, cv, pxy, pv, rng, r, c, r.shape[0], par, bad)


@njit(cache=True, error_model="numpy")
def size_gate(
    rows: np.ndarray,
    ij: np.ndarray,
    dd: np.ndarray,
    m: int,
    lb: np.ndarray,
    la0: np.ndarray,
    la1: np.ndarray,
    weight: float,
    log_ratio: float,
    s_size: np.ndarray,
    c_ns: np.ndarray,
    all_sized: bool,
    out_i: np.ndarray,
    out_j: np.ndarray,
    out_d: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """The size penalty and gate of :func:`~refpts_env.fusion.candidates._join_clusters` on the first ``m``
    pairs of :func:`join_pairs` (``lb``: ``np.log`` of its ratios; ``la0``, ``la1``: the points'
    :func:`~refpts_env.fusion.candidates.log_size`): :func:`~refpts_env.fusion.candidates.size_penalty`'s
    arithmetic, the penalty added where both sizes are real, the implausible pairs dropped. The pairs kept,
    in order, go to ``out_i``, ``out_j``, ``out_d``; returns their count."""
    k = 0
    for e in range(m):
        i = ij[0, e]
        j = ij[1, e]
        q = rows[i]
        d = dd[e]
        if all_sized or (s_size[q] and c_ns[j] > 0):
            d0 = abs(la0[q] - lb[e])
            d1 = abs(la1[q] - lb[m + e])
            if not (d0 <= log_ratio and d1 <= log_ratio):
                continue
            d = d + weight * ((d0 + d1) / 2.0)
        out_i[k] = i
        out_j[k] = j
        out_d[k] = d
        k += 1
    return k


@njit(cache=True, error_model="numpy")
def commit(
    r: np.ndarray,
    c: np.ndarray,
    rows: np.ndarray,
    lo: int,
    n_c: int,
    labels: np.ndarray,
    sums: np.ndarray,
    px_all: np.ndarray,
    py_all: np.ndarray,
    size: np.ndarray,
    s_size: np.ndarray,
    update: bool,
) -> int:  # pragma: no cover - compiled
    """One sender's points labelled: ``rows[r]`` join clusters ``c``, the others open new clusters from
    ``n_c`` on, in row order (``labels[lo:lo + len(rows)]``); with ``update``, the running sums ``sums``
    (x, y, count, length, width, count of real sizes; (6, M)) take the sender's points, as
    :func:`~refpts_env.fusion.candidates.cluster_leftovers`' fancy-index additions do. Returns the new
    cluster count."""
    n = rows.shape[0]
    lab = np.full(n, -1, np.int64)
    for k in range(r.shape[0]):
        lab[r[k]] = c[k]
    for k in range(n):
        if lab[k] < 0:
            lab[k] = n_c
            n_c += 1
        labels[lo + k] = lab[k]
    if update:
        for k in range(n):
            q = rows[k]
            g = lab[k]
            sums[0, g] += px_all[q]
            sums[1, g] += py_all[q]
            sums[2, g] += 1.0
            if s_size[q]:
                sums[3, g] += size[q, 0]
                sums[4, g] += size[q, 1]
                sums[5, g] += 1.0
    return n_c


@njit(cache=True, error_model="numpy")
def join_commit(
    rows: np.ndarray,
    ij: np.ndarray,
    dd: np.ndarray,
    p: int,
    sized: bool,
    lb: np.ndarray,
    la0: np.ndarray,
    la1: np.ndarray,
    gate: tuple[float, float],
    s_size: np.ndarray,
    all_sized: bool,
    work: np.ndarray,
    out_d: np.ndarray,
    match: np.ndarray,
    limits: tuple[int, int, int],
    lo: int,
    n_c: int,
    labels: np.ndarray,
    sums: np.ndarray,
    px_all: np.ndarray,
    py_all: np.ndarray,
    size: np.ndarray,
    update: bool,
) -> tuple:  # pragma: no cover - compiled
    """One sender's step of the Hungarian clustering after ``join_pairs``, in one call: the size gate
    (:func:`size_gate`, where ``sized``; ``gate``: weight and log ratio), the matching's first step
    (:func:`few_matching`, ties by index, as ``association._hungarian`` runs it) and, where that settles it,
    :func:`commit`.

    ``work``: (5, >= p) int64: the gated pairs' rows and columns, then ``few_matching``'s pairs and hard
    part; ``out_d``: the gated pairs' costs; ``match``: (>= len(rows)) ``few_matching``'s. Returns
    ``(n_c, k)``: the new cluster count, or -1 where the caller must match the ``k`` pairs (the first ``k``
    of ``work[0]``, ``work[1]``, ``out_d`` when ``sized``, else of ``ij`` and ``dd``) and commit.
    """
    if sized:
        k = size_gate(
            rows, ij, dd, p, lb, la0, la1, gate[0], gate[1], s_size, sums[5], all_sized, work[0], work[1], out_d
        )
        i, j, cost = work[0, :k], work[1, :k], out_d[:k]
    else:
        k = p
        i, j, cost = ij[0, :p], ij[1, :p], dd[:p]
    n_r = rows.shape[0]
    km = 0
    if k:
        tiny_max, stars_max, dense_max = limits
        km = few_matching(
            i, j, cost, n_r, n_c, True, tiny_max, stars_max, dense_max, match[:n_r], work[4], work[2], work[3]
        )
        if km < 0:
            return -1, k
    return commit(work[2, :km], work[3, :km], rows, lo, n_c, labels, sums, px_all, py_all, size, s_size, update), k
