"""Steps 1-2 of fusion: the frame's received points, screened, checked and aligned to the ego frame.

Messages are screened one by one (header, staleness, packets: :func:`latest_messages`); their points
are then checked all together: invalid rows, check (a) range and check (b) motion (which also
updates each sender's history), aligned (:func:`align_points`), and, with the self filter, cleared
of points describing the ego itself.

With numba the row-wise steps run compiled (:mod:`refpts_env.fusion._prepare_kernels`, two passes
around the history's check b); the numpy code below is their reference and the path without numba,
and takes over in the rare cases the kernels leave to it (see :func:`_compiled`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from types import ModuleType

import numpy as np

from refpts_env.comm.message import Fields
from refpts_env.frozen import frozen_record
from refpts_env.fusion.align import CLASS_DEFAULT_SIZE, N_CLASSES, align_points
from refpts_env.fusion.config import FusionConfig
from refpts_env.fusion.plausibility import SenderHistory, norm_bounds, range_violation
from refpts_env.fusion.received import Message, ReceivedRefPts, latest_messages
from refpts_env.fusion.result import FusionStats
from refpts_env.geometry import rotate_xy
from refpts_env.kernels import prepare_kernels
from refpts_env.types import ObjectSet, Pose

_NO_QUERY: tuple[str, ...] = tuple(f.name for f in fields(ObjectSet) if f.name != "query")
_VEL, _SIZE, _QUERY = int(Fields.VEL), int(Fields.SIZE), int(Fields.QUERY)
_NUMPY = object()  # _compiled's answer where the numpy path must decide
_IS_FLOAT = float.__instancecheck__  # isinstance(v, float)
_INT = frozenset((int,))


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

    @classmethod
    def record(
        cls,
        obj: ObjectSet,
        group: np.ndarray,
        sizes: list[int],
        has_vel: np.ndarray,
        has_size: np.ndarray,
        queries: list[np.ndarray | None],
    ) -> Senders:
        """``cls(...)`` without the frozen ``__init__`` (once per fusion call): the same instance, built cheaper.

        A classmethod so that modules holding a ``Senders`` build another without importing this one.
        """
        return frozen_record(
            cls, obj=obj, group=group, sizes=sizes, has_vel=has_vel, has_size=has_size, queries=queries
        )


def valid_rows(o: ObjectSet) -> np.ndarray | None:
    """(N,) bool: rows with finite values, a score in [0, 1] and a known class; None when all are.

    Nearly every set is entirely valid, which whole-array reductions establish far faster than the
    row-wise test: a finite sum means every term is finite (inf and nan propagate; an overflow to inf
    merely sends a valid set to the row-wise test), and a nan score fails the min/max comparison.
    """
    if len(o) == 0:
        return None
    kernels = prepare_kernels()
    if kernels is not None:
        status, ok = kernels.valid_rows(o.pos, o.vel, o.size, o.yaw, o.score, o.cls, N_CLASSES)
        if status != 2:
            return None if status == 0 else ok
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


def _sent_query(f: Fields) -> bool:
    """``bool(f & Fields.QUERY)``, without the enum's operator for the usual types."""
    return bool(int(f) & _QUERY) if type(f) is Fields or type(f) is int else bool(f & Fields.QUERY)


def join_query_messages(received: Sequence[ReceivedRefPts]) -> Sequence[ReceivedRefPts]:
    """Each sender's query message and main message of one frame joined into one entry.

    With top-K queries a sender sends its K rows with ``fields | QUERY`` and the rest with ``fields``,
    at the same time and pose: one message in two parts, which :func:`latest_messages` would otherwise
    take for disagreeing packets (and drop the second as invalid). The joined entry carries ``QUERY``;
    the rows that came without a query get zeros (:func:`~refpts_env.fusion.query.present_queries`: no
    query). Entries that differ in anything else, or whose queries differ in width, stay as they are.
    """
    if not any(_sent_query(r.fields) for r in received):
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
    kernels = prepare_kernels()
    if kernels is not None:
        done = _compiled(kernels, msgs, ego_pose, now, cfg, history, ego_vel, st)
        if done is not _NUMPY:
            return done  # type: ignore[return-value]
    n_per = [len(m.objects) for m in msgs]
    pts = concat_points([m.objects for m in msgs])
    sid = np.arange(len(msgs)).repeat(n_per)  # message (sender) of each row, non-decreasing
    has_vel = np.array([bool(m.fields & Fields.VEL) for m in msgs])
    pts, sid, orig = _plausible(pts, sid, msgs, has_vel, cfg, history, st)
    if len(pts) == 0:
        return None
    return _aligned(pts, sid, orig, msgs, n_per, has_vel, ego_pose, now, cfg, ego_vel, st)


