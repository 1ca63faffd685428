"""Steps 1-2 of fusion: the frame's received points, screened, checked and aligned to the ego frame.

Messages are screened one by one (header, staleness, packets: :func:`latest_messages`); their points
are then checked all together: invalid rows, check (a) range and check (b) motion (which also
updates each sender's history), aligned (:func:`align_points`), and, with the self filter, cleared
of points describing the ego itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from refpts_env.comm.message import Fields
from refpts_env.fusion.align import N_CLASSES, align_points
from refpts_env.fusion.config import FusionConfig
from refpts_env.fusion.plausibility import SenderHistory, range_violation
from refpts_env.fusion.received import Message, ReceivedRefPts, latest_messages
from refpts_env.fusion.result import FusionStats
from refpts_env.geometry import rotate_xy
from refpts_env.types import ObjectSet, Pose

_NO_QUERY: tuple[str, ...] = tuple(f.name for f in fields(ObjectSet) if f.name != "query")


@dataclass(frozen=True, eq=False)
class Senders:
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


def valid_rows(o: ObjectSet) -> np.ndarray | None:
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
    ok = np.all(np.isfinite(o.pos), axis=1) & np.all(np.isfinite(o.vel), axis=1) & np.all(np.isfinite(o.size), axis=1)
    ok &= np.isfinite(o.yaw) & np.isfinite(o.score) & (o.score >= 0.0) & (o.score <= 1.0)
    return ok & (o.cls >= 0) & (o.cls < N_CLASSES)


def concat_points(sets: Sequence[ObjectSet]) -> ObjectSet:
    """Concatenation of valid sets, without queries."""
    if len(sets) == 1:
        return sets[0].updated(query=None)
    kw: dict[str, np.ndarray | None] = {n: np.concatenate([getattr(s, n) for s in sets]) for n in _NO_QUERY}
    kw["query"] = None
    return ObjectSet.from_canonical(kw)


def join_query_messages(received: Sequence[ReceivedRefPts]) -> Sequence[ReceivedRefPts]:
    """Each sender's query message and main message of one frame joined into one entry.

    With top-K queries a sender sends its K rows with ``fields | QUERY`` and the rest with ``fields``,
    at the same time and pose: one message in two parts, which :func:`latest_messages` would otherwise
    take for disagreeing packets (and drop the second as invalid). The joined entry carries ``QUERY``;
    the rows that came without a query get zeros (:func:`~refpts_env.fusion.query.present_queries`: no
    query). Entries that differ in anything else, or whose queries differ in width, stay as they are.
    """
    if not any(r.fields & Fields.QUERY for r in received):
        return received
    groups: dict[tuple, list[ReceivedRefPts]] = {}
    for r in received:
        p = r.sender_pose
        key = (int(r.sender), r.measured_at, p.x, p.y, p.yaw, p.z, int(r.fields & ~Fields.QUERY))
        groups.setdefault(key, []).append(r)
    out: list[ReceivedRefPts] = []
    for parts in groups.values():
        with_q = [r for r in parts if r.fields & Fields.QUERY and r.objects.query is not None]
        widths = {r.objects.query.shape[1] for r in with_q}  # type: ignore[union-attr]
        if not with_q or len(with_q) == len(parts) or len(widths) != 1:
            out.extend(parts)
            continue
        d = widths.pop()
        objs = [
            r.objects if r in with_q else r.objects.updated(query=np.zeros((len(r.objects), d), np.float32))
            for r in parts
        ]
        first = parts[0]
        out.append(
            ReceivedRefPts(
                first.sender, first.sender_pose, first.measured_at, first.fields | Fields.QUERY, ObjectSet.concat(objs)
            )
        )
    return out


def prepare_senders(
    received: Sequence[ReceivedRefPts],
    ego_pose: Pose,
    now: float,
    cfg: FusionConfig,
    ego_index: int,
    history: SenderHistory,
    ego_vel: np.ndarray,
    st: FusionStats,
) -> Senders | None:
    """Every sender's valid, plausible points, aligned to the ego frame (None: none left).

    Args:
        received: this frame's received entries (see :meth:`RefPtsFusion.fuse`).
        ego_pose: the ego's believed pose; now: current time, seconds.
        cfg: the fusion configuration; ego_index: the ego's agent index.
        history: each sender's previous report (check b reads and updates it).
        ego_vel: the ego's world-frame velocity estimate (for the self filter).
        st: this frame's counts, updated.
    """
    msgs = latest_messages(join_query_messages(received), ego_index, now, cfg.max_age_s, st)
    if not msgs:
        return None
    n_per = [len(m.objects) for m in msgs]
    pts = concat_points([m.objects for m in msgs])
    sid = np.arange(len(msgs)).repeat(n_per)  # message (sender) of each row, non-decreasing
    has_vel = np.array([bool(m.fields & Fields.VEL) for m in msgs])
    pts, sid, orig = _plausible(pts, sid, msgs, has_vel, cfg, history, st)
    if len(pts) == 0:
        return None
    use_vel = has_vel & cfg.uses_velocity
    use_size = np.array([bool(m.fields & Fields.SIZE) for m in msgs]) & cfg.uses_size
    counts = np.bincount(sid, minlength=len(msgs))
    aligned = align_points(pts, sid, counts, msgs, ego_pose, now, use_vel, use_size, cfg.compensate_delay)
    if cfg.self_filter:
        me = _is_self(aligned, ego_pose, ego_vel, cfg.self_box_m)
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
        q, sent = msgs[k].objects.query, bool(msgs[k].fields & Fields.QUERY)
        if q is not None and sent:
            a, b = int(ends[k] - counts[k]), int(ends[k])
            rows = np.arange(a, b) if orig is None else orig[a:b]
            q = q.take(rows - sum(n_per[:k]), axis=0)  # the sender's own row numbers
        queries.append(q if sent else None)
    group = sid if present.size == len(msgs) else ((counts > 0).cumsum() - 1)[sid]
    return Senders(aligned, group, counts[present].tolist(), use_vel[present], use_size[present], queries)


def _plausible(
    pts: ObjectSet,
    sid: np.ndarray,
    msgs: list[Message],
    has_vel: np.ndarray,
    cfg: FusionConfig,
    history: SenderHistory,
    st: FusionStats,
) -> tuple[ObjectSet, np.ndarray, np.ndarray | None]:
    """The rows that are valid and pass checks (a) and (b): ``(points, sid, orig)``.

    ``orig``: the row of the input each kept row came from (None: all rows kept).
    """
    pc = cfg.plausibility
    orig = None
    ok = valid_rows(pts)  # None: all valid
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
    if pc.check_motion:
        bad = history.check(pts, sid, msgs, has_vel, pc, cfg.assignment)
        n_bad = int(np.count_nonzero(bad))
        if n_bad:
            st.n_rejected_motion += n_bad
            keep = (~bad).nonzero()[0]
            pts, sid = pts.take(keep), sid[keep]
            orig = keep if orig is None else orig[keep]
    return pts, sid, orig


def _is_self(pts: ObjectSet, ego_pose: Pose, ego_vel: np.ndarray, self_box_m: tuple[float, float]) -> np.ndarray:
    """(N,) bool: ego-frame points inside the ego's own box where the ego was ``age`` ago."""
    v_local = rotate_xy(ego_vel[None, :], -ego_pose.yaw)[0]
    back = -np.maximum(pts.age, 0.0)[:, None] * v_local
    d = pts.pos[:, :2] - back
    hl, hw = self_box_m
    return (np.abs(d[:, 0]) < hl) & (np.abs(d[:, 1]) < hw)
