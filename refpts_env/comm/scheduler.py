"""Scheduling of the channel's transmit queues when sized payloads or a loaded medium are involved.

Helpers of :class:`refpts_env.comm.channel.Channel` (they read and write its state), used instead of its
per-packet loop when bursts (:class:`~refpts_env.comm.bursts.Burst`) are queued or background stations load
the medium. :func:`advance_vector` is the channel's round robin, computed in segments: from the moment
the medium frees up, every station with ready rows takes one row per round in rotation order after the
last station served, so the order of the ready rows is a sort by (round, rotation) and their start times
a cumulative sum of their service times (airtime, stretched by the background's CSMA deferral). A
segment ends where a row offered later becomes ready. Rows that cannot arrive within ``max_age_s`` are
discarded at the head without airtime, as the per-packet loop does; rows that surely cannot (a whole
message that is already too old, or the rest of a message once one of its rows is) are discarded
together. With numba the walk over a segment's rows is compiled (:mod:`refpts_env.comm._scheduler_kernels`,
from ``_COMPILED_MIN_ROWS`` rows; the same rows and floats as the Python walk), and so is the gathering of the
rows when every queued item is a burst of the channel's pool (:func:`_rows_pooled`); such rows are then walked,
discarded and committed in one compiled call per serve (:func:`_serve_pooled`, writing into the pool), and in
:func:`advance_vector` the preparation, the gathering and that serve are one call (:func:`_step_prepared`).
:func:`advance_loop` is the per-row loop, used with DCC gaps. :func:`enforce_limit` is the stalest-first backlog
limit with bursts losing their tail.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import pairwise
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from refpts_env.comm.bursts import Burst, BurstPool
from refpts_env.kernels import scheduler_kernels

#: Smallest service time, relative to the clock, for which the row-by-row walk of :func:`_serve` runs.
_MIN_SVC_REL = 2.0**-30
#: From this many gathered rows the compiled walk runs (below, its set-up costs more than the Python walk).
_COMPILED_MIN_ROWS = 24
#: Whether rows of pooled bursts are served in one compiled call (:func:`_serve_pooled`; off: segment by segment,
#: the same results).
_SERVE_POOLED = True

if TYPE_CHECKING:
    from refpts_env.comm.channel import Channel, _Pkt


class SchedulerError(RuntimeError):
    """The queue service broke one of its own invariants (a bug, not bad input); raised instead of looping forever."""


def _stuck(station: int, row: int) -> SchedulerError:
    """The error of a discard that left its own ``row`` of ``station`` waiting (every walk would reach it again)."""
    return SchedulerError(f"station {station}'s queue: discarding row {row} left it waiting (the walk would not end)")


def _check_discarded(r: _Rows, alive: np.ndarray, row: int) -> None:
    """Raise :func:`_stuck`'s error if the discard of ``row`` left it ``alive``."""
    if alive[row]:
        raise _stuck(int(r.st[row]), row)


@dataclass(eq=False)
class _Rows:
    """Waiting rows of one server's stations, station after station, in queue order per station."""

    items: list[object]
    st: np.ndarray
    air: np.ndarray
    off: np.ndarray
    meas: np.ndarray
    item: np.ndarray
    frag: np.ndarray
    #: Whether every queued item was a burst of the channel's pool when the rows were gathered (still so while
    #: they are served: serving only removes items).
    pooled: bool = False
    #: (pooled, gathered by the kernel) the queues' entries the rows came from, for :func:`_serve_pooled`.
    queue: _PooledQueue | None = None


@dataclass(eq=False)
class _PooledQueue:
    """The entries of the served stations' queues, all bursts of the channel's pool, as
    :func:`refpts_env.comm._scheduler_kernels.gather` read them: station, cursor, end, pool offset, measurement time
    and item number (-1: none of its rows gathered) per entry, in queue order, station after station."""

    entries: list[Burst]
    st: np.ndarray
    c: np.ndarray
    e: np.ndarray
    off: np.ndarray
    meas: np.ndarray
    item: np.ndarray


#: The reductions of ``ndarray.any``, ``ndarray.all`` and ``ndarray.min`` without their Python-level wrappers (same
#: results).
_any, _all, _min = np.logical_or.reduce, np.logical_and.reduce, np.minimum.reduce


def _heads(ch: Channel, stations: tuple[int, ...]) -> tuple[list[float], float]:
    """Offer times of the stations' first waiting items, and the smallest on-air size among those items."""
    o = ch.cfg.overhead_bytes
    heads, min_air = [], math.inf
    for s in stations:
        for it in ch._queues[s]:
            if isinstance(it, Burst):
                if not it.has_waiting:
                    continue
                min_air = min(min_air, float(it.min_size + o))
            else:
                min_air = min(min_air, float(it.air_bytes))
            heads.append(it.offered_at)  # type: ignore[attr-defined]
            break
    return heads, min_air


def _drop_hopeless(ch: Channel, stations: tuple[int, ...], start0: float) -> bool:
    """Discard every waiting item that cannot arrive in time even if it went on air at ``start0``.

    Such rows would be discarded at the head whenever the scheduler reached them; doing it at once
    counts them in this report window (the per-packet loop may count a few of them one call later).
    """
    cfg = ch.cfg
    o = cfg.overhead_bytes
    stretch = ch._stretch()
    # Latest measurement time an item may carry and still arrive in time, for the shortest row.
    base = start0 + cfg.latency_s + cfg.phy_preamble_s - cfg.max_age_s
    per_byte = 8.0 / cfg.capacity_bps
    stretch_l = stretch.tolist()  # the same floats, without a numpy scalar per station
    dropped = touched = False
    for s in stations:
        k = per_byte * stretch_l[s]
        for it in list(ch._queues[s]):
            burst = isinstance(it, Burst)
            air = float(it.min_size + o) if burst else float(it.air_bytes)  # type: ignore[union-attr]
            if it.measured_at >= base + air * k:  # type: ignore[attr-defined]
                continue
            if burst:
                c, e = it.cursor, it.end  # type: ignore[union-attr]
                if e <= c:
                    continue
                n = (e - c) - int(np.count_nonzero(it.discarded[c:e]))  # type: ignore[union-attr]
                if n == 0:  # every waiting fragment discarded already: nothing changes but the trim below
                    touched = True
                    continue
                it.discarded[c:e] = True  # type: ignore[union-attr]
                it.tx_end[c:e] = -np.inf  # type: ignore[union-attr]
                ch._c_expired_tx[s] += n
            else:
                ch._queues[s].remove(it)
                ch._c_expired_tx[s] += 1
            dropped = True
    if dropped or touched:
        before = sum(len(q) for q in ch._queues)
        _trim(ch)
        # A pass that changed nothing would repeat identically forever (such an emptied burst behind another
        # item used to hang the scheduler): report a change only if there was one.
        dropped = dropped or sum(len(q) for q in ch._queues) < before
    return dropped


