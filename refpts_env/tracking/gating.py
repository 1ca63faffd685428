"""Gating and one-to-one association of detections with predicted tracks (and the pair search behind it).

Candidate pairs come from a sweep along one axis with a radius per track (the gate, widened by how
far a lagging detection may still move), are gated on the exact distance (and optionally class,
Mahalanobis distance and size ratio), cost the distance (+ a size penalty) and are assigned with
:func:`refpts_env.fusion.association.assign`.
"""

from __future__ import annotations

import functools
from types import ModuleType
from typing import Literal

import numpy as np

from refpts_env.fusion.association import assign
from refpts_env.kernels import f64, kalman_kernels
from refpts_env.tracking.config import TrackerConfig
from refpts_env.tracking.kalman import mahalanobis2
from refpts_env.tracking.state import TrackState
from refpts_env.types import ObjectSet

_EMPTY = np.zeros(0, np.int64)
_ALL_PAIRS_MAX = 400  # up to this many track-detection pairs, test them all instead of sweeping
_PY_CHECK_MAX = 64  # up to this many pairs, the one-to-one test runs on Python sets
_SWEEP_PAD_M = 1e-6  # widens sweep windows past rounding (exact distances decide; windows must not miss)


def associate(
    s: TrackState,
    det: ObjectSet,
    hs: np.ndarray,
    hv: np.ndarray,
    age: np.ndarray,
    fwd: np.ndarray,
    dt: float,
    cfg: TrackerConfig,
    *,
    lagged: bool | None = None,
    hs_all: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Detections to predicted tracks, one-to-one: ``(track rows, detection rows)``, track rows ascending.

    Args:
        s: the tracks, predicted to the frame time; det: the detections.
        hs, hv: (N,) the detection's size / velocity is real.
        age: (N,) the detection's lag; fwd: (N, 2) its position brought to the frame time by its own
            velocity (rows with ``hv``; the others are compensated per pair by the track's velocity).
        dt: time since the previous frame.
        cfg: gates, costs and assignment method.
        lagged: whether any detection without a velocity has a nonzero ``age`` (computed when None).
        hs_all: ``hs`` is known to be all True (skips reading it).
    """
    nt, nd = len(s), len(det)
    if nt == 0 or nd == 0:
        return _EMPTY, _EMPTY
    # Per-track gate: wider for the second detection of a track born without a velocity.
    gate: np.ndarray | float = cfg.gate_m
    kernels = kalman_kernels()
    if cfg.unknown_vel_gate_mps > 0.0 and dt > 0.0 and kernels is not None:  # compiled, the same gates
        rows = np.empty(nt)
        wide = cfg.gate_m + cfg.unknown_vel_gate_mps * dt
        if kernels.young_gate(s.hits, s.born_vel, s.misses, float(cfg.gate_m), wide, rows):
            gate = rows
    elif cfg.unknown_vel_gate_mps > 0.0 and dt > 0.0:
        once = s.hits == 1
        if _any(once):
            young = once & ~s.born_vel & (s.misses == 0)
            if _any(young):  # the same sum as ``gate[young] += ...`` on a full array of gate_m
                gate = np.where(young, cfg.gate_m + cfg.unknown_vel_gate_mps * dt, cfg.gate_m)
    # Detections without velocity are compensated by the track's velocity: before compensation a
    # pair may be up to the track's speed times the largest such age farther apart.
    if lagged is None:
        lagged = _any(age[~hv])
    x = s.x
    if nt * nd <= _ALL_PAIRS_MAX and cfg.gate == "euclidean":
        return _associate_dense(s, det, hs, hv, age, fwd, gate, lagged, hs_all, cfg)
    gate = gate if isinstance(gate, np.ndarray) else np.full(nt, gate)
    reach = gate + np.hypot(x[:, 2], x[:, 3]) * age[~hv].max() if lagged else gate
    # Candidate pairs from a sweep: costs are only computed where the gate may pass.
    r, c = near_pairs(x[:, :2], fwd, reach)
    if lagged:
        diff = fwd[c] + np.where(hv[c, None], 0.0, x[r, 2:4] * age[c, None]) - x[r, :2]
    else:  # the compensation would add (signed) zeros only: no effect on distances or costs
        diff = fwd[c] - x[r, :2]
    dist = np.hypot(diff[:, 0], diff[:, 1])
    ok = dist < gate[r]
    if cfg.class_gating:
        ok &= s.cls[r] == det.cls[c]
    r, c, dist, diff = r[ok], c[ok], dist[ok], diff[ok]
    wide = dist >= cfg.gate_m  # only young tracks' wide gates let these through
    cost = dist
    if cfg.gate == "mahalanobis" and r.size:
        m2 = mahalanobis2(diff, s.p[r, :2, :2] + np.eye(2) * cfg.meas_pos_std**2)
        ok = m2 < cfg.gate_chi2
        r, c, cost, wide = r[ok], c[ok], np.sqrt(m2[ok]), wide[ok]
    both = s.has_size[r] & hs[c]
    if _any(both):
        dl = np.abs(np.log(np.maximum(s.size[r, :2], 1e-3)) - np.log(np.maximum(det.size[c, :2], 1e-3)))
        cost = np.where(both, cost + cfg.size_weight * ((dl[:, 0] + dl[:, 1]) * 0.5), cost)
        ok = ~both | (dl <= np.log(cfg.max_size_ratio)).all(axis=1)
        r, c, cost, wide = r[ok], c[ok], cost[ok], wide[ok]
    return _assign_stages(r, c, cost, wide, nt, nd, cfg)


def _associate_dense(
    s: TrackState,
    det: ObjectSet,
    hs: np.ndarray,
    hv: np.ndarray,
    age: np.ndarray,
    fwd: np.ndarray,
    gate: np.ndarray | float,
    lagged: bool,
    hs_all: bool,
    cfg: TrackerConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`associate` (euclidean gate) on the full track x detection matrix, for small frames.

    Every pair's distance, gates and cost are the same element-wise operations as on the pair
    list (tracks x detections, row-major, is the pair list's order), only broadcast instead of
    gathered; the size cost is computed only when the gated pairs are not already one-to-one
    (the assignment then takes them all and never reads a cost).
    """
    x = s.x
    kernels = kalman_kernels()
    if kernels is not None:  # the offsets compiled (the same sums), the distances in numpy
        dx, dy = np.empty((len(s), len(det))), np.empty((len(s), len(det)))
        kernels.pair_diff(x, fwd, hv, age, lagged, dx, dy)
        return _gate_dense_compiled(s, det, hs, np.hypot(dx, dy), gate, hs_all, cfg, kernels)
    if lagged:
        comp = np.where(hv[None, :, None], 0.0, x[:, None, 2:4] * age[None, :, None])
        diff = fwd[None, :, :] + comp - x[:, None, :2]
    else:  # the compensation would add (signed) zeros only: no effect on distances or costs
        diff = fwd[None, :, :] - x[:, None, :2]
    dist = np.hypot(diff[:, :, 0], diff[:, :, 1])
    ok = dist < (gate[:, None] if isinstance(gate, np.ndarray) else gate)
    if cfg.class_gating:
        ok &= s.cls[:, None] == det.cls[None, :]
    r, c = ok.nonzero()
    if r.size == 0:
        return _EMPTY, _EMPTY
    dist = dist[r, c]
    both = s.has_size[r] if hs_all else s.has_size[r] & hs[c]
    size_cost = None
    if _any(both):
        # log of the clamped sizes per row, then gathered: log is element-wise, so these are the
        # values the pair list's logs have (the arrays are contiguous, as they were there).
        dl = np.abs(np.log(np.maximum(s.size[:, :2], 1e-3))[r] - np.log(np.maximum(det.size[:, :2], 1e-3))[c])
        size_ok = (dl <= np.log(cfg.max_size_ratio)).all(axis=1)
        if not _all(both):
            size_ok |= ~both
        if not _all(size_ok):
            r, c, dist, both, dl = r[size_ok], c[size_ok], dist[size_ok], both[size_ok], dl[size_ok]
        size_cost = (both, dl)
    wide = dist >= cfg.gate_m  # only young tracks' wide gates let these through
    if not _any(wide) and _one_to_one(r, c, nd=len(det)):
        return r, c
    cost = dist
    if size_cost is not None:
        both, dl = size_cost
        cost = np.where(both, cost + cfg.size_weight * ((dl[:, 0] + dl[:, 1]) * 0.5), cost)
    return _assign_stages(r, c, cost, wide, len(s), len(det), cfg, row_major=True)  # (nonzero: row-major)


def _gate_dense_compiled(
    s: TrackState,
    det: ObjectSet,
    hs: np.ndarray,
    dist: np.ndarray,
    gate: np.ndarray | float,
    hs_all: bool,
    cfg: TrackerConfig,
    kernels: ModuleType,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_associate_dense` after the distances, with the gates, size costs and one-to-one test compiled
    (:func:`refpts_env.tracking._kernels.gate_dense`): the same pairs, costs and wide flags in the same order.
    The logs of the sizes stay in numpy."""
    nt, nd = dist.shape
    rows = isinstance(gate, np.ndarray)
    if hs_all:
        sized = _any(s.has_size)
    else:
        sized = _any(s.has_size) and _any(hs)
    log_t = np.log(np.maximum(s.size[:, :2], 1e-3)) if sized else _NO_LOG
    log_d = np.log(np.maximum(det.size[:, :2], 1e-3)) if sized else _NO_LOG
    pairs, cost, wide = np.empty((2, nt * nd), np.int64), np.empty(nt * nd), np.empty(nt * nd, bool)
    m, status = kernels.gate_dense(
        dist, f64(gate) if rows else _NO_GATE, rows, 0.0 if rows else float(gate), s.votes, det.cls, cfg.class_gating,
        s.has_size, hs, hs_all, log_t, log_d, _log_ratio(cfg.max_size_ratio), float(cfg.gate_m),
        float(cfg.size_weight), pairs, cost, wide,
    )  # fmt: skip
    if status == 0:
        return _EMPTY, _EMPTY
    r, c = pairs[0, :m], pairs[1, :m]
    if status == 1:  # one-to-one, none wide: every method takes them all
        return r, c
    return _assign_stages(r, c, cost[:m], wide[:m], nt, nd, cfg, row_major=True)


_NO_LOG = np.zeros((0, 2))
_NO_GATE = np.zeros(0)


@functools.cache
def _log_ratio(max_size_ratio: float) -> float:
    """``float(np.log(max_size_ratio))``, once per value."""
    return float(np.log(max_size_ratio))


def _assign_stages(
    r: np.ndarray,
    c: np.ndarray,
    cost: np.ndarray,
    wide: np.ndarray,
    nt: int,
    nd: int,
    cfg: TrackerConfig,
    row_major: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The gated pairs assigned: those within the normal gate first, then the wide gates' pairs (``row_major``:
    the pairs are sorted by track, then detection, as the dense gate forms them; so is every subset of them)."""
    if not _any(wide):
        return assign_pairs(r, c, cost, nt, nd, cfg.assignment, row_major)
    # Two stages: every track within the normal gate first, then young tracks' wide gates take
    # only what is left (a wide gate must never steal a detection that a nearby track explains).
    first = ~wide
    ti, di = assign_pairs(r[first], c[first], cost[first], nt, nd, cfg.assignment, row_major)
    free_t = np.ones(nt, bool)
    free_t[ti] = False
    free_d = np.ones(nd, bool)
    free_d[di] = False
    w = wide & free_t[r] & free_d[c]
    t2, d2 = assign_pairs(r[w], c[w], cost[w], nt, nd, cfg.assignment, row_major)
    if t2.size:
        ti, di = np.concatenate([ti, t2]), np.concatenate([di, d2])
        o = np.argsort(ti, kind="stable")
        ti, di = ti[o], di[o]
    return ti, di


def near_pairs(a_xy: np.ndarray, b_xy: np.ndarray, radius: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Candidate pairs ``(i, j)``, ``i`` ascending, among them every pair with ``|a_i - b_j| < radius_i``.

    Small problems take all pairs. Otherwise a sweep along the axis where ``b`` spreads most: each
    ``a_i`` takes the ``b`` within ``radius_i`` of it along that axis (a band holding the disc), found
    by binary search in ``b`` sorted on that coordinate. For a few hundred points this is several
    times cheaper than building KD-trees, and it handles a radius per row.
    """
    na, nb = len(a_xy), len(b_xy)
    if na * nb <= _ALL_PAIRS_MAX:
        return np.repeat(np.arange(na), nb), np.tile(np.arange(nb), na)
    span = b_xy.max(axis=0) - b_xy.min(axis=0)
    k = int(span[1] > span[0])
    key = b_xy[:, k]
    order = np.argsort(key)
    sk = key[order]
    ak = a_xy[:, k]
    pad = radius + _SWEEP_PAD_M
    lo = np.searchsorted(sk, ak - pad, "left")
    cnt = np.searchsorted(sk, ak + pad, "right") - lo
    i = np.repeat(np.arange(na), cnt)
    # Sorted position of each pair's b: its row's first position plus its rank within the row.
    j = order[np.arange(i.size) + np.repeat(lo - (np.cumsum(cnt) - cnt), cnt)]
    return i, j


def within(a_xy: np.ndarray, b_xy: np.ndarray, radius: float) -> np.ndarray:
    """Indices into ``b_xy`` of the points closer than ``radius`` to some point of ``a_xy``."""
    i, j = near_pairs(a_xy, b_xy, radius)
    d = b_xy[j] - a_xy[i]
    # The distance as a KD-tree computes it (root of the summed squares), so that ties at the
    # radius fall the same way as with ``radius_pairs``.
    return j[np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) < radius]


def assign_pairs(
    r: np.ndarray,
    c: np.ndarray,
    cost: np.ndarray,
    nt: int,
    nd: int,
    method: Literal["hungarian", "greedy"],
    row_major: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~refpts_env.fusion.association.assign` on gated pairs ``(r, c)`` with ``r`` ascending.

    When no track and no detection is in two pairs (the usual frame: objects farther apart than
    the gates), every method takes all pairs and the solver is skipped. ``row_major``: the distinct pairs
    are sorted by ``r``, then ``c`` already (their lexsort is the identity, so it is skipped).
    """
    if r.size == 0:
        return _EMPTY, _EMPTY
    if _one_to_one(r, c, nd):
        return r, c
    if row_major:
        return assign(r, c, cost, nt, nd, method)
    o = np.lexsort((c, r))  # row-major order, as the solver's tie-breaking between equal costs expects
    return assign(r[o], c[o], cost[o], nt, nd, method)


def _one_to_one(r: np.ndarray, c: np.ndarray, nd: int) -> bool:
    """No track (``r``, ascending) and no detection (``c``, in ``[0, nd)``) is in two pairs."""
    n = r.size
    if n <= 1:
        return True
    if n <= _PY_CHECK_MAX:  # a few pairs: Python sets cost less than numpy calls
        return len(set(r.tolist())) == n and len(set(c.tolist())) == n
    return _all(r[1:] > r[:-1]) and int(np.bincount(c, minlength=nd).max()) <= 1


def _any(a: np.ndarray) -> bool:
    """``a.any()``: count_nonzero skips the ufunc-reduction machinery (several times cheaper on small arrays)."""
    return np.count_nonzero(a) > 0


def _all(a: np.ndarray) -> bool:
    """``a.all()``, the same way as :func:`_any`."""
    return np.count_nonzero(a) == a.size
