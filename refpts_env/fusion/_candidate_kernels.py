"""Compiled (numba) kernels of the candidates (:func:`refpts_env.fusion.candidates.aggregate_clusters`, the clustering).

Imported lazily through :func:`refpts_env.kernels.candidate_kernels`; without numba the numpy path runs. It does the
numpy path's operations in its order, each rounded once (no fastmath): per-label sums in row order from zero (as
``np.bincount`` with weights adds), means by the float count, the merged score in row order (``np.maximum.at`` /
``np.multiply.at``), and the first highest-scoring member of each cluster (``tests/test_fusion_fastpaths.py`` compares
them). The clustering's kernels (:func:`join_pairs`, :func:`size_gate`, :func:`commit`; the last two live in
:mod:`~refpts_env.fusion._association_kernels`, next to the matching that ``join_commit`` runs between them, and are
re-exported here) do the numpy code's element operations in its order too; the logs they need come in computed by numpy.
:func:`append_kept` (step 5's gather and append of the kept candidates) only copies; :func:`candidate_yaw` does the
candidates' yaw but for its ``arctan2`` (numpy's), deciding the moving test on the squared norm as
:func:`~refpts_env.fusion.plausibility.norm_exceeds` does. :func:`merge_matched` is step 3's merge of the matched pairs
without fused queries and step 4's leftover rows (``tests/test_fusion_stages.py`` compares it). :func:`candidate_rows`
joins :func:`aggregate`, the default sizes and :func:`candidate_yaw`, :func:`append_rows` writes step 5's rows, and
:func:`candidates_appended` does both with an all-around region's range test between them in one call;
:func:`merged_appended` does one sender's :func:`merge_matched` and those in one call (``tests/test_fusion_near.py``
compares them with the numpy steps).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# (moved next to few_matching, which join_commit calls with them: one module for numba's cache)
from refpts_env.fusion._association_kernels import commit, size_gate  # noqa: F401


@njit(cache=True, error_model="numpy")
def aggregate(
    labels: np.ndarray,
    left: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    score: np.ndarray,
    s_vel: np.ndarray,
    s_size: np.ndarray,
    n_c: int,
    noisy_or: bool,
) -> tuple[np.ndarray, ...]:  # pragma: no cover - compiled
    """Per cluster ``0 .. n_c - 1`` of the rows ``left`` (cluster ``labels``): mean position, mean of the
    real velocities and sizes and whether there are any, member count, merged score (max, or noisy-or) and
    the representative (index into ``left``: the first member with the highest score).

    Returns:
        ``(pos (n_c, 3), vel (n_c, 2), has_vel, size (n_c, 3), has_size, count (int64), score, rep)``.
    """
    c_pos = np.zeros((n_c, 3))
    c_vel = np.zeros((n_c, 2))
    c_size = np.zeros((n_c, 3))
    cnt = np.zeros(n_c, np.int64)
    n_vel = np.zeros(n_c, np.int64)
    n_size = np.zeros(n_c, np.int64)
    best = np.full(n_c, -np.inf)
    rep = np.zeros(n_c, np.int64)
    merged = np.ones(n_c) if noisy_or else np.zeros(n_c)  # noisy-or: the miss product, from 1 - 0
    for p in range(labels.shape[0]):
        lab = labels[p]
        r = left[p]
        cnt[lab] += 1
        for k in range(3):
            c_pos[lab, k] += pos[r, k]
        if s_vel[r]:
            n_vel[lab] += 1
            for k in range(2):
                c_vel[lab, k] += vel[r, k]
        if s_size[r]:
            n_size[lab] += 1
            for k in range(3):
                c_size[lab, k] += size[r, k]
        s = score[r]
        if s > best[lab]:
            best[lab] = s
            rep[lab] = p
        if noisy_or:
            merged[lab] *= 1.0 - s
        elif s > merged[lab]:
            merged[lab] = s
    has_vel = np.empty(n_c, np.bool_)
    has_size = np.empty(n_c, np.bool_)
    for c in range(n_c):
        fc = float(cnt[c])
        for k in range(3):
            c_pos[c, k] /= fc
        has_vel[c] = n_vel[c] > 0
        if has_vel[c]:
            fv = float(n_vel[c])
            for k in range(2):
                c_vel[c, k] /= fv
        has_size[c] = n_size[c] > 0
        if has_size[c]:
            fs = float(n_size[c])
            for k in range(3):
                c_size[c, k] /= fs
        if noisy_or:
            merged[c] = 1.0 - merged[c]
    return c_pos, c_vel, has_vel, c_size, has_size, cnt, merged, rep


@njit(cache=True, error_model="numpy")
def join_pairs(
    rows: np.ndarray,
    px_all: np.ndarray,
    py_all: np.ndarray,
    sums: np.ndarray,
    n_c: int,
    radius: float,
    r2: float,
    s_size: np.ndarray,
    all_sized: bool,
    ij: np.ndarray,
    dd: np.ndarray,
    ratio: np.ndarray,
) -> tuple:  # pragma: no cover - compiled
    """The pairs (sender point, cluster) within ``radius`` of the clusters' running means (``c_x / c_n``):
    :func:`~refpts_env.fusion.neighbors.radius_pairs_xy` on the points ``rows`` and the first ``n_c``
    clusters, the small (all-pairs) path's arithmetic in its row-major order, written to ``ij[:, :P]`` and
    ``dd[:P]``; and for the size penalty of :func:`~refpts_env.fusion.candidates._join_clusters` the pairs'
    clamped mean cluster lengths and widths, ``np.maximum(c_l[j] / np.maximum(c_ns[j], 1), 1e-3)``, to
    ``ratio[:P]`` and ``ratio[P:2P]`` (one contiguous block for one ``np.log``).

    ``sums``: the running sums (x, y, count, length, width, count of real sizes; (6, >= n_c)). Returns
    ``(P, sized)``; ``sized``: some pair needs the penalty (``both.any()``, or ``all_sized`` and P > 0).
    """
    na = rows.shape[0]
    mx = np.empty(n_c)
    my = np.empty(n_c)
    for k in range(n_c):
        mx[k] = sums[0, k] / sums[2, k]
        my[k] = sums[1, k] / sums[2, k]
    m = 0
    for i in range(na):
        x, y = px_all[rows[i]], py_all[rows[i]]
        for j in range(n_c):
            du = x - mx[j]
            dv = y - my[j]
            d2 = du * du + dv * dv
            if d2 <= r2:
                d = np.sqrt(d2)
                if d < radius:
                    ij[0, m], ij[1, m], dd[m] = i, j, d
                    m += 1
    sized = all_sized and m > 0
    for k in range(m):
        j = ij[1, k]
        ns = sums[5, j]
        if not all_sized and s_size[rows[ij[0, k]]] and ns > 0:
            sized = True
        den = ns if ns >= 1.0 or ns != ns else 1.0  # np.maximum(c_ns, 1) (NaN propagates)
        a = sums[3, j] / den
        b = sums[4, j] / den
        ratio[k] = a if a >= 1e-3 or a != a else 1e-3
        ratio[m + k] = b if b >= 1e-3 or b != b else 1e-3
    return m, sized


@njit(cache=True, error_model="numpy")
def _rows_2d(e: np.ndarray, c: np.ndarray, kept: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """``np.concatenate([e, c[kept]])`` for 2-D arrays of one dtype and width (copies, no arithmetic)."""
    n, w = e.shape
    out = np.empty((n + kept.shape[0], w), e.dtype)
    for r in range(n):
        for q in range(w):
            out[r, q] = e[r, q]
    for t in range(kept.shape[0]):
        for q in range(w):
            out[n + t, q] = c[kept[t], q]
    return out


@njit(cache=True, error_model="numpy")
def _rows_1d(e: np.ndarray, c: np.ndarray, kept: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """``np.concatenate([e, c[kept]])`` for 1-D arrays of one dtype."""
    n = e.shape[0]
    out = np.empty(n + kept.shape[0], e.dtype)
    for r in range(n):
        out[r] = e[r]
    for t in range(kept.shape[0]):
        out[n + t] = c[kept[t]]
    return out


@njit(cache=True, error_model="numpy")
def append_kept(
    e_pos: np.ndarray,
    e_vel: np.ndarray,
    e_size: np.ndarray,
    e_yaw: np.ndarray,
    e_score: np.ndarray,
    e_cls: np.ndarray,
    e_gt: np.ndarray,
    e_src: np.ndarray,
    e_age: np.ndarray,
    e_hv: np.ndarray,
    e_sup: np.ndarray,
    c_pos: np.ndarray,
    c_vel: np.ndarray,
    c_size: np.ndarray,
    c_yaw: np.ndarray,
    c_score: np.ndarray,
    c_cls: np.ndarray,
    c_gt: np.ndarray,
    c_src: np.ndarray,
    c_age: np.ndarray,
    c_hv: np.ndarray,
    c_hs: np.ndarray,
    c_sup: np.ndarray,
    kept: np.ndarray,
) -> tuple[np.ndarray, ...]:  # pragma: no cover - compiled
    """Step 5's result rows: the ego part's rows, then the kept candidates' (``RefPtsFusion._add_candidates``'
    ``take`` and ``ObjectSet.concat`` / ``np.concatenate`` of every field and flag, in one pass).

    Returns ``(pos, vel, size, yaw, score, cls, gt_id, source, age, has_vel, has_size, from_v2v, support)``.
    """
    n = e_pos.shape[0]
    m = n + kept.shape[0]
    has_size = np.empty(m, np.bool_)
    from_v2v = np.empty(m, np.bool_)
    has_size[:n] = True
    from_v2v[:n] = False
    for t in range(kept.shape[0]):
        has_size[n + t] = c_hs[kept[t]]
        from_v2v[n + t] = True
    return (
        _rows_2d(e_pos, c_pos, kept),
        _rows_2d(e_vel, c_vel, kept),
        _rows_2d(e_size, c_size, kept),
        _rows_1d(e_yaw, c_yaw, kept),
        _rows_1d(e_score, c_score, kept),
        _rows_1d(e_cls, c_cls, kept),
        _rows_1d(e_gt, c_gt, kept),
        _rows_1d(e_src, c_src, kept),
        _rows_1d(e_age, c_age, kept),
        _rows_1d(e_hv, c_hv, kept),
        has_size,
        from_v2v,
        _rows_1d(e_sup, c_sup, kept),
    )


@njit(cache=True, error_model="numpy")
def candidate_yaw(
    at: np.ndarray, yaw: np.ndarray, s_size: np.ndarray, vel: np.ndarray, has_vel: np.ndarray, hi: float, lo: float
) -> tuple:  # pragma: no cover - compiled
    """The candidates' yaw but for its ``arctan2``: ``(state, yaw, need)``.

    Per candidate (representative row ``at`` of the sender rows): the representative's ``yaw`` where its size
    is real (``s_size``), else 0, with ``need`` True where instead the heading of its mean velocity ``vel`` is
    needed: it has one (``has_vel``) and its norm exceeds the moving speed (the squared norm above ``hi``,
    :func:`~refpts_env.fusion.plausibility.norm_bounds`). ``state`` 0: no candidate needs it; 1: some do; 2: a
    needed norm lies between the bounds (``hypot`` decides: the numpy path).
    """
    n = at.shape[0]
    out = np.empty(n)
    need = np.zeros(n, np.bool_)
    state = 0
    for c in range(n):
        r = at[c]
        if s_size[r]:
            out[c] = yaw[r]
            continue
        out[c] = 0.0
        if has_vel[c]:
            n2 = vel[c, 0] * vel[c, 0] + vel[c, 1] * vel[c, 1]
            if n2 > hi:
                need[c] = True
                state = max(state, 1)
            elif n2 >= lo:
                state = 2
    return state, out, need


@njit(cache=True, error_model="numpy")
def candidate_rows(
    labels: np.ndarray,
    left: np.ndarray,
    snd: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    s_vel: np.ndarray,
    s_size: np.ndarray,
    n_c: int,
    noisy_or: bool,
    default_size: np.ndarray,
    moving: tuple[float, float],
) -> tuple:  # pragma: no cover - compiled
    """``aggregate_clusters``' candidates with ``_candidate_yaw`` (``snd``: the sender rows' pos, vel, size,
    score, yaw, cls): ``(state, pos, vel, has_vel, size, has_size, count, score, yaw, at)``; ``state`` 0: done,
    1-2: :func:`candidate_yaw`'s (a heading for numpy), 3: a class code without a default size (numpy raises)."""
    pos, vel, size, score, yaw, cls = snd
    c_pos, c_vel, c_hv, c_size, c_hs, cnt, c_score, rep = aggregate(
        labels, left, pos, vel, size, score, s_vel, s_size, n_c, noisy_or
    )
    at = np.empty(n_c, np.int64)
    state = 0
    for c in range(n_c):
        at[c] = left[rep[c]]
        if not c_hs[c]:  # (default_size: the class's row)
            k = cls[at[c]]
            if k < 0 or k >= default_size.shape[0]:
                state = 3
                continue
            for q in range(3):
                c_size[c, q] = default_size[k, q]
    y_state, c_yaw, _ = candidate_yaw(at, yaw, s_size, c_vel, c_hv, moving[0], moving[1])
    return max(state, y_state), c_pos, c_vel, c_hv, c_size, c_hs, cnt, c_score, c_yaw, at