def _rows(ch: Channel, stations: tuple[int, ...], busy: float, t: float) -> tuple[_Rows | None, float]:
    """The rows that could start by ``t`` (at most as many per station as fit), and the start of the medium (nan
    when computed by :func:`_rows_prepared`)."""
    ent, kernels = _prepared_entries(ch, stations)
    if ent is not None:
        return _rows_prepared(ch, stations, ent, busy, t, kernels), math.nan  # type: ignore[arg-type]
    return _rows_unprepared(ch, stations, busy, t)


def _prepared_entries(ch: Channel, stations: tuple[int, ...]) -> tuple[_Entries | None, ModuleType | None]:
    """The stations' queue entries (:func:`_pooled_entries`) and the kernels, when every entry is a pooled burst and
    ``_SERVE_POOLED`` is on (else None: the Python preparation)."""
    pool: BurstPool | None = ch.__dict__.get("_burst_pool")
    if not (_SERVE_POOLED and pool is not None and pool.owners):  # (else no entry is pooled: at no cost)
        return None, None
    kernels = scheduler_kernels()
    return (None if kernels is None else _pooled_entries(ch, stations)), kernels


def _rows_unprepared(ch: Channel, stations: tuple[int, ...], busy: float, t: float) -> tuple[_Rows | None, float]:
    """:func:`_rows` in Python: its loop of :func:`_heads` and :func:`_drop_hopeless`, its cap, the gathering."""
    cfg = ch.cfg
    while True:
        heads, min_air = _heads(ch, stations)
        if not heads:
            return None, math.inf
        start0 = max(busy, min(heads))
        if start0 > t:
            return None, start0
        if not _drop_hopeless(ch, stations, start0):
            break
    svc_min = min_air * 8.0 / cfg.capacity_bps * float(_min(ch._stretch())) + cfg.phy_preamble_s
    cap = None if svc_min <= 0.0 else int((t - start0) / svc_min) + 2
    return _rows_pooled(ch, stations, cap) or _gather(ch, stations, cap), start0


def _gather(ch: Channel, stations: tuple[int, ...], cap: int | None) -> _Rows:
    """The waiting rows of the stations' queues, at most ``cap`` per station (all: None), in :class:`_Rows`."""
    o = ch.cfg.overhead_bytes
    items: list[object] = []
    scal: list[tuple[int, float, float, int]] = []
    counts: list[int] = []
    frags: list[np.ndarray] = []
    airs: list[np.ndarray] = []
    pay0 = index0 = air0 = None  # the last payload seen and its (read-only) arrays
    for s in stations:
        got = 0
        for it in ch._queues[s]:
            left = None if cap is None else cap - got
            if left is not None and left <= 0:
                break
            if isinstance(it, Burst):
                c, e = it.cursor, it.end
                hi = e if left is None else min(e, c + left)
                if it.payload is not pay0:  # the queued bursts mostly share one payload: its arrays looked up once
                    pay0 = it.payload
                    index0, air0 = pay0.fragment_index(), pay0.air_bytes(o)
                if c < hi and not _any(it.discarded[c:hi]):
                    # None of the first ones discarded: they are what waiting(left) gives, their rows and on-air
                    # sizes slices of the payload's arrays.
                    frag = index0[c:hi]
                    air = air0[c:hi]
                else:
                    frag = it.waiting(left)
                    air = air0[frag]
            else:
                frag = np.zeros(1, np.int64)
                air = np.array([float(it.air_bytes)])
            if frag.size == 0:
                continue
            nf = frag.size
            scal.append((s, it.offered_at, it.measured_at, len(items)))  # type: ignore[attr-defined]
            items.append(it)
            counts.append(nf)
            frags.append(frag)
            airs.append(air)
            got += nf
    # The four columns (station, offer, measurement, item) in one (4, items) array, repeated per row at once: each
    # row of it is contiguous; stations and item numbers are small integers, exact as floats.
    cols = np.repeat(np.array(scal, np.float64).T, counts, axis=1)
    ints = cols[::3].astype(np.int64)  # the station and item rows
    one = len(frags) == 1
    return _Rows(
        items,
        ints[0],
        airs[0] if one else np.concatenate(airs),  # float64 already (integers: exact)
        cols[1],
        cols[2],
        ints[1],
        frags[0] if one else np.concatenate(frags),
    )


def _rows_pooled(ch: Channel, stations: tuple[int, ...], cap: int | None) -> _Rows | None:
    """:func:`_rows`' gathering in one compiled call (:func:`refpts_env.comm._scheduler_kernels.gather`) when every
    queued item is a burst of the channel's pool: the same rows, in the same order, with the same values. None
    otherwise (or without numba, or if no row is found), for the Python gathering."""
    kernels = scheduler_kernels()
    ent = None if kernels is None else _pooled_entries(ch, stations)
    return None if ent is None else _gather_pooled(ch, ent, cap, kernels)  # type: ignore[arg-type]


#: The entries of the served stations' queues as :func:`_pooled_entries` reads them: the bursts, and per entry
#: (station, cursor, end, pool offset) and (offer, measurement, smallest on-air size) as the rows of two arrays.
_Entries = tuple[list[Burst], np.ndarray, np.ndarray]


def _pooled_entries(ch: Channel, stations: tuple[int, ...]) -> _Entries | None:
    """The stations' queue entries when every one is a burst of the channel's pool (None otherwise, or if none)."""
    pool: BurstPool | None = ch.__dict__.get("_burst_pool")
    if pool is None or not pool.owners:  # (no pooled burst alive)
        return None
    o = ch.cfg.overhead_bytes
    entries: list[Burst] = []
    ints: list[tuple[int, int, int, int]] = []
    floats: list[tuple[float, float, float]] = []
    for s in stations:
        for it in ch._queues[s]:
            if not isinstance(it, Burst) or not pool.holds(it):
                return None
            entries.append(it)
            ints.append((s, it.cursor, it.end, it.off))
            floats.append((it.offered_at, it.measured_at, float(it.min_size + o)))
    if not entries:
        return None
    return entries, np.array(ints, np.int64).T, np.array(floats, np.float64).T


