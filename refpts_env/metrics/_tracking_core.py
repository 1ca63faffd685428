"""Matching engine and per-threshold CLEAR-MOT arithmetic behind :mod:`refpts_env.metrics.tracking`.

This reproduces, in numpy, what nuscenes-devkit 1.2.0 gets from py-motmetrics 1.4.0
(``MOTAccumulator.update`` plus the metric functions the devkit registers):

* per frame, first re-establish last frame's correspondences (object ``o`` last
  matched hypothesis ``h`` and ``h`` is here within the threshold -> MATCH; when
  two objects claim the same ``h`` the first in frame order wins), then solve the
  rest as a linear assignment (maximum cardinality, then minimum total distance,
  exactly motmetrics' "expensive edges" construction), a pair whose object last
  matched another hypothesis is a SWITCH; the rest are MISS / FP;
* frames where the class has neither ground truth nor (thresholded) predictions
  are skipped and do not count as frames;
* the metric definitions of ``nuscenes.eval.tracking.metrics`` (MOTAR, clipped
  MOTA, MOTP, FAF, FRAG, TID, LGD) and motmetrics' MT / ML / recall.

Internal module: no input validation here, :mod:`~refpts_env.metrics.tracking` does it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

#: Event type codes for ground-truth rows.
MATCH, SWITCH, MISS = 0, 1, 2


@dataclass(frozen=True, eq=False)
class ClassFrame:
    """One frame of one class, rows in the devkit's order.

    Attributes:
        g: (n_g,) dense ground-truth object index (unique over all scenes).
        p: (n_p,) dense predicted track index (unique over all scenes).
        s: (n_p,) track-averaged (or interpolated) tracking score.
        d: (n_g, n_p) BEV centre distance, NaN where >= the match threshold.
    """

    g: np.ndarray
    p: np.ndarray
    s: np.ndarray
    d: np.ndarray


@dataclass(frozen=True, eq=False)
class PassEvents:
    """Events of one matching pass over all frames of a class.

    Attributes:
        frame: (E,) running frame index of each ground-truth event.
        g: (E,) dense ground-truth object index.
        kind: (E,) MATCH / SWITCH / MISS.
        dist: (E,) matched distance (NaN for MISS).
        n_fp: false positives in total.
        n_frames: frames counted (with ground truth or predictions of the class).
        match_scores: (K,) scores of the predictions in MATCH events (threshold search only).
    """

    frame: np.ndarray
    g: np.ndarray
    kind: np.ndarray
    dist: np.ndarray
    n_fp: int
    n_frames: int
    match_scores: np.ndarray


def _expensive_edges(costs: np.ndarray) -> np.ndarray:
    """motmetrics.lap.add_expensive_edges: NaN -> a constant large enough to force max cardinality."""
    valid = np.isfinite(costs)
    if valid.all():
        return costs.copy()
    if not valid.any():
        return np.zeros_like(costs)
    r = min(costs.shape)
    c = np.abs(costs[valid]).max() + 1
    return np.where(valid, costs, 2 * r * c + 1)


def match_pass(frames: list[ClassFrame], n_g: int, n_p: int, threshold: float | None) -> PassEvents:
    """Run motmetrics' frame-by-frame association over ``frames`` at one score threshold.

    Args:
        frames: the class' frames, scene after scene, each scene in time order.
        n_g: number of dense ground-truth indices.
        n_p: number of dense prediction indices.
        threshold: keep predictions with ``score >= threshold``; None keeps all and
            records the scores of matched predictions (the devkit's threshold search).

    Returns:
        The pass' events.
    """
    last_h = np.full(n_g, -1, np.int64)  # motmetrics' ``m``: object -> last matched hypothesis
    col_of = np.full(n_p, -1, np.int64)  # scratch: prediction index -> column in this frame
    ev_frame: list[np.ndarray] = []
    ev_g: list[np.ndarray] = []
    ev_kind: list[np.ndarray] = []
    ev_dist: list[np.ndarray] = []
    scores: list[np.ndarray] = []
    n_fp = 0
    frame_idx = 0
    for fr in frames:
        if threshold is None:
            p, s, d = fr.p, fr.s, fr.d
        else:
            keep = fr.s >= threshold
            p, s, d = fr.p[keep], fr.s[keep], fr.d[:, keep]
        ng, npred = fr.g.shape[0], p.shape[0]
        if ng == 0 and npred == 0:
            continue
        if ng == 0:
            n_fp += npred
            frame_idx += 1
            continue
        col = np.full(ng, -1, np.int64)
        kind = np.full(ng, MISS, np.int8)
        if npred > 0:
            # 1. Carry forward last frame's correspondences, first object in frame order wins.
            prev = last_h[fr.g]
            col_of[p] = np.arange(npred)
            j = np.where(prev >= 0, col_of[np.maximum(prev, 0)], -1)
            col_of[p] = -1
            rows = np.arange(ng)
            cand = np.flatnonzero((j >= 0) & np.isfinite(d[rows, np.maximum(j, 0)]))
            if cand.size:
                _, first = np.unique(j[cand], return_index=True)
                keep_rows = cand[np.sort(first)]
                col[keep_rows] = j[keep_rows]
                kind[keep_rows] = MATCH
            # 2. Assign the rest (max cardinality, then min distance).
            taken_rows = col >= 0
            rem = d.copy()
            if taken_rows.any():
                rem[taken_rows, :] = np.nan
                rem[:, col[taken_rows]] = np.nan
            valid = np.isfinite(rem)
            if valid.any():
                if (valid.sum(axis=0) <= 1).all() and (valid.sum(axis=1) <= 1).all():
                    ri, ci = np.nonzero(valid)  # disjoint candidates: the optimum takes them all
                else:
                    ri, ci = linear_sum_assignment(_expensive_edges(rem))
                    ok = valid[ri, ci]
                    ri, ci = ri[ok], ci[ok]
                if ri.size:
                    before = last_h[fr.g[ri]]
                    kind[ri] = np.where((before >= 0) & (before != p[ci]), SWITCH, MATCH)
                    col[ri] = ci
            matched = col >= 0
            last_h[fr.g[matched]] = p[col[matched]]
            if threshold is None:
                scores.append(s[col[kind == MATCH]])
        n_fp += npred - int(np.count_nonzero(col >= 0))
        dist = np.full(ng, np.nan)
        hit = col >= 0
        dist[hit] = d[np.flatnonzero(hit), col[hit]]
        ev_frame.append(np.full(ng, frame_idx, np.int64))
        ev_g.append(fr.g)
        ev_kind.append(kind)
        ev_dist.append(dist)
        frame_idx += 1

    def cat(parts: list[np.ndarray], dtype: type) -> np.ndarray:
        return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(0, dtype)

    return PassEvents(
        frame=cat(ev_frame, np.int64),
        g=cat(ev_g, np.int64),
        kind=cat(ev_kind, np.int8),
        dist=cat(ev_dist, np.float64),
        n_fp=n_fp,
        n_frames=frame_idx,
        match_scores=cat(scores, np.float64),
    )


def pass_metrics(ev: PassEvents, period: float) -> dict[str, float]:
    """The devkit's per-threshold metrics from one pass' events.

    Args:
        ev: events of a pass at one threshold.
        period: seconds per frame step in TID / LGD (the devkit hard-codes 0.5).

    Returns:
        gt, tp, fp, fn, ids, recall, motar, mota, motp, faf, mt, ml, frag, tid, lgd.
    """
    kind = ev.kind
    n_obj = int(kind.shape[0])
    tp = int(np.count_nonzero(kind == MATCH))
    ids = int(np.count_nonzero(kind == SWITCH))
    fn = int(np.count_nonzero(kind == MISS))
    fp = int(ev.n_fp)
    n_det = tp + ids

    # motar / mota_custom / motp_custom / faf, operation for operation as in the devkit.
    rec_m = tp / n_obj
    nominator = (fn + ids + fp) - (1 - rec_m) * n_obj
    denominator = rec_m * n_obj
    motar = np.nan if denominator == 0 else max(0.0, 1 - 1.0 * nominator / denominator)
    mota = max(0.0, 1.0 - (fn + ids + fp) / n_obj)
    hit = kind != MISS
    motp = np.nan if n_det == 0 else float(np.sum(ev.dist[hit])) / n_det
    faf = fp / ev.n_frames * 100

    # Per-object statistics: events sorted by object, then frame (stable keeps frame order).
    order = np.argsort(ev.g, kind="stable")
    g, fr, h = ev.g[order], ev.frame[order], hit[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    n_per = np.diff(np.r_[starts, g.shape[0]])
    obj_of = np.repeat(np.arange(starts.shape[0]), n_per)
    n_hit = np.add.reduceat(h.astype(np.int64), starts)
    ratio = n_hit / n_per
    mt = int(np.count_nonzero(ratio >= 0.8))
    ml = int(np.count_nonzero(ratio < 0.2))
    tracked = n_hit > 0
    n_tracked = int(np.count_nonzero(tracked))

    big = np.iinfo(np.int64).max
    first_fr = fr[starts]
    last_fr = fr[starts + n_per - 1]
    first_hit_fr = np.minimum.reduceat(np.where(h, fr, big), starts)
    last_hit_fr = np.maximum.reduceat(np.where(h, fr, -1), starts)

    # FRAG: tracked -> missed transitions between the first and last tracked frame.
    pos = np.arange(g.shape[0])
    last_hit_pos = np.maximum.reduceat(np.where(h, pos, -1), starts)
    same_prev = np.r_[False, g[1:] == g[:-1]]
    prev_hit = np.r_[False, h[:-1]]
    frag_start = ~h & prev_hit & same_prev & (pos < last_hit_pos[obj_of])
    frag = int(np.count_nonzero(frag_start))

    if n_tracked == 0:
        tid = lgd = np.nan
    else:
        tid = float(np.sum((first_hit_fr[tracked] - first_fr[tracked]) * period)) / n_tracked
        # Longest run of frame indices without a hit inside [first event, last event].
        hf = fr[h]
        ho = obj_of[h]
        inner = np.zeros(starts.shape[0], np.int64)
        if hf.shape[0] > 1:
            same = ho[1:] == ho[:-1]
            gaps = np.where(same, np.diff(hf) - 1, 0)
            np.maximum.at(inner, ho[1:], gaps)
        gap = np.maximum(inner, np.maximum(first_hit_fr - first_fr, last_fr - last_hit_fr))
        lgd = float(np.sum(gap[tracked] * period)) / n_tracked

    return {
        "gt": float(n_obj),
        "tp": float(tp),
        "fp": float(fp),
        "fn": float(fn),
        "ids": float(ids),
        "recall": n_det / n_obj,
        "motar": float(motar),
        "mota": float(mota),
        "motp": float(motp),
        "faf": float(faf),
        "mt": float(mt),
        "ml": float(ml),
        "frag": float(frag),
        "tid": float(tid),
        "lgd": float(lgd),
    }
