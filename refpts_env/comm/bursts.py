"""Sized payloads in the channel (bursts of fragments) and their reception, as arrays.

A :class:`Burst` is one :class:`~refpts_env.comm.payloads.SizedPayload` in a station's transmit queue: its
fragments are scheduled (:mod:`refpts_env.comm.scheduler`), dropped, lost and delivered as arrays, never one
Python object per fragment. :func:`deliver_bursts` decides, when their airtime has ended, which receivers
get which fragments and when (with the channel's loss model and radio: :func:`_decide`, :func:`_arrive`), and
hands over what arrived by a delivery time to receivers present then (:func:`_collect`), as
:class:`PayloadDelivery` records; with numba one kernel call per burst does both (:func:`_settle`). A channel's
small bursts keep their arrays in its :class:`BurstPool` (views of flat arrays): without a loss model drawing between
the bursts, two compiled calls settle all of them (:func:`_settle_pool`), with the same results; with the radio on,
its loss terms for every burst and the draws of all bursts (the radio's, then the latency's, burst after burst: the
same stream) are taken first (:func:`_pool_radio`).
Fragments certain to arrive in time before the delivery time skip the latency draw (the outcome is the
same whatever it would have been).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from functools import cache, partial
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from refpts_env.comm.payloads import SizedPayload
from refpts_env.kernels import scheduler_kernels

if TYPE_CHECKING:
    from refpts_env.comm.channel import Channel
    from refpts_env.comm.medium import Radio


#: ``ndarray.any`` and ``ndarray.all`` without their Python-level wrappers (the same results).
_any, _all = np.logical_or.reduce, np.logical_and.reduce

#: Per (fragment, receiver) states of a burst.
UNDECIDED, PENDING, ARRIVED, RETURNED, DROPPED = 0, 1, 2, 3, 4

#: Up to this many tracked fragments, _collect counts every receiver in one reduction (cheaper than
#: one per receiver on small blocks, dearer on a payload kept whole), or in the compiled kernel, which
#: _arrive also uses up to this many fragments (beyond, numpy's vectorized passes are faster).
_SMALL_BLOCK = 4096

#: Whether the pooled delivery pass (:func:`_settle_pool`) also runs with the radio on (its draws taken ahead,
#: :func:`_pool_radio`); off: such deliveries go burst by burst (:func:`_decide`, :func:`_settle`), the reference.
_POOL_RADIO = True


@dataclass(eq=False)
class Burst:
    """A sized payload in the channel: per-fragment schedule and per-receiver outcome.

    Fragments ``[0, cursor)`` are on air or discarded (``discarded``: too old to arrive, no airtime),
    ``[cursor, end)`` wait (less the discarded), ``[end, F)`` were dropped from the full queue.
    ``state[f, r]`` is one of UNDECIDED, PENDING (arrives after the last delivery; its time is in the
    pending arrays), ARRIVED (arrived, not yet handed over), RETURNED or DROPPED (lost, late, out of range,
    or its receiver absent when it arrived). ``tx_end[f]``: when fragment ``f``'s airtime ends (inf: not on
    air yet, -inf: discarded); its start is not kept (nothing reads it: ``tx_end`` less its airtime).
    """

    src: int
    pid: int
    payload: SizedPayload
    measured_at: float
    offered_at: float
    seq: int
    n_agents: int
    n_keep: int  # fragments that can ever stay in the queue (the rest are dropped on arrival)
    cursor: int = 0
    end: int = 0
    resolved: int = 0
    n_open: int = 0  # (fragment, receiver) pairs PENDING or ARRIVED
    min_size: int = 0  # smallest fragment kept (bounds its rows' airtime from below)
    cum: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))
    tx_end: np.ndarray = field(default_factory=lambda: np.zeros(0))
    discarded: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    state: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int8))
    pend: tuple[np.ndarray, np.ndarray, np.ndarray] = field(
        default_factory=lambda: (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    )
    # Receivers at which every fragment of ``[0, resolved)`` arrived at once (one decision, nothing lost, late,
    # pending or handed over since): _collect then knows their counts without scanning a whole map.
    whole: np.ndarray | None = None
    # Buffers of the compiled path's pending arrivals (``pend`` views their first entries); made on first use.
    pbuf: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    # Where its arrays start in the channel's :class:`BurstPool` (fragments; -1: arrays of its own).
    off: int = -1

    def __post_init__(self) -> None:
        n = self.n_keep
        self.end = n
        # Both depend on the payload only: shared between the frames that offer the same payload.
        self.min_size = self.payload.min_size(n) if n else 0
        self.cum = self.payload.prefix_bytes()[: n + 1]
        self.tx_end = np.full(n, np.inf)
        self.discarded = np.zeros(n, bool)
        self.state = np.zeros((n, self.n_agents), np.int8, order="F")

    @property
    def has_waiting(self) -> bool:
        """Whether any fragment still waits (cheap: no array is built unless some were discarded)."""
        c, e = self.cursor, self.end
        if c >= e:
            return False
        d = self.discarded
        # The last or the first one still waiting settles it without a scan (discards are mostly at the tail).
        return not d[e - 1] or not d[c] or not _all(d[c:e])

    def waiting(self, limit: int | None = None) -> np.ndarray:
        """Indices of the (first ``limit``) fragments still waiting in the queue."""
        hi = self.end if limit is None else min(self.end, self.cursor + limit)
        while True:
            idx = np.arange(self.cursor, hi)
            d = self.discarded[self.cursor : hi]
            if d.any():
                idx = idx[~d]
            if limit is None or idx.size >= limit or hi >= self.end:
                return idx if limit is None else idx[:limit]
            hi = min(self.end, hi + 2 * (limit - idx.size))

    def waiting_air(self, overhead: int) -> int:
        """On-air bytes still waiting."""
        c, e = self.cursor, self.end
        if e <= c:
            return 0
        n = e - c
        b = int(self.cum[e] - self.cum[c])
        d = self.discarded[c:e]
        if _any(d):
            n -= int(d.sum())
            b -= int(self.payload.sizes[c:e][d].sum())
        return b + overhead * n

    @property
    def done(self) -> bool:
        """Nothing left to send, decide or hand over (fragments discarded at the tail count as sent)."""
        return self.n_open == 0 and self.resolved >= self.cursor and not self.has_waiting  # (cheapest test first)


def _owner(a: np.ndarray) -> np.ndarray:
    """The array owning ``a``'s memory (``a`` itself, or the one its ``base`` names)."""
    return a if a.base is None else a.base