def _gather_pooled(ch: Channel, ent: _Entries, cap: int | None, kernels: ModuleType) -> _Rows | None:
    """The rows of the pooled entries ``ent`` (:func:`refpts_env.comm._scheduler_kernels.gather`; None if none)."""
    _, qi, qf = ent
    pool: BurstPool = ch._burst_pool  # type: ignore[attr-defined]
    st, air, off, meas, item, frag, q_item = kernels.gather(
        qi[0], qi[1], qi[2], qi[3], qf[0], qf[1], -1 if cap is None else cap, pool.discarded, pool.sizes,
        ch.cfg.overhead_bytes,
    )  # fmt: skip
    if st.size == 0:
        return None
    return _pooled_rows(ent, st, air, off, meas, item, frag, q_item)


def _pooled_rows(ent: _Entries, *rows: np.ndarray) -> _Rows:
    """The :class:`_Rows` of :func:`refpts_env.comm._scheduler_kernels.gather`'s ``rows`` (station, on-air size,
    offer, measurement, item, fragment, each entry's item) over the pooled entries ``ent``."""
    entries, qi, qf = ent
    st, air, off, meas, item, frag, q_item = rows
    items: list[object] = [entries[q] for q, i in enumerate(q_item.tolist()) if i >= 0]
    queue = _PooledQueue(entries, qi[0], qi[1].copy(), qi[2], qi[3], qf[1], q_item) if _SERVE_POOLED else None
    return _Rows(items, st, air, off, meas, item, frag, True, queue)


def _step_prepared(
    ch: Channel, k: int, stations: tuple[int, ...], ent: _Entries, t: float, kernels: ModuleType
) -> bool:
    """:func:`_rows_prepared` then :func:`_serve` of server ``k`` over pooled entries ``ent``, mostly in one compiled
    call (:func:`refpts_env.comm._scheduler_kernels.prepare_serve`: the preparation, the gathering and, when ``_serve``
    would take the one-call kernel, :func:`_serve_pooled`'s serve); then the bursts' cursors and one trim of the
    queues (what the preparation's trim and the serve's would leave: each drops the heads with nothing waiting, and
    serving only lessens what waits). Returns what ``_serve`` returns (False: no row)."""
    cfg = ch.cfg
    entries, qi, qf = ent
    pool: BurstPool = ch._burst_pool  # type: ignore[attr-defined]
    # Work for every waiting fragment's row at most (what the gathering can find) and every entry.
    w = _walk_work(ch, int(np.maximum(qi[2] - qi[1], 0).sum()), len(entries))
    code, res, trim, cap, *rows = kernels.prepare_serve(
        qi[0], qi[1], qi[2], qi[3], qf[0], qf[1], qf[2], len(entries), pool.discarded, pool.tx_end, pool.sizes,
        cfg.overhead_bytes, k, ch._busy_until, ch._last_served, float(t), ch._stretch(), 8.0 / cfg.capacity_bps,
        float(cfg.capacity_bps), float(cfg.latency_s), float(cfg.phy_preamble_s), float(cfg.max_age_s),
        _MIN_SVC_REL * max(1.0, abs(t)), _COMPILED_MIN_ROWS, ch._c_expired_tx, ch.n_agents, w.alive, w.rows_of,
        w.lo, w.hi, w.ptr, w.act, w.still, w.out_r, w.out_s, w.out_e, w.ist, w.fst, w.gi, w.gb, w.gf, w.frag_p,
        w.start_p, w.end_p, ch._c_sent_p, ch._c_sent_b, ch._c_airtime, ch._last_end,
    )  # fmt: skip
    if code == kernels.PS_SERVED:
        if res & kernels.SERVE_STUCK:
            raise _stuck(int(w.ist[5]), int(w.ist[4]))
        if res & kernels.SERVE_TOUCHED:
            for b, c in zip(entries, qi[1].tolist(), strict=True):
                b.cursor = c
        if trim or res & kernels.SERVE_TOUCHED:
            _trim(ch)
        return bool(res & kernels.SERVE_RAN_OUT)
    if trim:
        _trim(ch)
    if code == kernels.PS_NO_ROWS:
        return False
    if code == kernels.PS_ROWS:  # (for _serve's other walks)
        r = _pooled_rows(ent, *rows[:-1])
    else:
        r = _gather(ch, stations, None if cap < 0 else int(cap))
    return _serve(ch, k, r, t)


def _rows_prepared(
    ch: Channel, stations: tuple[int, ...], ent: _Entries, busy: float, t: float, kernels: ModuleType
) -> _Rows | None:
    """:func:`_rows` over pooled entries: its loop of :func:`_heads` and :func:`_drop_hopeless` and its cap in one
    compiled call (:func:`refpts_env.comm._scheduler_kernels.prepare_pooled`, discarding into the pool), the trim
    its passes do, then the gathering."""
    cfg = ch.cfg
    _, qi, qf = ent
    pool: BurstPool = ch._burst_pool  # type: ignore[attr-defined]
    w = _walk_work(ch, 0, 0)
    rows, cap, trim = kernels.prepare_pooled(
        qi[0], qi[1], qi[2], qi[3], qf[0], qf[1], qf[2], pool.discarded, pool.tx_end, float(busy), float(t),
        ch._stretch(), 8.0 / cfg.capacity_bps, float(cfg.capacity_bps), float(cfg.latency_s),
        float(cfg.phy_preamble_s), float(cfg.max_age_s), ch._c_expired_tx, w.hi,
    )  # fmt: skip
    if trim:
        _trim(ch)
    if not rows:
        return None
    cap_r = None if cap < 0 else int(cap)
    return _gather_pooled(ch, ent, cap_r, kernels) or _gather(ch, stations, cap_r)


def _advance_instant(ch: Channel, t: float) -> None:
    """Unlimited capacity, no preamble: every row offered by ``t`` goes on air when offered (or when the
    medium's last transmission ended), taking no time; rows already too old to arrive are discarded."""
    cfg = ch.cfg
    for k, stations in enumerate(ch._servers):
        busy = float(ch._busy_until[k])
        for s in stations:
            for it in list(ch._queues[s]):
                if it.offered_at > t:  # type: ignore[attr-defined]
                    break
                start = max(busy, it.offered_at)  # type: ignore[attr-defined]
                hopeless = start + cfg.latency_s - it.measured_at > cfg.max_age_s  # type: ignore[attr-defined]
                if isinstance(it, Burst):
                    c, e = it.cursor, it.end
                    # Without discarded fragments the waiting ones are the slice [c, e): no index arrays.
                    w: np.ndarray | slice = it.waiting() if it.discarded[c:e].any() else slice(c, e)
                    nw = int(w.size) if isinstance(w, np.ndarray) else max(e - c, 0)
                    if hopeless:
                        it.discarded[w] = True
                        it.tx_end[w] = -np.inf
                        ch._c_expired_tx[s] += nw
                        continue
                    it.tx_end[w] = start
                    it.cursor = it.end
                    ch._c_sent_p[s] += nw
                    sent_b = int(it.payload.sizes[w].sum()) if isinstance(w, np.ndarray) else int(it.cum[e] - it.cum[c])
                    ch._c_sent_b[s] += sent_b + cfg.overhead_bytes * nw
                elif hopeless:
                    ch._queues[s].remove(it)
                    ch._c_expired_tx[s] += 1
                else:
                    it.tx_start = it.tx_end = start
                    ch._queues[s].remove(it)
                    ch._on_air.append(it)
                    ch._c_sent_p[s] += 1
                    ch._c_sent_b[s] += it.air_bytes
                ch._last_end[s] = max(ch._last_end[s], start)
                ch._last_served[k] = s
    _trim(ch)