@njit(cache=True, error_model="numpy")
def append_rows(
    cand: tuple,
    inside: np.ndarray,
    cls: np.ndarray,
    snd_ids: tuple[np.ndarray, np.ndarray, np.ndarray],
    ego: tuple,
    out: tuple,
) -> tuple[int, int, int]:  # pragma: no cover - compiled
    """Step 5's result rows into ``out``: the ego part's, then the candidates ``inside`` the region
    (:func:`append_kept`'s copies).

    Args:
        cand: :func:`candidate_rows`' pos, vel, has_vel, size, has_size, count, score, yaw, at.
        inside: (n_c,) bool; cls: the sender rows' classes; snd_ids: their gt_id, source, age.
        ego: the ego part's pos, vel, size, yaw, score, cls, gt_id, source, age, has_vel, support (N rows).
        out: the result's pos, vel, size, yaw, score, cls, gt_id, source, age, has_vel, has_size, from_v2v,
            support, each with at least ``N + n_c`` rows (the first ``N + n_kept`` written).

    Returns:
        ``(n_kept, n_outside, kept_support)``: the kept candidates, the support of those outside and of those kept.
    """
    c_pos, c_vel, c_hv, c_size, c_hs, cnt, c_score, c_yaw, at = cand
    gt, src, age = snd_ids
    e_pos, e_vel, e_size, e_yaw, e_score, e_cls, e_gt, e_src, e_age, e_hv, e_sup = ego
    o_pos, o_vel, o_size, o_yaw, o_score, o_cls, o_gt, o_src, o_age, o_hv, o_hs, o_v2v, o_sup = out
    n = e_pos.shape[0]
    for r in range(n):
        for q in range(3):
            o_pos[r, q] = e_pos[r, q]
            o_size[r, q] = e_size[r, q]
        o_vel[r, 0], o_vel[r, 1] = e_vel[r, 0], e_vel[r, 1]
        o_yaw[r], o_score[r], o_cls[r], o_gt[r], o_src[r], o_age[r] = (
            e_yaw[r], e_score[r], e_cls[r], e_gt[r], e_src[r], e_age[r]
        )  # fmt: skip
        o_hv[r], o_hs[r], o_v2v[r], o_sup[r] = e_hv[r], True, False, e_sup[r]
    t = n
    n_out = 0
    kept_sup = 0
    for c in range(inside.shape[0]):
        if not inside[c]:
            n_out += cnt[c]
            continue
        a = at[c]
        for q in range(3):
            o_pos[t, q] = c_pos[c, q]
            o_size[t, q] = c_size[c, q]
        o_vel[t, 0], o_vel[t, 1] = c_vel[c, 0], c_vel[c, 1]
        o_yaw[t], o_score[t], o_cls[t], o_gt[t], o_src[t], o_age[t] = (
            c_yaw[c], c_score[c], cls[a], gt[a], src[a], age[a]
        )  # fmt: skip
        o_hv[t], o_hs[t], o_v2v[t], o_sup[t] = c_hv[c], c_hs[c], True, cnt[c]
        kept_sup += cnt[c]
        t += 1
    return t - n, n_out, kept_sup


