"""Sender points no ego point explains: clustered across senders into candidates (step 4 of RefPtsFusion).

Each sender in turn joins existing clusters one-to-one (the same gated assignment as step 3,
against the clusters' running mean positions and sizes) or opens new ones, so several senders
seeing one object yield ONE candidate: mean position, mean of the real velocities and sizes, the
highest-scoring member's class, ids and yaw, and a merged score. Also the small numeric helpers
shared with the association step (size penalty, per-label sums, score merging).
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Iterator
from types import ModuleType

import numpy as np

from refpts_env.fusion import association
from refpts_env.fusion._arrays import all_set
from refpts_env.fusion.align import default_size
from refpts_env.fusion.association import _hungarian, assign
from refpts_env.fusion.config import FusionConfig
from refpts_env.fusion.neighbors import _BRUTE_MAX, radius_pairs_xy
from refpts_env.fusion.plausibility import norm_bounds, norm_exceeds
from refpts_env.kernels import association_kernels, candidate_kernels, f64
from refpts_env.types import ObjectSet

_MOVING = 0.5  # m/s; below this a velocity says nothing about heading
_NO_ROWS = np.zeros(0, np.int64)
_NO_F = np.zeros(0)
_MOVING_BOUNDS = norm_bounds(_MOVING)  # (the squared norm's bounds: a constant)


def log_size(size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Log length and log width (floored at 1 mm): the terms of the size penalty."""
    return np.log(np.maximum(size[:, 0], 1e-3)), np.log(np.maximum(size[:, 1], 1e-3))


