"""Compiled (numba) kernels of the tracker: the Kalman predict and update of :mod:`refpts_env.tracking.kalman`,
track by track; the dense gate of :mod:`refpts_env.tracking.gating` (:func:`gate_dense`, its offsets
:func:`pair_diff`, the young tracks' gates :func:`young_gate`); of :class:`~refpts_env.tracking.Tracker` the input
check (:func:`check_rows`), the lag compensation (:func:`forward`), the matched tracks' update and bookkeeping
(:func:`update_matched`, :func:`bookkeep`), misses and deletions (:func:`age_misses`), births (:func:`birth_rows`,
:func:`rebuild`: into arrays the caller allocates) and the report's arithmetic (:func:`report`, :func:`report_yaw`);
and those steps fused into the few calls of a small frame's update (:func:`frame_start`, :func:`frame_match`,
:func:`frame_finish`, :func:`report_all`: numba's dispatch costs per call and per argument); the same on the tracks
packed in row blocks (``state.PackedTracks``: :func:`views`, :func:`frame_start_packed`, :func:`frame_match_packed`,
:func:`frame_finish_packed`, :func:`report_packed`), births and deaths compacted in place (:func:`compact`).

Imported lazily through :func:`refpts_env.kernels.kalman_kernels`; without numba the numpy functions run.
Each entry is computed with the numpy path's operations in its order: every matrix product an index-order
sum of products (``((a0 b0 + a1 b1) + a2 b2) + ...``, each product and sum rounded once), the solve the
same Gauss-Jordan elimination (the pivot row divided by its pivot, then every row, the pivot row included,
less its factor times the pivot row as it was). numba's defaults (no fastmath) fuse no multiply-add, so
both give the same bits (``tests/test_tracker.py`` compares them). The gate and the bookkeeping do per pair
and per row the numpy code's comparisons, sums and products in its order; the distances and the logs of
the sizes (transcendental) stay in numpy.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _mm(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out = a @ b`` (2-D), the sum over the inner index in index order (:func:`kalman.matmul`)."""
    n, m = a.shape
    k = b.shape[1]
    for i in range(n):
        for j in range(k):
            s = a[i, 0] * b[0, j]
            if m > 1:
                s = s + a[i, 1] * b[1, j]
                for q in range(2, m):
                    s = s + a[i, q] * b[q, j]
            out[i, j] = s