def _aligned(
    pts: ObjectSet,
    sid: np.ndarray,
    orig: np.ndarray | None,
    msgs: list[Message],
    n_per: list[int],
    has_vel: np.ndarray,
    ego_pose: Pose,
    now: float,
    cfg: FusionConfig,
    ego_vel: np.ndarray,
    st: FusionStats,
) -> Senders | None:
    """The plausible points (:func:`_plausible`'s answer) aligned, self-filtered and grouped by sender."""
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
    return _grouped(aligned, sid, counts, orig, msgs, n_per, use_vel, use_size)


def _grouped(
    aligned: ObjectSet,
    sid: np.ndarray,
    counts: np.ndarray,
    orig: np.ndarray | None,
    msgs: list[Message],
    n_per: list[int],
    use_vel: np.ndarray,
    use_size: np.ndarray,
) -> Senders:
    """The senders with points left, numbered 0..G-1 in sender order, with their queries."""
    present = counts.nonzero()[0]
    everyone = present.size == len(msgs)
    queries: list[np.ndarray | None] = []
    if any(int(m.fields) & _QUERY for m in msgs):
        ends = counts.cumsum()
        for k in present.tolist():
            q, sent = msgs[k].objects.query, bool(int(msgs[k].fields) & _QUERY)
            if q is not None and sent:
                a, b = int(ends[k] - counts[k]), int(ends[k])
                rows = np.arange(a, b) if orig is None else orig[a:b]
                q = q.take(rows - sum(n_per[:k]), axis=0)  # the sender's own row numbers
            queries.append(q if sent else None)
    else:
        queries = [None] * present.size
    if everyone:  # (the usual case: no indexing)
        return Senders.record(aligned, sid, counts.tolist(), use_vel, use_size, queries)
    # sid is non-decreasing and counts its bincount: each present sender's number, repeated over its rows
    group = np.arange(present.size).repeat(counts[present])
    return Senders.record(aligned, group, counts[present].tolist(), use_vel[present], use_size[present], queries)