def size_penalty(
    la0: np.ndarray, la1: np.ndarray, lb0: np.ndarray, lb1: np.ndarray, weight: float, log_ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Penalty ``weight * mean |log ratio|`` of length and width, and which pairs are plausible.

    Takes :func:`log_size` terms of the paired rows and ``np.log(max_size_ratio)``. ``(d0 + d1) / 2``
    is exactly what ``mean(axis=1)`` computes over two columns.
    """
    d0 = np.abs(la0 - lb0)
    d1 = np.abs(la1 - lb1)
    return weight * ((d0 + d1) / 2.0), (d0 <= log_ratio) & (d1 <= log_ratio)


def row_sums(idx: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, K) sums of the rows of ``values`` (P, K) per ``idx`` (P,): ``np.add.at`` on zeros, faster.

    ``bincount`` adds in the same (index) order starting from zero, so the sums are bit-identical.
    """
    out = np.zeros((n, values.shape[1]))
    if idx.size:  # (bincount of nothing would be int64)
        for k in range(values.shape[1]):
            out[:, k] = np.bincount(idx, weights=values[:, k], minlength=n)
    return out


def masked_means(
    labels: np.ndarray, values: np.ndarray, mask: np.ndarray, n: int, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-label means of the rows of ``values`` flagged by ``mask``, and which labels have any.

    ``counts`` is ``bincount(labels)``, reused when every row is flagged; labels without a flagged
    row get zeros.
    """
    if mask.all():
        cnt, out = counts, row_sums(labels, values, n)
    else:
        cnt, out = np.bincount(labels[mask], minlength=n), row_sums(labels[mask], values[mask], n)
    has = cnt > 0
    if has.all():
        out /= cnt[:, None]
    else:
        out[has] /= cnt[has, None]
    return out, has


def merge_scores(base: np.ndarray, rows: np.ndarray, s: np.ndarray, rule: str) -> np.ndarray:
    """Combine ``base`` scores with extra scores ``s`` landing on ``rows`` (``ego`` keeps ``base``)."""
    out = base.copy()
    if rule == "max":
        np.maximum.at(out, rows, s)
    elif rule == "noisy_or":
        miss = 1.0 - out
        np.multiply.at(miss, rows, 1.0 - s)
        out = 1.0 - miss
    return out


def cluster_leftovers(
    snd: ObjectSet,
    left: np.ndarray,
    gidx: np.ndarray,
    s_size: np.ndarray,
    s_logsize: tuple[np.ndarray, np.ndarray] | None,
    cfg: FusionConfig,
) -> tuple[np.ndarray, int]:
    """Cluster label per leftover point: each sender in turn joins clusters one-to-one or opens new ones.

    Args:
        snd: all senders' aligned points; left: the rows of ``snd`` to cluster (ascending).
        gidx: (M,) each row's sender (non-decreasing); s_size: (M,) the row's size is real.
        s_logsize: :func:`log_size` of ``snd.size`` (None when no row has a real size).
        cfg: gate ``tau_d``, size penalty and assignment method.

    Returns:
        ``(labels, n_clusters)``; clusters are numbered in order of creation.
    """
    n_left = left.size
    if n_left == 0 or gidx[left[0]] == gidx[left[-1]]:  # one sender (gidx non-decreasing): a cluster per point
        return np.arange(n_left, dtype=np.int64), n_left
    kernels = candidate_kernels()
    if kernels is not None:
        return _cluster_compiled(kernels, snd, left, gidx, s_size, s_logsize, cfg)
    labels = np.empty(n_left, np.int64)
    # Running sums per cluster (x, y, count; length, width, count of real sizes), preallocated for
    # the worst case of one cluster per point. A sender adds at most one point to a cluster, so
    # plain fancy-index updates add exactly as ``np.add.at`` would.
    c_x, c_y, c_n = np.zeros(n_left), np.zeros(n_left), np.zeros(n_left)
    c_l, c_w, c_ns = np.zeros(n_left), np.zeros(n_left), np.zeros(n_left)
    px_all, py_all = snd.pos[:, 0], snd.pos[:, 1]
    all_sized = all_set(s_size[left])  # then every cluster has a real mean size too
    n_c = 0
    for lo, hi in _sender_runs(gidx, left):
        rows = left[lo:hi]
        px, py = px_all[rows], py_all[rows]
        lab = np.full(rows.size, -1, np.int64)
        if n_c:
            sums = (c_x[:n_c], c_y[:n_c], c_n[:n_c], c_l[:n_c], c_w[:n_c], c_ns[:n_c])
            i, j, cost = radius_pairs_xy(px, py, c_x[:n_c] / c_n[:n_c], c_y[:n_c] / c_n[:n_c], cfg.tau_d, sort=False)
            r, c = _join_clusters(rows, i, j, cost, sums, s_size, s_logsize, all_sized, cfg)
            lab[r] = c
        new = lab < 0
        n_new = int(np.count_nonzero(new))
        lab[new] = n_c + np.arange(n_new)
        n_c += n_new
        labels[lo:hi] = lab
        if hi == n_left:
            break  # the last sender: no one queries the running sums any more
        c_x[lab] += px
        c_y[lab] += py
        c_n[lab] += 1.0
        sz = None if all_sized else s_size[rows]
        if sz is None or sz.any():
            ls, rs = (lab, rows) if sz is None else (lab[sz], rows[sz])
            c_l[ls] += snd.size[:, 0][rs]
            c_w[ls] += snd.size[:, 1][rs]
            c_ns[ls] += 1.0
    return labels, n_c


def _sender_runs(gidx: np.ndarray, left: np.ndarray) -> Iterator[tuple[int, int]]:
    """``(lo, hi)`` of each sender's run of ``left`` (senders are concatenated in order: ``gidx`` non-decreasing)."""
    g_left = gidx[left]
    cuts = (g_left[1:] != g_left[:-1]).nonzero()[0] + 1
    return itertools.pairwise([0, *cuts.tolist(), left.size])


def _cluster_compiled(
    kernels: ModuleType,
    snd: ObjectSet,
    left: np.ndarray,
    gidx: np.ndarray,
    s_size: np.ndarray,
    s_logsize: tuple[np.ndarray, np.ndarray] | None,
    cfg: FusionConfig,
) -> tuple[np.ndarray, int]:
    """:func:`cluster_leftovers` with the running sums, the labelling and the small radius queries compiled
    (the numpy path's arithmetic); on the small path the size penalty and gate too (``join_pairs`` gives
    the pairs and the mean sizes' ratios, numpy their logs, ``size_gate`` the rest of
    :func:`_join_clusters`), the assignment as in numpy."""
    n_left = left.size
    labels = np.empty(n_left, np.int64)
    sums = np.zeros((6, n_left))  # x, y, count; length, width, count of real sizes (as c_x ... c_ns)
    pos, size = f64(snd.pos), f64(snd.size)
    px_all, py_all = pos[:, 0], pos[:, 1]
    all_sized = all_set(s_size[left])
    tau = float(cfg.tau_d)
    small = 0.0 < tau < np.inf  # (radius_pairs_xy's all-pairs path, up to _BRUTE_MAX pairs)
    # The all-pairs queries' work arrays (at most _BRUTE_MAX pairs), filled by the kernels.
    cap = min(_BRUTE_MAX, n_left * n_left) if small else 0
    if cap:
        ij, dd, ratio = np.empty((2, cap), np.int64), np.empty(cap), np.empty(2 * cap)
        # The gated pairs' rows and columns, then few_matching's pairs and hard part (join_commit's work).
        work, out_d = np.empty((5, cap), np.int64), np.empty(cap)
        la = (_NO_F, _NO_F) if s_logsize is None else (f64(s_logsize[0]), f64(s_logsize[1]))
        gate = float(cfg.size_weight), _log_ratio(cfg.max_size_ratio)
        hungarian = cfg.assignment == "hungarian"
        # _hungarian's compiled front called here with work arrays for all senders (not four per call).
        front = association_kernels() if hungarian else None
        if front is not None:
            m_match = np.empty(n_left, np.int64)
            limits = association._TINY_MAX, association._STARS_MAX, association._DENSE_MAX  # (as _hungarian reads them)
    n_c = 0
    for lo, hi in _sender_runs(gidx, left):
        rows = left[lo:hi]
        r = c = _NO_ROWS
        update = hi != n_left  # (the last sender: no one queries the running sums any more)
        if n_c:
            if cap and rows.size * n_c <= _BRUTE_MAX:
                # Pairs, size penalty and gate compiled around the one np.log of the pairs' mean sizes.
                p, sized = kernels.join_pairs(
                    rows, px_all, py_all, sums, n_c, tau, tau * tau, s_size, all_sized, ij, dd, ratio
                )
                if sized and s_logsize is None:  # (no log sizes for real sizes: the numpy path's error)
                    pairs = ij[0, :p], ij[1, :p], dd[:p]
                    _join_clusters(rows, *pairs, tuple(sums[:, :n_c]), s_size, s_logsize, all_sized, cfg)
                lb = np.log(ratio[: 2 * p]) if sized else _NO_F
                if front is not None:  # size gate, _hungarian's first step and commit in one call
                    n_new, k = front.join_commit(
                        rows,
                        ij,
                        dd,
                        p,
                        sized,
                        lb,
                        *la,
                        gate,
                        s_size,
                        all_sized,
                        work,
                        out_d,
                        m_match,
                        limits,
                        lo,
                        n_c,
                        labels,
                        sums,
                        px_all,
                        py_all,
                        size,
                        update,
                    )
                    if n_new >= 0:
                        n_c = n_new
                        continue
                    # where few_matching does not settle it: _hungarian on the same pairs
                    i, j, cost = (work[0, :k], work[1, :k], out_d[:k]) if sized else (ij[0, :k], ij[1, :k], dd[:k])
                    r, c = _hungarian(i, j, cost, rows.size, n_c, distinct=True, by_index=True)
                else:
                    i, j, cost = ij[0, :p], ij[1, :p], dd[:p]
                    if sized:
                        k = kernels.size_gate(
                            rows, ij, dd, p, lb, *la, *gate, s_size, sums[5], all_sized, work[0], work[1], out_d
                        )
                        i, j, cost = work[0, :k], work[1, :k], out_d[:k]
                    if i.size:
                        r, c = assign(i, j, cost, rows.size, n_c, cfg.assignment, check=False, ties="index")
            else:
                mx, my = sums[0, :n_c] / sums[2, :n_c], sums[1, :n_c] / sums[2, :n_c]
                i, j, cost = radius_pairs_xy(px_all[rows], py_all[rows], mx, my, tau, sort=False)
                r, c = _join_clusters(rows, i, j, cost, tuple(sums[:, :n_c]), s_size, s_logsize, all_sized, cfg)
        n_c = kernels.commit(r, c, rows, lo, n_c, labels, sums, px_all, py_all, size, s_size, update)
    return labels, n_c


@functools.cache
def _log_ratio(max_size_ratio: float) -> float:
    """``float(np.log(max_size_ratio))`` (a configuration constant: computed once per value)."""
    return float(np.log(max_size_ratio))


def _join_clusters(
    rows: np.ndarray,
    i: np.ndarray,
    j: np.ndarray,
    cost: np.ndarray,
    sums: tuple[np.ndarray, ...],
    s_size: np.ndarray,
    s_logsize: tuple[np.ndarray, np.ndarray] | None,
    all_sized: bool,
    cfg: FusionConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """One sender's points (``rows``) assigned one-to-one to the clusters so far, from the pairs ``(i, j)``
    within the gate of the clusters' running means and their distances ``cost``.

    ``sums``: the clusters' running x, y, count, length, width, count of real sizes.
    """
    c_x, _, _, c_l, c_w, c_ns = sums
    if i.size == 0:
        return i, j
    # Size penalty where both the point and the cluster have real sizes (with every sender sending
    # sizes, all pairs).
    both = None if all_sized else s_size[rows[i]] & (c_ns[j] > 0)
    if both is None or both.any():
        den = np.maximum(c_ns[j], 1)
        ri = rows[i]
        pen, ok = size_penalty(
            s_logsize[0][ri],  # type: ignore[index]
            s_logsize[1][ri],  # type: ignore[index]
            np.log(np.maximum(c_l[j] / den, 1e-3)),  # as log_size of the mean sizes
            np.log(np.maximum(c_w[j] / den, 1e-3)),
            cfg.size_weight,
            float(np.log(cfg.max_size_ratio)),
        )
        if both is None:
            cost, keep = cost + pen, ok
        else:
            cost = np.where(both, cost + pen, cost)
            keep = ~both | ok
        if not keep.all():
            i, j, cost = i[keep], j[keep], cost[keep]
    return assign(i, j, cost, rows.size, c_x.size, cfg.assignment, check=False, ties="index")


def aggregate_clusters(
    snd: ObjectSet,
    left: np.ndarray,
    labels: np.ndarray,
    n_c: int,
    s_vel: np.ndarray,
    s_size: np.ndarray,
    s_query: np.ndarray,
    s_hasq: np.ndarray,
    score_merge: str,
) -> tuple[ObjectSet, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One candidate per cluster: mean position, mean of real velocities/sizes, merged score.

    Args:
        snd: all senders' aligned points; left: the clustered rows; labels: their clusters (``n_c``).
        s_vel, s_size: (M,) the row's velocity / size is real.
        s_query: (M, D) the rows' queries; s_hasq: (M,) the row carries one.
        score_merge: the fusion's ``score_merge`` (``ego`` merges senders by ``max``).

    Returns:
        ``(candidates, has_vel, has_size, members, queries)``, one row per cluster.
    """
    rule = "max" if score_merge == "ego" else score_merge
    kernels = candidate_kernels()
    if kernels is not None and rule in ("max", "noisy_or"):
        pos, vel, c_vel, size, c_size, cnt_i, score, rep = kernels.aggregate(
            labels, left, f64(snd.pos), f64(snd.vel), f64(snd.size), f64(snd.score), s_vel, s_size, n_c,
            rule == "noisy_or",
        )  # fmt: skip
    else:
        pos, vel, c_vel, size, c_size, cnt_i, score, rep = _aggregate_numpy(snd, left, labels, n_c, s_vel, s_size, rule)
    at = left[rep]
    cls = snd.cls[at]
    if not c_size.all():
        size[~c_size] = default_size(cls[~c_size])
    yaw = _candidate_yaw(kernels, at, snd.yaw, s_size, vel, c_vel)
    cand = ObjectSet.from_canonical(
        {
            "pos": pos,
            "vel": vel,
            "size": size,
            "yaw": yaw,
            "score": score,
            "cls": cls,
            "query": None,
            "gt_id": snd.gt_id[at],
            "source": snd.source[at],
            "age": snd.age[at],
        }
    )
    q = s_query.take(at, axis=0)
    if q.shape[1]:  # (without queries there is nothing to clear)
        q[~s_hasq[at]] = 0.0
    return cand, c_vel, c_size, cnt_i, q


def _candidate_yaw(
    kernels: ModuleType | None,
    at: np.ndarray,
    s_yaw: np.ndarray,
    s_size: np.ndarray,
    vel: np.ndarray,
    has_vel: np.ndarray,
) -> np.ndarray:
    """Each candidate's yaw: its representative sender row's (``at``) where that row's size is real, else the
    heading of a real mean velocity ``vel`` above the moving speed, else 0.

    With numba everything but the ``arctan2`` compiled (``candidate_yaw``); the numpy code below is its
    reference and the path without numba (and where a norm at the moving speed needs ``hypot``).
    """
    if kernels is not None and s_yaw.dtype == vel.dtype == np.float64:
        state, yaw, need = kernels.candidate_yaw(at, s_yaw, s_size, vel, has_vel, *_MOVING_BOUNDS)
        if state == 0:
            return yaw
        if state == 1:
            return np.where(need, np.arctan2(vel[:, 1], vel[:, 0]), yaw)
    moving = has_vel & norm_exceeds(vel[:, 0], vel[:, 1], _MOVING)
    return np.where(s_size[at], s_yaw[at], np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), 0.0))


def _aggregate_numpy(
    snd: ObjectSet, left: np.ndarray, labels: np.ndarray, n_c: int, s_vel: np.ndarray, s_size: np.ndarray, rule: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`aggregate_clusters`' sums, means, merged score and representatives in numpy (without numba;
    the kernel's reference): ``(pos, vel, has_vel, size, has_size, count, score, rep)``."""
    # The leftovers' rows that are summed or scored; representatives' other attributes come from snd.
    p_pos, p_vel, p_size, p_score = (getattr(snd, n).take(left, axis=0) for n in ("pos", "vel", "size", "score"))
    cnt_i = np.bincount(labels, minlength=n_c)
    pos = row_sums(labels, p_pos, n_c) / cnt_i.astype(np.float64)[:, None]
    vel, c_vel = masked_means(labels, p_vel, s_vel[left], n_c, cnt_i)
    size, c_size = masked_means(labels, p_size, s_size[left], n_c, cnt_i)
    # Representative member: the highest score (ties: the first), gives class, ids and yaw.
    best = np.full(n_c, -np.inf)
    np.maximum.at(best, labels, p_score)
    top = (p_score == best[labels]).nonzero()[0]
    rep = np.full(n_c, left.size)
    np.minimum.at(rep, labels[top], top)  # one per label, in label order
    score = merge_scores(np.zeros(n_c), labels, p_score, rule)
    return pos, vel, c_vel, size, c_size, cnt_i, score, rep
