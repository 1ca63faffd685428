"""RefPtsFusion: cross-agent fusion of reference points (the paper's Sections 3.2-3.5).

One :class:`RefPtsFusion` per ego. Each frame :meth:`RefPtsFusion.fuse` takes the ego's own
detections (ego frame), its believed pose, and the reference points received from any number of
senders, and returns one fused point set in the ego frame:

1. validation and plausibility: invalid rows, stale messages, points beyond a sender's sensing
   range (a) and physically impossible motion (b) are dropped and counted;
2. alignment (Eqs. 1, 4, 5) with the relative transform of the two *believed* poses, delay
   compensation by velocity x age when velocity is used (steps 1-2: :mod:`~refpts_env.fusion.prepare`);
3. association (Eq. 2) of every sender's points to the ego's, one-to-one per sender, all senders
   solved in one sparse assignment; cost = distance (+ size penalty for the size variants);
   matched pairs keep the ego point as canonical, their scores combine per ``score_merge``;
4. sender points left over are clustered across senders (each sender joins an existing candidate
   one-to-one or opens a new one), so several senders seeing one object yield ONE candidate
   (:mod:`~refpts_env.fusion.candidates`);
5. candidates are added only inside the ego's visible region, and, if check (c) is on, not where
   the ego has a clear view and saw nothing (unless enough senders corroborate);
6. selective top-K query fusion (Eqs. 6-8) for matched pairs carrying queries: the sender's semantic
   half is added to the ego's (:func:`~refpts_env.fusion.query.fuse_queries`); unmatched sender
   queries ride with their reference point into the candidates.

With a ``scorer`` (the ego's trained scoring head, :meth:`~refpts_env.perception.query_detector.
QueryDetector.score`), the head decides the confidence wherever a query is involved: a matched ego
row that fused queries takes the head's confidence on its fused query (merged per ``score_merge``
only with the senders that sent no query: the others' evidence is in the query), and a received
point carrying a query takes the head's confidence on that query instead of the transmitted score.
Without a scorer, fused queries only bump matched scores by ``query_score_gain``. With
``min_score`` (query perception: the head's detection threshold), own rows below it are not fused
and fused rows left below it are dropped.

The ``late`` method replaces steps 3-6 by BEV NMS (:mod:`~refpts_env.fusion.late`). Fusion never
reads ``gt_id``; it only carries it through (ego row's for matched, the representative sender
row's for added) so that metrics can attribute rows.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from types import ModuleType

import numpy as np

from refpts_env.fusion._arrays import all_set, any_set, filled
from refpts_env.fusion.align import CLASS_DEFAULT_SIZE, N_CLASSES, VisibleRegion
from refpts_env.fusion.association import FEW_LIMITS, _hungarian, assign, dense_rest
from refpts_env.fusion.candidates import (
    _MOVING_BOUNDS,
    _log_ratio,
    aggregate_clusters,
    cluster_leftovers,
    log_size,
    merge_scores,
    row_sums,
    size_penalty,
)
from refpts_env.fusion.config import FusionConfig
from refpts_env.fusion.late import late_fusion
from refpts_env.fusion.neighbors import _BRUTE_MAX, radius_pairs_diff, radius_pairs_xy
from refpts_env.fusion.plausibility import MotionCheckCache, SenderHistory
from refpts_env.fusion.prepare import Senders, prepare_senders, valid_rows
from refpts_env.fusion.query import fuse_queries, present_queries
from refpts_env.fusion.received import ReceivedRefPts
from refpts_env.fusion.result import FusionResult, FusionStats, fusion_result
from refpts_env.fusion.trust import EgoView, MisbehaviourScreen, take_senders
from refpts_env.kernels import association_kernels, candidate_kernels, f64, prepare_kernels
from refpts_env.types import ObjectSet, Pose

__all__ = ["ClearView", "FusionResult", "FusionStats", "ReceivedRefPts", "RefPtsFusion", "Scorer"]

ClearView = Callable[[np.ndarray], np.ndarray]
#: A scoring head: ``(N, 2d) float32 queries -> (N,) confidences in [0, 1]``.
Scorer = Callable[[np.ndarray], np.ndarray]

_I64, _F64 = np.dtype(np.int64), np.dtype(np.float64)
_EMPTY = np.zeros(0, np.int64)
_NO_F64 = np.zeros(0)


def _gate_args(
    pairs: bool,
    own_size: np.ndarray,
    s_size: np.ndarray,
    s_logsize: tuple[np.ndarray, np.ndarray] | None,
    cfg: FusionConfig,
) -> tuple[float, bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, float, np.ndarray, bool]:
    """``pair_gate``'s parameters from ``tau`` to ``use_all`` (see :func:`gate_pairs`): the size penalty's logs
    (the ego's computed here) where there are pairs (``pairs``) and the senders' sizes are used."""
    if pairs and s_logsize is not None:
        o0, o1 = log_size(own_size)
        la0, la1 = f64(s_logsize[0]), f64(s_logsize[1])
        return (
            float(cfg.tau_d), True, la0, la1, o0, o1, float(cfg.size_weight),
            _log_ratio(cfg.max_size_ratio), s_size, all_set(s_size),
        )  # fmt: skip
    no = _NO_F64
    return float(cfg.tau_d), False, no, no, no, no, float(cfg.size_weight), _log_ratio(cfg.max_size_ratio), s_size, True


def gate_pairs(
    i: np.ndarray,
    j: np.ndarray,
    d: np.ndarray,
    own_size: np.ndarray,
    s_size: np.ndarray,
    s_logsize: tuple[np.ndarray, np.ndarray] | None,
    cfg: FusionConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 3's candidate pairs (sender row ``i``, ego row ``j``, distance ``d``) gated: closer than ``tau_d``
    (the query used a widened radius or its own rounding), then, where the sender point's size is real,
    the size penalty added and implausible sizes dropped. Returns ``(i, j, cost)``.

    With numba one compiled pass (``pair_gate``) after the two logs of the ego's sizes; the numpy code
    below is its reference and the path without numba.
    """
    kernels = association_kernels()
    if kernels is not None and i.size and i.dtype == j.dtype == _I64 and d.dtype == _F64:  # (no pairs: numpy)
        n = i.size
        out_i, out_j, out_d = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n)
        k = kernels.pair_gate(i, j, d, *_gate_args(True, own_size, s_size, s_logsize, cfg), out_i, out_j, out_d)
        return out_i[:k], out_j[:k], out_d[:k]
    ok = d < cfg.tau_d
    if not ok.all():
        i, j, d = i[ok], j[ok], d[ok]
    cost = d
    if i.size and s_logsize is not None:
        senders_size_all = bool(s_size.all())
        o0, o1 = log_size(own_size)
        log_ratio = _log_ratio(cfg.max_size_ratio)
        pen, ok = size_penalty(s_logsize[0][i], s_logsize[1][i], o0[j], o1[j], cfg.size_weight, log_ratio)
        use = None if senders_size_all else s_size[i]
        if use is None or use.all():
            cost, keep = cost + pen, ok
        else:
            cost = np.where(use, cost + pen, cost)
            keep = ~use | ok
        if not keep.all():
            i, j, cost = i[keep], j[keep], cost[keep]
    return i, j, cost