def _unsent(n: int) -> np.ndarray:
    """``np.full(n, np.inf)`` without its Python-level wrapper."""
    out = np.empty(n)
    out.fill(np.inf)
    return out


def new_burst(
    src: int,
    pid: int,
    payload: SizedPayload,
    measured_at: float,
    offered_at: float,
    seq: int,
    n_agents: int,
    n_keep: int,
    pool: BurstPool | None = None,
) -> Burst:
    """``Burst(src, pid, payload, measured_at, offered_at, seq, n_agents, n_keep)``: the same instance state in
    one dict update, without the field defaults (seven arrays) that ``__post_init__`` replaces at once.

    With a ``pool`` (of ``n_agents`` receivers) a small burst's arrays are views of it instead, with the same
    contents.

    ``pbuf`` and ``off`` keep their class defaults (None, -1) until set: with them in the dict (21 keys) every
    burst's attribute reads measurably slower (case4 replay ~+5 %)."""
    b = object.__new__(Burst)
    n = n_keep
    own = pool is None or not 0 < n <= _SMALL_BLOCK  # arrays of its own (else the pool's, set by place)
    b.__dict__.update(
        src=src, pid=pid, payload=payload, measured_at=measured_at, offered_at=offered_at, seq=seq,
        n_agents=n_agents, n_keep=n_keep, cursor=0, end=n, resolved=0, n_open=0,
        min_size=payload.min_size(n) if n else 0, cum=payload.prefix_bytes()[: n + 1],
        tx_end=_unsent(n) if own else None, discarded=np.zeros(n, bool) if own else None,
        state=np.zeros((n, n_agents), np.int8, order="F") if own else None,
        pend=(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)) if own else None, whole=None,
    )  # fmt: skip
    if not own:
        pool.place(b)  # type: ignore[union-attr]
    return b


class BurstPool:
    """Flat arrays holding the per-fragment state of a channel's small bursts, one slot per burst.

    Slot ``i`` holds up to ``S`` fragments (``slot``): a burst in it, at fragment offset ``o = i S`` with ``n <= S``
    kept fragments, owns ``[o, o + n)`` of ``tx_end``, ``discarded`` and ``sizes`` (its payload's first ``n`` sizes)
    and ``[o A, (o + n) A)`` of ``state`` (its column-major (n, A) map) and of the pending buffers ``pf``, ``pd``,
    ``pt``. The burst's arrays are views of them, so the Python code reads and writes the pool and one compiled call
    can walk every burst (:func:`deliver_bursts`). A slot is reused only once its burst is gone (a weak reference
    tells: nothing can read the slot through it any more). When the pool is full, or a burst needs a larger slot,
    new arrays are made and every live burst's segment is copied there, its views re-pointed.

    A pickled pool comes back empty: the unpickled bursts hold copies, not views (:meth:`holds` tells), and are
    settled one by one.
    """

    def __init__(self, n_agents: int) -> None:
        self.n_agents = n_agents
        self.slot, self.n_slots = 0, 0
        self.free: list[int] = []
        self.owners: dict[int, weakref.ref[Burst]] = {}
        self._alloc(0, 0)

    def __reduce__(self) -> tuple[type, tuple[int]]:
        return BurstPool, (self.n_agents,)

    def _alloc(self, slot: int, n_slots: int) -> None:
        """Fresh (uninitialized) arrays for ``n_slots`` slots of ``slot`` fragments; every slot free."""
        cap = slot * n_slots
        na = cap * self.n_agents
        self.slot, self.n_slots = slot, n_slots
        self.tx_end, self.discarded, self.sizes = np.empty(cap), np.empty(cap, bool), np.empty(cap, np.int64)
        self.state = np.empty(na, np.int8)
        self.pf, self.pd, self.pt = np.empty(na, np.int64), np.empty(na, np.int64), np.empty(na)
        self.free = list(range(n_slots - 1, -1, -1))  # (popped from the end: the lowest slot first)
        # Each slot's weak-reference callback, made once (not one partial per burst).
        self.release = [partial(self._release, i) for i in range(n_slots)]
        # Per slot, the payload and count whose first sizes it holds (the same payload is mostly offered again).
        self.filled: dict[int, tuple[SizedPayload, int]] = {}
        # Views of a fresh slot (i, length), nothing pending: what _point gives, kept for the slot's next bursts.
        self.views: dict[tuple[int, int], tuple] = {}

    def holds(self, b: Burst) -> bool:
        """Whether ``b``'s arrays are views of this pool (not copies of them)."""
        return b.off >= 0 and b.tx_end.base is self.tx_end

    def place(self, b: Burst) -> None:
        """Give ``b`` (nothing sent yet) a free slot: the arrays ``new_burst`` would make, as views."""
        n = b.n_keep
        if n > self.slot or not self.free:
            self._grow(n)
        i = self.free.pop()
        self.owners[i] = weakref.ref(b, self.release[i])
        o = b.off = i * self.slot
        views = self.views.get((i, n))
        if views is None:  # (a slot mostly holds bursts of one length: its views are made once)
            self._point(b, o, 0)
            views = self.views[i, n] = (b.tx_end, b.discarded, b.state, b.pbuf, b.pend)
        else:
            b.tx_end, b.discarded, b.state, b.pbuf, b.pend = views
        b.tx_end.fill(np.inf)
        b.discarded.fill(False)
        b.state.fill(0)
        fill = (b.payload, n)
        if self.filled.get(i) != fill:  # (payloads compare by identity; their sizes are read-only)
            self.sizes[o : o + n] = b.payload.sizes[:n]
            self.filled[i] = fill

    def _release(self, i: int, _ref: object) -> None:
        """The burst of slot ``i`` is gone: the slot is free."""
        if self.owners.get(i) is _ref:
            del self.owners[i]
            self.free.append(i)

    def _point(self, b: Burst, o: int, n_pend: int) -> None:
        """Make ``b``'s arrays the views of its segment at ``o`` (its first ``n_pend`` pending arrivals)."""
        n, A = b.n_keep, self.n_agents
        b.tx_end, b.discarded = self.tx_end[o : o + n], self.discarded[o : o + n]
        b.state = self.state[o * A : (o + n) * A].reshape(A, n).T  # column-major (n, A)
        buf = b.pbuf = (self.pf[o * A : (o + n) * A], self.pd[o * A : (o + n) * A], self.pt[o * A : (o + n) * A])
        b.pend = (buf[0][:n_pend], buf[1][:n_pend], buf[2][:n_pend])

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return self.tx_end, self.discarded, self.sizes, self.state, self.pf, self.pd, self.pt

    def _grow(self, n: int) -> None:
        """New arrays with slots of at least ``n`` fragments and at least one free slot; the live bursts moved."""
        live = [(i, b) for i, r in sorted(self.owners.items()) if (b := r()) is not None]
        old = self._arrays()
        old_slot = self.slot
        slot = max(self.slot, 1 << max(n - 1, 0).bit_length())
        self._alloc(slot, max(2 * self.n_slots, 2 * len(live) + 2, 8))
        A = self.n_agents
        taken = set()
        for i, b in live:
            o0, o, k = i * old_slot, i * slot, b.n_keep
            for a_old, a_new, w in zip(old, self._arrays(), (1, 1, 1, A, A, A, A), strict=True):
                a_new[o * w : (o + k) * w] = a_old[o0 * w : (o0 + k) * w]
            pend = b.pend
            # Pending arrivals held elsewhere (left by the numpy path) stay where they are.
            mine = not pend[0].size or pend[0].base is old[4]
            b.off = o
            self._point(b, o, pend[0].size if mine else 0)
            if not mine:
                b.pend = pend
            taken.add(i)
        self.free = [i for i in self.free if i not in taken]


