"""Compiled (numba) kernel of the candidates' aggregation (:func:`refpts_env.fusion.candidates.aggregate_clusters`).

Imported lazily through :func:`refpts_env.kernels.candidate_kernels`; without numba the numpy path runs. It
does the numpy path's operations in its order, each rounded once (no fastmath): per-label sums in row
order from zero (as ``np.bincount`` with weights adds), means by the float count, the merged score in row
order (``np.maximum.at`` / ``np.multiply.at``), and the first highest-scoring member of each cluster
(``tests/test_fusion_fastpaths.py`` compares them).
"""

from __future__ import annotations

import numpy as np
from numba import njit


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
    c_x: np.ndarray,
    c_y: np.ndarray,
    c_n: np.ndarray,
    n_c: int,
    radius: float,
    r2: float,
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """The pairs (sender point, cluster) within ``radius`` of the clusters' running means (``c_x / c_n``):
    :func:`~refpts_env.fusion.neighbors.radius_pairs_xy` on the points ``rows`` and the first ``n_c``
    clusters, the small (all-pairs) path's arithmetic in its row-major order. ``(ij (2, P), d (P,))``."""
    na = rows.shape[0]
    mx = np.empty(n_c)
    my = np.empty(n_c)
    for k in range(n_c):
        mx[k] = c_x[k] / c_n[k]
        my[k] = c_y[k] / c_n[k]
    ij = np.empty((2, na * n_c), np.int64)
    dd = np.empty(na * n_c)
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
    return ij[:, :m].copy(), dd[:m].copy()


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
