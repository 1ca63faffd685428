"""The tracker exactly as it was before issue 13's speed work (state, Kalman, gating, Tracker).

A frozen copy, for the bit-identity tests of the optimized tracker (``test_tracker_equivalence``)
and the before/after figures of ``benchmarks/tracker.py``. Do not edit except to follow renames.
One deliberate exception: the Kalman filter (``cv_model``, ``predict``, ``update``) and the
Mahalanobis distance (``mahalanobis2``) are the library's, since their products stopped going through
BLAS and LAPACK (the same bits on every CPU); they are checked against numpy's ``matmul``,
``linalg.solve`` and ``linalg.inv`` in ``tests/test_tracker.py``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

from refpts_env.fusion.association import assign
from refpts_env.geometry import wrap_angle
from refpts_env.tracking.config import TrackerConfig
from refpts_env.tracking.kalman import cv_model, mahalanobis2, predict, update
from refpts_env.tracking.tracker import Tracks
from refpts_env.types import ObjectClass, ObjectSet

N_CLASSES = len(ObjectClass)


@dataclass(eq=False)
class TrackState:
    """All live tracks, one row each."""

    ids: np.ndarray
    x: np.ndarray  # (N, 4)
    p: np.ndarray  # (N, 4, 4)
    z: np.ndarray
    size: np.ndarray  # (N, 3)
    has_size: np.ndarray
    yaw: np.ndarray
    votes: np.ndarray  # (N, classes) association counts per class
    score_sum: np.ndarray
    hits: np.ndarray
    own_hits: np.ndarray  # hits by the ego's own sensor (not only via V2V)
    misses: np.ndarray
    born: np.ndarray
    born_vel: np.ndarray  # born with a supplied velocity
    last_t: np.ndarray
    gt_id: np.ndarray
    source: np.ndarray
    confirmed: np.ndarray

    @classmethod
    def empty(cls) -> TrackState:
        return cls(
            ids=np.zeros(0, np.int64),
            x=np.zeros((0, 4)),
            p=np.zeros((0, 4, 4)),
            z=np.zeros(0),
            size=np.zeros((0, 3)),
            has_size=np.zeros(0, bool),
            yaw=np.zeros(0),
            votes=np.zeros((0, N_CLASSES), np.int64),
            score_sum=np.zeros(0),
            hits=np.zeros(0, np.int64),
            own_hits=np.zeros(0, np.int64),
            misses=np.zeros(0, np.int64),
            born=np.zeros(0),
            born_vel=np.zeros(0, bool),
            last_t=np.zeros(0),
            gt_id=np.zeros(0, np.int64),
            source=np.zeros(0, np.int16),
            confirmed=np.zeros(0, bool),
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def select(self, idx: np.ndarray) -> TrackState:
        return TrackState(*[getattr(self, name)[idx] for name in _FIELDS])

    def extend(self, other: TrackState) -> TrackState:
        return TrackState(*[np.concatenate([getattr(self, name), getattr(other, name)]) for name in _FIELDS])

    @property
    def cls(self) -> np.ndarray:
        return np.argmax(self.votes, axis=1).astype(np.int16)  # ties -> lowest class code


_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(TrackState))


_EMPTY = np.zeros(0, np.int64)
_ALL_PAIRS_MAX = 400  # up to this many track-detection pairs, test them all instead of sweeping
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
) -> tuple[np.ndarray, np.ndarray]:
    """Detections to predicted tracks, one-to-one: ``(track rows, detection rows)``, track rows ascending.

    Args:
        s: the tracks, predicted to the frame time; det: the detections.
        hs, hv: (N,) the detection's size / velocity is real.
        age: (N,) the detection's lag; fwd: (N, 2) its position brought to the frame time by its own
            velocity (rows with ``hv``; the others are compensated per pair by the track's velocity).
        dt: time since the previous frame.
        cfg: gates, costs and assignment method.
    """
    nt, nd = len(s), len(det)
    if nt == 0 or nd == 0:
        return _EMPTY, _EMPTY
    # Per-track gate: wider for the second detection of a track born without a velocity.
    gate = np.full(nt, cfg.gate_m)
    if cfg.unknown_vel_gate_mps > 0.0 and dt > 0.0:
        young = ~s.born_vel & (s.hits == 1) & (s.misses == 0)
        gate[young] += cfg.unknown_vel_gate_mps * dt
    # Detections without velocity are compensated by the track's velocity: before compensation a
    # pair may be up to the track's speed times the largest such age farther apart.
    lagged = bool(age[~hv].any())
    reach = gate + np.hypot(s.x[:, 2], s.x[:, 3]) * age[~hv].max() if lagged else gate
    # Candidate pairs from a sweep: costs are only computed where the gate may pass.
    r, c = near_pairs(s.x[:, :2], fwd, reach)
    if lagged:
        diff = fwd[c] + np.where(hv[c, None], 0.0, s.x[r, 2:4] * age[c, None]) - s.x[r, :2]
    else:  # the compensation would add (signed) zeros only: no effect on distances or costs
        diff = fwd[c] - s.x[r, :2]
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
    if both.any():
        dl = np.abs(np.log(np.maximum(s.size[r, :2], 1e-3)) - np.log(np.maximum(det.size[c, :2], 1e-3)))
        cost = np.where(both, cost + cfg.size_weight * ((dl[:, 0] + dl[:, 1]) * 0.5), cost)
        ok = ~both | (dl <= np.log(cfg.max_size_ratio)).all(axis=1)
        r, c, cost, wide = r[ok], c[ok], cost[ok], wide[ok]
    if not wide.any():
        return assign_pairs(r, c, cost, nt, nd, cfg.assignment)
    # Two stages: every track within the normal gate first, then young tracks' wide gates take
    # only what is left (a wide gate must never steal a detection that a nearby track explains).
    first = ~wide
    ti, di = assign_pairs(r[first], c[first], cost[first], nt, nd, cfg.assignment)
    free_t = np.ones(nt, bool)
    free_t[ti] = False
    free_d = np.ones(nd, bool)
    free_d[di] = False
    w = wide & free_t[r] & free_d[c]
    t2, d2 = assign_pairs(r[w], c[w], cost[w], nt, nd, cfg.assignment)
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
    r: np.ndarray, c: np.ndarray, cost: np.ndarray, nt: int, nd: int, method: Literal["hungarian", "greedy"]
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~refpts_env.fusion.association.assign` on gated pairs ``(r, c)`` with ``r`` ascending.

    When no track and no detection is in two pairs (the usual frame: objects farther apart than
    the gates), every method takes all pairs and the solver is skipped.
    """
    if r.size == 0:
        return _EMPTY, _EMPTY
    if (r[1:] > r[:-1]).all() and np.bincount(c, minlength=nd).max() <= 1:
        return r, c
    o = np.lexsort((c, r))  # row-major order, as the solver's tie-breaking between equal costs expects
    return assign(r[o], c[o], cost[o], nt, nd, method)


class ReferenceTracker:
    """Constant-velocity Kalman multi-object tracker (one per ego).

    Args:
        cfg: tracker configuration.
    """

    def __init__(self, cfg: TrackerConfig | None = None) -> None:
        cfg = TrackerConfig() if cfg is None else cfg
        if not isinstance(cfg, TrackerConfig):
            raise TypeError(f"cfg must be a TrackerConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self._r2 = np.eye(2) * cfg.meas_pos_std**2
        self._r4 = np.diag([cfg.meas_pos_std**2] * 2 + [cfg.meas_vel_std**2] * 2)
        self._models: dict[float, tuple[np.ndarray, np.ndarray]] = {}  # cv_model per step length
        self.reset()

    def reset(self) -> None:
        """Drop all tracks and restart ids at 0."""
        self._s = TrackState.empty()
        self._next_id = 0
        self._t: float | None = None

    @property
    def num_tracks(self) -> int:
        """Live tracks (tentative and confirmed)."""
        return len(self._s)

    def update(
        self,
        objects_world: ObjectSet,
        has_vel: np.ndarray | bool,
        t: float,
        has_size: np.ndarray | bool = True,
        from_v2v: np.ndarray | bool = False,
    ) -> Tracks:
        """Advance to time ``t`` and associate this frame's detections.

        Args:
            objects_world: detections / fused points in the world frame (as the ego believes it).
            has_vel: (N,) or scalar, which rows carry a real velocity.
            t: frame time, seconds; must not decrease.
            has_size: (N,) or scalar, which rows carry a real size (else class defaults: no size cost).
            from_v2v: (N,) or scalar, which rows exist only thanks to received points (the fusion's
                ``from_v2v``); a track none of whose hits came from the ego's own sensor is hidden
                while tentative when ``report_v2v_tentative`` is off.

        Returns:
            The reported tracks after the update.

        Raises:
            ValueError: on time going backwards, mismatched flag shapes or non-finite detections.
        """
        cfg = self.cfg
        det = objects_world
        t = float(t)
        hv, hs, fv = self._checked(det, t, has_vel, has_size, from_v2v)
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        s = self._s
        if len(s) and dt > 0:
            s.x, s.p = predict(s.x, s.p, *self._model(dt))
        age = np.maximum(det.age, 0.0) if cfg.compensate_age else np.zeros(len(det))
        # Detections with their own velocity are brought to time t here; the others per pair.
        fwd = det.pos[:, :2] + np.where(hv[:, None], det.vel * age[:, None], 0.0)
        ti, di = associate(s, det, hs, hv, age, fwd, dt, cfg)
        if ti.size:
            self._update_matched(s, det, ti, di, fwd, hv, hs, fv, age, t)
        s.misses += 1
        s.misses[ti] = 0
        keep = s.misses <= np.where(s.confirmed, cfg.max_misses, cfg.max_misses_tentative)
        if not keep.all():
            s = s.select(keep)
        s = self._births(s, det, ti, di, fwd, hv, hs, fv, t)
        s.confirmed |= s.hits >= cfg.n_confirm
        self._s = s
        return self._report(t)

    # ------------------------------------------------------------------ internals
    def _checked(
        self,
        det: ObjectSet,
        t: float,
        has_vel: np.ndarray | bool,
        has_size: np.ndarray | bool,
        from_v2v: np.ndarray | bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Validate one frame's input (before anything changes); the three per-row flags."""
        if not isinstance(det, ObjectSet):
            raise TypeError(f"objects_world must be an ObjectSet, got {type(det).__name__}")
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        if self._t is not None and t < self._t:
            raise ValueError(f"time went backwards: t={t} < previous {self._t}")
        n = len(det)
        hv = _flag(has_vel, n, "has_vel")
        hs = _flag(has_size, n, "has_size")
        fv = _flag(from_v2v, n, "from_v2v")
        if not all(np.isfinite(a).all() for a in (det.pos, det.vel, det.size, det.score, det.yaw)):
            finite = np.all(np.isfinite(det.pos), axis=1) & np.all(np.isfinite(det.vel), axis=1)
            finite &= np.all(np.isfinite(det.size), axis=1) & np.isfinite(det.score) & np.isfinite(det.yaw)
            raise ValueError(f"objects_world has {int((~finite).sum())} rows with non-finite values")
        if n and (det.cls.min() < 0 or det.cls.max() >= N_CLASSES):
            raise ValueError(f"objects_world.cls must be in [0, {N_CLASSES - 1}]")
        return hv, hs, fv

    def _model(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``cv_model(dt)``, cached per step length."""
        model = self._models.get(dt)
        if model is None:
            if len(self._models) >= 16:  # frames come at a few fixed rates; bound the cache anyway
                self._models.clear()
            model = self._models[dt] = cv_model(dt, self.cfg.accel_std)
        return model

    def _update_matched(
        self,
        s: TrackState,
        det: ObjectSet,
        ti: np.ndarray,
        di: np.ndarray,
        fwd: np.ndarray,
        hv: np.ndarray,
        hs: np.ndarray,
        fv: np.ndarray,
        age: np.ndarray,
        t: float,
    ) -> None:
        """Kalman update and bookkeeping of tracks ``ti`` with their detections ``di`` (in place)."""
        cfg = self.cfg
        zxy = fwd[di] + np.where(hv[di, None], 0.0, s.x[ti, 2:4] * age[di, None])
        # Rows with a supplied velocity update position and velocity, the others position only.
        use_v = hv[di] & cfg.use_det_velocity
        n_v = int(use_v.sum())
        groups = [(~use_v, False), (use_v, True)] if 0 < n_v < ti.size else [(None, n_v > 0)]
        for mask, with_vel in groups:
            tt, dd, zz = (ti, di, zxy) if mask is None else (ti[mask], di[mask], zxy[mask])
            if with_vel:
                z4 = np.empty((zz.shape[0], 4))  # np.column_stack without its Python overhead
                z4[:, :2], z4[:, 2:] = zz, det.vel[dd]
                s.x[tt], s.p[tt] = update(s.x[tt], s.p[tt], z4, self._r4)
            else:
                s.x[tt], s.p[tt] = update(s.x[tt], s.p[tt], zz, self._r2)
        s.z[ti] = det.pos[di, 2]
        real = hs[di]
        had = s.has_size[ti]
        size_t, size_d = s.size[ti], det.size[di]
        a = np.where(had, cfg.size_alpha, 1.0)[:, None]
        blend = a * size_d + (1 - a) * size_t
        if real.all():
            s.size[ti] = blend
            s.has_size[ti] = True
        else:
            # A track without a real size follows the (default) size until a real one arrives.
            s.size[ti] = np.where(real[:, None], blend, np.where(had[:, None], size_t, size_d))
            s.has_size[ti] = had | real
        s.yaw[ti] = det.yaw[di]
        s.votes[ti, det.cls[di]] += 1
        s.score_sum[ti] += det.score[di]
        s.hits[ti] += 1
        s.own_hits[ti] += ~fv[di]
        s.last_t[ti] = t
        s.gt_id[ti] = det.gt_id[di]
        s.source[ti] = det.source[di]

    def _births(
        self,
        s: TrackState,
        det: ObjectSet,
        ti: np.ndarray,
        di: np.ndarray,
        fwd: np.ndarray,
        hv: np.ndarray,
        hs: np.ndarray,
        fv: np.ndarray,
        t: float,
    ) -> TrackState:
        """``s`` with a new track for every unmatched detection that may start one."""
        cfg = self.cfg
        new = np.ones(len(det), bool)
        new[di] = False
        new &= det.score >= cfg.birth_min_score
        if cfg.birth_exclusion_m > 0.0 and ti.size and (new & fv).any():
            # V2V-only leftovers next to a track updated this frame are duplicates of its object (the
            # ego's own detector reports each object once, so its own leftovers are always new).
            # (Tracks hit this frame are exactly those with no misses now.)
            cand = np.flatnonzero(new & fv)
            new[cand[within(s.x[s.misses == 0, :2], fwd[cand], cfg.birth_exclusion_m)]] = False
        if not new.any():
            return s
        idx = np.flatnonzero(new)
        return s.extend(self._birth(det, idx, fwd[idx], hv[idx], hs[idx], fv[idx], t))

    def _birth(
        self, det: ObjectSet, idx: np.ndarray, xy: np.ndarray, hv: np.ndarray, hs: np.ndarray, fv: np.ndarray, t: float
    ) -> TrackState:
        """New tracks from rows ``idx`` of ``det`` at positions ``xy``; ``hv``, ``hs``, ``fv``: those rows' flags."""
        cfg = self.cfg
        n = idx.size
        vel = np.where(hv[:, None], det.vel[idx], 0.0)
        p = np.zeros((n, 4, 4))
        p[:, 0, 0] = p[:, 1, 1] = cfg.meas_pos_std**2
        p[:, 2, 2] = p[:, 3, 3] = np.where(hv, cfg.init_vel_std_known, cfg.init_vel_std) ** 2
        votes = np.zeros((n, N_CLASSES), np.int64)
        votes[np.arange(n), det.cls[idx]] = 1
        ids = self._next_id + np.arange(n, dtype=np.int64)
        self._next_id += n
        x = np.empty((n, 4))
        x[:, :2], x[:, 2:] = xy, vel
        return TrackState(
            ids=ids,
            x=x,
            p=p,
            z=det.pos[idx, 2],
            size=det.size[idx],
            has_size=hs,
            yaw=det.yaw[idx],
            votes=votes,
            score_sum=det.score[idx],
            hits=np.ones(n, np.int64),
            own_hits=(~fv).astype(np.int64),
            misses=np.zeros(n, np.int64),
            born=np.full(n, t),
            born_vel=hv,
            last_t=np.full(n, t),
            gt_id=det.gt_id[idx],
            source=det.source[idx],
            confirmed=np.zeros(n, bool),
        )

    def _report(self, t: float) -> Tracks:
        cfg = self.cfg
        s = self._s
        show = None  # all
        if cfg.report == "confirmed":
            show = s.confirmed
        elif not cfg.report_v2v_tentative:
            show = s.confirmed | (s.own_hits > 0)
        if not cfg.report_coasting:
            show = s.misses == 0 if show is None else show & (s.misses == 0)
        if show is not None and not show.all():
            s = s.select(show)
        # Every array handed out is a fresh one: the state is updated in place next frame.
        vel = s.x[:, 2:4].copy()
        pos = np.empty((len(s), 3))
        pos[:, :2], pos[:, 2] = s.x[:, :2], s.z
        speed = np.hypot(vel[:, 0], vel[:, 1])
        yaw = np.where(speed > cfg.yaw_min_speed, np.arctan2(vel[:, 1], vel[:, 0]), s.yaw)
        score = s.score_sum / np.maximum(s.hits, 1)
        score = score * cfg.coast_score_decay ** s.misses.astype(np.float64)
        score = np.where(s.confirmed, score, score * cfg.tentative_score_scale)
        if cfg.v2v_tentative_score_scale != 1.0:
            # Few uncorroborated received points rank below the ego's own first sightings.
            weak = (s.own_hits == 0) & (s.hits < cfg.v2v_min_hits)
            score = np.where(weak, score * cfg.v2v_tentative_score_scale, score)
        objects = ObjectSet.from_canonical(  # all arrays built here with ObjectSet's shapes and dtypes
            {
                "pos": pos,
                "vel": vel,
                "size": s.size.copy(),
                "yaw": wrap_angle(yaw),
                "score": np.clip(score, 0.0, 1.0),
                "cls": s.cls,
                "query": None,
                "gt_id": s.gt_id.copy(),
                "source": s.source.copy(),
                "age": t - s.last_t,
            }
        )
        return Tracks(
            ids=s.ids.copy(),
            objects=objects,
            confirmed=s.confirmed.copy(),
            age_s=t - s.born,
            hits=s.hits.copy(),
            misses=s.misses.copy(),
        )


def _flag(v: np.ndarray | bool, n: int, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=bool)
    if a.ndim == 0:
        return np.full(n, bool(a))
    if a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or shape ({n},), got {a.shape}")
    return a
