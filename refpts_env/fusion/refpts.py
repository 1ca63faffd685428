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

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from refpts_env.comm.message import Fields, RefPtsMessage
from refpts_env.fusion.align import N_CLASSES, VisibleRegion, align_to_ego, default_size
from refpts_env.fusion.association import assign, radius_pairs
from refpts_env.fusion.config import FusionConfig
from refpts_env.fusion.nms import nms_bev
from refpts_env.fusion.plausibility import SenderReport, motion_violation, range_violation, sender_report
from refpts_env.fusion.query import fuse_queries, present_queries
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
class _Group:
    """One sender's valid, plausible points for this frame, aligned to the ego frame."""

    sender: int
    obj: ObjectSet
    has_vel: bool
    has_size: bool


def _finite_rows(o: ObjectSet) -> np.ndarray:
    ok = np.all(np.isfinite(o.pos), axis=1) & np.all(np.isfinite(o.vel), axis=1) & np.all(np.isfinite(o.size), axis=1)
    ok &= np.isfinite(o.yaw) & np.isfinite(o.score) & (o.score >= 0.0) & (o.score <= 1.0)
    return ok & (o.cls >= 0) & (o.cls < N_CLASSES)


def _keep(o: ObjectSet, mask: np.ndarray) -> ObjectSet:
    return o if mask.all() else o.select(mask)