def advance_vector(ch: Channel, t: float) -> None:
    """Put on air every waiting row whose transmission can begin by ``t`` (no DCC gaps)."""
    cfg = ch.cfg
    if math.isinf(cfg.capacity_bps) and cfg.phy_preamble_s == 0.0:
        _advance_instant(ch, t)
        return
    for k, stations in enumerate(ch._servers):
        while ch._busy_until[k] <= t:  # else the medium is taken past t: nothing can start by then
            ent, kernels = _prepared_entries(ch, stations)
            if ent is not None:
                more = _step_prepared(ch, k, stations, ent, t, kernels)  # type: ignore[arg-type]
            else:
                r, _ = _rows_unprepared(ch, stations, float(ch._busy_until[k]), t)
                more = r is not None and _serve(ch, k, r, t)
            if not more:
                break


def _serve(ch: Channel, k: int, r: _Rows, t: float) -> bool:
    """Schedule the gathered rows of server ``k`` up to ``t``; True if they ran out before ``t`` (gather more).

    The round robin walked row by row: from the moment the medium frees up (``start0``), the ready rows
    go in rounds (each station's next row, stations in rotation after the last one served), each
    ending at ``start0`` plus the running sum of the service times so far (the cumulative sum of
    :func:`_serve_arrays`, term by term: the same floats). A row that cannot arrive in time is
    discarded with the rows of its station that surely cannot either (:func:`_discard`); its
    station's next row takes its slot and the walk goes on from the same running sum: the rows
    before it keep their times, the ones after move up, as a recomputation from ``start0`` gives.
    The walk stops at the first row that would start after ``t`` or once rows offered later are
    ready (they join the rotation from the end of the rows before them); the rows walked go on air.
    """
    cfg = ch.cfg
    stretch = ch._stretch()
    svc_all = r.air * (8.0 / cfg.capacity_bps) * stretch[r.st] + cfg.phy_preamble_s
    # Starts are then increasing along the walk (each row's start exceeds the previous one's by about its
    # service time, far above the rounding of a sum), so "starts by t" is a prefix of the rotation, as the
    # array version assumes; below that, the array version itself.
    if not float(_min(svc_all)) > _MIN_SVC_REL * max(1.0, abs(t)):
        return _serve_arrays(ch, k, r, t, svc_all)
    kernels = scheduler_kernels() if r.st.size >= _COMPILED_MIN_ROWS else None
    if kernels is not None:
        return _serve_compiled(ch, k, r, t, svc_all, kernels)
    A = ch.n_agents
    lat, max_age = cfg.latency_s, cfg.max_age_s
    svc, meas, st = svc_all.tolist(), r.meas.tolist(), r.st.tolist()
    alive = np.ones(r.st.size, bool)
    while True:
        al = np.flatnonzero(alive)
        if al.size == 0:
            return True
        off = r.off[al]
        start0 = max(float(ch._busy_until[k]), float(off.min()))
        if start0 > t:
            return False
        nxt = _next_offer(off, start0)
        last = int(ch._last_served[k])
        # Each ready station's rows in queue order, the stations in rotation order after the last one served.
        ready = al[off <= start0]
        rs = r.st[ready]
        bounds = [0, *(np.flatnonzero(rs[1:] != rs[:-1]) + 1).tolist(), ready.size]
        ready_l = ready.tolist()
        lists: dict[int, list[int]] = {}
        for a, b in pairwise(bounds):  # rows come station after station, each station's in queue order
            lists.setdefault(st[ready_l[a]], []).extend(ready_l[a:b])
        active = sorted(lists, key=lambda s: (s - last - 1) % A)
        ptr = [0] * A
        rows: list[int] = []
        starts: list[float] = []
        ends: list[float] = []
        total = 0.0
        stop_start: float | None = None  # start of the first row that may not go on air in this segment
        restart = False
        while active and stop_start is None and not restart:
            still = []
            for s in active:
                lst = lists[s]
                while ptr[s] < len(lst):
                    j = lst[ptr[s]]
                    sv = svc[j]
                    run = total + sv
                    e = start0 + run
                    b = e - sv
                    if not (b <= t and b < nxt):
                        stop_start = b
                        break
                    if e + lat - meas[j] > max_age:
                        _discard(ch, r, j)
                        mine = np.flatnonzero(alive & (r.st == s))
                        alive[mine] = _still_waiting(ch, r, mine)
                        _check_discarded(r, alive, j)
                        if not rows:  # nothing walked yet: start over (the medium's start may move)
                            restart = True
                            break
                        nxt = _next_offer(r.off[alive], start0)
                        lst = lists[s] = lst[: ptr[s]] + [x for x in lst[ptr[s] :] if alive[x]]
                        continue
                    total = run
                    rows.append(j)
                    starts.append(b)
                    ends.append(e)
                    ptr[s] += 1
                    break
                if stop_start is not None or restart:
                    break
                if ptr[s] < len(lists[s]):
                    still.append(s)
            active = still
        if restart:
            continue
        m = len(rows)
        if m == 0:
            return False
        order = np.array(rows, dtype=np.int64)
        _commit(ch, r, order, np.array(starts), np.array(ends))
        alive[order] = False
        ch._busy_until[k] = ends[-1]
        ch._last_served[k] = st[rows[-1]]
        if stop_start is not None and stop_start > t:
            return False