@njit(cache=True)
def predict(
    x: np.ndarray, p: np.ndarray, f: np.ndarray, q: np.ndarray, x_out: np.ndarray, p_out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``F x`` and ``F P F^T + Q`` of every track into ``x_out`` (N, 4), ``p_out`` (N, 4, 4)."""
    ft = f.T.copy()
    fp = np.empty((4, 4))
    fpf = np.empty((4, 4))
    row = np.empty((1, 4))
    xr = np.empty((1, 4))
    for n in range(x.shape[0]):
        for j in range(4):
            xr[0, j] = x[n, j]
        _mm(xr, ft, row)
        for j in range(4):
            x_out[n, j] = row[0, j]
        _mm(f, p[n], fp)
        _mm(fp, ft, fpf)
        for i in range(4):
            for j in range(4):
                p_out[n, i, j] = fpf[i, j] + q[i, j]


@njit(cache=True, inline="always")
def _update_row(x, p, n, z, zn, r, x_out, p_out, m, work):  # pragma: no cover - compiled
    """Track ``n``'s update (state ``x[n]``, covariance ``p[n]``, measurement ``z[zn]`` of the first ``k``
    components) into row ``m`` of ``x_out``, ``p_out`` (which may be row ``n`` of ``x``, ``p``: each value is
    written only after its last read); ``work``: the work arrays of :func:`_work` for ``k``."""
    aug, piv, gain, innov, upd, ikh, ikh_t, gain_t, a1, a2, c1, c2 = work
    k = z.shape[1]
    pn = p[n]
    # [S | P H^T transposed], S = P[:k, :k] + R.
    for i in range(k):
        for j in range(k):
            aug[i, j] = pn[i, j] + r[i, j]
        for c in range(4):
            aug[i, k + c] = pn[c, i]
    for j in range(k):
        pv = aug[j, j]
        for c in range(k + 4):
            aug[j, c] = aug[j, c] / pv
        for c in range(k + 4):
            piv[c] = aug[j, c]
        for i in range(k):
            fi = 0.0 if i == j else aug[i, j]
            for c in range(k + 4):
                aug[i, c] = aug[i, c] - fi * piv[c]
    for i in range(4):
        for c in range(k):
            gain[i, c] = aug[c, k + i]
    for c in range(k):
        innov[c, 0] = z[zn, c] - x[n, c]
    _mm(gain, innov, upd)
    for i in range(4):
        x_out[m, i] = x[n, i] + upd[i, 0]
    for i in range(4):
        for c in range(4):
            eye = 1.0 if i == c else 0.0
            ikh[i, c] = eye - gain[i, c] if c < k else eye
    for i in range(4):
        for c in range(4):
            ikh_t[c, i] = ikh[i, c]
        for c in range(k):
            gain_t[c, i] = gain[i, c]
    _mm(ikh, pn, a1)
    _mm(a1, ikh_t, a2)
    _mm(gain, r, c1)
    _mm(c1, gain_t, c2)
    for i in range(4):
        for c in range(4):
            p_out[m, i, c] = a2[i, c] + c2[i, c]


@njit(cache=True)
def _work(k):  # pragma: no cover - compiled
    """The work arrays of :func:`_update_row` for ``k`` measured components."""
    return (
        np.empty((k, k + 4)), np.empty(k + 4), np.empty((4, k)), np.empty((k, 1)), np.empty((4, 1)),
        np.empty((4, 4)), np.empty((4, 4)), np.empty((k, 4)), np.empty((4, 4)), np.empty((4, 4)),
        np.empty((4, k)), np.empty((4, 4)),
    )  # fmt: skip


@njit(cache=True)
def update(
    x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray, x_out: np.ndarray, p_out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """The update with measurements of the first ``k`` state components (:func:`kalman.update`), Joseph form."""
    work = _work(z.shape[1])
    for n in range(x.shape[0]):
        _update_row(x, p, n, z, n, r, x_out, p_out, n, work)


@njit(cache=True)
def update_matched(
    ti, di, x, p, fwd, hv, age, compensate, vel_rows, d_vel, r2, r4,
    pos, size, yaw, cls, score, gt_id, source, hs, hs_all, fv, fv_any, alpha, t,
    s_z, s_size, s_has_size, s_yaw, s_votes, s_score_sum, s_hits, s_own_hits, s_last_t, s_gt_id, s_source,
    s_misses, s_confirmed, n_confirm,
):  # fmt: skip  # pragma: no cover - compiled
    """``Tracker._update_matched`` in place: track ``ti[k]`` updated with detection ``di[k]``, then
    :func:`bookkeep`, then its misses back to 0 and confirmed from ``n_confirm`` hits on (``update``'s
    ``confirmed |= hits >= n_confirm``: only these tracks' hits changed). The measured position is ``fwd``
    plus, with ``compensate``, the track's velocity times ``age`` for rows without ``hv`` (``0.0`` for those
    with); with ``vel_rows`` the rows with ``hv`` measure the detection's velocity too (noise ``r4``, else
    ``r2``)."""
    w2 = _work(2)
    w4 = _work(4) if vel_rows else w2  # (unused without velocity rows)
    z2 = np.empty((1, 2))
    z4 = np.empty((1, 4))
    for k in range(ti.size):
        i, j = ti[k], di[k]
        v = vel_rows and hv[j]
        for c in range(2):
            zc = fwd[j, c] + (0.0 if hv[j] else x[i, 2 + c] * age[j]) if compensate else fwd[j, c]
            if v:
                z4[0, c] = zc
            else:
                z2[0, c] = zc
        if v:
            z4[0, 2] = d_vel[j, 0]
            z4[0, 3] = d_vel[j, 1]
            _update_row(x, p, i, z4, 0, r4, x, p, i, w4)
        else:
            _update_row(x, p, i, z2, 0, r2, x, p, i, w2)
    bookkeep(
        ti, di, pos, size, yaw, cls, score, gt_id, source, hs, hs_all, fv, fv_any, alpha, t,
        s_z, s_size, s_has_size, s_yaw, s_votes, s_score_sum, s_hits, s_own_hits, s_last_t, s_gt_id, s_source,
    )  # fmt: skip
    for k in range(ti.size):
        i = ti[k]
        s_misses[i] = 0
        s_confirmed[i] = s_confirmed[i] or s_hits[i] >= n_confirm


@njit(cache=True)
def gate_dense(
    dist, gate, gate_rows, gate0, votes, cls_d, class_gating, size_t, hs, hs_all, log_t, log_d, log_ratio,
    gate_m, size_weight, pairs, cost, wide,
):  # fmt: skip  # pragma: no cover - compiled
    """The gated pairs of the (tracks x detections) distance matrix, as ``gating._associate_dense`` forms them.

    A pair passes if ``dist < gate`` (``gate_rows``: the per-track gates ``gate``, else ``gate0``), the classes
    agree (``class_gating``; the track's the first of its most ``votes``, as ``TrackState.cls``) and, where both
    have a real size (``size_t``; ``hs``, unless ``hs_all``), the length and width log-ratios ``|log_t - log_d|``
    are at most ``log_ratio``; its cost is the distance plus ``size_weight`` times their mean where both have one;
    ``wide`` if ``dist >= gate_m``. Pairs come in row-major order into ``pairs`` (2, P), ``cost`` and ``wide``.
    Returns (pairs, status): 0 no pair, 1 one-to-one and none wide (the assignment takes them all; costs unused),
    2 needs the assignment.
    """
    nt, nd = dist.shape
    m = 0
    any_wide = False
    one = True
    used_d = np.zeros(nd, np.bool_)
    for i in range(nt):
        g = gate[i] if gate_rows else gate0
        ct = 0
        if class_gating:
            for k in range(1, votes.shape[1]):
                if votes[i, k] > votes[i, ct]:
                    ct = k
        first = m
        for j in range(nd):
            d = dist[i, j]
            if not d < g:
                continue
            if class_gating and ct != cls_d[j]:
                continue
            c = d
            if size_t[i] and (hs_all or hs[j]):
                d0 = abs(log_t[i, 0] - log_d[j, 0])
                d1 = abs(log_t[i, 1] - log_d[j, 1])
                if not (d0 <= log_ratio and d1 <= log_ratio):
                    continue
                c = c + size_weight * ((d0 + d1) * 0.5)
            pairs[0, m] = i
            pairs[1, m] = j
            cost[m] = c
            w = d >= gate_m
            wide[m] = w
            any_wide = any_wide or w
            if m > first or used_d[j]:
                one = False
            used_d[j] = True
            m += 1
    if m == 0:
        return 0, 0
    return m, (1 if one and not any_wide else 2)


@njit(cache=True)
def bookkeep(
    ti, di, pos, size, yaw, cls, score, gt_id, source, hs, hs_all, fv, fv_any, alpha, t,
    s_z, s_size, s_has_size, s_yaw, s_votes, s_score_sum, s_hits, s_own_hits, s_last_t, s_gt_id, s_source,
):  # fmt: skip  # pragma: no cover - compiled
    """Everything ``Tracker._update_matched`` records of track ``ti[k]``'s detection ``di[k]`` besides the
    Kalman update, in place: height, size (blended with weight ``alpha`` where the track had a real size,
    else taken; kept where the detection's size is not real), yaw, class vote, score sum, hits, own hits,
    last update time, ground-truth id and source."""
    for k in range(ti.size):
        i, j = ti[k], di[k]
        s_z[i] = pos[j, 2]
        had = s_has_size[i]
        real = hs_all or hs[j]
        a = alpha if had else 1.0
        b = 1 - a
        for q in range(3):
            blend = a * size[j, q] + b * s_size[i, q]
            if real:
                s_size[i, q] = blend
            elif not had:
                s_size[i, q] = size[j, q]
        s_has_size[i] = had or real
        s_yaw[i] = yaw[j]
        s_votes[i, cls[j]] += 1
        s_score_sum[i] += score[j]
        s_hits[i] += 1
        s_own_hits[i] += 0 if (fv_any and fv[j]) else 1
        s_last_t[i] = t
        s_gt_id[i] = gt_id[j]
        s_source[i] = source[j]


@njit(cache=True)
def _finite_2d(a):  # pragma: no cover - compiled
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if not np.isfinite(a[i, j]):
                return False
    return True


@njit(cache=True)
def _finite_1d(a):  # pragma: no cover - compiled
    for i in range(a.size):  # noqa: SIM110  (a loop: no generator in compiled code)
        if not np.isfinite(a[i]):
            return False
    return True


@njit(cache=True)
def all_finite(pos, vel, size, score, yaw):  # pragma: no cover - compiled
    """Whether every value of the five arrays is finite (what ``Tracker._checked`` needs to know)."""
    return _finite_2d(pos) and _finite_2d(vel) and _finite_2d(size) and _finite_1d(score) and _finite_1d(yaw)


@njit(cache=True)
def check_rows(pos, vel, size, score, yaw, cls, n_classes):  # pragma: no cover - compiled
    """``Tracker._checked``'s value tests in one pass: 1 if a value is not finite (:func:`all_finite`), else 2 if
    a class code lies outside ``[0, n_classes)``, else 0."""
    if not all_finite(pos, vel, size, score, yaw):
        return 1
    for i in range(cls.size):
        if cls[i] < 0 or cls[i] >= n_classes:
            return 2
    return 0


@njit(cache=True)
def report(
    x, z, score_sum, hits, decay, confirmed, own_hits, tentative_scale, weak_scale, min_hits, votes,
    pos, vel, score, cls,
):  # fmt: skip  # pragma: no cover - compiled
    """The reported position, velocity, score and class of every track, as ``Tracker._report`` computes them:
    the score ``score_sum / hits``, times ``decay`` (each track's coasting factor; empty: none coasts), times
    ``tentative_scale`` unless confirmed, times ``weak_scale`` (when not 1) for tracks without own hits and
    fewer than ``min_hits`` hits, clipped to [0, 1]; the class the first of the most votes."""
    n = x.shape[0]
    coast = decay.size > 0
    for i in range(n):
        pos[i, 0] = x[i, 0]
        pos[i, 1] = x[i, 1]
        pos[i, 2] = z[i]
        vel[i, 0] = x[i, 2]
        vel[i, 1] = x[i, 3]
        v = score_sum[i] / hits[i]
        if coast:
            v = v * decay[i]
        if not confirmed[i]:
            v = v * tentative_scale
        if weak_scale != 1.0 and own_hits[i] == 0 and hits[i] < min_hits:
            v = v * weak_scale
        if v == v:  # np.clip's rules: NaN stays, -0.0 becomes 0.0 (max(v, 0.0) takes 0.0 unless v > 0.0)
            v = v if v > 0.0 else 0.0
            v = v if v < 1.0 else 1.0
        score[i] = v
        best = 0
        for k in range(1, votes.shape[1]):
            if votes[i, k] > votes[i, best]:
                best = k
        cls[i] = best


@njit(cache=True)
def age_misses(ti, misses, confirmed, max_misses, max_misses_tentative, keep):  # pragma: no cover - compiled
    """``Tracker.update``'s misses when not every track was matched, in place: every track's ``misses`` plus
    one, the matched tracks ``ti`` back to 0; ``keep`` the tracks within their limit (``max_misses``
    confirmed, else ``max_misses_tentative``). Returns how many are kept."""
    n = misses.size
    for i in range(n):
        misses[i] += 1
    for k in range(ti.size):
        misses[ti[k]] = 0
    kept = 0
    for i in range(n):
        ok = misses[i] <= (max_misses if confirmed[i] else max_misses_tentative)
        keep[i] = ok
        kept += ok
    return kept


@njit(cache=True)
def birth_rows(nd, di, score, min_score, fv, exclude, radius, x, ti, fwd, out):  # pragma: no cover - compiled
    """The detections ``Tracker._births`` starts tracks from, ascending, into ``out``; returns how many.

    Every detection not matched (``di``) with ``score >= min_score``; with ``exclude``, none from V2V only
    (``fv``) whose ``fwd`` lies closer than ``radius`` to a matched track ``ti`` (``x``): the distance the
    root of the summed squares, as :func:`~refpts_env.tracking.gating.within` computes it."""
    new = np.ones(nd, np.bool_)
    for k in range(di.size):
        new[di[k]] = False
    m = 0
    for j in range(nd):
        if not (new[j] and score[j] >= min_score):
            continue
        if exclude and fv[j]:
            near = False
            for k in range(ti.size):
                i = ti[k]
                d0 = fwd[j, 0] - x[i, 0]
                d1 = fwd[j, 1] - x[i, 1]
                if np.sqrt(d0 * d0 + d1 * d1) < radius:
                    near = True
                    break
            if near:
                continue
        out[m] = j
        m += 1
    return m


@njit(cache=True)
def rebuild(
    keep, ids, x, p, z, size, has_size, yaw, votes, score_sum, hits, own_hits, misses, born, born_vel, last_t,
    gt_id, source, confirmed,
    idx, fwd, hv, hs, fv, d_vel, d_pos, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, pos_var, vel_var,
    next_id, t, born_confirmed,
    n_ids, n_x, n_p, n_z, n_size, n_has_size, n_yaw, n_votes, n_score_sum, n_hits, n_own_hits, n_misses, n_born,
    n_born_vel, n_last_t, n_gt_id, n_source, n_confirmed,
):  # fmt: skip  # pragma: no cover - compiled
    """The tracks ``keep`` (in order) then a new track from each detection row ``idx`` into the ``n_`` arrays:
    ``TrackState.select(keep).extend(Tracker._birth(...))``. A new track: ids from ``next_id`` on, position
    ``fwd``, velocity the detection's where ``hv`` else 0, covariance diagonal ``pos_var`` and ``vel_var[hv]``,
    one hit (an own hit unless ``fv``), one class vote, born and last updated at ``t``, confirmed if
    ``born_confirmed`` (one hit confirms)."""
    m = 0
    for i in range(ids.size):
        if not keep[i]:
            continue
        n_ids[m] = ids[i]
        for c in range(4):
            n_x[m, c] = x[i, c]
            for q in range(4):
                n_p[m, c, q] = p[i, c, q]
        n_z[m] = z[i]
        for c in range(3):
            n_size[m, c] = size[i, c]
        n_has_size[m] = has_size[i]
        n_yaw[m] = yaw[i]
        for c in range(votes.shape[1]):
            n_votes[m, c] = votes[i, c]
        n_score_sum[m] = score_sum[i]
        n_hits[m] = hits[i]
        n_own_hits[m] = own_hits[i]
        n_misses[m] = misses[i]
        n_born[m] = born[i]
        n_born_vel[m] = born_vel[i]
        n_last_t[m] = last_t[i]
        n_gt_id[m] = gt_id[i]
        n_source[m] = source[i]
        n_confirmed[m] = confirmed[i]
        m += 1
    for k in range(idx.size):
        j = idx[k]
        v = hv[j]
        n_ids[m] = next_id + k
        n_x[m, 0] = fwd[j, 0]
        n_x[m, 1] = fwd[j, 1]
        n_x[m, 2] = d_vel[j, 0] if v else 0.0
        n_x[m, 3] = d_vel[j, 1] if v else 0.0
        for c in range(4):
            for q in range(4):
                n_p[m, c, q] = 0.0
        n_p[m, 0, 0] = pos_var
        n_p[m, 1, 1] = pos_var
        n_p[m, 2, 2] = vel_var[1] if v else vel_var[0]
        n_p[m, 3, 3] = vel_var[1] if v else vel_var[0]
        n_z[m] = d_pos[j, 2]
        for c in range(3):
            n_size[m, c] = d_size[j, c]
        n_has_size[m] = hs[j]
        n_yaw[m] = d_yaw[j]
        for c in range(n_votes.shape[1]):
            n_votes[m, c] = 0
        n_votes[m, d_cls[j]] = 1
        n_score_sum[m] = d_score[j]
        n_hits[m] = 1
        n_own_hits[m] = 0 if fv[j] else 1
        n_misses[m] = 0
        n_born[m] = t
        n_born_vel[m] = v
        n_last_t[m] = t
        n_gt_id[m] = d_gt_id[j]
        n_source[m] = d_source[j]
        n_confirmed[m] = born_confirmed
        m += 1


@njit(cache=True)
def forward(pos, vel, age_in, hv, hv_any, compensate_age, age, fwd):  # pragma: no cover - compiled
    """``Tracker.update``'s ``age`` (``np.maximum(age_in, 0.0)``: NaN kept, -0.0 to 0.0; zeros unless
    ``compensate_age``) and ``fwd`` (the position plus, where ``hv``, the velocity times ``age``; ``+ 0.0``
    elsewhere), in place. Returns ``lagged``: whether a row without ``hv`` has a nonzero (or NaN) age."""
    lagged = False
    for j in range(pos.shape[0]):
        a = age_in[j] if compensate_age else 0.0
        a = a if (a > 0.0 or a != a) else 0.0
        age[j] = a
        v = hv_any and hv[j]
        for c in range(2):
            fwd[j, c] = pos[j, c] + (vel[j, c] * a if v else 0.0)
        if not v and a != 0.0:
            lagged = True
    return lagged


@njit(cache=True)
def pair_diff(x, fwd, hv, age, lagged, dx, dy):  # pragma: no cover - compiled
    """The (tracks x detections) offsets of ``gating._associate_dense`` into ``dx``, ``dy``: ``fwd`` plus (with
    ``lagged``) the track's velocity times ``age`` where not ``hv`` (``0.0`` where ``hv``), less the track's
    position."""
    for i in range(x.shape[0]):
        for j in range(fwd.shape[0]):
            if lagged:
                dx[i, j] = (fwd[j, 0] + (0.0 if hv[j] else x[i, 2] * age[j])) - x[i, 0]
                dy[i, j] = (fwd[j, 1] + (0.0 if hv[j] else x[i, 3] * age[j])) - x[i, 1]
            else:
                dx[i, j] = fwd[j, 0] - x[i, 0]
                dy[i, j] = fwd[j, 1] - x[i, 1]


@njit(cache=True)
def report_yaw(speed, heading, yaw, min_speed, out):  # pragma: no cover - compiled
    """``Tracker._report``'s yaw, the heading where ``speed > min_speed`` else ``yaw``, into ``out`` as
    ``_wrap_angle`` gives it for angles in (-pi, pi] (``pi - (pi - a)``). Returns False, ``out`` the unwrapped
    yaw, if one lies outside (``_wrap_angle`` then takes the general path)."""
    inside = True
    for i in range(speed.size):
        a = heading[i] if speed[i] > min_speed else yaw[i]
        b = np.pi - a
        if not (b >= 0.0 and b < 2.0 * np.pi):
            inside = False
        out[i] = a
    if not inside:
        return False
    for i in range(speed.size):
        out[i] = np.pi - (np.pi - out[i])
    return True


@njit(cache=True)
def young_gate(hits, born_vel, misses, gate_m, wide, gate):  # pragma: no cover - compiled
    """``gating.associate``'s per-track gates into ``gate``: ``wide`` for a track with one hit, born without a
    velocity and seen last frame, else ``gate_m``. Returns whether any track is such a young one."""
    young = False
    for i in range(hits.size):
        y = hits[i] == 1 and not born_vel[i] and misses[i] == 0
        gate[i] = wide if y else gate_m
        young = young or y
    return young


@njit(cache=True)
def frame_start(
    pos, vel, size, score, yaw, cls, n_classes, age_in, hv, hv_any, compensate_age,
    x, p, f, q, do_predict, young_on, hits, born_vel, misses, gate_m, wide, gate, dense, diff, s_size, has_size, hs,
    hs_all, clamp, age, fwd,
):  # fmt: skip  # pragma: no cover - compiled
    """The compiled ``Tracker.update`` up to the distances, in one call: :func:`check_rows` (on a code, nothing
    else runs), then with ``do_predict`` :func:`predict` in place, :func:`forward`, with ``young_on``
    :func:`young_gate`, with ``dense`` :func:`pair_diff` into ``diff[0]``, ``diff[1]``. Returns the check's code
    (bits 0-1), ``lagged`` (4), whether any track is young (8) and, with ``dense``, whether the dense gate needs
    the logs of the sizes (16: a track has a real size and, unless ``hs_all``, so has a detection; then ``clamp``
    holds the tracks' lengths and widths (``s_size``) then the detections' (``size``), each at least 1e-3 as
    ``np.maximum(., 1e-3)`` gives them, for numpy's ``log``)."""
    code = check_rows(pos, vel, size, score, yaw, cls, n_classes)
    if code != 0:
        return code
    if do_predict:
        predict(x, p, f, q, x, p)
    out = 4 if forward(pos, vel, age_in, hv, hv_any, compensate_age, age, fwd) else 0
    if young_on and young_gate(hits, born_vel, misses, gate_m, wide, gate):
        out |= 8
    if dense:
        pair_diff(x, fwd, hv, age, out & 4 != 0, diff[0], diff[1])
        sized = False
        for i in range(has_size.size):
            if has_size[i]:
                sized = True
                break
        if sized and not hs_all:
            sized = False
            for j in range(hs.size):
                if hs[j]:
                    sized = True
                    break
        if sized:
            out |= 16
            nt = x.shape[0]
            for i in range(nt + pos.shape[0]):
                for c in range(2):
                    a = s_size[i, c] if i < nt else size[i - nt, c]
                    clamp[i, c] = a if (a >= 1e-3 or a != a) else 1e-3  # np.maximum: NaN kept
    return out


@njit(cache=True)
def frame_match(
    dist, gate, gate_rows, gate0, votes, class_gating, size_t, logs, log_ratio, gate_m, size_weight,
    pairs, cost, wide,
    x, p, fwd, hv, age, compensate, vel_rows, r2, r4,
    d_pos, d_vel, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, hs, hs_all, fv, fv_any, alpha, t,
    s_z, s_size, s_yaw, s_score_sum, s_hits, s_own_hits, s_last_t, s_gt_id, s_source, s_misses, s_confirmed,
    n_confirm, max_misses, max_misses_tentative, min_score, exclusion_m, keep, idx,
):  # fmt: skip  # pragma: no cover - compiled
    """The compiled ``Tracker.update`` from the distances to the births, in one call: :func:`gate_dense` (``logs``:
    the tracks' then the detections' log sizes, where :func:`frame_start` asked for them, else empty); unless
    the pairs need the assignment (status 2: nothing else runs), the pairs are the matches: :func:`frame_finish`.
    Returns (pairs, status, tracks kept, new tracks)."""
    nt = dist.shape[0]
    log_t, log_d = logs[:nt], logs[nt:]
    m, status = gate_dense(
        dist, gate, gate_rows, gate0, votes, d_cls, class_gating, size_t, hs, hs_all, log_t, log_d, log_ratio,
        gate_m, size_weight, pairs, cost, wide,
    )  # fmt: skip
    if status == 2:
        return m, status, 0, 0
    kept, n_new = frame_finish(
        pairs[0, :m], pairs[1, :m], x, p, fwd, hv, age, compensate, vel_rows, r2, r4,
        d_pos, d_vel, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, hs, hs_all, fv, fv_any, alpha, t,
        s_z, s_size, size_t, s_yaw, votes, s_score_sum, s_hits, s_own_hits, s_last_t, s_gt_id, s_source, s_misses,
        s_confirmed, n_confirm, max_misses, max_misses_tentative, min_score, exclusion_m, keep, idx,
    )  # fmt: skip
    return m, status, kept, n_new


@njit(cache=True)
def frame_finish(
    ti, di, x, p, fwd, hv, age, compensate, vel_rows, r2, r4,
    d_pos, d_vel, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, hs, hs_all, fv, fv_any, alpha, t,
    s_z, s_size, s_has_size, s_yaw, s_votes, s_score_sum, s_hits, s_own_hits, s_last_t, s_gt_id, s_source, s_misses,
    s_confirmed, n_confirm, max_misses, max_misses_tentative, min_score, exclusion_m, keep, idx,
):  # fmt: skip  # pragma: no cover - compiled
    """The compiled ``Tracker.update`` from the matches (tracks ``ti``, ascending, with detections ``di``) to the
    births, in one call: (some match) :func:`update_matched`, then (some track not matched) :func:`age_misses` into
    ``keep`` (else ``keep`` all True), then (some detection not matched) :func:`birth_rows` into ``idx`` (the
    exclusion with ``exclusion_m > 0`` and some match). Returns (tracks kept, new tracks)."""
    nt, nd, m = s_misses.size, d_pos.shape[0], ti.size
    if m:
        update_matched(
            ti, di, x, p, fwd, hv, age, compensate, vel_rows, d_vel, r2, r4,
            d_pos, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, hs, hs_all, fv, fv_any, alpha, t,
            s_z, s_size, s_has_size, s_yaw, s_votes, s_score_sum, s_hits, s_own_hits, s_last_t, s_gt_id, s_source,
            s_misses, s_confirmed, n_confirm,
        )  # fmt: skip
    kept = nt
    if m < nt:
        kept = age_misses(ti, s_misses, s_confirmed, max_misses, max_misses_tentative, keep)
    else:
        for i in range(nt):
            keep[i] = True
    n_new = 0
    if m < nd:
        n_new = birth_rows(nd, di, d_score, min_score, fv, exclusion_m > 0.0 and m > 0, exclusion_m, x, ti, fwd, idx)
    return kept, n_new


@njit(cache=True)
def report_all(
    x, z, score_sum, hits, decay, confirmed, own_hits, tentative_scale, weak_scale, min_hits, votes,
    speed, heading, s_yaw, min_speed, last_t, born, t,
    pos, vel, score, cls, yaw, age, age_s,
):  # fmt: skip  # pragma: no cover - compiled
    """``Tracker._report``'s arithmetic in one call: :func:`report`, :func:`report_yaw` (``speed``, ``heading``:
    of the filter velocity) and the ages ``t - last_t``, ``t - born``. Returns :func:`report_yaw`'s flag."""
    report(x, z, score_sum, hits, decay, confirmed, own_hits, tentative_scale, weak_scale, min_hits, votes,
           pos, vel, score, cls)  # fmt: skip
    for i in range(last_t.size):
        age[i] = t - last_t[i]
        age_s[i] = t - born[i]
    return report_yaw(speed, heading, s_yaw, min_speed, yaw)


# ---------------------------------------------------------------- the packed state (state.PackedTracks)
@njit(cache=True, inline="always")
def views(f, p, i, b, src, n):  # pragma: no cover - compiled
    """The first ``n`` tracks of the blocks of ``state.PackedTracks`` as ``TrackState``'s fields, in its field
    order (views: writes go to the blocks). :func:`frame_start_packed` and :func:`report_packed` slice the columns
    they use themselves, the same ones (each view costs a reference count up and down; the tracker's tests compare
    every reported array with the numpy path's)."""
    return (
        i[:n, 0], f[:n, 0:4], p[:n], f[:n, 4], f[:n, 5:8], b[:n, 0], f[:n, 8], i[:n, 5:], f[:n, 9], i[:n, 1],
        i[:n, 2], i[:n, 3], f[:n, 10], b[:n, 1], f[:n, 11], i[:n, 4], src[:n], b[:n, 2],
    )  # fmt: skip


@njit(cache=True)
def compact(
    keep, kept, idx, f, p, i, b, src, n, fwd, hv, hs, fv, d_vel, d_pos, d_size, d_yaw, d_cls, d_score, d_gt_id,
    d_source, pos_var, vel_var, next_id, t, born_confirmed,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`rebuild` in place in the blocks: the ``kept`` tracks ``keep`` of the first ``n`` rows moved up (in
    order; a row moves only to a row at or before it, after its own row was read), then the new tracks from the
    detection rows ``idx``. The blocks must hold ``kept + idx.size`` rows. Returns that count."""
    m = kept + idx.size
    if kept == n and idx.size == 0:
        return n
    ids, x, pp, z, size, has_size, yaw, votes, score_sum, hits, own_hits, misses, born, born_vel, last_t, gt_id, \
        source, confirmed = views(f, p, i, b, src, n)  # fmt: skip
    n_ids, n_x, n_p, n_z, n_size, n_has_size, n_yaw, n_votes, n_score_sum, n_hits, n_own_hits, n_misses, n_born, \
        n_born_vel, n_last_t, n_gt_id, n_source, n_confirmed = views(f, p, i, b, src, m)  # fmt: skip
    rebuild(
        keep, ids, x, pp, z, size, has_size, yaw, votes, score_sum, hits, own_hits, misses, born, born_vel, last_t,
        gt_id, source, confirmed,
        idx, fwd, hv, hs, fv, d_vel, d_pos, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, pos_var, vel_var,
        next_id, t, born_confirmed,
        n_ids, n_x, n_p, n_z, n_size, n_has_size, n_yaw, n_votes, n_score_sum, n_hits, n_own_hits, n_misses, n_born,
        n_born_vel, n_last_t, n_gt_id, n_source, n_confirmed,
    )  # fmt: skip
    return m


@njit(cache=True)
def frame_start_packed(
    pos, vel, size, score, yaw, cls, n_classes, age_in, hv, hv_any, compensate_age,
    f, p, i, b, src, n, fm, q, do_predict, young_on, gate_m, wide, gate, dense, diff, hs, hs_all, clamp, age, fwd,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`frame_start` on the first ``n`` tracks of the blocks (``fm``, ``q``: the motion model)."""
    # (only the views used: each view costs a reference count up and down)
    x, pp, s_size, has_size = f[:n, 0:4], p[:n], f[:n, 5:8], b[:n, 0]
    hits, misses, born_vel = i[:n, 1], i[:n, 3], b[:n, 1]
    return frame_start(
        pos, vel, size, score, yaw, cls, n_classes, age_in, hv, hv_any, compensate_age, x, pp, fm, q, do_predict,
        young_on, hits, born_vel, misses, gate_m, wide, gate, dense, diff, s_size, has_size, hs, hs_all, clamp, age,
        fwd,
    )  # fmt: skip


@njit(cache=True)
def frame_match_packed(
    dist, gate, gate_rows, gate0, class_gating, logs, log_ratio, gate_m, size_weight, pairs, cost, wide,
    fwd, hv, age, compensate, vel_rows, r2, r4,
    d_pos, d_vel, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, hs, hs_all, fv, fv_any, alpha, t,
    f, p, i, b, src, n, n_confirm, max_misses, max_misses_tentative, min_score, exclusion_m, keep, idx,
    pos_var, vel_var, next_id,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`frame_match` on the first ``n`` tracks of the blocks, then (unless the pairs need the assignment,
    status 2) :func:`compact` (a new track confirmed when ``n_confirm <= 1``). Returns (pairs, status, tracks
    kept, new tracks)."""
    _, x, pp, z, size, has_size, yaw, votes, score_sum, hits, own_hits, misses, _, _, last_t, gt_id, source, \
        confirmed = views(f, p, i, b, src, n)  # fmt: skip
    m, status, kept, n_new = frame_match(
        dist, gate, gate_rows, gate0, votes, class_gating, has_size, logs, log_ratio, gate_m, size_weight,
        pairs, cost, wide, x, pp, fwd, hv, age, compensate, vel_rows, r2, r4,
        d_pos, d_vel, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, hs, hs_all, fv, fv_any, alpha, t,
        z, size, yaw, score_sum, hits, own_hits, last_t, gt_id, source, misses, confirmed,
        n_confirm, max_misses, max_misses_tentative, min_score, exclusion_m, keep, idx,
    )  # fmt: skip
    if status != 2 and (kept < n or n_new > 0):
        compact(
            keep, kept, idx[:n_new], f, p, i, b, src, n, fwd, hv, hs, fv, d_vel, d_pos, d_size, d_yaw, d_cls,
            d_score, d_gt_id, d_source, pos_var, vel_var, next_id, t, n_confirm <= 1,
        )  # fmt: skip
    return m, status, kept, n_new


@njit(cache=True)
def frame_finish_packed(
    ti, di, fwd, hv, age, compensate, vel_rows, r2, r4,
    d_pos, d_vel, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, hs, hs_all, fv, fv_any, alpha, t,
    f, p, i, b, src, n, n_confirm, max_misses, max_misses_tentative, min_score, exclusion_m, keep, idx,
    pos_var, vel_var, next_id,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`frame_finish` on the first ``n`` tracks of the blocks, then :func:`compact`. Returns (tracks kept,
    new tracks)."""
    _, x, pp, z, size, has_size, yaw, votes, score_sum, hits, own_hits, misses, _, _, last_t, gt_id, source, \
        confirmed = views(f, p, i, b, src, n)  # fmt: skip
    kept, n_new = frame_finish(
        ti, di, x, pp, fwd, hv, age, compensate, vel_rows, r2, r4,
        d_pos, d_vel, d_size, d_yaw, d_cls, d_score, d_gt_id, d_source, hs, hs_all, fv, fv_any, alpha, t,
        z, size, has_size, yaw, votes, score_sum, hits, own_hits, last_t, gt_id, source, misses,
        confirmed, n_confirm, max_misses, max_misses_tentative, min_score, exclusion_m, keep, idx,
    )  # fmt: skip
    compact(
        keep, kept, idx[:n_new], f, p, i, b, src, n, fwd, hv, hs, fv, d_vel, d_pos, d_size, d_yaw, d_cls,
        d_score, d_gt_id, d_source, pos_var, vel_var, next_id, t, n_confirm <= 1,
    )  # fmt: skip
    return kept, n_new


@njit(cache=True)
def report_packed(
    f, i, b, n, decay_of, coasting, tentative_scale, weak_scale, min_hits, speed, heading, min_speed, t,
    pos, vel, score, cls, yaw, age, age_s, size, gt_id, source, src, ids, confirmed, hits, misses,
):  # fmt: skip  # pragma: no cover - compiled
    """:func:`report_all` on the first ``n`` tracks of the blocks, and the copies of their sizes, ground-truth
    ids, sources (of ``src``), ids, confirmations, hits and misses the report hands out. With ``coasting`` a
    track's coasting factor is ``decay_of[its misses]`` (the table of numpy's powers ``decay ** k``: the same
    values, without a power per frame). Returns :func:`report_all`'s flag, or -1 (nothing written) where a
    track's misses lie outside the table."""
    s_ids, x, z, s_size, s_yaw, votes, score_sum, s_hits = i[:n, 0], f[:n, 0:4], f[:n, 4], f[:n, 5:8], f[:n, 8], \
        i[:n, 5:], f[:n, 9], i[:n, 1]  # fmt: skip
    own_hits, s_misses, born, last_t, s_gt_id, s_source, s_confirmed = i[:n, 2], i[:n, 3], f[:n, 10], f[:n, 11], \
        i[:n, 4], src[:n], b[:n, 2]  # fmt: skip
    decay = np.empty(n if coasting else 0)
    for k in range(decay.size):
        m = s_misses[k]
        if m < 0 or m >= decay_of.size:
            return -1
        decay[k] = decay_of[m]
    for k in range(n):
        for c in range(3):
            size[k, c] = s_size[k, c]
        gt_id[k] = s_gt_id[k]
        source[k] = s_source[k]
        ids[k] = s_ids[k]
        confirmed[k] = s_confirmed[k]
        hits[k] = s_hits[k]
        misses[k] = s_misses[k]
    return 1 if report_all(
        x, z, score_sum, s_hits, decay, s_confirmed, own_hits, tentative_scale, weak_scale, min_hits, votes,
        speed, heading, s_yaw, min_speed, last_t, born, t, pos, vel, score, cls, yaw, age, age_s,
    ) else 0  # fmt: skip