def _int64(*arrays: np.ndarray) -> bool:
    """All given arrays are int64."""
    return all(a.dtype == _I64 for a in arrays)


def _buffers(n: int, n_rows: int) -> tuple[np.ndarray, ...]:
    """``gate_matching``'s output buffers for ``n`` pairs of ``n_rows`` sender rows: ``out_i``, ``out_j``, ``out_d``,
    ``match``, ``hard``, ``out_r``, ``out_c``."""
    i64 = np.int64
    return (
        np.empty(n, i64), np.empty(n, i64), np.empty(n), np.empty(n_rows, i64),
        np.empty(n, i64), np.empty(n, i64), np.empty(n, i64),
    )  # fmt: skip


def _gate_matched(
    kernels: ModuleType,
    i: np.ndarray,
    j: np.ndarray,
    d: np.ndarray,
    own_size: np.ndarray,
    s_size: np.ndarray,
    s_logsize: tuple[np.ndarray, np.ndarray] | None,
    gidx: np.ndarray,
    n_rows: int,
    n_own: int,
    n_g: int,
    cfg: FusionConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """``RefPtsFusion._associate``'s Hungarian association after the distances: :func:`gate_pairs`, the senders'
    blocks of ego columns and ``_hungarian``'s common cases in one compiled call (``gate_matching``); the dense
    solver, an empty gate and the cases ``few_matching`` leaves to Python as ``_associate`` does them.
    ``(sender rows, ego rows)`` matched."""
    buf = _buffers(i.size, n_rows)
    gate = _gate_args(True, own_size, s_size, s_logsize, cfg)
    p, k = kernels.gate_matching(i, j, d, gate, gidx, n_own, n_g, FEW_LIMITS, *buf)
    return _settled(kernels, p, k, buf, n_rows, n_own, n_g, cfg)


def _settled(
    kernels: ModuleType,
    p: int,
    k: int,
    buf: tuple[np.ndarray, ...],
    n_rows: int,
    n_own: int,
    n_g: int,
    cfg: FusionConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """``gate_matching``'s answer ``(p, k)`` in its buffers (:func:`_buffers`) as ``(sender rows, ego rows)``:
    the matched pairs where it settled them, else the dense solver or ``_hungarian`` on its ``p`` gated pairs
    (an empty gate: ``assign``)."""
    out_i, out_j, out_d, match, hard, out_r, out_c = buf
    if k >= 0:  # (the ego rows already)
        return out_r[:k], out_c[:k]
    rows, cols, cost, n_cols = out_i[:p], out_j[:p], out_d[:p], n_own * n_g
    if p == 0:
        r, c = assign(rows, cols, cost, n_rows, n_cols, cfg.assignment, check=False, ties="index")
        return r, c % n_own
    k = dense_rest(kernels, rows, cols, cost, n_rows, n_cols, k, hard, match, out_r, out_c)
    if k >= 0:
        return out_r[:k], out_c[:k] % n_own
    r, c = _hungarian(rows, cols, cost, n_rows, n_cols, distinct=True, by_index=True)
    return r, c % n_own


def _near_matched(
    kernels: ModuleType,
    own: ObjectSet,
    snd: ObjectSet,
    gidx: np.ndarray,
    n_g: int,
    s_size: np.ndarray,
    s_logsize: tuple[np.ndarray, np.ndarray] | None,
    cfg: FusionConfig,
) -> tuple[np.ndarray, np.ndarray] | None:
    """``RefPtsFusion._associate``'s Hungarian association of small inputs where no point lags, from the
    positions in one compiled call (``near_matching``: the radius query's all-distances path, ``np.hypot`` of
    the differences, ``gate_matching``); None where ``_associate`` decides (lag, large inputs, other dtypes,
    a radius that is not positive and finite)."""
    n_rows, n_own = len(snd), len(own)
    n = n_rows * n_own
    radius = float(cfg.tau_d)
    if not (
        0 < n <= _BRUTE_MAX
        and 0.0 < radius < np.inf
        and snd.pos.dtype == own.pos.dtype == snd.age.dtype == own.age.dtype == _F64
        and gidx.dtype == _I64
    ):
        return None
    buf = _buffers(n, n_rows)
    gate = _gate_args(True, own.size, s_size, s_logsize, cfg)
    lag, q, p, k = kernels.near_matching(snd.pos, own.pos, snd.age, own.age, gate, gidx, n_g, FEW_LIMITS, *buf)
    if lag:
        return None
    # (no pair in the radius: the empty gate's assign, as _associate's numpy gate gives it)
    return _settled(kernels, p if q else 0, k, buf, n_rows, n_own, n_g, cfg)


def _own_compiled(own: ObjectSet, has_vel: bool, cfg: FusionConfig) -> tuple[ObjectSet, np.ndarray] | None:
    """``RefPtsFusion._own_rows`` in one compiled call (``own_rows``: :func:`valid_rows`' test and
    :func:`own_to_present`'s lag) where every row has velocities or none has, ``min_score`` is off and the delay
    is compensated; None where the steps go one by one (invalid or huge rows, a -0.0 age, no numba, an empty
    set or other dtypes: nothing has changed then)."""
    kernels = prepare_kernels()
    n = own.pos.shape[0]
    if (
        kernels is None
        or n == 0
        or cfg.min_score > 0.0
        or not cfg.compensate_delay
        or not own.pos.dtype == own.vel.dtype == own.age.dtype == _F64
    ):
        return None
    own_vel = filled(n, has_vel, bool)
    status, _, lag, pos, age = kernels.own_rows(
        own.pos, own.vel, own.size, own.yaw, own.score, own.cls, own.age, own_vel, N_CLASSES
    )
    if status != 0 or lag == 2:
        return None
    return (own if lag == 0 else own.updated(pos=pos, age=age)), own_vel


def own_to_present(own: ObjectSet, has_vel: np.ndarray) -> ObjectSet:
    """The ego's detections with those that have a velocity (``has_vel``, (N,) bool) brought to the present:
    they lag by the sensor latency (``age``), so ``pos`` moves by ``vel * age`` and the age drops to zero.

    With numba one compiled pass (``own_lag``); the numpy code below is its reference and the path without
    numba (and where the kernel leaves the sign of a zero age to it).
    """
    kernels = prepare_kernels()
    if kernels is not None and own.pos.dtype == own.vel.dtype == own.age.dtype == _F64 and has_vel.dtype == bool:
        status, pos, age = kernels.own_lag(own.pos, own.vel, own.age, has_vel)
        if status != 2:
            return own if status == 0 else own.updated(pos=pos, age=age)
    if not (has_vel.any() and (own.age[has_vel] > 0.0).any()):
        return own
    lag = np.where(has_vel, np.maximum(own.age, 0.0), 0.0)
    xy = own.pos[:, :2] + own.vel * lag[:, None]
    return own.updated(pos=np.column_stack([xy, own.pos[:, 2]]), age=own.age - lag)


def _appended(
    kernels: ModuleType,
    ego_part: ObjectSet,
    has_vel: np.ndarray,
    support: np.ndarray,
    cand: tuple[ObjectSet, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    kept: np.ndarray,
    st: FusionStats,
) -> FusionResult:
    """The end of ``RefPtsFusion._add_candidates``: the kept candidates' rows gathered and appended to the ego
    part's, every field and flag in one compiled pass (``append_kept``) instead of a ``take`` and
    ``ObjectSet.concat``; queries as ``ObjectSet.concat`` keeps them (numpy)."""
    c_obj, c_vel, c_size, c_support, c_query = cand
    e, c = ego_part, c_obj
    pos, vel, size, yaw, score, cls, gt_id, source, age, hv, hs, v2v, sup = kernels.append_kept(
        e.pos, e.vel, e.size, e.yaw, e.score, e.cls, e.gt_id, e.source, e.age, has_vel, support,
        c.pos, c.vel, c.size, c.yaw, c.score, c.cls, c.gt_id, c.source, c.age, c_vel, c_size, c_support, kept,
    )  # fmt: skip
    n_own = len(e)
    st.n_merged = int(sup[n_own:].sum()) - st.n_added
    query = None
    if e.query is not None:
        add_q = c_query.take(kept, axis=0)
        if e.query.shape[1] == add_q.shape[1]:  # (ObjectSet.concat's rule)
            query = np.concatenate([e.query, add_q])
    objects = ObjectSet.from_canonical(
        {
            "pos": pos,
            "vel": vel,
            "size": size,
            "yaw": yaw,
            "score": score,
            "cls": cls,
            "query": query,
            "gt_id": gt_id,
            "source": source,
            "age": age,
        }
    )
    return fusion_result(objects, hv, hs, v2v, sup, st)


def _result_buffers(e: ObjectSet, n: int) -> tuple[np.ndarray, ...]:
    """``candidates_appended``'s output rows for ``n`` rows (the ego part ``e``'s dtypes): pos, vel, size, yaw,
    score, cls, gt_id, source, age, has_vel, has_size, from_v2v, support."""
    return (
        np.empty((n, 3)), np.empty((n, 2)), np.empty((n, 3)), np.empty(n), np.empty(n), np.empty(n, e.cls.dtype),
        np.empty(n, e.gt_id.dtype), np.empty(n, e.source.dtype), np.empty(n), np.empty(n, bool), np.empty(n, bool),
        np.empty(n, bool), np.empty(n, np.int64),
    )  # fmt: skip


def _canonical(e: ObjectSet, snd: ObjectSet, *flags: np.ndarray) -> bool:
    """The ego rows' floats are float64, the senders' integer fields have the ego's dtypes and ``flags`` are
    bool: the arrays the compiled steps 4-5 take (the sets as this package builds them)."""
    return (
        e.pos.dtype == e.vel.dtype == e.size.dtype == e.yaw.dtype == e.score.dtype == e.age.dtype == _F64
        and snd.cls.dtype == e.cls.dtype
        and snd.gt_id.dtype == e.gt_id.dtype
        and snd.source.dtype == e.source.dtype
        and all(f.dtype == bool for f in flags)
    )


def _sender_rows(snd: ObjectSet) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """The sender rows as the compiled steps 4-5 take them: (pos, vel, size, score, yaw, cls), (gt_id, source, age)."""
    return (f64(snd.pos), f64(snd.vel), f64(snd.size), f64(snd.score), f64(snd.yaw), snd.cls), (
        snd.gt_id,
        snd.source,
        f64(snd.age),
    )


def _all_around(region: VisibleRegion) -> bool:
    """``region`` tests the range alone (what the kernels do in place of ``contains``)."""
    return type(region) is VisibleRegion and region.fov_deg >= 360.0


def _written(out: tuple[np.ndarray, ...], n_rows: int, st: FusionStats, counts: tuple[int, int, int]) -> FusionResult:
    """The result in the compiled steps' buffers ``out`` (their first ``n_rows`` rows), ``st`` taking the
    candidates' counts ``(n_kept, n_outside, kept_support)``."""
    n_kept, n_out, kept_sup = counts
    st.n_rejected_outside, st.n_added, st.n_merged = n_out, n_kept, kept_sup - n_kept
    pos, vel, size, yaw, score, cls, gt_id, source, age, hv, hs, v2v, sup = (
        out if n_rows == out[0].shape[0] else [a[:n_rows] for a in out]
    )
    objects = ObjectSet.from_canonical(
        {
            "pos": pos,
            "vel": vel,
            "size": size,
            "yaw": yaw,
            "score": score,
            "cls": cls,
            "query": None,
            "gt_id": gt_id,
            "source": source,
            "age": age,
        }
    )
    return fusion_result(objects, hv, hs, v2v, sup, st)


def _candidates_compiled(
    cfg: FusionConfig,
    ego_part: ObjectSet,
    has_vel: np.ndarray,
    support: np.ndarray,
    snd: ObjectSet,
    left: np.ndarray,
    labels: np.ndarray,
    n_c: int,
    s_vel: np.ndarray,
    s_size: np.ndarray,
    region: VisibleRegion,
    st: FusionStats,
) -> FusionResult | None:
    """``aggregate_clusters`` and ``RefPtsFusion._add_candidates`` compiled where check (c) is off and the ego has
    no queries: one call (``candidates_appended``) for an all-around region, else two (``candidate_rows``, the
    region's test, ``append_rows``); None where those two decide (other rules or dtypes, a heading or a class
    for numpy)."""
    kernels = candidate_kernels()
    rule = "max" if cfg.score_merge == "ego" else cfg.score_merge
    e = ego_part
    if (
        kernels is None
        or rule not in ("max", "noisy_or")
        or e.query is not None
        or cfg.plausibility.check_line_of_sight
        or not _canonical(e, snd, has_vel, s_vel, s_size)
        or support.dtype != _I64
        or not labels.dtype == left.dtype == _I64
    ):
        return None
    n = len(e) + n_c
    out = _result_buffers(e, n)
    rows, ids = _sender_rows(snd)
    ego = (e.pos, e.vel, e.size, e.yaw, e.score, e.cls, e.gt_id, e.source, e.age, has_vel, support)
    noisy_or = rule == "noisy_or"
    if _all_around(region):  # (the range test alone: in the kernel)
        state, *counts = kernels.candidates_appended(
            labels, left, rows, ids, s_vel, s_size, n_c, noisy_or, CLASS_DEFAULT_SIZE, _MOVING_BOUNDS,
            float(region.range_m), ego, out,
        )  # fmt: skip
    else:  # the bearing's arctan2 stays numpy's: the region tests the candidates between two calls
        state, *cand = kernels.candidate_rows(
            labels, left, rows, s_vel, s_size, n_c, noisy_or, CLASS_DEFAULT_SIZE, _MOVING_BOUNDS
        )
        counts = [0, 0, 0]
        if not state:
            inside = np.asarray(region.contains(cand[0][:, :2]), dtype=bool)
            counts = kernels.append_rows(tuple(cand), inside, snd.cls, ids, ego, out)
    if state:
        return None
    return _written(out, len(e) + counts[0], st, tuple(counts))


def _one_sender_compiled(
    cfg: FusionConfig,
    own: ObjectSet,
    own_vel: np.ndarray,
    snd: ObjectSet,
    mi: np.ndarray,
    me: np.ndarray,
    s_vel: np.ndarray,
    s_size: np.ndarray,
    claims: np.ndarray,
    region: VisibleRegion,
    st: FusionStats,
) -> FusionResult | None:
    """Steps 3 (the merge) to 5 of one sender's points (``RefPtsFusion._refpts`` after the association) in one
    compiled call (``merged_appended``) where the region is all around, check (c) is off, the ego has no
    queries and the rule is not ``max``; None where ``_refpts`` goes on (also where a heading or class needs
    numpy: nothing has changed then)."""
    kernels = candidate_kernels()
    if (
        kernels is None
        or cfg.score_merge not in ("noisy_or", "ego")
        or own.query is not None
        or cfg.plausibility.check_line_of_sight
        or not _all_around(region)
        or not _canonical(own, snd, own_vel, s_vel, s_size, claims)
        or not snd.score.dtype == snd.vel.dtype == _F64
        or not mi.dtype == me.dtype == _I64
    ):
        return None
    n_own = len(own)
    out = _result_buffers(own, n_own + len(snd))
    rows, ids = _sender_rows(snd)
    e = own
    noisy_or = cfg.score_merge == "noisy_or"
    state, *counts = kernels.merged_appended(
        (e.pos, e.vel, e.size, e.yaw, e.score, e.cls, e.gt_id, e.source, e.age), own_vel, mi, me, rows, ids,
        s_vel, s_size, claims, (noisy_or, bool(cfg.fill_missing_velocity), noisy_or), CLASS_DEFAULT_SIZE,
        _MOVING_BOUNDS, float(region.range_m), out,
    )  # fmt: skip
    if state:
        return None
    return _written(out, n_own + counts[0], st, tuple(counts))


def _sender_queries(senders: Senders, q_width: int | None, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The senders' ``m`` rows of queries of the ego's width ``q_width`` (zero rows where a sender sent none or
    of another width; no columns without ego queries) and which rows carry one."""
    s_query = np.zeros((m, q_width or 0), np.float32)
    if q_width is None:
        return s_query, np.zeros(m, bool)
    off = 0
    for q, k in zip(senders.queries, senders.sizes, strict=True):
        if q is not None and q.shape[1] == q_width:
            s_query[off : off + k] = q
        off += k
    return s_query, (present_queries(s_query, m) if q_width else np.zeros(m, bool))


def _above(res: FusionResult, min_score: float) -> FusionResult:
    """``res`` without the rows scoring below ``min_score``."""
    keep = res.objects.score >= min_score
    if keep.all():
        return res
    k = keep.nonzero()[0]
    return FusionResult(
        res.objects.take(k), res.has_vel[k], res.has_size[k], res.from_v2v[k], res.support[k], res.stats
    )


class RefPtsFusion:
    """Stateful fusion for one ego (state: each sender's previous report, for check b).

    Args:
        cfg: fusion configuration.
        ego_index: the ego's agent index (written to ``source`` of rows its own sensor saw).
        scorer: the ego's scoring head on queries (see the module docstring); None = no head. The
            attribute of the same name may be set later (before the next ``fuse``).
        motion_cache: check (b)'s results shared with the other receivers of the same broadcasts
            (:class:`~refpts_env.fusion.plausibility.MotionCheckCache`; the same results, computed once per
            pair of reports); None: this fusion checks alone.
    """

    def __init__(
        self,
        cfg: FusionConfig,
        ego_index: int,
        scorer: Scorer | None = None,
        motion_cache: MotionCheckCache | None = None,
    ) -> None:
        if not isinstance(cfg, FusionConfig):
            raise TypeError(f"cfg must be a FusionConfig, got {type(cfg).__name__}")
        if isinstance(ego_index, bool) or not isinstance(ego_index, (int, np.integer)) or ego_index < 0:
            raise ValueError(f"ego_index must be a non-negative integer, got {ego_index!r}")
        self.cfg = cfg
        self.ego_index = int(ego_index)
        self.scorer = scorer
        self._history = SenderHistory(motion_cache)
        self._screen = MisbehaviourScreen(cfg.plausibility)  # checks (d) trust and (e) sender
        self._last_pose: tuple[float, Pose] | None = None
        self._ego_vel = np.zeros(2)

    def reset(self) -> None:
        """Forget all per-sender history and the ego's previous pose (call at episode reset)."""
        self._history.clear()
        self._screen.reset()
        self._last_pose = None
        self._ego_vel = np.zeros(2)

    def _track_ego(self, pose: Pose, now: float) -> None:
        """Ego velocity (world frame) from consecutive believed poses, for the self filter."""
        if self._last_pose is not None:
            t0, p0 = self._last_pose
            dt = now - t0
            if 0.0 < dt <= 1.0:
                self._ego_vel = np.array([pose.x - p0.x, pose.y - p0.y]) / dt
            elif dt > 1.0:
                self._ego_vel = np.zeros(2)
        if self._last_pose is None or now > self._last_pose[0]:
            self._last_pose = (now, pose)

    def default_clear_view(self, region: VisibleRegion) -> ClearView:
        """The default clear-view test: inside ``region`` and closer than ``certain_range_m``."""
        r = self.cfg.plausibility.certain_range_m

        def clear(xy: np.ndarray) -> np.ndarray:
            return region.contains(xy) & (np.hypot(xy[:, 0], xy[:, 1]) < r)

        return clear

    # ------------------------------------------------------------------ public
    def fuse(
        self,
        own: ObjectSet,
        ego_pose: Pose,
        received: Sequence[ReceivedRefPts],
        now: float,
        visible: VisibleRegion,
        *,
        own_has_vel: bool | np.ndarray | None = None,
        clear_view: ClearView | None = None,
    ) -> FusionResult:
        """Fuse the ego's detections with received reference points.

        Args:
            own: the ego's detections in its local frame.
            ego_pose: the ego's pose as it believes it (world frame).
            received: reference points from any number of senders (several entries from one sender
                with the same ``measured_at`` are its packets and are joined; older ones are stale).
            now: current time, seconds.
            visible: the ego detector's visible region (where sender-only points may be added).
            own_has_vel: whether the ego's detector estimates velocity (scalar or (N,) bool); None takes
                ``cfg.ego_velocity``.
            clear_view: ``xy_local (M, 2) -> (M,) bool`` where the ego has a clear unoccluded view
                (check c); defaults to :meth:`default_clear_view`.

        Returns:
            The fused points and per-row flags.

        Raises:
            ValueError: on malformed own detections (non-finite values, bad classes) or a message
                claiming to come from the ego itself.
        """
        if not isinstance(own, ObjectSet):
            raise TypeError(f"own must be an ObjectSet, got {type(own).__name__}")
        own, own_vel = self._own_rows(own, self.cfg.ego_velocity if own_has_vel is None else own_has_vel)
        n_own = len(own)
        stats = FusionStats(n_own=n_own)
        self._track_ego(ego_pose, float(now))
        senders = prepare_senders(
            received, ego_pose, float(now), self.cfg, self.ego_index, self._history, self._ego_vel, stats
        )
        pc = self.cfg.plausibility
        if senders is not None and (pc.check_trust or pc.check_sender or pc.check_line_of_sight):
            if clear_view is None:  # the ego's own view (without the map's buildings: the pipeline adds them)
                clear_view = EgoView(visible, own, ego_pose, (), pc)
            if pc.check_trust or pc.check_sender:
                senders = self._screened(senders, received, own, ego_pose, clear_view, stats, float(now))
        own = own.updated(source=filled(n_own, self.ego_index, np.int16))
        algorithm = self.cfg.spec.algorithm  # what the method runs (the fusion-method table)
        if algorithm == "none" or senders is None:
            res = fusion_result(
                own, own_vel, filled(n_own, True, bool), np.zeros(n_own, bool), filled(n_own, 1, np.int64), stats
            )
        elif algorithm == "late":
            res = late_fusion(own, own_vel, senders, self.cfg, self.ego_index, stats)
        else:
            res = self._refpts(own, own_vel, senders, visible, clear_view, stats)
        return res if self.cfg.min_score <= 0.0 else _above(res, self.cfg.min_score)

    # ------------------------------------------------------------- internals
    def _own_rows(self, own: ObjectSet, own_has_vel: bool | np.ndarray) -> tuple[ObjectSet, np.ndarray]:
        """The ego's detections checked (ValueError: invalid rows), above ``min_score``, and brought to the present
        where the delay is compensated, with their velocity flags: :meth:`fuse`'s first steps (one compiled call,
        :func:`_own_compiled`, where it applies)."""
        if isinstance(own_has_vel, (bool, np.bool_)):
            done = _own_compiled(own, bool(own_has_vel), self.cfg)
            if done is not None:
                return done
        n_own = len(own)
        ok_own = valid_rows(own)
        if ok_own is not None and not ok_own.all():
            n_bad = n_own - int(np.count_nonzero(ok_own))
            raise ValueError(f"own detections have {n_bad} invalid rows (non-finite, score or class)")
        if isinstance(own_has_vel, (bool, np.bool_)):
            own_vel = filled(n_own, bool(own_has_vel), bool)
        else:
            own_vel = np.broadcast_to(np.asarray(own_has_vel, dtype=bool), (n_own,)).copy()
        if self.cfg.min_score > 0.0 and n_own:  # rows below it are no detections (a query pool's background)
            det = np.flatnonzero(own.score >= self.cfg.min_score)
            if det.size < n_own:
                own, own_vel, n_own = own.take(det), own_vel[det], int(det.size)
        if self.cfg.compensate_delay:
            own = own_to_present(own, own_vel)
        return own, own_vel

    def _refpts(
        self,
        own: ObjectSet,
        own_vel: np.ndarray,
        senders: Senders,
        region: VisibleRegion,
        clear_view: ClearView | None,
        st: FusionStats,
    ) -> FusionResult:
        """Steps 3-6 on the prepared sender points."""
        n_own = len(own)
        snd = senders.obj
        m = len(snd)
        claims = snd.score >= self.cfg.min_score  # by the sender's own score, before any rescoring
        gidx = senders.group
        s_vel = senders.has_vel[gidx]
        s_size = senders.has_size[gidx]
        q_width = None if own.query is None else own.query.shape[1]
        s_query, s_hasq = None, None  # (without ego queries: built only where a later step reads them)
        if q_width is not None:
            s_query, s_hasq = _sender_queries(senders, q_width, m)
            if self.scorer is not None and self.cfg.use_queries and s_hasq.any():
                snd = self._rescored(snd, s_query, s_hasq)
        s_logsize = log_size(snd.size) if any_set(s_size) else None

        # --- 3. association to ego points.
        n_g = len(senders.sizes)
        mi, me = self._associate(own, own_vel, snd, gidx, n_g, s_size, s_logsize) if n_own else (_EMPTY, _EMPTY)
        st.n_matched = int(mi.size)
        if n_g == 1:  # (no clustering to do between the merge and the candidates: one compiled call)
            done = _one_sender_compiled(self.cfg, own, own_vel, snd, mi, me, s_vel, s_size, claims, region, st)
            if done is not None:
                return done
        if s_query is None or s_hasq is None:
            s_query, s_hasq = _sender_queries(senders, q_width, m)
        merged = self._merged_compiled(own, own_vel, snd, mi, me, s_vel, s_hasq, claims)
        if merged is None:
            matched_ego = np.full(m, -1, np.int64)
            matched_ego[mi] = me
            ego_part, has_vel, support = self._merge_matched(
                own, own_vel, snd, mi, matched_ego, s_vel, s_query, s_hasq, st
            )
            left = ((matched_ego < 0) & claims).nonzero()[0]  # points below min_score never become candidates
        else:
            ego_part, has_vel, support, left = merged

        # --- 4. cluster leftovers across senders.
        if left.size == 0:
            return fusion_result(ego_part, has_vel, filled(n_own, True, bool), np.zeros(n_own, bool), support, st)
        labels, n_c = cluster_leftovers(snd, left, gidx, s_size, s_logsize, self.cfg)
        done = _candidates_compiled(
            self.cfg, ego_part, has_vel, support, snd, left, labels, n_c, s_vel, s_size, region, st
        )
        if done is not None:
            return done
        cand = aggregate_clusters(snd, left, labels, n_c, s_vel, s_size, s_query, s_hasq, self.cfg.score_merge)
        return self._add_candidates(ego_part, has_vel, support, cand, region, clear_view, st)

    def _associate(
        self,
        own: ObjectSet,
        own_vel: np.ndarray,
        snd: ObjectSet,
        gidx: np.ndarray,
        n_g: int,
        s_size: np.ndarray,
        s_logsize: tuple[np.ndarray, np.ndarray] | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Step 3: each sender's points one-to-one to the ego's; ``(sender rows, ego rows)`` matched.

        One problem per sender, all solved at once by giving each sender its own copy of the ego
        columns (block-diagonal sparse cost).
        """
        cfg = self.cfg
        kernels = association_kernels()
        if kernels is not None and cfg.assignment == "hungarian":
            near = _near_matched(kernels, own, snd, gidx, n_g, s_size, s_logsize, cfg)
            if near is not None:
                return near
        n_own = len(own)
        sx, sy = snd.pos[:, 0], snd.pos[:, 1]
        ex, ey = own.pos[:, 0], own.pos[:, 1]
        # A sender point still lagging (no velocity) is compared with the ego's points moved back by
        # the ego's own velocity estimate over the lag difference.
        # (max(age, 0) has a positive maximum where age has: the lags only where some row lags)
        if snd.age.max() > 0.0 or own.age.max() > 0.0:
            s_lag = np.maximum(snd.age, 0.0)
            e_lag = np.maximum(own.age, 0.0)
            shx = np.where(own_vel, own.vel[:, 0], 0.0)
            shy = np.where(own_vel, own.vel[:, 1], 0.0)
            reach = float(np.max(np.hypot(shx, shy)) * s_lag.max())
            i, j, _ = radius_pairs_xy(sx, sy, ex, ey, cfg.tau_d + reach, sort=False)
            dl = s_lag[i] - e_lag[j]
            d = np.hypot(sx[i] - (ex[j] - shx[j] * dl), sy[i] - (ey[j] - shy[j] * dl))
        else:  # no lag anywhere: no shift, and the query's own coordinate differences serve
            i, j, _, u, v = radius_pairs_diff(sx, sy, ex, ey, cfg.tau_d)
            d = np.hypot(u, v)
        if kernels is not None and cfg.assignment == "hungarian" and i.size and _int64(i, j, gidx) and d.dtype == _F64:
            # (assign's checks and conversions are moot: distinct pairs of a radius query)
            return _gate_matched(kernels, i, j, d, own.size, s_size, s_logsize, gidx, len(snd), n_own, n_g, cfg)
        i, j, cost = gate_pairs(i, j, d, own.size, s_size, s_logsize, cfg)
        # Pairs in any order: ties by index give what the (row, col)-sorted pairs gave.
        cols = j + gidx[i] * n_own
        if cfg.assignment == "hungarian" and i.size and i.dtype == cols.dtype == _I64 and cost.dtype == _F64:
            # (assign's checks and conversions are moot: distinct pairs of a radius query)
            r, c = _hungarian(i, cols, cost, len(snd), n_own * n_g, distinct=True, by_index=True)
        else:
            r, c = assign(i, cols, cost, len(snd), n_own * n_g, cfg.assignment, check=False, ties="index")
        return r, c % n_own

    def _merged_compiled(
        self,
        own: ObjectSet,
        own_vel: np.ndarray,
        snd: ObjectSet,
        mi: np.ndarray,
        me: np.ndarray,
        s_vel: np.ndarray,
        s_hasq: np.ndarray,
        claims: np.ndarray,
    ) -> tuple[ObjectSet, np.ndarray, np.ndarray, np.ndarray] | None:
        """:meth:`_merge_matched` where no query is fused, and step 4's leftover rows, in one compiled pass
        (``merge_matched``): ``(ego rows, has_vel, support, left)``; None where the numpy path decides (no numba,
        fused queries, the ``max`` merge, arrays of other types)."""
        cfg = self.cfg
        kernels = candidate_kernels()
        if (
            kernels is None
            or cfg.score_merge == "max"
            or (own.query is not None and cfg.use_queries and s_hasq[mi].any())
            or not own.score.dtype == own.vel.dtype == snd.score.dtype == snd.vel.dtype == _F64
            or not mi.dtype == me.dtype == _I64
            or not own_vel.dtype == s_vel.dtype == claims.dtype == bool
        ):
            return None
        score, vel, has_vel, support, left = kernels.merge_matched(
            own.score, own.vel, own_vel, mi, me, snd.score, snd.vel, s_vel, claims,
            cfg.score_merge == "noisy_or", bool(cfg.fill_missing_velocity),
        )  # fmt: skip
        query = None if own.query is None else own.query.copy()
        return own.updated(score=score, vel=vel, query=query), has_vel, support, left

    def _merge_matched(
        self,
        own: ObjectSet,
        own_vel: np.ndarray,
        snd: ObjectSet,
        mi: np.ndarray,
        matched_ego: np.ndarray,
        s_vel: np.ndarray,
        s_query: np.ndarray,
        s_hasq: np.ndarray,
        st: FusionStats,
    ) -> tuple[ObjectSet, np.ndarray, np.ndarray]:
        """Matched pairs keep the ego row; it takes the merged score, a missing velocity, fused queries.

        Returns:
            ``(ego rows, has_vel, support)``.
        """
        cfg = self.cfg
        n_own = len(own)
        me = matched_ego[mi]
        score = own.score.copy()
        vel = own.vel.copy() if own_vel.any() else np.zeros((n_own, 2))
        if not own_vel.all():
            vel[~own_vel] = 0.0
        has_vel = own_vel.copy()
        query = None if own.query is None else own.query.copy()
        support = np.bincount(me, minlength=n_own) + 1  # (np.add.at on ones: the same integer counts)
        if mi.size:
            qi = mi[s_hasq[mi]] if query is not None and cfg.use_queries else mi[:0]
            head = self.scorer is not None and qi.size > 0
            base, plain = score, mi
            if qi.size:
                e_q: np.ndarray = own.query  # type: ignore[assignment]
                query, cos = fuse_queries(e_q, matched_ego[qi], s_query.take(qi, axis=0), cfg.query_lambda)
                st.n_queries_fused = int(qi.size)
                if head:  # the head on the fused queries; the other senders' scores merge with it
                    rows = np.unique(matched_ego[qi])
                    base = score.copy()
                    base[rows] = self.scorer(query[rows])  # type: ignore[misc]
                    plain = mi[~s_hasq[mi]]
            score = merge_scores(base, matched_ego[plain], snd.score[plain], cfg.score_merge)
            if qi.size and not head and cfg.query_score_gain > 0:
                miss = np.ones(n_own)
                np.multiply.at(miss, matched_ego[qi], 1.0 - cfg.query_score_gain * np.maximum(cos, 0.0))
                score = 1.0 - (1.0 - score) * miss
            if cfg.fill_missing_velocity and not has_vel.all() and s_vel[mi].any():
                sel = mi[s_vel[mi]]
                tgt = matched_ego[sel]
                vsum = row_sums(tgt, snd.vel.take(sel, axis=0), n_own)
                cnt = np.bincount(tgt, minlength=n_own)
                fill = (cnt > 0) & ~has_vel
                vel[fill] = vsum[fill] / cnt[fill, None]
                has_vel |= fill
        return own.updated(score=score, vel=vel, query=query), has_vel, support

    def _screened(
        self,
        senders: Senders,
        received: Sequence[ReceivedRefPts],
        own: ObjectSet,
        ego_pose: Pose,
        view: ClearView,
        st: FusionStats,
        now: float | None = None,
    ) -> Senders | None:
        """The misbehaviour screen (checks d and e) on the senders' claims.

        With ``min_score``, a received point scoring below it claims nothing (a query pool's top-K beyond
        the sender's detections: a background query's anchor is no phantom): it is not judged, it is
        dropped with a quarantined sender, and it never becomes a candidate (``_refpts``), so it can only
        act on a matched pair.
        """
        ms = self.cfg.min_score
        claim = None if ms <= 0.0 else senders.obj.score >= ms  # (None: every point claims)
        if claim is None or all_set(claim):
            return self._screen.screen(senders, received, own, ego_pose, view, st, now)
        rows = np.arange(len(claim))
        keep = ~claim
        if claim.any():  # rows tagged through gt_id, which the screen never reads
            tagged = dataclasses.replace(senders, obj=senders.obj.updated(gt_id=rows))
            kept = self._screen.screen(take_senders(tagged, rows[claim]), received, own, ego_pose, view, st, now)  # type: ignore[arg-type]
            if kept is not None:
                keep[kept.obj.gt_id] = True
        src = senders.obj.source
        bad = [s for s in np.unique(src[~claim]).tolist() if self._screen.quarantined(s)]
        if bad:
            keep &= claim | ~np.isin(src, bad)
        return take_senders(senders, rows[keep]) if keep.any() else None

    def _rescored(self, snd: ObjectSet, s_query: np.ndarray, s_hasq: np.ndarray) -> ObjectSet:
        """Sender points with the ego head's confidence on their queries in place of the transmitted score."""
        rows = s_hasq.nonzero()[0]
        score = snd.score.copy()
        score[rows] = self.scorer(s_query.take(rows, axis=0))  # type: ignore[misc]
        return snd.updated(score=score)

    def _add_candidates(
        self,
        ego_part: ObjectSet,
        has_vel: np.ndarray,
        support: np.ndarray,
        cand: tuple[ObjectSet, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        region: VisibleRegion,
        clear_view: ClearView | None,
        st: FusionStats,
    ) -> FusionResult:
        """Step 5: the candidates inside the visible region (and not contradicting a clear view), appended."""
        cfg = self.cfg
        c_obj, c_vel, c_size, c_support, c_query = cand
        keep_c = region.contains(c_obj.pos[:, :2])
        # (integer counts: nothing outside when every candidate is inside, the usual case)
        st.n_rejected_outside = 0 if keep_c.all() else int(c_support.sum() - c_support[keep_c].sum())
        if cfg.plausibility.check_line_of_sight:
            cv = clear_view or self.default_clear_view(region)
            blocked = np.asarray(cv(c_obj.pos[:, :2]), dtype=bool) & (c_support < cfg.plausibility.los_override_support)
            blocked &= keep_c
            st.n_rejected_los += int(c_support[blocked].sum())
            keep_c &= ~blocked
        kept = keep_c.nonzero()[0]
        st.n_added = int(kept.size)
        kernels = candidate_kernels()
        if (
            kernels is not None
            and has_vel.dtype == c_vel.dtype
            and support.dtype == c_support.dtype
            and c_size.dtype == bool
        ):
            # (both sets canonical, as this package builds them: every field's dtype and width agree)
            return _appended(kernels, ego_part, has_vel, support, cand, kept, st)
        if kept.size < len(c_obj):  # (all kept, the usual case: no row gathers)
            c_obj, c_vel, c_size, c_support, c_query = (
                c_obj.take(kept),
                c_vel[kept],
                c_size[kept],
                c_support[kept],
                c_query if ego_part.query is None else c_query.take(kept, axis=0),  # (unused without ego queries)
            )
        st.n_merged = int(c_support.sum()) - st.n_added
        add = c_obj.updated(query=None if ego_part.query is None else c_query)
        n_own = len(ego_part)
        return FusionResult(
            ObjectSet.concat([ego_part, add]),
            np.concatenate([has_vel, c_vel]),
            np.concatenate([np.ones(n_own, bool), c_size]),
            np.concatenate([np.zeros(n_own, bool), np.ones(kept.size, bool)]),
            np.concatenate([support, c_support]),
            st,
        )