def _serve_compiled(ch: Channel, k: int, r: _Rows, t: float, svc_all: np.ndarray, kernels: ModuleType) -> bool:
    """:func:`_serve` with each segment's walk compiled (:func:`refpts_env.comm._scheduler_kernels.walk`).

    The kernel walks until the segment ends or a row must be discarded. Then the queues are read into a
    :class:`_QueueTable` and :func:`~refpts_env.comm._scheduler_kernels.walk_discarding` resumes at that row,
    doing the common discards itself; the other discards and the commit run here, as in :func:`_serve`, and
    the walk resumes with the same running sum. (A segment without discards never builds the table.)
    """
    if r.queue is not None:
        return _serve_pooled(ch, k, r, r.queue, t, svc_all, kernels)
    cfg = ch.cfg
    n, n_st = r.st.size, ch.n_agents
    # _rows builds its columns contiguous (rows of 2-d arrays, concatenations) and svc_all is new: no f64 copies.
    st, off, meas, svc = r.st, r.off, r.meas, svc_all
    w = _walk_work(ch, n, len(r.items))
    alive, rows_of, out_r, out_s, out_e = w.alive[:n], w.rows_of[:n], w.out_r[:n], w.out_s[:n], w.out_e[:n]
    alive.fill(True)
    lo, hi, ptr, act, still, ist, fst = w.lo, w.hi, w.ptr, w.act, w.still, w.ist, w.fst
    lat, max_age = float(cfg.latency_s), float(cfg.max_age_s)
    st_of: np.ndarray | None = None  # the items' stations, read on the first commit
    # The queue table is read only by discards: the plain walk runs until one is due, then the table is made and
    # the discarding walk resumes there (it walks to the same row again: same state, same floats).
    qt: _QueueTable | None = None
    init = True
    while True:
        busy, last = float(ch._busy_until[k]), int(ch._last_served[k])
        if qt is None:
            code = kernels.walk(
                init, alive, off, st, busy, last, n_st, t, svc, meas, lat, max_age,
                rows_of, lo, hi, ptr, act, still, out_r, out_s, out_e, ist, fst,
            )  # fmt: skip
            if code == kernels.DISCARD:
                qt = _QueueTable(ch, ch._servers[k], r, kernels)
                init = False
        if qt is not None:
            code = kernels.walk_discarding(
                init, alive, off, st, busy, last, n_st, t, svc, meas, lat, max_age,
                rows_of, lo, hi, ptr, act, still, out_r, out_s, out_e, ist, fst,
                r.item, r.frag, r.air, qt.item, qt.meas, qt.kind, qt.min_air, qt.c, qt.e, qt.lo, qt.hi, qt.log_q,
                qt.log_a, ch._c_expired_tx,
            )  # fmt: skip
            if ist[5]:
                qt.apply(ch, int(ist[5]))
                qt = None  # the queues changed: read them again at the next discard
        if code == kernels.NO_ROWS:
            return True
        if code == kernels.AFTER_T:
            return False
        m = int(ist[3])
        if code == kernels.DISCARD:
            j = int(ist[4])
            _discard(ch, r, j)
            mine = np.flatnonzero(alive & (st == st[j]))
            alive[mine] = _still_waiting(ch, r, mine)
            _check_discarded(r, alive, j)
            qt = None  # the queues changed: read them again at the next discard
            init = m == 0  # nothing walked yet: start over (the medium's start may move)
            continue
        if m == 0:
            return False
        if st_of is None:
            st_of = np.array([it.src for it in r.items], np.int64)  # type: ignore[attr-defined]
        ni = len(r.items)
        gi, gb, gf = w.gi[:ni], w.gb[: ni + 1], w.gf[: 2 * ni]
        frag_p, start_p, end_p = w.frag_p[:n], w.start_p[:n], w.end_p[:n]
        ng = kernels.commit(
            m, out_r, out_s, out_e, r.item, r.frag, r.air, st_of, alive, gi, gb, gf, frag_p, start_p, end_p,
            ch._c_sent_p, ch._c_sent_b, ch._c_airtime, ch._last_end,
        )  # fmt: skip
        _commit_items(ch, r, ng, gi, gb, gf, frag_p, start_p, end_p)
        ch._busy_until[k] = out_e[m - 1]
        ch._last_served[k] = st[out_r[m - 1]]
        if code == kernels.STOPPED and fst[1] > t:
            return False
        init = True


def _serve_pooled(
    ch: Channel, k: int, r: _Rows, q: _PooledQueue, t: float, svc_all: np.ndarray, kernels: ModuleType
) -> bool:
    """:func:`_serve_compiled` of rows of pooled bursts in one compiled call
    (:func:`refpts_env.comm._scheduler_kernels.serve_pooled`: walk, discards and commits writing into the pool); then
    the bursts' new cursors and the queues' trim, which the Python loop does after each commit and discard."""
    cfg = ch.cfg
    pool: BurstPool = ch._burst_pool  # type: ignore[attr-defined]
    n, ni = r.st.size, len(r.items)
    w = _walk_work(ch, n, ni)
    res = kernels.serve_pooled(
        float(t), svc_all, r.meas, float(cfg.latency_s), float(cfg.max_age_s), r.st, r.off, r.air, r.item, r.frag,
        q.st, q.off, q.c, q.e, q.meas, q.item, pool.discarded, pool.tx_end, pool.sizes, cfg.overhead_bytes, k,
        ch._busy_until, ch._last_served, ch.n_agents, w.alive[:n], w.rows_of[:n], w.lo, w.hi, w.ptr, w.act,
        w.still, w.out_r[:n], w.out_s[:n], w.out_e[:n], w.ist, w.fst, w.gi[:ni], w.gb[: ni + 1], w.gf[: 2 * ni],
        w.frag_p[:n], w.start_p[:n], w.end_p[:n], ch._c_sent_p, ch._c_sent_b, ch._c_airtime, ch._last_end,
        ch._c_expired_tx,
    )  # fmt: skip
    if res & kernels.SERVE_STUCK:
        raise _stuck(int(w.ist[5]), int(w.ist[4]))
    if res & kernels.SERVE_TOUCHED:
        for b, c in zip(q.entries, q.c.tolist(), strict=True):
            b.cursor = c
        _trim(ch)  # (emptied heads stay empty: one trim at the end drops what the loop's trims would)
    return bool(res & kernels.SERVE_RAN_OUT)


class _WalkWork:
    """Work arrays of :func:`_serve_compiled` for up to ``n`` rows and ``n_items`` items, kept by the channel between
    calls (each call uses views of them instead of allocating its own; their contents do not carry over)."""

    def __init__(self, n: int, n_items: int, n_st: int) -> None:
        self.n, self.n_items = n, n_items
        self.alive = np.empty(n, bool)
        self.rows_of, self.out_r, self.frag_p = (np.empty(n, np.int64) for _ in range(3))
        self.out_s, self.out_e, self.start_p, self.end_p = (np.empty(n) for _ in range(4))
        self.gi, self.gb = np.empty(n_items, np.int64), np.empty(n_items + 1, np.int64)
        self.gf = np.empty(2 * n_items, np.int64)  # each group's first and last fragment
        self.lo, self.hi, self.ptr, self.act, self.still = (np.empty(n_st, np.int64) for _ in range(5))
        self.ist, self.fst = np.zeros(6, np.int64), np.zeros(4)


