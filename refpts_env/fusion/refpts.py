"""RefPtsFusion: cross-agent fusion of reference points (the paper's Sections 3.2-3.5).

One :class:`RefPtsFusion` per ego. Each frame :meth:`RefPtsFusion.fuse` takes the ego's own
detections (ego frame), its believed pose, and the reference points received from any number of
senders, and returns one fused point set in the ego frame:

1. validation and plausibility: invalid rows, stale messages, points beyond a sender's sensing
   range (a) and physically impossible motion (b) are dropped and counted;
2. alignment (Eqs. 1, 4, 5) with the relative transform of the two *believed* poses, delay
   compensation by velocity x age when velocity is used;
3. association (Eq. 2) of every sender's points to the ego's, one-to-one per sender, all senders
   solved in one sparse assignment; cost = distance (+ size penalty for the size variants);
   matched pairs keep the ego point as canonical, their scores combine per ``score_merge``;
4. sender points left over are clustered across senders (each sender joins an existing candidate
   one-to-one or opens a new one), so several senders seeing one object yield ONE candidate;
5. candidates are added only inside the ego's visible region, and, if check (c) is on, not where
   the ego has a clear view and saw nothing (unless enough senders corroborate);
6. selective top-K query fusion (Eqs. 6-8) for matched pairs carrying queries.

Fusion never reads ``gt_id``; it only carries it through (ego row's for matched, the
representative sender row's for added) so that metrics can attribute rows.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from math import isfinite

import numpy as np

from refpts_env.comm.message import Fields, RefPtsMessage
from refpts_env.fusion.align import N_CLASSES, VisibleRegion, default_size
from refpts_env.fusion.association import assign, radius_pairs_diff, radius_pairs_xy
from refpts_env.fusion.config import FusionConfig
from refpts_env.fusion.nms import nms_bev
from refpts_env.fusion.plausibility import SenderReport, motion_violation, norm_exceeds, range_violation
from refpts_env.fusion.query import fuse_queries, present_queries
from refpts_env.geometry import rot2, wrap_angle
from refpts_env.types import ObjectSet, Pose

ClearView = Callable[[np.ndarray], np.ndarray]

_MOVING = 0.5  # m/s; below this a velocity says nothing about heading


@dataclass(frozen=True, eq=False)
class ReceivedRefPts:
    """Reference points received from one sender (one decoded message or packet).

    Attributes:
        sender: the sender's agent index.
        sender_pose: the sender's pose as the sender believed it (message header).
        measured_at: simulation time the points were measured, seconds.
        fields: which optional fields the sender actually sent.
        objects: points in the sender's local frame; fields not sent are zero.
    """

    sender: int
    sender_pose: Pose
    measured_at: float
    fields: Fields
    objects: ObjectSet

    @classmethod
    def from_message(cls, msg: RefPtsMessage) -> ReceivedRefPts:
        """Wrap a decoded :class:`RefPtsMessage`."""
        return cls(msg.sender_id, msg.sender_pose, msg.timestamp, Fields(msg.fields), msg.objects)


@dataclass
class FusionStats:
    """Per-frame counts. Rejections count sender points; ``n_added`` counts added candidates."""

    n_own: int = 0
    n_received: int = 0
    n_matched: int = 0
    n_merged: int = 0
    n_added: int = 0
    n_suppressed: int = 0
    n_rejected_outside: int = 0
    n_rejected_self: int = 0
    n_rejected_invalid: int = 0
    n_rejected_stale: int = 0
    n_rejected_range: int = 0
    n_rejected_motion: int = 0
    n_rejected_los: int = 0
    n_queries_fused: int = 0

    @property
    def n_rejected_plausibility(self) -> int:
        """Points rejected by plausibility checks (a) + (b) + (c)."""
        return self.n_rejected_range + self.n_rejected_motion + self.n_rejected_los

    def as_dict(self) -> dict[str, int]:
        """All counts (including ``n_rejected_plausibility``) as a plain dict, e.g. for ``infos``."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["n_rejected_plausibility"] = self.n_rejected_plausibility
        return d

    def __iter__(self) -> Iterator[tuple[str, int]]:
        """``dict(stats)`` works: iterates ``(name, count)`` pairs."""
        return iter(self.as_dict().items())


@dataclass(frozen=True, eq=False)
class FusionResult:
    """The fused reference points of one ego and frame.

    Attributes:
        objects: fused points in the ego frame; ``source`` is the ego's index for rows its own sensor
            saw (kept or matched) and the sender's for rows only known via V2V.
        has_vel: (N,) the row's velocity is a real estimate (else zero / unknown).
        has_size: (N,) the row's size is a real estimate (else a class default).
        from_v2v: (N,) the row exists only thanks to received points.
        support: (N,) number of distinct agents whose points back the row.
        stats: counts for this frame.
    """

    objects: ObjectSet
    has_vel: np.ndarray
    has_size: np.ndarray
    from_v2v: np.ndarray
    support: np.ndarray
    stats: FusionStats = field(default_factory=FusionStats)