def burst_pool(ch: Channel) -> BurstPool:
    """The channel's :class:`BurstPool` (made on first use)."""
    pool: BurstPool | None = ch.__dict__.get("_burst_pool")
    if pool is None or pool.n_agents != ch.n_agents:
        pool = ch._burst_pool = BurstPool(ch.n_agents)  # type: ignore[attr-defined]
    return pool


@dataclass(frozen=True, eq=False)
class PayloadDelivery:
    """What of one sized payload has reached one receiver so far.

    Attributes:
        src: sender.
        dst: receiver.
        pid: the payload's id (``Channel.send_payload``'s return value).
        payload: the payload.
        measured_at: the measurement time the sender attached.
        head: (n,) which of the first n fragments were handed to the receiver up to now (cumulative);
            none beyond them was (yet). ``arrived`` is the same over all F fragments.
        new_bytes: payload bytes handed over in this ``deliver`` call.
    """

    src: int
    dst: int
    pid: int
    payload: SizedPayload
    measured_at: float
    head: np.ndarray
    new_bytes: int

    @property
    def arrived(self) -> np.ndarray:
        """(F,) fragments handed to the receiver up to now (cumulative); built on first use."""
        full = self.__dict__.get("_arrived")
        if full is None:
            full = np.zeros(self.payload.n_fragments, bool)
            full[: self.head.size] = self.head
            self.__dict__["_arrived"] = full
        return full

    def delivered_tiles(self) -> np.ndarray:
        """(n_tiles,) tiles that arrived."""
        out = np.zeros(self.payload.n_tiles, bool)
        out[self.payload.tiles[: self.head.size][self.head]] = True
        return out

    def delivered_bytes(self) -> int:
        """Payload bytes of the fragments that arrived (cumulative)."""
        return int(self.payload.sizes[: self.head.size][self.head].sum())


def _delivery(b: Burst, dst: int, head: np.ndarray, new_bytes: int) -> PayloadDelivery:
    """``PayloadDelivery(b.src, dst, b.pid, b.payload, b.measured_at, head, new_bytes)``: the same instance
    state, set in one dict update instead of one frozen-dataclass setattr per field (it has no
    ``__post_init__`` to skip)."""
    d = object.__new__(PayloadDelivery)
    d.__dict__.update(
        src=b.src, dst=dst, pid=b.pid, payload=b.payload, measured_at=b.measured_at, head=head, new_bytes=new_bytes
    )
    return d


# ---------------------------------------------------------------------------------------- reception


@cache
def _others(n_agents: int) -> np.ndarray:
    """(A, A) read-only: ``[s, r]`` is whether ``r`` is not ``s`` (a sender's possible receivers)."""
    out = ~np.eye(n_agents, dtype=bool)
    out.flags.writeable = False
    return out