def _walk_work(ch: Channel, n: int, n_items: int) -> _WalkWork:
    """The channel's :class:`_WalkWork`, made (or grown, to at least twice its size) when it holds fewer rows or
    items than asked for."""
    w: _WalkWork | None = ch.__dict__.get("_walk_work")
    if w is None or w.n < n or w.n_items < n_items or w.lo.size != ch.n_agents:
        w0 = (0, 0) if w is None else (w.n, w.n_items)
        w = ch._walk_work = _WalkWork(max(n, 2 * w0[0], 64), max(n_items, 2 * w0[1], 8), ch.n_agents)  # type: ignore[attr-defined]
    return w


class _QueueTable:
    """The queues of one server's stations as :func:`refpts_env.comm._scheduler_kernels.walk_discarding` reads
    them (entries of station ``s`` at ``lo[s]:hi[s]``, in queue order), and the discards it logs.

    Over pooled bursts (``r.pooled``) the entries' kinds come from one compiled scan of the pool's ``discarded``
    (:func:`refpts_env.comm._scheduler_kernels.queue_kinds`) instead of two reductions per burst: the same kinds.
    """

    def __init__(self, ch: Channel, stations: tuple[int, ...], r: _Rows, kernels: ModuleType) -> None:
        o = ch.cfg.overhead_bytes
        gathered = {id(it): i for i, it in enumerate(r.items)}
        self.entries: list[Burst | None] = []
        item, meas, kind, min_air, c_l, e_l = [], [], [], [], [], []  # built as lists: one array each at the end
        lo, hi = [0] * ch.n_agents, [0] * ch.n_agents
        q_other, q_clean, q_gone = kernels.Q_OTHER, kernels.Q_CLEAN, kernels.Q_GONE
        pay0, min_air0 = None, 0  # the last payload seen and its smallest on-air size (bursts mostly share one)
        pool: BurstPool | None = ch._burst_pool if r.pooled else None  # type: ignore[attr-defined]
        q_off: list[int] = []  # (pooled) each entry's offset in the pool
        for s in stations:
            lo[s] = len(item)
            for it in ch._queues[s]:
                item.append(gathered.get(id(it), -1))
                meas.append(it.measured_at)  # type: ignore[attr-defined]
                if isinstance(it, Burst):
                    self.entries.append(it)
                    c, e = it.cursor, it.end
                    c_l.append(c)
                    e_l.append(e)
                    if it.payload is not pay0:
                        pay0 = it.payload
                        min_air0 = pay0.size_range()[0] + o
                    min_air.append(min_air0)
                    if pool is not None:
                        q_off.append(it.off)
                    # has_waiting and the discard scan in one: gone if nothing waits, or every waiting one is discarded.
                    elif c >= e:
                        kind.append(q_gone)
                    else:
                        d = it.discarded[c:e]
                        kind.append(q_clean if not _any(d) else q_gone if _all(d) else q_other)
                else:
                    self.entries.append(None)
                    c_l.append(0)
                    e_l.append(0)
                    min_air.append(0)
                    kind.append(q_other)
            hi[s] = len(item)
        n_q = len(item)
        self.item = np.array(item, np.int64)
        self.meas, self.min_air = np.array(meas, np.float64), np.array(min_air, np.float64)
        self.c, self.e = np.array(c_l, np.int64), np.array(e_l, np.int64)
        if pool is None:
            self.kind = np.array(kind, np.int64)
        else:
            self.kind = np.empty(n_q, np.int64)
            kernels.queue_kinds(np.array(q_off, np.int64), self.c, self.e, pool.discarded, self.kind)
        self.lo, self.hi = np.array(lo, np.int64), np.array(hi, np.int64)
        self.log_q, self.log_a = np.empty(n_q, np.int64), np.empty(n_q, np.int64)

    def apply(self, ch: Channel, n_log: int) -> None:
        """Discard the logged slices of the bursts (as :func:`_discard` does), then drop emptied heads."""
        for q, a in zip(self.log_q[:n_log].tolist(), self.log_a[:n_log].tolist(), strict=True):
            b = self.entries[q]
            b.discarded[a : b.end] = True  # type: ignore[union-attr]
            b.tx_end[a : b.end] = -np.inf  # type: ignore[union-attr]
        _trim(ch)


def _next_offer(off: np.ndarray, start0: float) -> float:
    """The earliest of the offer times ``off`` after ``start0`` (inf if none)."""
    later = off[off > start0]
    return float(later.min()) if later.size else math.inf


def _serve_arrays(ch: Channel, k: int, r: _Rows, t: float, svc_all: np.ndarray) -> bool:
    """:func:`_serve` recomputing the whole rotation after each discard (the reference; used for tiny rows)."""
    cfg = ch.cfg
    A = ch.n_agents
    alive = np.ones(r.st.size, bool)
    while alive.any():
        off = r.off[alive]
        start0 = max(float(ch._busy_until[k]), float(off.min()))
        if start0 > t:
            return False
        ready = alive & (r.off <= start0)
        off_later = off[off > start0]
        nxt = float(off_later.min()) if off_later.size else math.inf
        idx = np.flatnonzero(ready)
        st = r.st[idx]
        if st[0] == st[-1]:
            order = idx  # one station: its queue order
        else:  # round robin: round = rank within the station, then rotation after the last served
            if (st[1:] >= st[:-1]).all():
                # Stations in ascending order (both media gather them so): a row's rank is its offset from
                # its station's first row.
                rank = np.arange(idx.size) - np.searchsorted(st, st)
            else:  # grouped by station in another order
                first = np.flatnonzero(np.concatenate(([True], st[1:] != st[:-1])))
                rank = np.arange(idx.size) - np.repeat(first, np.diff(np.append(first, idx.size)))
            order = idx[np.lexsort(((st - int(ch._last_served[k]) - 1) % A, rank))]
        svc = svc_all[order]
        end = start0 + np.cumsum(svc)
        start = end - svc
        cut = (start <= t) & (start < nxt)
        late = cut & (end + cfg.latency_s - r.meas[order] > cfg.max_age_s)
        if late.any():
            j = int(order[int(np.argmax(late))])
            s = int(r.st[j])
            _discard(ch, r, j)
            mine = np.flatnonzero(alive & (r.st == s))
            alive[mine] = _still_waiting(ch, r, mine)
            _check_discarded(r, alive, j)
            continue
        m = int(np.count_nonzero(cut))  # cut is a prefix of the order
        if m == 0:
            return False
        _commit(ch, r, order[:m], start[:m], end[:m])
        alive[order[:m]] = False
        ch._busy_until[k] = float(end[m - 1])
        ch._last_served[k] = int(r.st[order[m - 1]])
        if m < order.size and start[m] > t:
            return False
    return True