@dataclass(frozen=True, eq=False)
class _Senders:
    """All senders' valid, plausible points for this frame, aligned to the ego frame.

    Attributes:
        obj: the points of every sender that has any left, in sender order (no queries).
        group: (M,) each point's sender, numbered 0..G-1 among those senders.
        sizes: (G,) points per sender.
        has_vel: (G,) the sender's velocities are used.
        has_size: (G,) the sender's sizes are used.
        queries: per sender, its points' queries if it sent any, else None.
    """

    obj: ObjectSet
    group: np.ndarray
    sizes: list[int]
    has_vel: np.ndarray
    has_size: np.ndarray
    queries: list[np.ndarray | None]


def _finite_rows(o: ObjectSet) -> np.ndarray:
    ok = np.all(np.isfinite(o.pos), axis=1) & np.all(np.isfinite(o.vel), axis=1) & np.all(np.isfinite(o.size), axis=1)
    ok &= np.isfinite(o.yaw) & np.isfinite(o.score) & (o.score >= 0.0) & (o.score <= 1.0)
    return ok & (o.cls >= 0) & (o.cls < N_CLASSES)


def _valid_rows(o: ObjectSet) -> np.ndarray | None:
    """(N,) bool: rows with finite values, a score in [0, 1] and a known class; None when all are.

    Nearly every set is entirely valid, which whole-array reductions establish far faster than the
    row-wise test: a finite sum means every term is finite (inf and nan propagate; an overflow to inf
    merely sends a valid set to the row-wise test), and a nan score fails the min/max comparison.
    """
    if len(o) == 0:
        return None
    if (
        np.isfinite(o.pos.sum() + o.vel.sum() + o.size.sum() + o.yaw.sum())
        and o.score.min() >= 0.0
        and o.score.max() <= 1.0
        and o.cls.min() >= 0
        and o.cls.max() < N_CLASSES
    ):
        return None
    return _finite_rows(o)