def _compiled(
    kernels: ModuleType,
    msgs: list[Message],
    ego_pose: Pose,
    now: float,
    cfg: FusionConfig,
    history: SenderHistory,
    ego_vel: np.ndarray,
    st: FusionStats,
) -> Senders | object | None:
    """:func:`prepare_senders` after the messages, with the row-wise steps compiled.

    The same points, counts and history as the numpy path: ``kernels.screen`` does the invalid rows,
    check (a) and check (b)'s world-frame rows and speed test, the history (:meth:`SenderHistory.
    check_world`) the rest of check (b), ``kernels.align`` the alignment and the self filter. Returns
    ``_NUMPY`` (before anything changed) where the numpy path must decide: a norm at its limit, a pose
    or time that is not a float (the kernels take them as float64: only for floats the same
    arithmetic), a sender id beyond int16. A heading sum that needs ``np.mod`` sends the plausible rows
    to the numpy alignment (:func:`_aligned`).
    """
    e = ego_pose
    ey = e.yaw
    head = [e.x, e.y, ey, e.z, now]
    rows: list[float] = []
    yaws: list[float] = []
    fl: list[int] = []
    n_per: list[int] = []
    senders: list[int] = []
    cols: list[tuple[np.ndarray, ...]] = []
    for m in msgs:
        p, o = m.pose, m.objects
        rows += (p.x, p.y, p.yaw, p.z, m.measured_at)
        yaws.append(p.yaw)
        fl.append(int(m.fields))
        n_per.append(o.pos.shape[0])  # (len(o), without ObjectSet.__len__'s call)
        senders.append(m.sender)
        cols.append((o.pos, o.vel, o.size, o.yaw, o.score, o.cls, o.gt_id, o.age))
    # (map over the bound checks: no generator frame per value)
    if not all(map(_IS_FLOAT, head)) or not all(map(_IS_FLOAT, rows)):
        return _NUMPY
    if not set(map(type, senders)) <= _INT or not -32768 <= min(senders) <= max(senders) <= 32767:
        return _NUMPY  # (the numpy path's int16 conversion raises)
    if len(cols) == 1:
        pos, vel, size, yaw, score, cls, gt_id, age = cols[0]
    else:
        # (the columns gathered in the loop above: no second pass over the sets)
        pos, vel, size, yaw, score, cls, gt_id, age = map(np.concatenate, zip(*cols, strict=True))
    pc = cfg.plausibility
    vx, vy = ego_vel[0], ego_vel[1]
    # The kernels' parameters (see _prepare_kernels.PAR), the messages' poses and times, then the
    # angles whose cos and sin they need: the senders' yaws (world rows), the heading offsets
    # (relative_transform's sender.yaw - ego.yaw) and minus the ego's yaw.
    fin = np.array(
        [
            N_CLASSES,
            pc.check_range,
            pc.check_motion,
            *norm_bounds(pc.max_sensing_range_m),
            *norm_bounds(pc.v_max),
            *head,
            vx,
            vy,
            cfg.uses_velocity,
            cfg.uses_size,
            cfg.compensate_delay,
            cfg.self_filter,
            *cfg.self_box_m,
            *rows,
            *yaws,
            *[y - ey for y in yaws],
            -ey,
        ],
        float,
    )
    g = len(msgs)
    ang = fin[fin.size - 2 * g - 1 :]
    cs, sn = np.cos(ang), np.sin(ang)
    ints = np.array(fl + n_per + senders, np.int64)
    n = pos.shape[0]
    keep, sid, wxy, wv, bad = (
        np.empty(n, np.int64),
        np.empty(n, np.int64),
        np.empty((n, 2)),
        np.empty((n, 2)),
        np.empty(n, bool),
    )
    counts = np.empty(g, np.int64)
    k, n_invalid, n_range, near = kernels.screen(
        pos, vel, size, yaw, score, cls, fin, cs, sn, ints, keep, sid, wxy, wv, bad, counts
    )
    if near:
        return _NUMPY
    if k < n:
        keep, sid, wxy, wv, bad = keep[:k], sid[:k], wxy[:k], wv[:k], bad[:k]
    st.n_rejected_invalid += n_invalid
    st.n_rejected_range += n_range
    has_vel = [bool(f & _VEL) for f in fl]
    n_left = keep.size
    if pc.check_motion:
        bad = history.check_world(wxy, wv, bad, counts.tolist(), msgs, has_vel, pc, cfg.assignment)
        n_bad = int(np.count_nonzero(bad))
        st.n_rejected_motion += n_bad
        n_left -= n_bad
    if n_left == 0:
        return None
    out = [np.empty(k, np.int64), np.empty(k, np.int64), np.empty((k, 3)), np.empty((k, 2)), np.empty((k, 3))]
    out += [np.empty(k), np.empty(k), np.empty(k, np.int16), np.empty(k), np.empty(k, np.int16), np.empty(k, np.int64)]
    m, n_self, wrap = kernels.align(
        pos, vel, size, yaw, score, cls, gt_id, age, keep, sid, bad, fin, cs, sn, ints, CLASS_DEFAULT_SIZE, *out, counts
    )
    if m < k:
        out = [a[:m] for a in out]
    orig, sid_m, pos, vel, size, yaw, age, source, score, cls, gt_id = out
    if wrap:  # a heading for np.mod: the numpy alignment, on the same plausible rows
        kept = keep[~bad]
        pts = concat_points([m.objects for m in msgs]).take(kept)
        return _aligned(pts, sid[~bad], kept, msgs, n_per, np.array(has_vel), ego_pose, now, cfg, ego_vel, st)
    st.n_rejected_self += n_self
    if orig.size == 0:
        return None
    aligned = ObjectSet.from_canonical(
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
    # (2, G) bool: the messages' VEL and SIZE flags where the configuration uses them (ints starts with the flags)
    # (the messages' flags as the ints they already are: no array of masks)
    use_vel = np.array(has_vel if cfg.uses_velocity else [False] * g, bool)
    use_size = np.array([bool(f & _SIZE) for f in fl] if cfg.uses_size else [False] * g, bool)
    return _grouped(aligned, sid_m, counts, orig, msgs, n_per, use_vel, use_size)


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