def _still_waiting(ch: Channel, r: _Rows, rows: np.ndarray) -> np.ndarray:
    """Which of the gathered ``rows`` are still in their queues (not discarded meanwhile)."""
    items = r.item[rows]
    if items.size and items[0] == items[-1] and isinstance(it := r.items[int(items[0])], Burst):
        return ~it.discarded[r.frag[rows]]  # the common case: rows of one burst
    out = np.ones(rows.size, bool)
    queued: set[int] | None = None
    for ii in np.unique(items):
        it = r.items[int(ii)]
        sel = items == ii
        if isinstance(it, Burst):
            out[sel] = ~it.discarded[r.frag[rows[sel]]]
        else:
            if queued is None:
                queued = {id(x) for q in ch._queues for x in q}
            out[sel] = id(it) in queued
    return out


def _discard(ch: Channel, r: _Rows, row: int) -> None:
    """Discard the first row that cannot arrive in time, and every row of its station that surely cannot either.

    A later row of the same station and measurement that is at least as long starts no earlier than
    the discarded one would have (rows only move up when it goes) and ends later: it expires as well.
    """
    o = ch.cfg.overhead_bytes
    s, meas, air = int(r.st[row]), float(r.meas[row]), float(r.air[row])
    it0, f0 = r.items[int(r.item[row])], int(r.frag[row])
    after = False
    n = 0
    for it in list(ch._queues[s]):
        after = after or it is it0
        if not after or it.measured_at != meas:  # type: ignore[attr-defined]
            continue
        if isinstance(it, Burst):
            c, e = it.cursor, it.end
            if it.payload.size_range()[0] + o >= air and not it.discarded[c:e].any():
                # Every fragment is at least as long (bev: all equal) and none was discarded: the rows
                # to discard are a slice.
                a = max(c, f0) if it is it0 else c
                if a < e:
                    it.discarded[a:e] = True
                    it.tx_end[a:e] = -np.inf
                    n += e - a
                continue
            w = it.waiting()
            sel = w[(it.payload.sizes[w] + o >= air) & ((w >= f0) if it is it0 else True)]
            it.discarded[sel] = True
            it.tx_end[sel] = -np.inf
            n += int(sel.size)
        elif it.air_bytes >= air:
            ch._queues[s].remove(it)
            n += 1
    ch._c_expired_tx[s] += n
    _trim(ch)


def _commit(ch: Channel, r: _Rows, rows: np.ndarray, start: np.ndarray, end: np.ndarray) -> None:
    """Put ``rows`` (in schedule order) on air."""
    item_of = r.item[rows]
    if len(r.items) == 1 or item_of.min() == item_of.max():
        groups = [(int(item_of[0]), rows, start, end)]
    else:
        # Group the rows by item, in item order, each in schedule order (a stable sort: what a mask per
        # item selects, in one pass).
        perm = np.argsort(item_of, kind="stable")
        srt = item_of[perm]
        cut = [0, *(np.flatnonzero(srt[1:] != srt[:-1]) + 1).tolist(), srt.size]
        rows_p, start_p, end_p = rows[perm], start[perm], end[perm]
        groups = [(int(srt[a]), rows_p[a:b], start_p[a:b], end_p[a:b]) for a, b in pairwise(cut)]
    for ii, rs, ss, es in groups:
        it = r.items[ii]
        fr = r.frag[rs]
        s = it.src  # type: ignore[attr-defined]  # an item sits in its sender's queue
        if isinstance(it, Burst):
            it.tx_end[fr] = es
            it.cursor = int(fr[-1]) + 1
        else:
            p: _Pkt = it  # type: ignore[assignment]
            p.tx_start, p.tx_end = float(ss[0]), float(es[0])
            ch._queues[s].remove(p)
            ch._on_air.append(p)
        ch._c_sent_p[s] += int(fr.size)
        ch._c_sent_b[s] += int(r.air[rs].sum())
        ch._c_airtime[s] += float((es - ss).sum())
        ch._last_end[s] = max(ch._last_end[s], float(es[-1]))
    _trim(ch)


def _commit_items(
    ch: Channel,
    r: _Rows,
    ng: int,
    gi: np.ndarray,
    gb: np.ndarray,
    gf: np.ndarray,
    frag_p: np.ndarray,
    start_p: np.ndarray,
    end_p: np.ndarray,
) -> None:
    """The items' part of :func:`_commit` after :func:`refpts_env.comm._scheduler_kernels.commit` grouped the rows
    and counted them: each burst's ends and cursor, each packet on air."""
    bounds, ends = gb[: ng + 1].tolist(), gf[: 2 * ng].tolist()  # Python ints at once, not two scalars per group
    for g, ii in enumerate(gi[:ng].tolist()):
        a, b = bounds[g], bounds[g + 1]
        it = r.items[ii]
        if isinstance(it, Burst):
            f_a, f_z = ends[2 * g], ends[2 * g + 1]
            if f_z - f_a == b - a - 1:  # a burst's rows ascend: without discards between them, a slice
                it.tx_end[f_a : f_z + 1] = end_p[a:b]
            else:
                it.tx_end[frag_p[a:b]] = end_p[a:b]
            it.cursor = f_z + 1
        else:
            p: _Pkt = it  # type: ignore[assignment]
            p.tx_start, p.tx_end = float(start_p[a]), float(end_p[a])
            ch._queues[p.src].remove(p)
            ch._on_air.append(p)
    _trim(ch)


def _trim(ch: Channel) -> None:
    """Drop bursts with nothing left to send from the heads of the queues."""
    for q in ch._queues:
        while q:
            h = q[0]
            if not isinstance(h, Burst):
                break
            c, e = h.cursor, h.end
            # The common head, its last waiting fragment not discarded: has_waiting's first test, without its call.
            if (c < e and not h.discarded[e - 1]) or h.has_waiting:
                break
            q.popleft()