@njit(cache=True, error_model="numpy")
def candidates_appended(
    labels: np.ndarray,
    left: np.ndarray,
    snd: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    snd_ids: tuple[np.ndarray, np.ndarray, np.ndarray],
    s_vel: np.ndarray,
    s_size: np.ndarray,
    n_c: int,
    noisy_or: bool,
    default_size: np.ndarray,
    moving: tuple[float, float],
    range_m: float,
    ego: tuple,
    out: tuple,
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """Steps 4-5 after the clustering in one call, for an all-around visible region without check (c):
    :func:`candidate_rows`, the candidates within ``range_m`` (``VisibleRegion.contains``: ``np.hypot`` of x and
    y at most the range) and :func:`append_rows` (arguments as those two take them).

    Returns:
        ``(state, n_kept, n_outside, kept_support)``: ``state`` as :func:`candidate_rows` (nonzero: nothing
        written, the numpy path decides), then :func:`append_rows`' answer.
    """
    cand = candidate_rows(labels, left, snd, s_vel, s_size, n_c, noisy_or, default_size, moving)
    if cand[0] != 0:
        return cand[0], 0, 0, 0
    n_kept, n_out, kept_sup = append_rows(cand[1:], _in_range(cand[1], range_m), snd[5], snd_ids, ego, out)
    return 0, n_kept, n_out, kept_sup


@njit(cache=True, error_model="numpy")
def _in_range(pos: np.ndarray, range_m: float) -> np.ndarray:  # pragma: no cover - compiled
    """``VisibleRegion.contains`` of an all-around region: ``np.hypot(x, y) <= range_m`` (NaN: outside)."""
    inside = np.empty(pos.shape[0], np.bool_)
    for c in range(pos.shape[0]):
        inside[c] = np.hypot(pos[c, 0], pos[c, 1]) <= range_m
    return inside


@njit(cache=True, error_model="numpy")
def merged_appended(
    own: tuple,
    own_has_vel: np.ndarray,
    mi: np.ndarray,
    me: np.ndarray,
    snd: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    snd_ids: tuple[np.ndarray, np.ndarray, np.ndarray],
    s_vel: np.ndarray,
    s_size: np.ndarray,
    claims: np.ndarray,
    rules: tuple[bool, bool, bool],
    default_size: np.ndarray,
    moving: tuple[float, float],
    range_m: float,
    out: tuple,
) -> tuple[int, int, int, int]:  # pragma: no cover - compiled
    """Steps 3 (the merge) to 5 of one sender's points in one call, for an all-around region without check (c):
    :func:`merge_matched`, every leftover its own cluster (one sender: nothing to join), then
    :func:`candidates_appended`'s steps into ``out``.

    Args:
        own: the ego rows' pos, vel, size, yaw, score, cls, gt_id, source, age; own_has_vel: (N,) bool.
        mi, me: the matched sender and ego rows; claims: (M,) the sender rows that may become candidates.
        snd, snd_ids, s_vel, s_size, default_size, moving, range_m, out: as :func:`candidates_appended`.
        rules: the matched pairs' noisy-or, the fill of missing velocities, the candidates' noisy-or.

    Returns:
        ``(state, n_kept, n_outside, kept_support)`` as :func:`candidates_appended` (nonzero ``state``: the
        numpy path decides, nothing is done).
    """
    e_pos, e_vel, e_size, e_yaw, e_score, e_cls, e_gt, e_src, e_age = own
    score, vel, has_vel, support, left = merge_matched(
        e_score, e_vel, own_has_vel, mi, me, snd[3], snd[1], s_vel, claims, rules[0], rules[1]
    )
    ego = (e_pos, vel, e_size, e_yaw, score, e_cls, e_gt, e_src, e_age, has_vel, support)
    labels = np.arange(left.shape[0])
    return candidates_appended(
        labels, left, snd, snd_ids, s_vel, s_size, left.shape[0], rules[2], default_size, moving, range_m, ego, out
    )


@njit(cache=True, error_model="numpy")
def merge_matched(
    own_score: np.ndarray,
    own_vel: np.ndarray,
    own_has_vel: np.ndarray,
    mi: np.ndarray,
    me: np.ndarray,
    s_score: np.ndarray,
    s_vel: np.ndarray,
    s_has_vel: np.ndarray,
    claims: np.ndarray,
    noisy_or: bool,
    fill: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """Step 3's merge of the matched pairs without fused queries (``RefPtsFusion._merge_matched``'s numpy path)
    and the leftovers of step 4: sender rows ``mi`` matched to ego rows ``me``.

    The ego rows keep their velocity where they have one (else 0); the score merges with the senders' in pair
    order (noisy-or: ``1 - (1 - score) * prod(1 - s)``, as ``np.multiply.at`` multiplies; else the ego's);
    with ``fill``, an ego row without a velocity takes the mean of its matched senders' velocities (summed in
    pair order from zero, as ``np.bincount`` adds). ``support``: 1 + the senders matched. ``left``: the sender
    rows neither matched nor below the minimum score (``claims`` False), ascending.

    Returns:
        ``(score, vel, has_vel, support, left)``.
    """
    n, m, p = own_score.shape[0], s_score.shape[0], mi.shape[0]
    vel = np.zeros((n, 2))
    has_vel = own_has_vel.copy()
    support = np.ones(n, np.int64)
    for r in range(n):
        if own_has_vel[r]:
            vel[r, 0], vel[r, 1] = own_vel[r, 0], own_vel[r, 1]
    for e in range(p):
        support[me[e]] += 1
    if noisy_or and p:
        miss = 1.0 - own_score
        for e in range(p):
            miss[me[e]] *= 1.0 - s_score[mi[e]]
        score = 1.0 - miss
    else:
        score = own_score.copy()
    if fill and p:
        vsum = np.zeros((n, 2))
        cnt = np.zeros(n, np.int64)
        for e in range(p):
            if s_has_vel[mi[e]]:
                t = me[e]
                cnt[t] += 1
                vsum[t, 0] += s_vel[mi[e], 0]
                vsum[t, 1] += s_vel[mi[e], 1]
        for r in range(n):
            if cnt[r] > 0 and not has_vel[r]:
                fc = float(cnt[r])
                vel[r, 0], vel[r, 1] = vsum[r, 0] / fc, vsum[r, 1] / fc
                has_vel[r] = True
    matched = np.zeros(m, np.bool_)
    for e in range(p):
        matched[mi[e]] = True
    k = 0
    for i in range(m):
        k += claims[i] and not matched[i]
    left = np.empty(k, np.int64)
    k = 0
    for i in range(m):
        if claims[i] and not matched[i]:
            left[k] = i
            k += 1
    return score, vel, has_vel, support, left