class _Links:
    """What one delivery's bursts share: the receivers present, the lossy models in use, the compiled arrival's
    constants and, per sender, its receivers in range, their distances and its out-of-range receivers (the same
    for all its bursts; every sender's at once on first use, row s: what ``present & (idx != s)`` and
    ``dist <= range`` give for s)."""

    def __init__(self, ch: Channel, present: np.ndarray) -> None:
        self.ch, self.present = ch, present
        cfg = ch.cfg
        self.lossy_model = cfg.loss.model != "none"
        self.radio = ch._radio if ch._radio is not None and ch._radio.lossy else None
        # The compiled arrival's constants, as floats (read once per delivery, not once per burst).
        self.lat, self.js, self.max_age = float(cfg.latency_s), float(cfg.jitter_s), float(cfg.max_age_s)
        self.links: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}
        self.rows: tuple[np.ndarray, np.ndarray, np.ndarray, list[bool]] | None = None

    def all_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[bool]]:
        """(A, A) distances, receivers in range and out of range of every sender, and whether each has any of
        the latter (computed on first use)."""
        if self.rows is None:
            ch = self.ch
            dist_all = np.where(ch._pos_known[:, None], ch._dist, np.inf)
            rx_all = self.present[None, :] & _others(ch.n_agents)
            in_all = rx_all & (dist_all <= ch.cfg.comm_range_m)
            oor_all = rx_all & ~in_all
            self.rows = dist_all, in_all, oor_all, oor_all.any(axis=1).tolist()
        return self.rows

    def masks(self, kernels: ModuleType) -> tuple[np.ndarray, np.ndarray]:
        """(A, A) receivers in range and out of range of every sender, as :meth:`all_rows` gives them: its rows
        when made, else one compiled pass (:func:`refpts_env.comm._scheduler_kernels.link_masks`)."""
        if self.rows is not None:
            return self.rows[1], self.rows[2]
        ch = self.ch
        A = ch.n_agents
        in_all, oor_all = np.empty((A, A), bool), np.empty((A, A), bool)
        kernels.link_masks(ch._pos_known, ch._dist, self.present, float(ch.cfg.comm_range_m), in_all, oor_all)
        return in_all, oor_all

    def of(self, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(receivers in range ascending, their distances, the out-of-range mask or None if there is none)."""
        link = self.links.get(s)
        if link is not None:
            return link
        dist_all, in_all, oor_all, oor_any = self.all_rows()
        dst_s = np.flatnonzero(in_all[s])
        link = self.links[s] = (dst_s, dist_all[s][dst_s], oor_all[s] if oor_any[s] else None)
        return link


#: What :func:`_decide` hands to the arrival: fragments, receivers, the loss model's mask, the radio's draws.
_Spec = tuple["np.ndarray | slice", np.ndarray, "np.ndarray | None", "tuple[np.ndarray, np.ndarray, np.ndarray] | None"]


def _decide(ch: Channel, b: Burst, now: float, links: _Links, kernels: ModuleType | None) -> _Spec | None:
    """Advance ``b``'s decided frontier to the fragments whose airtime ended by ``now``; count the out-of-range
    receivers and draw the losses of those fragments. Returns what :func:`_arrive` needs (None: nothing arrives)."""
    lo, hi = b.resolved, b.cursor
    if hi <= lo:
        return None
    if kernels is not None and hi - lo <= _SMALL_BLOCK:  # the frontier and the fragments before it, one pass
        fidx = np.empty(hi - lo, np.int64)
        k, n = kernels.frontier(b.tx_end, b.discarded, lo, hi, now, fidx)
        if k == lo:
            return None
        b.resolved = k
        b.whole = None  # more fragments decided: only _arrive's first decision sets it again
        # The fragments to decide: a slice when none was discarded (no index array of a whole map).
        frag: np.ndarray | slice = slice(lo, k) if n == k - lo else fidx[:n]
    else:
        # ``done = tx_end[lo:hi] <= now`` is needed only when its last entry is False (then the first False).
        k = hi if b.tx_end[hi - 1] <= now else lo + int(np.argmin(b.tx_end[lo:hi] <= now))
        if k == lo:
            return None
        b.resolved = k
        b.whole = None  # more fragments decided: only _arrive's first decision sets it again
        gone = b.discarded[lo:k]
        frag = lo + np.flatnonzero(~gone) if gone.any() else slice(lo, k)
        n = frag.size if isinstance(frag, np.ndarray) else k - lo
    if n == 0:
        return None
    dst, dist_dst, oor = links.of(b.src)
    if oor is not None:
        ch._c_oor[b.src, oor] += n  # their state stays UNDECIDED: never handed over
    if dst.size == 0:
        return None
    lost = ch._loss.lost_burst(b.src, dst, dist_dst, n, ch._rng) if links.lossy_model else None
    radio = links.radio
    if radio is None:
        return frag, dst, lost, None
    tot = b.cum[k] - b.cum[lo] if n == k - lo else b.payload.sizes[frag].sum()
    sen, p = radio.loss_probability(b.src, dst, np.array([_mean_airtime(ch, tot, n)]))
    return frag, dst, lost, (sen, p, ch._rng.random((n, dst.size)))


def _mean_airtime(ch: Channel, tot: int | np.integer, n: int) -> float:
    """The airtime of a fragment of ``n`` fragments' mean size (``tot`` bytes in all), what the radio's loss
    probability takes: the mean as ``sizes[frag].mean()`` gives it (integer sums are exact in float64), the
    airtime as ``cfg.airtime`` computes it, in plain floats (the same IEEE operations)."""
    cfg = ch.cfg
    return (float(tot) / n + cfg.overhead_bytes) * 8.0 / cfg.capacity_bps + cfg.phy_preamble_s


def _span(ch: Channel, b: Burst, frag: np.ndarray | slice, now: float) -> tuple[int, int, int, bool, bool]:
    """``(f0, f1, n, contiguous, in_time)`` of fragments ``frag``: they lie in ``[f0, f1)``, ``n`` of them
    (``contiguous``: all of that range), and ``in_time``: every one surely arrives by ``now``, in time."""
    if isinstance(frag, slice):
        f0, f1 = int(frag.start), int(frag.stop)
        n = f1 - f0
    else:
        n = frag.size
        f0, f1 = int(frag[0]), int(frag[-1]) + 1
    cfg = ch.cfg
    last = float(b.tx_end[f1 - 1]) + cfg.latency_s + ch._jitter_max  # (tx_end[frag][-1]: the fragments ascend)
    return f0, f1, n, f1 - f0 == n, last <= now and last - b.measured_at <= cfg.max_age_s


def _latency_draws(ch: Channel, size: int, in_time: bool, kernels: ModuleType) -> tuple[int, np.ndarray]:
    """The compiled arrival's latency mode and its ``size`` draws: the same draws as the numpy branch of
    :func:`_arrive` (none without jitter: every arrival is ``te + latency_s``); the uniform latency's two
    operations are the kernel's, the truncated normal's inverse CDF stays numpy's."""
    if in_time:
        return kernels.LAT_IN_TIME, _NO_SAMPLES
    mode = _latency_mode(ch, kernels)
    if mode == kernels.LAT_FIXED:
        return mode, _NO_SAMPLES
    if mode == kernels.LAT_UNIFORM:
        return mode, ch._rng.random(size)
    return mode, ch._sample_latency(size)


def _latency_mode(ch: Channel, kernels: ModuleType) -> int:
    """The compiled arrival's latency mode of fragments not surely in time (LAT_FIXED, LAT_UNIFORM, LAT_SAMPLES)."""
    jitter = ch.cfg.jitter
    if jitter == "none":
        return kernels.LAT_FIXED
    return kernels.LAT_UNIFORM if jitter == "uniform" else kernels.LAT_SAMPLES


def _arrive(
    ch: Channel,
    b: Burst,
    frag: np.ndarray | slice,
    dst: np.ndarray,
    lost: np.ndarray | None,
    now: float,
    radio: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> None:
    """Arrival, lateness and the state of fragments ``frag`` (indices, or a slice of them) at receivers ``dst``.

    ``lost``: the loss model's (n, R) mask; ``radio``: the radio's ``(sen, p, u)``, receivers that cannot sense
    the sender, loss probabilities (R, 1) and the (n, R) draws: a fragment is also lost where ``sen | (u < p)``.
    Counts are sums of the masks (integers: the same whatever the order).
    """
    cfg = ch.cfg
    R = dst.size
    f0, f1, n, contiguous, in_time = _span(ch, b, frag, now)
    plain = in_time and lost is None and radio is None and contiguous  # one block ARRIVED: numpy's slice below
    if not plain and n <= _SMALL_BLOCK and (kernels := scheduler_kernels()) is not None:
        _arrive_compiled(ch, b, frag, f0, n, contiguous, dst, lost, radio, in_time, now, kernels)
        return
    if radio is not None:
        sen, p, u = radio
        extra = sen[None, :] | (u < p[:, 0][None, :])
        lost = extra if lost is None else lost | extra
    te = b.tx_end[f0:f1] if contiguous else b.tx_end[frag]
    arrive = None
    if in_time:
        # Every fragment is surely in, in time: no latency draw needed.
        if lost is None:
            if contiguous:
                b.state[f0:f1, dst] = ARRIVED
                if f0 == 0 and f1 == b.resolved:  # the first decision, none discarded: every pair so far ARRIVED
                    b.whole = dst
                b.n_open += n * R
                ch._count_bins(b.src, dst, n, np.full(R, n))
                return
            state = np.full((n, R), ARRIVED, np.int8)
            drop_cnt = np.zeros(R, np.int64)
        else:
            drop_cnt = lost.sum(axis=0)
            ch._c_loss[b.src, dst] += drop_cnt
            state = np.full((n, R), ARRIVED, np.int8)
            state[lost] = DROPPED
        pending = None
    else:
        if cfg.jitter == "none":
            arrive = np.repeat((te + cfg.latency_s)[:, None], R, axis=1)
        else:
            arrive = te[:, None] + ch._sample_latency(n * R).reshape(n, R)
        drop = arrive - b.measured_at > cfg.max_age_s  # late
        if lost is not None:
            lost_cnt = lost.sum(axis=0)
            drop |= lost
        drop_cnt = drop.sum(axis=0)
        # Late but not lost: lateness counts only for fragments the loss spared.
        ch._c_expired[b.src, dst] += drop_cnt if lost is None else drop_cnt - lost_cnt
        if lost is not None:
            ch._c_loss[b.src, dst] += lost_cnt
        pending = ~drop & (arrive > now)
        state = np.full((n, R), ARRIVED, np.int8)
        state[drop] = DROPPED
        state[pending] = PENDING
    ok_cnt = n - drop_cnt
    ch._count_bins(b.src, dst, n, ok_cnt)
    if contiguous:
        b.state[f0:f1, dst] = state
    else:
        b.state[frag[:, None], dst[None, :]] = state  # type: ignore[index]  # not contiguous: an index array
    b.n_open += n * R - int(drop_cnt.sum())
    if pending is not None:
        pf, pd = np.nonzero(pending)
        if pf.size:
            b.pend = (
                np.concatenate([b.pend[0], f0 + pf if contiguous else frag[pf]]),  # type: ignore[index]
                np.concatenate([b.pend[1], dst[pd]]),
                np.concatenate([b.pend[2], arrive[pf, pd]]),
            )


def _arrive_compiled(
    ch: Channel,
    b: Burst,
    frag: np.ndarray | slice,
    f0: int,
    n: int,
    contiguous: bool,
    dst: np.ndarray,
    lost: np.ndarray | None,
    radio: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    in_time: bool,
    now: float,
    kernels: ModuleType,
) -> None:
    """:func:`_arrive` compiled (:func:`refpts_env.comm._scheduler_kernels.arrive`): the same draws, losses, states,
    counts, distance-bin counts and pending list (``in_time``: every fragment surely in, in time, no draw)."""
    cfg = ch.cfg
    R = dst.size
    mode, draws = _latency_draws(ch, n * R, in_time, kernels)
    if in_time:  # nothing can be pending
        pf, pd, pt = _NO_FRAG, _NO_FRAG, _NO_SAMPLES
    else:
        pf, pd, pt = np.empty(n * R, np.int64), np.empty(n * R, np.int64), np.empty(n * R)
    sen, p, u = _NO_RADIO if radio is None else radio
    s = b.src
    m, dropped = kernels.arrive(
        b.tx_end, f0, _NO_FRAG if contiguous else frag, n, float(cfg.latency_s),
        float(cfg.jitter_s), draws, mode, _NO_LOST if lost is None else lost, lost is not None, sen, p, u,
        radio is not None, float(b.measured_at), float(cfg.max_age_s), float(now), dst, b.state, pf, pd, pt,
        ch._c_expired[s], ch._c_loss[s], ch._dist_bin[s], ch._c_tried[s], ch._c_ok[s],
    )  # fmt: skip
    b.n_open += n * R - dropped
    if m:
        p0, p1, p2 = b.pend
        if p0.size:
            b.pend = (np.concatenate([p0, pf[:m]]), np.concatenate([p1, pd[:m]]), np.concatenate([p2, pt[:m]]))
        else:  # nothing pending yet: this call's buffers are the burst's own
            b.pend = (pf[:m], pd[:m], pt[:m])


_NO_SAMPLES = np.zeros(0)
_NO_FRAG = np.zeros(0, np.int64)
_NO_LOST = np.zeros((0, 0), bool)
_NO_RADIO = (np.zeros(0, bool), np.zeros((0, 1)), np.zeros((0, 0)))


def _hand_over(ch: Channel, b: Burst, dst: int, head: np.ndarray, k: int, nb: int, out: list[PayloadDelivery]) -> None:
    """Count ``k`` fragments (``nb`` bytes) of ``b`` handed to ``dst``; append its delivery (head ``head``)."""
    ch._c_deliv_p[b.src, dst] += k
    ch._c_deliv_b[b.src, dst] += nb
    if b.measured_at > ch._newest_measured[b.src, dst]:
        ch._newest_measured[b.src, dst] = b.measured_at
    out.append(_delivery(b, dst, head, nb))


def _hand_over_whole(
    ch: Channel, b: Burst, dsts: list[int], hi: int, present: np.ndarray, out: list[PayloadDelivery]
) -> None:
    """Hand over fragments ``[0, hi)`` of ``b``, every one ARRIVED at each of ``dsts`` (ascending) and none
    elsewhere: their columns turn RETURNED (DROPPED: the receiver left) whole and their heads are all True,
    what the block passes of :func:`_collect` give."""
    heads = np.ones((hi, len(dsts)), bool, order="F")
    blk = b.state
    nb = int(b.cum[hi])
    for i, dst in enumerate(dsts):
        b.n_open -= hi
        if not present[dst]:
            blk[:hi, dst] = DROPPED
            continue
        blk[:hi, dst] = RETURNED
        _hand_over(ch, b, dst, heads[:, i], hi, nb, out)


def deliver_bursts(ch: Channel, now: float, present: np.ndarray) -> list[PayloadDelivery]:
    """Decide range, loss and arrival of every fragment whose airtime ended by ``now``, then hand over every
    fragment that arrived by ``now`` at a receiver present now; forget finished bursts.

    Burst after burst: a burst's reception and hand-over touch only its own arrays and counters that no other
    step here reads (the draws keep their order), so deciding every burst before handing any over gives the same.
    With numba a small burst's arrival and hand-over are one call (:func:`_settle`); otherwise
    :func:`_arrive` and :func:`_collect`."""
    out: list[PayloadDelivery] = []
    links = _Links(ch, present)
    kernels = scheduler_kernels()
    pool = _pool_of(ch, links, kernels)
    if pool is not None:
        _settle_pool(ch, pool, now, links, out, kernels)  # type: ignore[arg-type]  # (finished ones forgotten)
        return out
    work = None if kernels is None else np.empty(3 * ch.n_agents, np.int64)
    for b in ch._bursts:
        spec = _decide(ch, b, now, links, kernels)
        if work is not None and b.cursor <= _SMALL_BLOCK:
            _settle(ch, b, spec, now, links, out, kernels, work)  # type: ignore[arg-type]
            continue
        if spec is not None:
            frag, dst, lost, radio = spec
            _arrive(ch, b, frag, dst, lost, now, radio)
        _collect(ch, b, now, present, out, kernels)
    _forget_done(ch)
    return out


def _forget_done(ch: Channel) -> None:
    """Drop the finished bursts from the channel's list."""
    keep = []
    for b in ch._bursts:
        if not b.done:
            keep.append(b)
        else:
            _forget(ch, b)
    ch._bursts = keep


def _forget(ch: Channel, b: Burst) -> None:
    """``b`` is done and leaves the channel's list: if its tail was discarded unsent, the channel stays on its
    vectorized scheduler. (Such a burst used to stay listed for the rest of the episode and kept the channel there;
    the flag keeps that choice: the same results, bit for bit.)"""
    if b.cursor < b.end:
        ch._vector_sticky = True


def _pool_of(ch: Channel, links: _Links, kernels: ModuleType | None) -> BurstPool | None:
    """The channel's pool when one compiled pass can settle every burst (:func:`_settle_pool`): numba, no loss
    model drawing between the bursts (the radio's draws are taken ahead, in order: :func:`_pool_radio`; not with
    ``_POOL_RADIO`` off), every burst in the pool, its pending arrivals in the pool's buffers. Else None (burst
    after burst)."""
    pool: BurstPool | None = ch.__dict__.get("_burst_pool")
    if kernels is None or pool is None or not pool.owners or links.lossy_model:
        return None
    if links.radio is not None and not _POOL_RADIO:
        return None
    pf = pool.pf
    for b in ch._bursts:
        if not pool.holds(b) or (b.pend[0].size and b.pend[0].base is not pf):
            return None
    return pool


def _settle_pool(
    ch: Channel, pool: BurstPool, now: float, links: _Links, out: list[PayloadDelivery], kernels: ModuleType
) -> None:
    """What :func:`_decide` then :func:`_settle` do burst after burst, for every burst of ``pool`` in two compiled
    calls (:func:`refpts_env.comm._scheduler_kernels.frontiers` and ``settle_pool``): the same frontiers,
    out-of-range counts, draws (the latency draws of all bursts in one call: the same stream, in the same order;
    with the radio, each burst's radio draws before its latency draws: :func:`_pool_radio`; nothing else draws
    here), states, counters, pending arrivals and deliveries; then what :func:`_forget_done`
    does (the finished bursts leave the channel's list), in the same pass over the bursts."""
    bs = ch._bursts
    A, k_ = ch.n_agents, kernels
    rows = [(b.off, b.resolved, b.cursor, b.n_keep, b.src, b.n_open, b.pend[0].size) for b in bs]
    bi = np.array(rows, np.int64)
    meas = np.array([b.measured_at for b in bs], np.float64)
    in_all, oor_all = links.masks(kernels)
    fr = np.empty((len(bs), 4), np.int64)
    total, n_draws = k_.frontiers(
        bi, meas, pool.tx_end, pool.discarded, now, in_all, oor_all, ch._c_oor, links.lat, float(ch._jitter_max),
        links.max_age, np.empty(_SMALL_BLOCK, np.int64), fr,
    )  # fmt: skip
    frl = fr.tolist()
    if links.radio is None:
        mode, draws = _latency_draws(ch, n_draws, False, kernels)  # (rng.random(0) draws nothing)
        rad_sen, rad_p = _NO_RADIO[0], _NO_SAMPLES
    else:
        mode, draws, rad_sen, rad_p = _pool_radio(ch, links.radio, bs, rows, frl, in_all, n_draws, kernels)
    ret = np.empty(total * A, bool)
    bo = np.empty((len(bs), 4), np.int64)
    out_d, out_nb = np.empty(len(bs) * A, np.int64), np.empty(len(bs) * A, np.int64)
    n_out = k_.settle_pool(
        bi, meas, fr, pool.tx_end, pool.discarded, pool.state, pool.pf, pool.pd, pool.pt, pool.sizes, now, in_all,
        links.lat, links.js, draws, mode, links.max_age, ch._c_expired, ch._c_loss, ch._dist_bin, ch._c_tried,
        ch._c_ok, links.present, ret, ch._c_deliv_p, ch._c_deliv_b, ch._newest_measured, bo, out_d, out_nb,
        links.radio is not None, rad_sen, rad_p,
    )  # fmt: skip
    hand = zip(out_d[:n_out].tolist(), out_nb[:n_out].tolist(), strict=True)  # (in burst order)
    i_lo, i_cur, i_pend = k_.BI_RESOLVED, k_.BI_CURSOR, k_.BI_PEND  # (from the Python rows: no fancy index of bi)
    new = object.__new__
    keep = []
    for b, row, (k, *_), (n_open, n_pend2, n_sel, rp) in zip(bs, rows, frl, bo.tolist(), strict=True):
        lo, n_pend = row[i_lo], row[i_pend]
        if k > lo:
            b.resolved = k
            b.whole = None
        b.n_open = n_open
        if n_pend2 != n_pend:
            p0, p1, p2 = b.pbuf  # type: ignore[misc]
            b.pend = (p0[:n_pend2], p1[:n_pend2], p2[:n_pend2])
        if n_open or k < row[i_cur] or b.has_waiting:  # not done (Burst.done): kept
            keep.append(b)
        else:
            _forget(ch, b)
        if not n_sel:
            continue
        # _delivery of each of its receivers (head: its column of the burst's (k, A) block of ret): one field
        # dict, the burst's fields read once, copied into each record.
        fields = {"src": b.src, "dst": 0, "pid": b.pid, "payload": b.payload, "measured_at": b.measured_at}
        for _, (d, nb) in zip(range(n_sel), hand, strict=False):  # (its n_sel next ones)
            c = rp + d * k
            fields["dst"], fields["head"], fields["new_bytes"] = d, ret[c : c + k], nb
            rec = new(PayloadDelivery)
            rec.__dict__.update(fields)
            out.append(rec)
    ch._bursts = keep


def _pool_radio(
    ch: Channel,
    radio: Radio,
    bs: list[Burst],
    rows: list[tuple[int, ...]],
    frl: list[list[int]],
    in_all: np.ndarray,
    n_lat: int,
    kernels: ModuleType,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """What :func:`_decide` asks of the radio and :func:`_settle` draws for every burst of the pool, for
    ``settle_pool``: its latency mode, the draws (per burst with fragments to decide, in burst order: its radio
    draws ``(n, R)`` row-major, then its ``n_lat`` share of latency draws if any; the stream's order), and the
    receivers' sensing misses and loss probabilities (the next ``R`` per such burst, flat).

    The radio's terms of all bursts come from one ``Radio.packet_losses`` call (per row what ``loss_probability``
    gives a burst's receiver at its mean fragment's airtime: the same bits), and the radio draws nothing from the
    channel's generator, so asking it first changes no draw. Uniform or no jitter need one ``rng.random`` for every
    burst (a Generator's ``random(a)`` then ``random(b)`` give the values of ``random(a + b)``), the truncated
    normal one pair of calls per burst."""
    # One row per (burst, receiver): sender, receiver (in_all's row ascending: _Links.of's receivers), airtime.
    srcs: list[int] = []
    dsts: list[int] = []
    airs: list[float] = []
    n_rows: list[tuple[int, bool]] = []  # per burst deciding fragments: its n R, whether it draws latencies
    rx = in_all.tolist()
    of: dict[int, list[int]] = {}  # (a sender's receivers, the same for all its bursts)
    i_lo = kernels.BI_RESOLVED
    for b, row, (k, n, spec, in_time) in zip(bs, rows, frl, strict=True):
        if not spec:
            continue
        lo, s = row[i_lo], b.src
        dst = of.get(s)
        if dst is None:
            dst = of[s] = [r for r, inr in enumerate(rx[s]) if inr]
        # (_decide's sum: of its fragments not discarded; integer sums, the same in any order)
        tot = b.cum[k] - b.cum[lo] if n == k - lo else b.payload.sizes[lo:k][~b.discarded[lo:k]].sum()
        n_r = len(dst)
        srcs += [s] * n_r
        dsts += dst
        airs += [_mean_airtime(ch, tot, n)] * n_r
        n_rows.append((n * n_r, not in_time))
    if not n_rows:
        mode, draws = _latency_draws(ch, n_lat, False, kernels)
        return mode, draws, _NO_RADIO[0], _NO_SAMPLES
    sen, p = radio.packet_losses(np.array(srcs, np.int64), np.array(dsts, np.int64), np.array(airs))
    mode = _latency_mode(ch, kernels)
    rng = ch._rng
    if mode == kernels.LAT_SAMPLES:
        parts = []
        for nr, late in n_rows:
            parts.append(rng.random(nr))
            if late:
                parts.append(ch._sample_latency(nr))
        draws = np.concatenate(parts)
    else:
        n_u = sum(nr for nr, _ in n_rows)
        draws = rng.random(n_u + (n_lat if mode == kernels.LAT_UNIFORM else 0))
    return mode, draws, sen, p


def _settle(
    ch: Channel,
    b: Burst,
    spec: _Spec | None,
    now: float,
    links: _Links,
    out: list[PayloadDelivery],
    kernels: ModuleType,
    work: np.ndarray,
) -> None:
    """:func:`_arrive` (compiled) then :func:`_collect` of ``b`` in one call
    (:func:`refpts_env.comm._scheduler_kernels.settle`): the same draws, states, counters, pending arrivals and
    deliveries. The pending arrivals live in buffers of the burst (``pbuf``) that ``pend`` views.

    ``links``: this delivery's links, receivers present and constants; ``work``: (3 A,) scratch for the kernel's
    per-receiver counts, bytes and receivers handed to."""
    if spec is None and not (b.n_open and b.resolved):  # nothing arrives, nothing to hand over
        return
    s, A = b.src, b.n_agents
    if spec is None:
        n, f0, fidx, dst, lost, radio, in_time = 0, 0, _NO_FRAG, _NO_FRAG, None, None, True
    else:
        frag, dst, lost, radio = spec
        f0, _, n, contiguous, in_time = _span(ch, b, frag, now)
        fidx = _NO_FRAG if contiguous else frag
    mode, draws = _latency_draws(ch, n * dst.size, in_time, kernels)
    pf, pd, pt = b.pend
    n_pend = pf.size
    buf = b.pbuf
    moved = False
    if not in_time or n_pend:  # pending arrivals possible: the burst's buffers, holding the pending ones first
        if buf is None:
            cap = b.n_keep * A  # a (fragment, receiver) pair is pending once at most
            buf = b.pbuf = (np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap))
        if n_pend and pf.base is not _owner(buf[0]):  # (left by the other code paths: copied in)
            buf[0][:n_pend], buf[1][:n_pend], buf[2][:n_pend] = pf, pd, pt
            moved = True
        pf, pd, pt = buf
    hi = b.resolved
    ret = np.empty((hi, A), bool, order="F")
    sen, p, u = _NO_RADIO if radio is None else radio
    n_open, n_pend2, n_sel = kernels.settle(
        b.tx_end, f0, fidx, n, links.lat, links.js, draws, mode,
        _NO_LOST if lost is None else lost, lost is not None, sen, p, u, radio is not None, float(b.measured_at),
        links.max_age, now, dst, b.state, pf, pd, pt, n_pend, s, ch._c_expired, ch._c_loss,
        ch._dist_bin, ch._c_tried, ch._c_ok, b.n_open, hi, b.payload.sizes, links.present, ret, work, ch._c_deliv_p,
        ch._c_deliv_b, ch._newest_measured,
    )  # fmt: skip
    b.n_open = n_open
    if n_pend2 != n_pend or moved:
        b.pend = (pf[:n_pend2], pd[:n_pend2], pt[:n_pend2])
    if n_sel:
        w = work.tolist()
        for dst_i in w[2 * A : 2 * A + n_sel]:
            out.append(_delivery(b, dst_i, ret[:, dst_i], w[A + dst_i]))


def _collect(
    ch: Channel, b: Burst, now: float, present: np.ndarray, out: list[PayloadDelivery], kernels: ModuleType | None
) -> None:
    """Hand over every fragment of ``b`` that arrived by ``now`` at a receiver present now.

    With numba a small block is handed over by :func:`refpts_env.comm._scheduler_kernels.collect` (the same
    counts, bytes, states and heads as the numpy code below it)."""
    hi = b.resolved
    whole, b.whole = b.whole, None  # (what arrived is handed over now)
    if kernels is not None and 0 < hi <= _SMALL_BLOCK and b.n_open:
        # Compiled: the due pending arrivals, then counts, bytes, states and heads, in one pass. (Pending
        # pairs are open and resolved: a burst outside this test has none.)
        A = b.n_agents
        counts_a, nbytes_a, sel = np.empty(A, np.int64), np.empty(A, np.int64), np.empty(A, np.int64)
        ret = np.empty((hi, A), bool, order="F")
        s = b.src
        pf, pd, pt = b.pend
        total, n_sel, n_pend = kernels.collect(
            b.state, hi, b.payload.sizes, present, counts_a, nbytes_a, ret, sel,
            ch._c_deliv_p[s], ch._c_deliv_b[s], ch._newest_measured[s], float(b.measured_at), pf, pd, pt, now,
        )  # fmt: skip
        if n_pend < pf.size:  # the ones not due yet, in order, moved to the front by the kernel
            b.pend = (pf[:n_pend], pd[:n_pend], pt[:n_pend])
        if not total:
            return
        b.n_open -= total  # (the kernel dropped what reached a receiver that left, and counted the rest)
        if n_sel:
            nbytes = nbytes_a.tolist()
            for dst in sel[:n_sel].tolist():
                out.append(_delivery(b, dst, ret[:, dst], nbytes[dst]))
        return
    pf, pd, pt = b.pend
    if pf.size:
        due = pt <= now
        if due.all():
            b.state[pf, pd] = ARRIVED
            b.pend = (pf[:0], pd[:0], pt[:0])
        elif due.any():
            b.state[pf[due], pd[due]] = ARRIVED
            b.pend = (pf[~due], pd[~due], pt[~due])
    if hi == 0 or b.n_open == 0:
        return
    blk = b.state[:hi]  # a view: column-major, one column per receiver
    if whole is not None and hi > _SMALL_BLOCK:
        # Every fragment arrived at once at these receivers and nothing else happened: the scans below
        # would find counts of ``hi`` there and nothing elsewhere.
        _hand_over_whole(ch, b, whole.tolist(), hi, present, out)
        return
    arrived = blk == ARRIVED
    if hi <= _SMALL_BLOCK:
        # Every receiver's count and bytes in one reduction each (integer sums: exact in any order).
        counts = arrived.sum(axis=0).tolist()
        dsts = [d for d, k in enumerate(counts) if k]
        if not dsts:
            return
        nbytes = (b.payload.sizes[:hi] @ arrived).tolist()
    else:  # a big block (a payload kept whole): per receiver, most often every fragment at once
        dsts = np.flatnonzero(arrived.any(axis=0)).tolist()
        if not dsts:
            return
        counts, nbytes = [0] * blk.shape[1], [0] * blk.shape[1]
        for d in dsts:
            got = arrived[:, d]
            counts[d] = k = int(np.count_nonzero(got))
            nbytes[d] = int(b.cum[hi]) if k == hi else int(b.payload.sizes[:hi][got].sum())
        if all(counts[d] == hi for d in dsts):
            _hand_over_whole(ch, b, dsts, hi, present, out)
            return
    blk += arrived.view(np.int8)  # ARRIVED -> RETURNED, every receiver at once
    ret = blk == RETURNED  # fresh each call: its columns are the deliveries' heads
    for dst in dsts:
        k = counts[dst]
        b.n_open -= k
        if not present[dst]:  # its receiver left before the packets reached it
            blk[:, dst][arrived[:, dst]] = DROPPED
            continue
        _hand_over(ch, b, dst, ret[:, dst], k, nbytes[dst], out)


__all__ = ["Burst", "BurstPool", "PayloadDelivery", "burst_pool", "deliver_bursts", "new_burst"]