def advance_loop(ch: Channel, t: float) -> None:
    """Per-row round robin with each station's DCC gap (``T_off`` after its last transmission)."""
    cfg = ch.cfg
    A = ch.n_agents
    stretch = ch._stretch()
    for k, stations in enumerate(ch._servers):
        while True:
            busy = float(ch._busy_until[k])
            ready_at = []
            for s in stations:
                head = _head(ch, s)
                if head is not None:
                    gate = ch._last_end[s] + ch._gap(s)
                    ready_at.append((max(head[0].offered_at, busy, gate), s))  # type: ignore[attr-defined]
            if not ready_at:
                break
            start = min(x[0] for x in ready_at)
            if start > t:
                break
            last = int(ch._last_served[k])
            s = min((s for x, s in ready_at if x == start), key=lambda s: (s - last - 1) % A)
            it, fi, air = _head(ch, s)  # type: ignore[misc]
            end = start + air * 8.0 / cfg.capacity_bps * stretch[s] + cfg.phy_preamble_s
            if end + cfg.latency_s - it.measured_at > cfg.max_age_s:  # type: ignore[attr-defined]
                _pop_head(ch, s, it, fi, None)
                ch._c_expired_tx[s] += 1
                continue
            _pop_head(ch, s, it, fi, (start, end))
            ch._busy_until[k] = end
            ch._last_served[k] = s
            ch._c_sent_p[s] += 1
            ch._c_sent_b[s] += int(air)
            ch._c_airtime[s] += end - start
            ch._last_end[s] = end


def _head(ch: Channel, s: int) -> tuple[object, int, int] | None:
    """The next row of station ``s``: (item, fragment index, on-air bytes)."""
    _trim(ch)
    q = ch._queues[s]
    if not q:
        return None
    it = q[0]
    if isinstance(it, Burst):
        fi = int(it.waiting(1)[0])
        return it, fi, int(it.payload.sizes[fi]) + ch.cfg.overhead_bytes
    return it, 0, it.air_bytes


def _pop_head(ch: Channel, s: int, it: object, fi: int, times: tuple[float, float] | None) -> None:
    if isinstance(it, Burst):
        if times is None:
            it.discarded[fi] = True
            it.tx_end[fi] = -np.inf
        else:
            it.tx_end[fi] = times[1]
        it.cursor = fi + 1
        _trim(ch)
        return
    ch._queues[s].popleft()
    if times is not None:
        it.tx_start, it.tx_end = times  # type: ignore[attr-defined]
        ch._on_air.append(it)  # type: ignore[arg-type]


def _last_seq(it: object) -> int:
    return it.seq + it.payload.n_fragments - 1 if isinstance(it, Burst) else it.seq  # type: ignore[attr-defined]


def enforce_limit(ch: Channel, q: int) -> None:
    """Drop the stalest waiting rows of station ``q`` until its backlog fits (bursts lose their tail)."""
    cfg = ch.cfg
    queue = ch._queues[q]
    limit_b = min(cfg.queue_limit_bytes, cfg.queue_limit_s * cfg.capacity_bps / 8.0)
    o = cfg.overhead_bytes
    backlog, clean = _backlog(queue, o)
    while queue and backlog > limit_b:
        # Stalest measurement first; among equals the latest offered (tail drop within a message).
        it = queue[0] if len(queue) == 1 else min(queue, key=lambda x: (x.measured_at, -_last_seq(x)))
        if isinstance(it, Burst):
            c, e = it.cursor, it.end
            # A clean burst stays clean when its tail goes: the scan of _backlog holds for it.
            if c < e and (id(it) in clean or not _any(it.discarded[c:e])):
                # None of the waiting ones discarded: the tail [x, e) frees cum[e] - cum[x] plus k overheads, what
                # waiting_air gives before less after (integers).
                k = _tail_to_drop_clean(it, backlog - limit_b, o)
                x = e - k
                ch._c_queue[q] += k
                backlog -= int(it.cum[e] - it.cum[x]) + o * k
                if x <= c:  # nothing waits any more
                    queue.remove(it)
                continue
            before = it.waiting_air(o)
            k = _tail_to_drop(it, backlog - limit_b, o)
            ch._c_queue[q] += k
            backlog -= before - it.waiting_air(o)
            if not it.has_waiting:
                queue.remove(it)
        else:
            queue.remove(it)
            backlog -= it.air_bytes
            ch._c_queue[q] += 1


def _backlog(queue: Iterable[object], o: int) -> tuple[int, set[int]]:
    """On-air bytes waiting in ``queue`` (``waiting_air`` of its bursts, its packets' sizes), and the ids of its
    bursts with fragments waiting, none of them discarded (what ``enforce_limit`` would scan for again)."""
    backlog = 0
    clean: set[int] = set()
    for it in queue:
        if not isinstance(it, Burst):
            backlog += it.air_bytes  # type: ignore[attr-defined]
            continue
        c, e = it.cursor, it.end
        if c < e and not _any(it.discarded[c:e]):
            backlog += int(it.cum[e] - it.cum[c]) + o * (e - c)  # waiting_air without discards (integers)
            clean.add(id(it))
        else:
            backlog += it.waiting_air(o)
    return backlog, clean


def _tail_to_drop(b: Burst, excess: float, o: int) -> int:
    """Drop the fewest waiting fragments from the tail of ``b`` that free ``excess`` on-air bytes; how many."""
    c, e = b.cursor, b.end
    if _any(b.discarded[c:e]):  # rare: exact count over the waiting ones
        w = b.waiting()
        tail = np.cumsum((b.payload.sizes[w] + o)[::-1])
        k = min(int(np.searchsorted(tail, excess)) + 1, w.size)
        b.end = int(w[w.size - k]) if k < w.size else c
        return k
    return _tail_to_drop_clean(b, excess, o)


def _tail_to_drop_clean(b: Burst, excess: float, o: int) -> int:
    """:func:`_tail_to_drop` of a burst none of whose waiting fragments was discarded."""
    c, e = b.cursor, b.end
    # On-air bytes of fragments [x, e) are g(e) - g(x), g(x) = cum[x] + o x increasing: the largest x
    # with g(x) <= g(e) - excess keeps the most.
    g_e = float(b.cum[e] + o * e)
    kernels = scheduler_kernels()
    if kernels is not None:  # the same bisection, compiled
        x = int(kernels.largest_at_most(b.cum, o, g_e - excess, c, e))
    else:
        x = _largest_at_most(b.cum, o, g_e - excess, c, e)
    b.end = x
    return e - x


def _largest_at_most(cum: np.ndarray, o: int, value: float, lo: int, hi: int) -> int:
    """The largest ``x`` in ``[lo, hi - 1]`` with ``cum[x] + o x <= value`` (``lo`` if none), by bisection."""
    a, b = lo, hi - 1
    if cum[a] + o * a > value:
        return lo
    while a < b:
        m = (a + b + 1) // 2
        if cum[m] + o * m <= value:
            a = m
        else:
            b = m - 1
    return a


__all__ = ["advance_loop", "advance_vector", "enforce_limit"]