def _log_size(size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Log length and log width (floored at 1 mm): the terms of the size penalty."""
    return np.log(np.maximum(size[:, 0], 1e-3)), np.log(np.maximum(size[:, 1], 1e-3))


def _size_pen(
    la0: np.ndarray, la1: np.ndarray, lb0: np.ndarray, lb1: np.ndarray, weight: float, log_ratio: float
) -> tuple[np.ndarray, np.ndarray]:
    """Penalty ``weight * mean |log ratio|`` of length and width, and which pairs are plausible.

    Takes :func:`_log_size` terms of the paired rows and ``np.log(max_size_ratio)``. ``(d0 + d1) / 2``
    is exactly what ``mean(axis=1)`` computes over two columns.
    """
    d0 = np.abs(la0 - lb0)
    d1 = np.abs(la1 - lb1)
    return weight * ((d0 + d1) / 2.0), (d0 <= log_ratio) & (d1 <= log_ratio)


def _concat(sets: Sequence[ObjectSet]) -> ObjectSet:
    """Concatenation of valid sets, without queries."""
    if len(sets) == 1:
        return sets[0].updated(query=None)
    kw: dict[str, np.ndarray | None] = {n: np.concatenate([getattr(s, n) for s in sets]) for n in _NO_QUERY}
    kw["query"] = None
    return ObjectSet.from_canonical(kw)


def _xyz(xy: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``np.column_stack([xy, z])`` without its Python overhead."""
    out = np.empty((z.size, 3))
    out[:, :2] = xy
    out[:, 2] = z
    return out


def _row_sums(idx: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """(n, K) sums of the rows of ``values`` (P, K) per ``idx`` (P,): ``np.add.at`` on zeros, faster.

    ``bincount`` adds in the same (index) order starting from zero, so the sums are bit-identical.
    """
    out = np.zeros((n, values.shape[1]))
    if idx.size:  # (bincount of nothing would be int64)
        for k in range(values.shape[1]):
            out[:, k] = np.bincount(idx, weights=values[:, k], minlength=n)
    return out


def _masked_means(
    labels: np.ndarray, values: np.ndarray, mask: np.ndarray, n: int, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per-label means of the rows of ``values`` flagged by ``mask``, and which labels have any.

    ``counts`` is ``bincount(labels)``, reused when every row is flagged; labels without a flagged
    row get zeros.
    """
    if mask.all():
        cnt, out = counts, _row_sums(labels, values, n)
    else:
        cnt, out = np.bincount(labels[mask], minlength=n), _row_sums(labels[mask], values[mask], n)
    has = cnt > 0
    if has.all():
        out /= cnt[:, None]
    else:
        out[has] /= cnt[has, None]
    return out, has


_EMPTY = np.zeros(0, np.int64)
_NO_QUERY: tuple[str, ...] = tuple(f.name for f in fields(ObjectSet) if f.name != "query")


class RefPtsFusion:
    """Stateful fusion for one ego (state: each sender's previous report, for check b).

    Args:
        cfg: fusion configuration.
        ego_index: the ego's agent index (written to ``source`` of rows its own sensor saw).
    """

    def __init__(self, cfg: FusionConfig, ego_index: int) -> None:
        if not isinstance(cfg, FusionConfig):
            raise TypeError(f"cfg must be a FusionConfig, got {type(cfg).__name__}")
        if isinstance(ego_index, bool) or not isinstance(ego_index, (int, np.integer)) or ego_index < 0:
            raise ValueError(f"ego_index must be a non-negative integer, got {ego_index!r}")
        self.cfg = cfg
        self.ego_index = int(ego_index)
        self._history: dict[int, SenderReport] = {}
        self._last_pose: tuple[float, Pose] | None = None
        self._ego_vel = np.zeros(2)

    def reset(self) -> None:
        """Forget all per-sender history and the ego's previous pose (call at episode reset)."""
        self._history.clear()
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
        n_own = len(own)
        ok_own = _valid_rows(own)
        if ok_own is not None and not ok_own.all():
            n_bad = n_own - int(np.count_nonzero(ok_own))
            raise ValueError(f"own detections have {n_bad} invalid rows (non-finite, score or class)")
        if own_has_vel is None:
            own_has_vel = self.cfg.ego_velocity
        if isinstance(own_has_vel, (bool, np.bool_)):
            own_vel = np.full(n_own, bool(own_has_vel))
        else:
            own_vel = np.broadcast_to(np.asarray(own_has_vel, dtype=bool), (n_own,)).copy()
        if self.cfg.compensate_delay and own_vel.any() and (own.age[own_vel] > 0.0).any():
            # Own detections lag by the sensor latency: bring those with a velocity to the present.
            lag = np.where(own_vel, np.maximum(own.age, 0.0), 0.0)
            xy = own.pos[:, :2] + own.vel * lag[:, None]
            own = own.updated(pos=np.column_stack([xy, own.pos[:, 2]]), age=own.age - lag)
        stats = FusionStats(n_own=n_own)
        self._track_ego(ego_pose, float(now))
        senders = self._prepare(received, ego_pose, float(now), stats)
        own = own.updated(source=np.full(n_own, self.ego_index, np.int16))
        if self.cfg.method == "none" or senders is None:
            return FusionResult(
                own, own_vel, np.ones(n_own, bool), np.zeros(n_own, bool), np.ones(n_own, np.int64), stats
            )
        if self.cfg.method == "late":
            return self._late(own, own_vel, senders, stats)
        return self._refpts(own, own_vel, senders, visible, clear_view, stats)

    # ------------------------------------------------------------- internals
    def _prepare(
        self, received: Sequence[ReceivedRefPts], ego_pose: Pose, now: float, st: FusionStats
    ) -> _Senders | None:
        """Steps 1-2: every sender's valid, plausible points, aligned to the ego frame (None: none left).

        Messages are screened one by one (header, staleness, packets); their points are then checked
        and aligned all together, with the arithmetic of :func:`range_violation`,
        :func:`sender_report` and :func:`align_to_ego` row by row (only the rotations are per sender).
        """
        cfg, pc = self.cfg, self.cfg.plausibility
        by_sender: dict[int, list[ReceivedRefPts]] = {}
        for r in received:
            if not isinstance(r, ReceivedRefPts) or not isinstance(r.objects, ObjectSet):
                raise TypeError(f"received entries must be ReceivedRefPts, got {type(r).__name__}")
            if int(r.sender) == self.ego_index:
                raise ValueError(f"received points from sender {r.sender}, which is the ego itself")
            st.n_received += len(r.objects)
            p = r.sender_pose
            pose_ok = isfinite(p.x) and isfinite(p.y) and isfinite(p.yaw) and isfinite(p.z)
            if not (pose_ok and isfinite(r.measured_at) and r.measured_at <= now + 1e-9):
                st.n_rejected_invalid += len(r.objects)
                continue
            if now - r.measured_at > cfg.max_age_s:
                st.n_rejected_stale += len(r.objects)
                continue
            by_sender.setdefault(int(r.sender), []).append(r)
        if not by_sender:
            return None
        # One message per sender: its newest packets that agree on fields and pose.
        senders = sorted(by_sender)
        msgs: list[tuple[float, Fields, Pose, ObjectSet]] = []
        for sender in senders:
            entries = by_sender[sender]
            if len(entries) == 1:  # the usual case: one message, one packet
                e = entries[0]
                msgs.append((e.measured_at, Fields(e.fields), e.sender_pose, e.objects))
                continue
            newest = max(e.measured_at for e in entries)
            parts = [e for e in entries if e.measured_at == newest]
            st.n_rejected_stale += sum(len(e.objects) for e in entries if e.measured_at != newest)
            # Packets of one message: fields and pose must agree, else treat them as the first packet's.
            fields_ = Fields(parts[0].fields)
            pose = parts[0].sender_pose
            key = (pose.x, pose.y, pose.yaw, pose.z)
            consistent = [
                p
                for p in parts
                if Fields(p.fields) == fields_
                and (p.sender_pose.x, p.sender_pose.y, p.sender_pose.yaw, p.sender_pose.z) == key
            ]
            st.n_rejected_invalid += sum(len(p.objects) for p in parts if p not in consistent)
            obj = consistent[0].objects if len(consistent) == 1 else ObjectSet.concat([p.objects for p in consistent])
            msgs.append((newest, fields_, pose, obj))

        # All senders' points are checked together (row-wise arithmetic as per sender, far fewer calls).
        n_per = [len(m[3]) for m in msgs]
        pts = _concat([m[3] for m in msgs])
        sid = np.arange(len(msgs)).repeat(n_per)  # message (sender) of each row, non-decreasing
        orig = None  # row of ``pts`` that each kept row came from (None: all rows kept)
        ok = _valid_rows(pts)  # None: all valid
        if ok is not None:
            st.n_rejected_invalid += len(pts) - int(np.count_nonzero(ok))
        if pc.check_range:
            bad = range_violation(pts, pc)
            if ok is not None:
                bad &= ok
            n_bad = int(np.count_nonzero(bad))
            if n_bad:
                st.n_rejected_range += n_bad
                ok = ~bad if ok is None else ok & ~bad
        if ok is not None and not ok.all():
            orig = ok.nonzero()[0]
            pts, sid = pts.take(orig), sid[orig]
        has_vel = np.array([bool(m[1] & Fields.VEL) for m in msgs])
        if pc.check_motion:
            bad = self._motion(pts, sid, has_vel, senders, msgs, cfg)
            n_bad = int(np.count_nonzero(bad))
            if n_bad:
                st.n_rejected_motion += n_bad
                keep = (~bad).nonzero()[0]
                pts, sid = pts.take(keep), sid[keep]
                orig = keep if orig is None else orig[keep]
        if len(pts) == 0:
            return None

        # --- alignment (Eqs. 1, 4, 5): the rotations per sender, everything else row-wise.
        use_vel = has_vel & cfg.uses_velocity
        use_size = np.array([bool(m[1] & Fields.SIZE) for m in msgs]) & cfg.uses_size
        counts = np.bincount(sid, minlength=len(msgs))
        ends = counts.cumsum()
        n = len(pts)
        xy = np.empty((n, 2))
        vel = np.zeros((n, 2))
        dyaw = np.zeros(len(msgs))
        to_ego = rot2(-ego_pose.yaw)  # geometry.relative_transform, its ego half computed once
        for k in counts.nonzero()[0].tolist():
            a, b = int(ends[k] - counts[k]), int(ends[k])
            sp = msgs[k][2]
            d = sp.yaw - ego_pose.yaw
            rot = rot2(d)
            t = to_ego @ np.array([sp.x - ego_pose.x, sp.y - ego_pose.y])
            dyaw[k] = float(d)
            np.matmul(pts.pos[a:b, :2], rot.T, out=xy[a:b])  # p_E = R p_S + t (Eq. 1)
            xy[a:b] += t
            if use_vel[k]:
                np.matmul(pts.vel[a:b], rot.T, out=vel[a:b])  # v_E = R v_S (Eq. 4)
        lag = np.array([now - m[0] for m in msgs])[sid]
        age = lag + np.maximum(pts.age, 0.0)
        if cfg.compensate_delay and use_vel.any():
            # Propagated to the present by velocity x age: no lag left.
            if use_vel.all():
                xy += vel * age[:, None]
                age = np.zeros(n)
            else:
                moved = use_vel[sid]
                xy = np.where(moved[:, None], xy + vel * age[:, None], xy)
                age = np.where(moved, 0.0, age)
        z = pts.pos[:, 2] + np.array([m[2].z - ego_pose.z for m in msgs])[sid]
        if use_size.all():
            size = pts.size if pts.size is not msgs[0][3].size else pts.size.copy()  # never the caller's array
            yaw = wrap_angle(pts.yaw + dyaw[sid])
        elif not use_size.any():
            size = default_size(pts.cls)
            yaw = np.zeros(n)
        else:
            sized = use_size[sid]
            size = np.where(sized[:, None], pts.size, default_size(pts.cls))
            yaw = np.where(sized, wrap_angle(pts.yaw + dyaw[sid]), 0.0)
        aligned = pts.updated(
            pos=_xyz(xy, z),
            vel=vel,
            size=size,
            yaw=yaw,
            age=age,
            source=np.array(senders, np.int16)[sid],
        )
        if cfg.self_filter:
            me = self._is_self(aligned, ego_pose)
            n_me = int(np.count_nonzero(me))
            if n_me:
                st.n_rejected_self += n_me
                keep = (~me).nonzero()[0]
                aligned, sid = aligned.take(keep), sid[keep]
                orig = keep if orig is None else orig[keep]
                if len(aligned) == 0:
                    return None
                counts = np.bincount(sid, minlength=len(msgs))
                ends = counts.cumsum()

        # Senders left with no points drop out; the others are numbered 0..G-1 in sender order.
        present = counts.nonzero()[0]
        queries: list[np.ndarray | None] = []
        for k in present.tolist():
            q = msgs[k][3].query
            if q is not None and msgs[k][1] & Fields.QUERY:
                a, b = int(ends[k] - counts[k]), int(ends[k])
                rows = np.arange(a, b) if orig is None else orig[a:b]
                q = q.take(rows - sum(n_per[:k]), axis=0)  # the sender's own row numbers
            queries.append(q if msgs[k][1] & Fields.QUERY else None)
        group = sid if present.size == len(msgs) else ((counts > 0).cumsum() - 1)[sid]
        return _Senders(aligned, group, counts[present].tolist(), use_vel[present], use_size[present], queries)

    def _motion(
        self,
        pts: ObjectSet,
        sid: np.ndarray,
        has_vel: np.ndarray,
        senders: list[int],
        msgs: list[tuple[float, Fields, Pose, ObjectSet]],
        cfg: FusionConfig,
    ) -> np.ndarray:
        """(N,) bool: check (b) for every sender's points; remembers each sender's report.

        The world-frame report (:func:`sender_report`, row-wise) and the speed test are computed for
        all senders at once; only senders with a usable previous report need :func:`motion_violation`.
        """
        pc = cfg.plausibility
        yaw = np.array([m[2].yaw for m in msgs])
        c, s = np.cos(yaw)[sid], np.sin(yaw)[sid]
        x, y = pts.pos[:, 0], pts.pos[:, 1]
        n = len(pts)
        wxy = np.empty((n, 2))  # local_to_world_xy, row-wise
        wxy[:, 0] = np.array([m[2].x for m in msgs])[sid] + c * x - s * y
        wxy[:, 1] = np.array([m[2].y for m in msgs])[sid] + s * x + c * y
        vx, vy = pts.vel[:, 0], pts.vel[:, 1]
        wv = np.empty((n, 2))  # rotate_xy, row-wise
        wv[:, 0] = c * vx - s * vy
        wv[:, 1] = s * vx + c * vy
        with_vel = has_vel[sid]
        bad = with_vel & norm_exceeds(wv[:, 0], wv[:, 1], pc.v_max)
        counts = np.bincount(sid, minlength=len(msgs))
        ends = counts.cumsum()
        for k, sender in enumerate(senders):
            a, b = int(ends[k] - counts[k]), int(ends[k])
            measured_at, _, pose, _ = msgs[k]
            report = SenderReport(
                float(measured_at), wxy[a:b], wv[a:b] if has_vel[k] else None, (float(pose.x), float(pose.y))
            )
            prev = self._history.get(sender)
            if prev is None or measured_at > prev.measured_at:
                if prev is not None:
                    bad[a:b] = motion_violation(report, prev, pc, cfg.assignment)
                self._history[sender] = report
            # else: a repeat of what was already checked; the speed test above is all that applies.
        return bad

    def _is_self(self, pts: ObjectSet, ego_pose: Pose) -> np.ndarray:
        """(N,) bool: ego-frame points inside the ego's own box where the ego was ``age`` ago."""
        c, s = np.cos(ego_pose.yaw), np.sin(ego_pose.yaw)
        v_local = np.array([c * self._ego_vel[0] + s * self._ego_vel[1], -s * self._ego_vel[0] + c * self._ego_vel[1]])
        back = -np.maximum(pts.age, 0.0)[:, None] * v_local
        d = pts.pos[:, :2] - back
        hl, hw = self.cfg.self_box_m
        return (np.abs(d[:, 0]) < hl) & (np.abs(d[:, 1]) < hw)

    def _late(self, own: ObjectSet, own_vel: np.ndarray, senders: _Senders, st: FusionStats) -> FusionResult:
        cfg = self.cfg
        n_own = len(own)
        allb = _concat([own, senders.obj])
        has_vel = np.concatenate([own_vel, senders.has_vel[senders.group]])
        has_size = np.concatenate([np.ones(n_own, bool), senders.has_size[senders.group]])
        keep, suppressor = nms_bev(
            allb.pos[:, :2],
            allb.yaw,
            allb.size,
            allb.score,
            criterion=cfg.late_nms,
            iou_threshold=cfg.late_iou_threshold,
            center_threshold_m=cfg.late_center_threshold_m,
        )
        # A kept sender box that suppressed one of the ego's boxes was seen by the ego's sensor too.
        seen_by_own = np.zeros(len(allb), bool)
        seen_by_own[suppressor[:n_own]] = True
        seen = seen_by_own[keep]
        out = allb.select(keep)
        out = out.updated(source=np.where(seen, self.ego_index, out.source).astype(np.int16))
        support = np.bincount(suppressor, minlength=len(allb))[keep]
        st.n_suppressed = len(allb) - len(keep)
        # Sender boxes whose NMS group holds an ego box count as matched; the other groups as added.
        s_root_seen = seen_by_own[suppressor[n_own:]]
        st.n_matched = int(s_root_seen.sum())
        st.n_added = int((~seen).sum())
        st.n_merged = int((~s_root_seen).sum()) - st.n_added
        return FusionResult(out, has_vel[keep], has_size[keep], ~seen, support.astype(np.int64), st)

    def _refpts(
        self,
        own: ObjectSet,
        own_vel: np.ndarray,
        senders: _Senders,
        region: VisibleRegion,
        clear_view: ClearView | None,
        st: FusionStats,
    ) -> FusionResult:
        cfg = self.cfg
        n_own = len(own)
        n_g = len(senders.sizes)
        snd = senders.obj
        m = len(snd)
        gidx = senders.group
        s_vel = senders.has_vel[gidx]
        s_size = senders.has_size[gidx]
        q_width = None if own.query is None else own.query.shape[1]
        s_query = np.zeros((m, q_width or 0), np.float32)
        if q_width is not None:
            off = 0
            for q, k in zip(senders.queries, senders.sizes, strict=True):
                if q is not None and q.shape[1] == q_width:
                    s_query[off : off + k] = q
                off += k
        s_hasq = present_queries(s_query, m) if q_width else np.zeros(m, bool)
        s_logsize = _log_size(snd.size) if s_size.any() else None

        # --- 3. association to ego points.
        matched_ego = np.full(m, -1, np.int64)
        mi, me = self._associate(own, own_vel, snd, gidx, n_g, s_size, s_logsize) if n_own else (_EMPTY, _EMPTY)
        matched_ego[mi] = me
        st.n_matched = int(mi.size)

        # --- matched: ego canonical; scores, missing velocity, queries.
        score = own.score.copy()
        vel = own.vel.copy() if own_vel.any() else np.zeros((n_own, 2))
        if not own_vel.all():
            vel[~own_vel] = 0.0
        has_vel = own_vel.copy()
        support = np.ones(n_own, np.int64)
        query = None if own.query is None else own.query.copy()
        np.add.at(support, me, 1)
        if mi.size:
            score = _merge_scores(score, me, snd.score[mi], cfg.score_merge)
            if cfg.fill_missing_velocity and not has_vel.all() and s_vel[mi].any():
                sel = mi[s_vel[mi]]
                tgt = matched_ego[sel]
                vsum = _row_sums(tgt, snd.vel.take(sel, axis=0), n_own)
                cnt = np.bincount(tgt, minlength=n_own)
                fill = (cnt > 0) & ~has_vel
                vel[fill] = vsum[fill] / cnt[fill, None]
                has_vel |= fill
            if query is not None and cfg.use_queries:
                qi = mi[s_hasq[mi]]
                if qi.size:
                    query, cos = fuse_queries(
                        own.query,  # type: ignore[arg-type]
                        matched_ego[qi],
                        s_query.take(qi, axis=0),
                        cfg.query_lambda,
                    )
                    st.n_queries_fused = int(qi.size)
                    if cfg.query_score_gain > 0:
                        miss = np.ones(n_own)
                        np.multiply.at(miss, matched_ego[qi], 1.0 - cfg.query_score_gain * np.maximum(cos, 0.0))
                        score = 1.0 - (1.0 - score) * miss
        ego_part = own.updated(score=score, vel=vel, query=query)

        # --- 4. cluster leftovers across senders.
        left = (matched_ego < 0).nonzero()[0]
        if left.size == 0:
            return FusionResult(ego_part, has_vel, np.ones(n_own, bool), np.zeros(n_own, bool), support, st)
        labels, n_c = self._cluster(snd, left, gidx, s_size, s_logsize)
        cand, c_vel, c_size, c_support, c_query = self._aggregate(
            snd, left, labels, n_c, s_vel, s_size, s_query, s_hasq
        )

        # --- 5. visibility and line-of-sight checks on candidates (``c_support`` = members).
        keep_c = region.contains(cand.pos[:, :2])
        st.n_rejected_outside = int(c_support.sum() - c_support[keep_c].sum())
        if cfg.plausibility.check_line_of_sight:
            cv = clear_view or self.default_clear_view(region)
            blocked = np.asarray(cv(cand.pos[:, :2]), dtype=bool) & (c_support < cfg.plausibility.los_override_support)
            blocked &= keep_c
            st.n_rejected_los = int(c_support[blocked].sum())
            keep_c &= ~blocked
        kept = keep_c.nonzero()[0]
        st.n_added = int(kept.size)
        st.n_merged = int(c_support[kept].sum()) - st.n_added
        add = cand.take(kept)
        add = add.updated(query=None if query is None else c_query.take(kept, axis=0))
        out = ObjectSet.concat([ego_part, add])
        return FusionResult(
            out,
            np.concatenate([has_vel, c_vel[kept]]),
            np.concatenate([np.ones(n_own, bool), c_size[kept]]),
            np.concatenate([np.zeros(n_own, bool), np.ones(kept.size, bool)]),
            np.concatenate([support, c_support[kept]]),
            st,
        )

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
        n_own = len(own)
        sx, sy = snd.pos[:, 0], snd.pos[:, 1]
        ex, ey = own.pos[:, 0], own.pos[:, 1]
        # A sender point still lagging (no velocity) is compared with the ego's points moved back by
        # the ego's own velocity estimate over the lag difference.
        s_lag = np.maximum(snd.age, 0.0)
        e_lag = np.maximum(own.age, 0.0)
        lagged = s_lag.max() > 0.0 or e_lag.max() > 0.0
        if lagged:
            shx = np.where(own_vel, own.vel[:, 0], 0.0)
            shy = np.where(own_vel, own.vel[:, 1], 0.0)
            reach = float(np.max(np.hypot(shx, shy)) * s_lag.max())
            i, j, _ = radius_pairs_xy(sx, sy, ex, ey, cfg.tau_d + reach, sort=False)
            dl = s_lag[i] - e_lag[j]
            d = np.hypot(sx[i] - (ex[j] - shx[j] * dl), sy[i] - (ey[j] - shy[j] * dl))
        else:  # no lag anywhere: no shift, and the query's own coordinate differences serve
            i, j, _, u, v = radius_pairs_diff(sx, sy, ex, ey, cfg.tau_d)
            d = np.hypot(u, v)
        ok = d < cfg.tau_d  # the exact distance (the query used a widened radius or its own rounding)
        if not ok.all():
            i, j, d = i[ok], j[ok], d[ok]
        cost = d
        if i.size and s_logsize is not None:
            senders_size_all = bool(s_size.all())
            o0, o1 = _log_size(own.size)
            log_ratio = float(np.log(cfg.max_size_ratio))
            pen, ok = _size_pen(s_logsize[0][i], s_logsize[1][i], o0[j], o1[j], cfg.size_weight, log_ratio)
            use = None if senders_size_all else s_size[i]
            if use is None or use.all():
                cost, keep = cost + pen, ok
            else:
                cost = np.where(use, cost + pen, cost)
                keep = ~use | ok
            if not keep.all():
                i, j, cost = i[keep], j[keep], cost[keep]
        # Pairs in any order: ties by index give what the (row, col)-sorted pairs gave.
        r, c = assign(i, j + gidx[i] * n_own, cost, len(snd), n_own * n_g, cfg.assignment, check=False, ties="index")
        return r, c % n_own

    def _cluster(
        self,
        snd: ObjectSet,
        left: np.ndarray,
        gidx: np.ndarray,
        s_size: np.ndarray,
        s_logsize: tuple[np.ndarray, np.ndarray] | None,
    ) -> tuple[np.ndarray, int]:
        """Cluster label per leftover point: each sender in turn joins candidates one-to-one or opens new ones.

        Returns:
            ``(labels, n_clusters)``; clusters are numbered in order of creation.
        """
        cfg = self.cfg
        n_left = left.size
        labels = np.empty(n_left, np.int64)
        # Running sums per cluster (x, y, count; length, width, count of real sizes), preallocated for
        # the worst case of one cluster per point. A sender adds at most one point to a cluster, so
        # plain fancy-index updates add exactly as ``np.add.at`` would.
        c_x, c_y, c_n = np.zeros(n_left), np.zeros(n_left), np.zeros(n_left)
        c_l, c_w, c_ns = np.zeros(n_left), np.zeros(n_left), np.zeros(n_left)
        px_all, py_all = snd.pos[:, 0], snd.pos[:, 1]
        all_sized = bool(s_size[left].all())  # then every cluster has a real mean size too
        log_ratio = float(np.log(cfg.max_size_ratio))
        n_c = 0
        g_left = gidx[left]  # non-decreasing: senders are concatenated in order
        cuts = (g_left[1:] != g_left[:-1]).nonzero()[0] + 1
        for lo, hi in itertools.pairwise([0, *cuts.tolist(), n_left]):
            rows = left[lo:hi]
            px, py = px_all[rows], py_all[rows]
            lab = np.full(rows.size, -1, np.int64)
            if n_c:
                cnt = c_n[:n_c]
                i, j, cost = radius_pairs_xy(px, py, c_x[:n_c] / cnt, c_y[:n_c] / cnt, cfg.tau_d, sort=False)
                if i.size:
                    # Size penalty where both the point and the cluster have real sizes (with every
                    # sender sending sizes, all pairs).
                    both = None if all_sized else s_size[rows[i]] & (c_ns[j] > 0)
                    if both is None or both.any():
                        den = np.maximum(c_ns[j], 1)
                        ri = rows[i]
                        pen, ok = _size_pen(
                            s_logsize[0][ri],  # type: ignore[index]
                            s_logsize[1][ri],  # type: ignore[index]
                            np.log(np.maximum(c_l[j] / den, 1e-3)),  # as _log_size of the mean sizes
                            np.log(np.maximum(c_w[j] / den, 1e-3)),
                            cfg.size_weight,
                            log_ratio,
                        )
                        if both is None:
                            cost, keep = cost + pen, ok
                        else:
                            cost = np.where(both, cost + pen, cost)
                            keep = ~both | ok
                        if not keep.all():
                            i, j, cost = i[keep], j[keep], cost[keep]
                    r, c = assign(i, j, cost, rows.size, n_c, cfg.assignment, check=False, ties="index")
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

    def _aggregate(
        self,
        snd: ObjectSet,
        left: np.ndarray,
        labels: np.ndarray,
        n_c: int,
        s_vel: np.ndarray,
        s_size: np.ndarray,
        s_query: np.ndarray,
        s_hasq: np.ndarray,
    ) -> tuple[ObjectSet, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One candidate per cluster: mean position, mean of real velocities/sizes, merged score.

        Returns:
            ``(candidates, has_vel, has_size, members, queries)``, one row per cluster.
        """
        cfg = self.cfg
        # The leftovers' rows that are summed or scored; representatives' other attributes come from snd.
        p_pos, p_vel, p_size, p_score = (getattr(snd, n).take(left, axis=0) for n in ("pos", "vel", "size", "score"))
        cnt_i = np.bincount(labels, minlength=n_c)
        pos = _row_sums(labels, p_pos, n_c) / cnt_i.astype(np.float64)[:, None]
        vel, c_vel = _masked_means(labels, p_vel, s_vel[left], n_c, cnt_i)
        ls = s_size[left]
        size, c_size = _masked_means(labels, p_size, ls, n_c, cnt_i)
        # Representative member: the highest score (ties: the first), gives class, ids and yaw.
        best = np.full(n_c, -np.inf)
        np.maximum.at(best, labels, p_score)
        top = (p_score == best[labels]).nonzero()[0]
        rep = np.full(n_c, left.size)
        np.minimum.at(rep, labels[top], top)  # one per label, in label order
        at = left[rep]
        cls = snd.cls[at]
        if not c_size.all():
            size[~c_size] = default_size(cls[~c_size])
        rule = "max" if cfg.score_merge == "ego" else cfg.score_merge
        score = _merge_scores(np.zeros(n_c), labels, p_score, rule)
        moving = c_vel & norm_exceeds(vel[:, 0], vel[:, 1], _MOVING)
        yaw = np.where(ls[rep], snd.yaw[at], np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), 0.0))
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
        q[~s_hasq[at]] = 0.0
        return cand, c_vel, c_size, cnt_i, q


def _merge_scores(base: np.ndarray, rows: np.ndarray, s: np.ndarray, rule: str) -> np.ndarray:
    """Combine ``base`` scores with extra scores ``s`` landing on ``rows`` (``ego`` keeps ``base``)."""
    out = base.copy()
    if rule == "max":
        np.maximum.at(out, rows, s)
    elif rule == "noisy_or":
        miss = 1.0 - out
        np.multiply.at(miss, rows, 1.0 - s)
        out = 1.0 - miss
    return out