def _size_cost(a: np.ndarray, b: np.ndarray, weight: float, max_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Penalty ``weight * mean |log ratio|`` of length and width, and which pairs are plausible."""
    la = np.log(np.maximum(a[:, :2], 1e-3))
    lb = np.log(np.maximum(b[:, :2], 1e-3))
    dl = np.abs(la - lb)
    return weight * dl.mean(axis=1), np.all(dl <= np.log(max_ratio), axis=1)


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
        bad_own = ~_finite_rows(own)
        if bad_own.any():
            raise ValueError(f"own detections have {int(bad_own.sum())} invalid rows (non-finite, score or class)")
        if own_has_vel is None:
            own_has_vel = self.cfg.ego_velocity
        own_vel = np.broadcast_to(np.asarray(own_has_vel, dtype=bool), (n_own,)).copy()
        if self.cfg.compensate_delay and own_vel.any() and np.any(own.age[own_vel] > 0.0):
            # Own detections lag by the sensor latency: bring those with a velocity to the present.
            lag = np.where(own_vel, np.maximum(own.age, 0.0), 0.0)
            xy = own.pos[:, :2] + own.vel * lag[:, None]
            own = own.with_(pos=np.column_stack([xy, own.pos[:, 2]]), age=own.age - lag)
        stats = FusionStats(n_own=n_own)
        self._track_ego(ego_pose, float(now))
        groups = self._prepare(received, ego_pose, float(now), stats)
        own = own.with_(source=np.full(n_own, self.ego_index, np.int16))
        if self.cfg.method == "none" or not groups:
            return FusionResult(
                own, own_vel, np.ones(n_own, bool), np.zeros(n_own, bool), np.ones(n_own, np.int64), stats
            )
        if self.cfg.method == "late":
            return self._late(own, own_vel, groups, stats)
        return self._refpts(own, own_vel, groups, visible, clear_view, stats)

    # ------------------------------------------------------------- internals
    def _prepare(self, received: Sequence[ReceivedRefPts], ego_pose: Pose, now: float, st: FusionStats) -> list[_Group]:
        cfg, pc = self.cfg, self.cfg.plausibility
        by_sender: dict[int, list[ReceivedRefPts]] = {}
        for r in received:
            if not isinstance(r, ReceivedRefPts) or not isinstance(r.objects, ObjectSet):
                raise TypeError(f"received entries must be ReceivedRefPts, got {type(r).__name__}")
            if int(r.sender) == self.ego_index:
                raise ValueError(f"received points from sender {r.sender}, which is the ego itself")
            st.n_received += len(r.objects)
            pose_ok = all(np.isfinite([r.sender_pose.x, r.sender_pose.y, r.sender_pose.yaw, r.sender_pose.z]))
            if not (pose_ok and np.isfinite(r.measured_at) and r.measured_at <= now + 1e-9):
                st.n_rejected_invalid += len(r.objects)
                continue
            if now - r.measured_at > cfg.max_age_s:
                st.n_rejected_stale += len(r.objects)
                continue
            by_sender.setdefault(int(r.sender), []).append(r)
        groups: list[_Group] = []
        for sender in sorted(by_sender):
            entries = by_sender[sender]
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
            ok = _finite_rows(obj)
            st.n_rejected_invalid += int((~ok).sum())
            has_vel = bool(fields_ & Fields.VEL)
            if pc.check_range:
                bad = range_violation(obj, pc) & ok
                st.n_rejected_range += int(bad.sum())
                ok &= ~bad
            obj = _keep(obj, ok)
            if pc.check_motion:
                report = sender_report(obj, pose, newest, has_vel)
                prev = self._history.get(sender)
                if prev is None or newest > prev.measured_at:
                    bad = motion_violation(report, prev, pc, cfg.assignment)
                    self._history[sender] = report
                else:  # a repeat of what was already checked
                    bad = motion_violation(report, None, pc, cfg.assignment)
                st.n_rejected_motion += int(bad.sum())
                obj = _keep(obj, ~bad)
            if len(obj) == 0:
                continue
            use_vel = cfg.uses_velocity and has_vel
            use_size = cfg.uses_size and bool(fields_ & Fields.SIZE)
            aligned = align_to_ego(
                obj,
                pose,
                ego_pose,
                use_vel=use_vel,
                use_size=use_size,
                age=(now - newest) + np.maximum(obj.age, 0.0),
                compensate_delay=cfg.compensate_delay,
            )
            aligned = aligned.with_(
                query=aligned.query if fields_ & Fields.QUERY else None,
                source=np.full(len(aligned), sender, np.int16),
            )
            if cfg.self_filter:
                me = self._is_self(aligned, ego_pose)
                st.n_rejected_self += int(me.sum())
                aligned = _keep(aligned, ~me)
                if len(aligned) == 0:
                    continue
            groups.append(_Group(sender, aligned, use_vel, use_size))
        return groups

    def _is_self(self, pts: ObjectSet, ego_pose: Pose) -> np.ndarray:
        """(N,) bool: ego-frame points inside the ego's own box where the ego was ``age`` ago."""
        c, s = np.cos(ego_pose.yaw), np.sin(ego_pose.yaw)
        v_local = np.array([c * self._ego_vel[0] + s * self._ego_vel[1], -s * self._ego_vel[0] + c * self._ego_vel[1]])
        back = -np.maximum(pts.age, 0.0)[:, None] * v_local
        d = pts.pos[:, :2] - back
        hl, hw = self.cfg.self_box_m
        return (np.abs(d[:, 0]) < hl) & (np.abs(d[:, 1]) < hw)

    def _late(self, own: ObjectSet, own_vel: np.ndarray, groups: list[_Group], st: FusionStats) -> FusionResult:
        cfg = self.cfg
        n_own = len(own)
        sets = [own.with_(query=None)] + [g.obj.with_(query=None) for g in groups]
        allb = ObjectSet.concat(sets)
        has_vel = np.concatenate([own_vel] + [np.full(len(g.obj), g.has_vel) for g in groups])
        has_size = np.concatenate([np.ones(n_own, bool)] + [np.full(len(g.obj), g.has_size) for g in groups])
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
        out = out.with_(source=np.where(seen, self.ego_index, out.source).astype(np.int16))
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
        groups: list[_Group],
        region: VisibleRegion,
        clear_view: ClearView | None,
        st: FusionStats,
    ) -> FusionResult:
        cfg = self.cfg
        n_own = len(own)
        snd = ObjectSet.concat([g.obj.with_(query=None) for g in groups])
        m = len(snd)
        gidx = np.concatenate([np.full(len(g.obj), k, np.int64) for k, g in enumerate(groups)])
        s_vel = np.concatenate([np.full(len(g.obj), g.has_vel) for g in groups])
        s_size = np.concatenate([np.full(len(g.obj), g.has_size) for g in groups])
        q_width = None if own.query is None else own.query.shape[1]
        s_query = np.zeros((m, q_width or 0), np.float32)
        if q_width is not None:
            off = 0
            for g in groups:
                if g.obj.query is not None and g.obj.query.shape[1] == q_width:
                    s_query[off : off + len(g.obj)] = g.obj.query
                off += len(g.obj)
        s_hasq = present_queries(s_query, m) if q_width else np.zeros(m, bool)

        # --- 3. association to ego points: one problem per sender, all solved at once by giving each
        # sender its own copy of the ego columns (block-diagonal sparse cost).
        ego_xy = own.pos[:, :2]
        matched_ego = np.full(m, -1, np.int64)
        if n_own:
            # A sender point still lagging (no velocity) is compared with the ego's points moved back by
            # the ego's own velocity estimate over the lag difference.
            shift = np.where(own_vel[:, None], own.vel, 0.0)
            s_lag = np.maximum(snd.age, 0.0)
            reach = float(np.max(np.hypot(shift[:, 0], shift[:, 1])) * s_lag.max()) if m else 0.0
            i, j, _ = radius_pairs(snd.pos[:, :2], ego_xy, cfg.tau_d + reach)
            dl = s_lag[i] - np.maximum(own.age[j], 0.0)
            diff = snd.pos[i, :2] - (ego_xy[j] - shift[j] * dl[:, None])
            d = np.hypot(diff[:, 0], diff[:, 1])
            ok = d < cfg.tau_d
            i, j, d = i[ok], j[ok], d[ok]
            cost = d.copy()
            if i.size and s_size.any():
                pen, ok = _size_cost(snd.size[i], own.size[j], cfg.size_weight, cfg.max_size_ratio)
                use = s_size[i]
                cost = np.where(use, cost + pen, cost)
                keep = ~use | ok
                i, j, cost = i[keep], j[keep], cost[keep]
            r, c = assign(i, j + gidx[i] * n_own, cost, m, n_own * len(groups), cfg.assignment)
            matched_ego[r] = c % n_own
        is_m = matched_ego >= 0
        st.n_matched = int(is_m.sum())

        # --- matched: ego canonical; scores, missing velocity, queries.
        score = own.score.copy()
        vel = own.vel.copy() if own_vel.any() else np.zeros((n_own, 2))
        vel[~own_vel] = 0.0
        has_vel = own_vel.copy()
        support = np.ones(n_own, np.int64)
        query = None if own.query is None else own.query.copy()
        mi = np.flatnonzero(is_m)
        me = matched_ego[mi]
        np.add.at(support, me, 1)
        if mi.size:
            score = _merge_scores(score, me, snd.score[mi], cfg.score_merge)
            if cfg.fill_missing_velocity and s_vel[mi].any():
                sel = mi[s_vel[mi]]
                tgt = matched_ego[sel]
                vsum = np.zeros((n_own, 2))
                np.add.at(vsum, tgt, snd.vel[sel])
                cnt = np.bincount(tgt, minlength=n_own)
                fill = (cnt > 0) & ~has_vel
                vel[fill] = vsum[fill] / cnt[fill, None]
                has_vel |= fill
            if query is not None and cfg.use_queries:
                qi = mi[s_hasq[mi]]
                if qi.size:
                    query, cos = fuse_queries(own.query, matched_ego[qi], s_query[qi], cfg.query_lambda)  # type: ignore[arg-type]
                    st.n_queries_fused = int(qi.size)
                    if cfg.query_score_gain > 0:
                        miss = np.ones(n_own)
                        np.multiply.at(miss, matched_ego[qi], 1.0 - cfg.query_score_gain * np.maximum(cos, 0.0))
                        score = 1.0 - (1.0 - score) * miss
        ego_part = own.with_(score=score, vel=vel, query=query)

        # --- 4. cluster leftovers across senders.
        left = np.flatnonzero(~is_m)
        labels = self._cluster(snd, left, gidx, s_size) if left.size else np.zeros(0, np.int64)
        n_c = int(labels.max()) + 1 if labels.size else 0
        if n_c == 0:
            return FusionResult(ego_part, has_vel, np.ones(n_own, bool), np.zeros(n_own, bool), support, st)
        cand, c_vel, c_size, c_support, c_query = self._aggregate(
            snd, left, labels, n_c, s_vel, s_size, s_query, s_hasq
        )

        # --- 5. visibility and line-of-sight checks on candidates.
        members = np.bincount(labels, minlength=n_c)
        inside = region.contains(cand.pos[:, :2])
        st.n_rejected_outside = int(members[~inside].sum())
        keep_c = inside
        if cfg.plausibility.check_line_of_sight:
            cv = clear_view or self.default_clear_view(region)
            blocked = np.asarray(cv(cand.pos[:, :2]), dtype=bool) & (c_support < cfg.plausibility.los_override_support)
            blocked &= keep_c
            st.n_rejected_los = int(members[blocked].sum())
            keep_c &= ~blocked
        st.n_added = int(keep_c.sum())
        st.n_merged = int(members[keep_c].sum()) - st.n_added
        add = cand.select(keep_c)
        add = add.with_(query=None if query is None else c_query[keep_c])
        out = ObjectSet.concat([ego_part, add])
        n_add = len(add)
        return FusionResult(
            out,
            np.concatenate([has_vel, c_vel[keep_c]]),
            np.concatenate([np.ones(n_own, bool), c_size[keep_c]]),
            np.concatenate([np.zeros(n_own, bool), np.ones(n_add, bool)]),
            np.concatenate([support, c_support[keep_c]]),
            st,
        )

    def _cluster(self, snd: ObjectSet, left: np.ndarray, gidx: np.ndarray, s_size: np.ndarray) -> np.ndarray:
        """Cluster label per leftover point: each sender in turn joins candidates one-to-one or opens new ones."""
        cfg = self.cfg
        labels = np.full(left.size, -1, np.int64)
        g_left = gidx[left]
        c_sum = np.zeros((0, 2))
        c_cnt = np.zeros(0)
        c_ssum = np.zeros((0, 3))
        c_scnt = np.zeros(0)
        for g in np.unique(g_left):
            sel = np.flatnonzero(g_left == g)
            pts = snd.pos[left[sel], :2]
            lab = np.full(sel.size, -1, np.int64)
            if c_cnt.size:
                centres = c_sum / c_cnt[:, None]
                i, j, d = radius_pairs(pts, centres, cfg.tau_d)
                cost = d
                if i.size:
                    both = s_size[left[sel[i]]] & (c_scnt[j] > 0)
                    if both.any():
                        csize = c_ssum[j] / np.maximum(c_scnt[j], 1)[:, None]
                        pen, ok = _size_cost(snd.size[left[sel[i]]], csize, cfg.size_weight, cfg.max_size_ratio)
                        cost = np.where(both, d + pen, d)
                        keep = ~both | ok
                        i, j, cost = i[keep], j[keep], cost[keep]
                r, c = assign(i, j, cost, sel.size, c_cnt.size, cfg.assignment)
                lab[r] = c
            new = lab < 0
            n_new = int(new.sum())
            lab[new] = c_cnt.size + np.arange(n_new)
            n_tot = c_cnt.size + n_new
            c_sum = np.concatenate([c_sum, np.zeros((n_new, 2))])
            c_cnt = np.concatenate([c_cnt, np.zeros(n_new)])
            c_ssum = np.concatenate([c_ssum, np.zeros((n_new, 3))])
            c_scnt = np.concatenate([c_scnt, np.zeros(n_new)])
            np.add.at(c_sum, lab, pts)
            c_cnt += np.bincount(lab, minlength=n_tot)
            sz = s_size[left[sel]]
            np.add.at(c_ssum, lab[sz], snd.size[left[sel[sz]]])
            c_scnt += np.bincount(lab[sz], minlength=n_tot)
            labels[sel] = lab
        return labels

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
        """One candidate per cluster: mean position, mean of real velocities/sizes, merged score."""
        cfg = self.cfg
        pts = snd.select(left)
        cnt = np.bincount(labels, minlength=n_c).astype(np.float64)
        pos = np.zeros((n_c, 3))
        np.add.at(pos, labels, pts.pos)
        pos /= cnt[:, None]
        lv = s_vel[left]
        vcnt = np.bincount(labels[lv], minlength=n_c)
        vel = np.zeros((n_c, 2))
        np.add.at(vel, labels[lv], pts.vel[lv])
        c_vel = vcnt > 0
        vel[c_vel] /= vcnt[c_vel, None]
        ls = s_size[left]
        scnt = np.bincount(labels[ls], minlength=n_c)
        size = np.zeros((n_c, 3))
        np.add.at(size, labels[ls], pts.size[ls])
        c_size = scnt > 0
        size[c_size] /= scnt[c_size, None]
        # Representative member: the highest score (ties: first), gives class, ids and yaw.
        order = np.lexsort((np.arange(left.size), -pts.score, labels))
        first = np.r_[True, labels[order][1:] != labels[order][:-1]]
        rep = order[first]  # one per label, in label order
        cls = pts.cls[rep]
        size[~c_size] = default_size(cls[~c_size])
        rule = "max" if cfg.score_merge == "ego" else cfg.score_merge
        score = _merge_scores(np.zeros(n_c), labels, pts.score, rule)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        yaw = np.where(
            ls[rep], pts.yaw[rep], np.where(c_vel & (speed > _MOVING), np.arctan2(vel[:, 1], vel[:, 0]), 0.0)
        )
        cand = ObjectSet(
            pos=pos,
            vel=vel,
            size=size,
            yaw=yaw,
            score=score,
            cls=cls,
            gt_id=pts.gt_id[rep],
            source=pts.source[rep],
            age=pts.age[rep],
        )
        q = s_query[left][rep].copy()
        q[~s_hasq[left][rep]] = 0.0
        return cand, c_vel, c_size, cnt.astype(np.int64), q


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
