"""A lossy, bandwidth-limited, delayed V2V broadcast channel (byte-agnostic).

Every packet a sender offers is broadcast to every other present agent within
``comm_range_m``. The model is a small discrete-event simulation driven by the
times the caller passes in:

1. **Queueing.** ``send(now, ...)`` appends the packets to the sender's own FIFO
   transmit queue (its radio buffer). With ``medium="shared"`` all stations contend
   for one medium whose airtime they share (CSMA-like, without collisions):
   transmissions are serialized, in offer order when there is no contention, and
   packet by packet round robin among stations that are all waiting (802.11 DCF is
   fair per packet in the long run), so one big sender cannot starve the others.
   With ``"per_sender"`` each station has its own transmitter at ``capacity_bps``.
2. **Airtime.** A packet occupies the medium for ``(payload + overhead_bytes) * 8 /
   capacity_bps`` seconds (1,394 B + 44 B at 6 Mb/s = 1.92 ms), starting when it
   reaches the head of its queue and the medium is free. Its ``sent_at`` is that start.
3. **Backlog limit.** When the packets *waiting* in a station's queue (not yet on air)
   exceed ``queue_limit_s`` seconds of airtime or ``queue_limit_bytes`` on-air bytes,
   the stalest are dropped first (smallest ``measured_at``; among equally stale ones the
   last offered, so a message loses its tail, where a sharing policy puts its least
   confident objects): cause "queue". A packet that reaches the air but could not arrive within
   ``max_age_s`` of ``measured_at`` even at the base latency is discarded without
   using airtime: cause "expired" (counted per sender).
4. **Reception.** When a packet's airtime has ended, the next ``deliver`` call decides
   its fate for each present receiver using the positions passed to *that* call:
   farther than ``comm_range_m`` -> "out_of_range"; else the loss model
   (:mod:`refpts_env.comm.loss`) may drop it -> "loss"; else it arrives at
   ``airtime end + latency`` with ``latency = latency_s + jitter`` drawn per delivery,
   and is dropped as "expired" if ``arrived_at - measured_at > max_age_s``.
   ``deliver(now)`` returns every packet that arrived at or before ``now`` and was
   not returned before, ordered by arrival time.

Time semantics for the env (5 Hz frames, 2-20 ms latencies). Two clean patterns:

* *Next frame* (default, simplest): at frame time ``t`` call ``deliver(t, ...)``
  first (everything that arrived since the previous frame), then perceive, then
  ``send(t, src, packets, measured_at=t)``. A message is used one frame (0.2 s)
  after it was measured, whatever the latency; fusion should propagate it by its
  age (``compensate_delay`` in :func:`refpts_env.fusion.align.align_to_ego`). Positions in
  ``deliver`` are then up to one frame late (a few metres at highway speed), small
  against a PDR curve tens of metres wide.
* *Same frame* (what ``refpts_env.pipeline`` does): ``send(t, ...)`` then
  ``deliver(t + deadline, ...)`` with a fusion deadline below the frame period (the
  scenario's ``comm.fusion_deadline_s``; the channel itself has no deadline): what made
  it by the deadline is fused in the same frame, the rest still arrives (late, with its
  true ``arrived_at``) at the next call.

Range and loss use the latest known position of each agent (a sender that has
left keeps its last position until its queued packets are resolved).

Capacity guarantee (the definition tested): on-air bytes (payload + overhead) whose
airtime lies inside any window of length ``T`` never exceed ``capacity_bps * T / 8``
for the medium (``shared``) or for each sender (``per_sender``); every receiver
therefore gets at most that many bytes per window.

All randomness (loss, jitter, Gilbert-Elliott states) comes from the one generator
given at construction, consumed in a fixed order: same seed and same calls, same
deliveries, bit for bit.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from itertools import chain
from types import ModuleType

import numpy as np
from scipy.special import ndtr, ndtri

from refpts_env.comm.bursts import Burst, PayloadDelivery, burst_pool, deliver_bursts, new_burst
from refpts_env.comm.channel_config import (
    _TRUNC_SIGMAS,
    DROP_CAUSES,
    ChannelConfig,
    ChannelError,
    Delivery,
    new_delivery,
)
from refpts_env.comm.contention import ContentionModel
from refpts_env.comm.loss import NoLoss, make_loss_model
from refpts_env.comm.medium import Radio
from refpts_env.comm.payloads import SizedPayload
from refpts_env.comm.report import ChannelReport
from refpts_env.comm.scheduler import advance_loop, advance_vector, enforce_limit
from refpts_env.frozen import frozen_record
from refpts_env.kernels import radio_kernels
from refpts_env.types import WorldState

#: ``ndtr(_TRUNC_SIGMAS) - 0.5``, the truncated half-normal's mass (a constant: computed once).
_TRUNC_HALF = ndtr(_TRUNC_SIGMAS) - 0.5
_NO_DST = np.zeros(0, np.int64)  # no receiver in range (read-only: shared)
_NO_DST.flags.writeable = False

__all__ = [
    "DROP_CAUSES",
    "Channel",
    "ChannelConfig",
    "ChannelError",
    "ChannelReport",
    "Delivery",
    "PayloadDelivery",
]


@dataclass(slots=True)
class _Pkt:
    src: int
    data: bytes
    air_bytes: int
    measured_at: float
    offered_at: float
    seq: int
    tx_start: float = math.nan
    tx_end: float = math.nan


#: A packet's arrival at one receiver: ``(arrived_at, seq, dst, packet)``; tuples sort by arrival, offer order
#: and receiver (each packet's (seq, dst) is unique: the packet itself is never compared).
_Arrival = tuple[float, int, int, _Pkt]


class Channel:
    """Broadcast V2V channel for ``n_agents`` agents (indices of ``possible_agents``).

    Args:
        cfg: the channel configuration.
        n_agents: number of possible agents A (fixed for the episode).
        rng: the channel's own generator (e.g. ``SeedStreams(seed).generator("channel")``). The radio
            (propagation, background stations) draws from a child spawned from it, so turning the
            radio on does not shift the channel's own draws.
        contention: a prebuilt :class:`~refpts_env.comm.contention.ContentionModel` to share its tables
            between episodes (built on first use when None).

    See the module docstring for the time semantics.
    """

    def __init__(
        self,
        cfg: ChannelConfig,
        n_agents: int,
        rng: np.random.Generator,
        *,
        contention: ContentionModel | None = None,
    ) -> None:
        if isinstance(n_agents, bool) or not isinstance(n_agents, (int, np.integer)) or n_agents < 1:
            raise ChannelError(f"n_agents must be a positive integer, got {n_agents!r}")
        if not isinstance(rng, np.random.Generator):
            raise ChannelError(f"rng must be a numpy Generator, got {type(rng).__name__}")
        self.cfg = cfg
        self.n_agents = A = int(n_agents)
        self._rng = rng
        self._loss = make_loss_model(cfg.loss, A)
        # One transmit queue (radio buffer) per station; a server is a medium those stations contend for.
        self._queues: list[deque[_Pkt]] = [deque() for _ in range(A)]
        self._servers: list[tuple[int, ...]] = [tuple(range(A))] if cfg.medium == "shared" else [(s,) for s in range(A)]
        self._busy_until = np.zeros(len(self._servers))
        self._last_served = np.full(len(self._servers), -1)
        self._on_air: list[_Pkt] = []
        self._arrivals: list[_Arrival] = []
        self._seq = 0
        self._now = 0.0
        self._t_report = 0.0
        self._last_pos = np.full((A, 2), np.nan)
        self._newest_measured = np.full((A, A), -math.inf)
        self._fb = np.zeros((4, A))  # decayed [offered, sent, delivered, tried] per sender
        self._bins = np.asarray(cfg.pdr_bin_edges_m, dtype=np.float64)
        self._dist = np.full((A, A), np.nan)  # this delivery's sender-receiver distances (row: sender)
        self._dist_bin = np.full((A, A), -1)  # their PDR bins (-1 or nb: outside the bins)
        self._pos_known = np.zeros(A, bool)
        self._bursts: list[Burst] = []
        self._vector_sticky = False  # see deliver_bursts
        self._pid = 0
        self._payload_out: list[PayloadDelivery] = []
        self._last_end = np.full(A, -math.inf)
        self._radio = Radio(cfg, A, rng.spawn(1)[0], contention) if cfg.radio_on else None
        self._no_stretch = np.ones(A)  # _stretch without a radio (read-only: shared between calls)
        self._no_stretch.flags.writeable = False
        self._jitter_max = 0.0 if cfg.jitter == "none" else cfg.jitter_max()  # per burst reception: computed once
        self._reset_counters()

    # The feedback per sender as lists, from the last frame_report (a class default: none before the first one,
    # and channels pickled before it existed).
    _fb_rows: list[list[float]] | None = None

    # ------------------------------------------------------------------ public API

    def send(self, now: float, src: int, packets: list[bytes] | tuple[bytes, ...], measured_at: float) -> None:
        """Offer one frame's packets from ``src`` for broadcast at time ``now``.

        Args:
            now: offer time, seconds; never earlier than any time given before.
            src: sender index in ``[0, n_agents)``.
            packets: payloads (bytes-like, 1..``max_payload_bytes`` each), queued in order.
            measured_at: when the carried information was measured (``<= now``).

        Raises:
            ChannelError: on a bad index, time, or packet.
        """
        now = self._check_time(now)
        src = self._check_agent(src, "src")
        if not math.isfinite(measured_at) or measured_at > now:
            raise ChannelError(f"measured_at must be finite and <= now={now}, got {measured_at!r}")
        if isinstance(packets, (bytes, bytearray, memoryview)):
            raise ChannelError("packets must be a sequence of bytes objects, got a single bytes object")
        max_b = self.cfg.max_payload_bytes
        datas = []
        for i, p in enumerate(packets):
            if not isinstance(p, (bytes, bytearray, memoryview)):
                raise ChannelError(f"packets[{i}] must be bytes, got {type(p).__name__}")
            b = bytes(p)
            if not 1 <= len(b) <= max_b:
                raise ChannelError(f"packets[{i}] has {len(b)} B; allowed 1..{max_b}")
            datas.append(b)
        if datas:  # (every packet checked first: a bad one queues nothing)
            self._queue_packets(now, src, datas, float(measured_at))
        self._advance(now)
        self._enforce_limit(src)

    def _queue_packets(self, now: float, src: int, datas: list[bytes], measured_at: float) -> None:
        """Append checked payloads to ``src``'s queue in offer order, and count them offered."""
        over = self.cfg.overhead_bytes
        queue = self._queues[src]
        seq = self._seq
        nbytes = 0
        for b in datas:
            n = len(b)
            queue.append(_Pkt(src, b, n + over, measured_at, now, seq))
            seq += 1
            nbytes += n
        self._seq = seq
        # One update per counter for the whole call (numpy element updates cost; the same integer sums).
        self._c_offered_p[src] += len(datas)
        self._c_offered_b[src] += nbytes

    def send_payload(self, now: float, src: int, payload: SizedPayload, measured_at: float) -> int:
        """Offer a sized payload (a feature map, a point cloud) from ``src`` at time ``now``.

        Its fragments queue behind the station's earlier packets and go through the same airtime,
        queueing, loss and latency as packets, as arrays (see :mod:`refpts_env.comm.bursts`). What
        arrives is reported by :meth:`payload_deliveries` after each :meth:`deliver`.

        Args:
            now: offer time, seconds (never earlier than any time given before).
            src: sender index.
            payload: fragment sizes and tiles; each fragment 1..``max_payload_bytes``.
            measured_at: when the carried information was measured (``<= now``).

        Returns:
            The payload's id (``PayloadDelivery.pid``).

        Raises:
            ChannelError: on a bad index, time or fragment size.
        """
        now = self._check_time(now)
        src = self._check_agent(src, "src")
        if not math.isfinite(measured_at) or measured_at > now:
            raise ChannelError(f"measured_at must be finite and <= now={now}, got {measured_at!r}")
        if not isinstance(payload, SizedPayload):
            raise ChannelError(f"payload must be a SizedPayload, got {type(payload).__name__}")
        n = payload.n_fragments
        lo, hi = payload.size_range()
        if n and (lo < 1 or hi > self.cfg.max_payload_bytes):
            raise ChannelError(f"payload fragments must have 1..{self.cfg.max_payload_bytes} B")
        pid = self._pid
        self._pid += 1
        if n:
            # Fragments beyond what the queue can ever hold (its limit, plus the one that may go on air
            # at once) are dropped on arrival: they are never tracked.
            cfg = self.cfg
            limit_b = min(cfg.queue_limit_bytes, cfg.queue_limit_s * cfg.capacity_bps / 8.0)
            keep = min(n, payload.fragments_within(limit_b, cfg.overhead_bytes) + 1)
            b = new_burst(src, pid, payload, float(measured_at), now, self._seq, self.n_agents, keep, burst_pool(self))
            self._seq += n
            self._queues[src].append(b)  # type: ignore[arg-type]
            self._bursts.append(b)
            self._c_offered_p[src] += n
            self._c_offered_b[src] += payload.total_bytes
            self._c_queue[src] += n - keep
        self._advance(now)
        enforce_limit(self, src)
        return pid

    def set_scene(self, world: WorldState) -> None:
        """This frame's world for the radio: buildings, blocking vehicles, background stations.

        Without a radio model (``ChannelConfig.radio_on`` false) this does nothing. Call it once per
        frame, before the frame's ``send``.

        Raises:
            ChannelError: when the world's agents are not the channel's (``agent_rows`` of another length).
        """
        if self._radio is not None:
            self._radio.set_scene(world)

    def payload_deliveries(self) -> list[PayloadDelivery]:
        """The sized payloads that reached a receiver in the last :meth:`deliver` call, cumulatively."""
        return list(self._payload_out)

    def deliver(self, now: float, positions: np.ndarray, present: np.ndarray) -> list[Delivery]:
        """Everything that arrived at or before ``now`` and was not returned before.

        Args:
            now: seconds; never earlier than any time given before.
            positions: (A, 2) or (A, 3) world positions of the agents now (rows of absent
                agents are ignored). Used to decide range and loss of every packet whose
                airtime ended by ``now``.
            present: (A,) bool, agents that exist now (absent ones receive nothing).

        Returns:
            Deliveries ordered by ``(arrived_at, offer order, dst)``.

        Raises:
            ChannelError: on a bad time or array shape.
        """
        now = self._check_time(now)
        A = self.n_agents
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[0] != A or pos.shape[1] not in (2, 3):
            raise ChannelError(f"positions must be ({A}, 2) or ({A}, 3), got {pos.shape}")
        pres = np.asarray(present)
        if pres.shape != (A,) or pres.dtype != np.bool_:
            raise ChannelError(f"present must be a ({A},) bool array, got {pres.dtype} {pres.shape}")
        # A handful of agents: the tests on Python values (numpy's all() costs more than the whole test here).
        everyone = all(pres.tolist())  # (the usual case: the same values without the masks)
        seen = pos[:, :2] if everyone else pos[pres, :2]
        if not all(map(math.isfinite, chain.from_iterable(seen.tolist()))):
            raise ChannelError("positions of present agents must be finite")
        if everyone:
            self._last_pos[:] = seen
        else:
            self._last_pos[pres] = seen
        self._link_geometry()
        self._advance(now)
        if self._radio is not None:
            self._radio.prepare(self._last_pos, pres)
        self._resolve(now, pres)
        if self._bursts:
            self._payload_out = deliver_bursts(self, now, pres)
        else:
            self._payload_out = []
        return self._hand_over(now, pres)

    def _hand_over(self, now: float, pres: np.ndarray) -> list[Delivery]:
        """The packet arrivals due at ``now`` as deliveries (and their counts), ordered by arrival."""
        # A receiver that is absent now gets nothing, even if the packet's fate was decided earlier.
        pres_l = pres.tolist()
        due = [a for a in self._arrivals if a[0] <= now and pres_l[a[2]]]
        self._arrivals = [a for a in self._arrivals if a[0] > now]
        if not due:
            return []
        due.sort()  # by (arrived_at, offer order, dst)
        # The link counters as Python lists, written back once (the same integers and floats).
        n_p, n_b, newest = self._c_deliv_p.tolist(), self._c_deliv_b.tolist(), self._newest_measured.tolist()
        out = []
        for t_a, _, d, p in due:
            s = p.src
            out.append(new_delivery(s, d, p.data, p.tx_start, t_a, p.measured_at))
            n_p[s][d] += 1
            n_b[s][d] += len(p.data)
            if p.measured_at > newest[s][d]:
                newest[s][d] = p.measured_at
        self._c_deliv_p[:] = n_p
        self._c_deliv_b[:] = n_b
        self._newest_measured[:] = newest
        return out

    def frame_report(self) -> ChannelReport:
        """Statistics since the previous call (then the per-window counters reset)."""
        rep = frozen_record(  # (ChannelReport(...) of every field, in their order)
            ChannelReport,
            t_start=self._t_report,
            t_end=self._now,
            packets_offered=self._c_offered_p,
            bytes_offered=self._c_offered_b,
            packets_sent=self._c_sent_p,
            bytes_sent=self._c_sent_b,
            dropped_queue=self._c_queue,
            dropped_expired_tx=self._c_expired_tx,
            packets_delivered=self._c_deliv_p,
            bytes_delivered=self._c_deliv_b,
            dropped_loss=self._c_loss,
            dropped_expired=self._c_expired,
            dropped_out_of_range=self._c_oor,
            aoi=self._now - self._newest_measured,
            airtime_s=self._c_airtime,
            channel_busy_ratio=self._busy_ratio(self._now - self._t_report),
            pdr_bin_edges_m=self.cfg.pdr_bin_edges_m,
            link_tried=self._c_tried,
            link_ok=self._c_ok,
        )
        if self._radio is not None and self._radio.dcc is not None:
            self._radio.dcc.update(rep.channel_busy_ratio)
        self._t_report = self._now
        self._fb = decayed_feedback(self.cfg.feedback_decay, self._fb, rep, radio_kernels())
        self._fb_rows = self._fb.T.tolist()  # per sender, for recent_delivery_ratio (the same floats)
        self._reset_counters()
        return rep

    def recent_delivery_ratio(self, src: int) -> float:
        """Recent end-to-end success of ``src``'s packets, for adaptive sharing.

        The fraction of offered packets that got on air (not dropped by the queue or as
        expired) times the fraction of in-range receptions that succeeded, over the past
        reports with weights ``feedback_decay**k``. 1.0 before anything was tried. Real
        senders would estimate this from the channel busy ratio or receiver feedback; here
        the simulator knows it.
        """
        i = self._check_agent(src, "src")
        rows = self._fb_rows
        offered, sent, delivered, tried = rows[i] if rows is not None else self._fb[:, i].tolist()
        on_air = min(1.0, sent / offered) if offered > 0 else 1.0  # backlog may be sent a window later
        rx = delivered / tried if tried > 0 else 1.0
        return float(on_air * rx)

    def backlog_s(self, src: int) -> float:
        """Airtime (seconds) waiting (not yet on air) in the transmit queue of ``src``, at the last time seen."""
        q = self._queues[self._check_agent(src, "src")]
        o = self.cfg.overhead_bytes
        return sum(p.waiting_air(o) if isinstance(p, Burst) else p.air_bytes for p in q) * 8.0 / self.cfg.capacity_bps

    @property
    def pending(self) -> int:
        """Packets not yet resolved or returned (queued, on air, or in flight to a receiver); fragments count."""
        n = sum(1 for q in self._queues for p in q if not isinstance(p, Burst))
        for b in self._bursts:
            n += int(b.waiting().size) + max(0, b.cursor - b.resolved) + int((b.state == 1).any(axis=1).sum())
        return n + len(self._on_air) + len(self._arrivals)

    def channel_busy_ratio(self) -> np.ndarray:
        """(A,) each agent's busy ratio of the current window so far (what DCC and sharing policies can read)."""
        return self._busy_ratio(self._now - self._t_report)

    # ------------------------------------------------------------------ internals

    def _reset_counters(self) -> None:
        A = self.n_agents
        self._c_offered_p = np.zeros(A, np.int64)
        self._c_offered_b = np.zeros(A, np.int64)
        self._c_sent_p = np.zeros(A, np.int64)
        self._c_sent_b = np.zeros(A, np.int64)
        self._c_queue = np.zeros(A, np.int64)
        self._c_expired_tx = np.zeros(A, np.int64)
        self._c_deliv_p = np.zeros((A, A), np.int64)
        self._c_deliv_b = np.zeros((A, A), np.int64)
        self._c_loss = np.zeros((A, A), np.int64)
        self._c_expired = np.zeros((A, A), np.int64)
        self._c_oor = np.zeros((A, A), np.int64)
        self._c_airtime = np.zeros(A)
        self._c_tried = np.zeros((A, self._bins.size - 1), np.int64)
        self._c_ok = np.zeros((A, self._bins.size - 1), np.int64)

    def _check_time(self, now: float) -> float:
        if type(now) is not float and (  # (a Python float, the usual case, needs only the finiteness test)
            isinstance(now, bool) or not isinstance(now, (int, float, np.floating, np.integer))
        ):
            raise ChannelError(f"now must be a finite number of seconds, got {now!r}")
        if not math.isfinite(now):
            raise ChannelError(f"now must be a finite number of seconds, got {now!r}")
        if now < self._now:
            raise ChannelError(f"time went backwards: now={now} < last time seen {self._now}")
        self._now = float(now)
        return self._now

    def _check_agent(self, i: int, name: str) -> int:
        if type(i) is int and 0 <= i < self.n_agents:  # (the usual case: a Python int in range, as it is)
            return i
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < self.n_agents:
            raise ChannelError(f"{name} must be an agent index in [0, {self.n_agents}), got {i!r}")
        return int(i)

    def _advance(self, t: float) -> None:
        """Put on air every queued packet whose transmission can begin by ``t``.

        On a shared medium, stations with a packet ready when the medium frees up take
        turns packet by packet (round robin, as 802.11 DCF is fair per packet in the long
        run); without contention packets go in offer order. With sized payloads queued or a
        loaded medium the same rule runs vectorized (:func:`~refpts_env.comm.bursts.advance_vector`),
        with DCC gaps per row (:func:`~refpts_env.comm.bursts.advance_loop`).
        """
        radio = self._radio
        if radio is not None and radio.dcc is not None:
            advance_loop(self, t)
            return
        if self._vector_sticky or (self._bursts and any(b.cursor < b.end for b in self._bursts)):
            advance_vector(self, t)
            return
        queues = self._queues
        if not any(queues):  # (nothing waiting: nothing to put on air)
            return
        # Background stations stretch each station's airtime (CSMA deferral); without them the
        # expression below is the channel's original one, bit for bit. (Read once a packet goes on air.)
        stretch: list[float] | None = None
        stretched = radio is not None and self.cfg.background.enabled
        cfg = self.cfg
        A = self.n_agents
        rate = cfg.capacity_bps
        for k, stations in enumerate(self._servers):
            busy = float(self._busy_until[k])
            # A medium taken past t: every start is at least ``busy``, nothing can start by then.
            while busy <= t:
                ready_at = [(max(queues[s][0].offered_at, busy), s) for s in stations if queues[s]]
                if not ready_at:
                    break
                if len(ready_at) == 1:  # (one station waiting: it goes next)
                    start, s = ready_at[0]
                    if start > t:
                        break
                else:
                    start = min(ready_at)[0]  # (the earliest start; ties broken by station below)
                    if start > t:
                        break
                    s = _next_in_turn(ready_at, start, int(self._last_served[k]), A)
                p = queues[s].popleft()
                if not stretched:
                    end = start + p.air_bytes * 8.0 / rate + cfg.phy_preamble_s
                else:
                    if stretch is None:
                        stretch = radio.stretch.tolist()  # type: ignore[union-attr]
                    end = start + p.air_bytes * 8.0 / rate * stretch[s] + cfg.phy_preamble_s
                if end + cfg.latency_s - p.measured_at > cfg.max_age_s:
                    self._c_expired_tx[p.src] += 1  # cannot arrive in time: do not waste airtime
                    continue
                p.tx_start, p.tx_end = start, end
                self._busy_until[k] = busy = end
                self._last_served[k] = s
                self._on_air.append(p)
                self._c_sent_p[p.src] += 1
                self._c_sent_b[p.src] += p.air_bytes
                self._c_airtime[p.src] += end - start
                self._last_end[p.src] = end

    def _enforce_limit(self, q: int) -> None:
        """Drop the stalest waiting packets until the backlog of station ``q``'s queue fits both limits."""
        queue = self._queues[q]
        if not queue:  # (everything went on air: no backlog)
            return
        if any(isinstance(p, Burst) for p in queue):
            enforce_limit(self, q)
            return
        cfg = self.cfg
        limit_b = min(cfg.queue_limit_bytes, cfg.queue_limit_s * cfg.capacity_bps / 8.0)
        backlog = sum(p.air_bytes for p in queue)
        while queue and backlog > limit_b:
            # Stalest measurement first; among equals the latest offered (tail drop within a message).
            i = min(range(len(queue)), key=lambda k: (queue[k].measured_at, -queue[k].seq))
            p = queue[i]
            del queue[i]
            backlog -= p.air_bytes
            self._c_queue[p.src] += 1

    def _sample_latency(self, n: int) -> np.ndarray:
        cfg = self.cfg
        if cfg.jitter == "none" or n == 0:
            return np.full(n, cfg.latency_s)
        u = self._rng.random(n)
        if cfg.jitter == "uniform":
            return cfg.latency_s + cfg.jitter_s * u
        # Inverse CDF of the half-normal truncated at _TRUNC_SIGMAS.
        return cfg.latency_s + cfg.jitter_s * ndtri(0.5 + u * _TRUNC_HALF)

    def _resolve(self, now: float, present: np.ndarray) -> None:
        """Decide range, loss and arrival of every packet whose airtime ended by ``now``."""
        done = [p for p in self._on_air if p.tx_end <= now]
        if not done:
            return
        self._on_air = [p for p in self._on_air if p.tx_end > now]
        done.sort(key=lambda p: (p.tx_end, p.seq))
        max_age = self.cfg.max_age_s
        radio = self._radio if self._radio is not None and self._radio.lossy else None
        no_loss = isinstance(self._loss, NoLoss)  # its masks are all False and it draws nothing: skip the calls
        links = self._links(done, present, no_loss)
        if radio is not None:
            sen_all, pl_all = self._radio_losses(radio, done, links)
            a = 0
        nb = self._bins.size - 1
        bin_rows = self._dist_bin.tolist()
        # The counters as Python lists, written back once (a numpy element update costs about a microsecond;
        # the same integers): bins per sender, and per sender the packets whose out-of-range receivers are
        # that sender's (the same ones for each of its packets here).
        tried_l, ok_l = self._c_tried.tolist(), self._c_ok.tolist()
        oor_n = dict.fromkeys(links, 0)
        lost: list[tuple[int, int]] = []
        expired: list[tuple[int, int]] = []
        arrivals = self._arrivals
        for p in done:
            src = p.src
            dst, dl, oor = links[src]
            if oor:
                oor_n[src] += 1
            n = len(dl)
            if n == 0:
                continue
            if radio is None:
                ll = [False] * n if no_loss else self._loss.lost(src, dst, self._dist[src, dst], self._rng).tolist()
            else:
                b = a + n
                if no_loss:
                    u = self._rng.random(n).tolist()
                    ll = [s or v < q for s, v, q in zip(sen_all[a:b], u, pl_all[a:b], strict=True)]
                else:  # the loss model draws first, then the radio
                    ll = self._loss.lost(src, dst, self._dist[src, dst], self._rng).tolist()
                    u = self._rng.random(n).tolist()
                    ll = [x or s or v < q for x, s, v, q in zip(ll, sen_all[a:b], u, pl_all[a:b], strict=True)]
                a = b
            # A handful of receivers: the outcome per receiver in plain Python (float arithmetic is IEEE
            # double, as numpy's elementwise one: the same arrival times and lateness).
            arrive = iter(self._arrival_times(p.tx_end, n - sum(ll)))
            tried, good, brow = tried_l[src], ok_l[src], bin_rows[src]
            measured_at = p.measured_at
            for d, x in zip(dl, ll, strict=True):
                ok = False
                if x:
                    lost.append((src, d))
                else:
                    t_a = next(arrive)
                    if t_a - measured_at > max_age:
                        expired.append((src, d))
                    else:
                        arrivals.append((t_a, p.seq, d, p))
                        ok = True
                bn = brow[d]
                if 0 <= bn < nb:  # receptions by distance bin, as _count_bins
                    tried[bn] += 1
                    good[bn] += ok
        self._c_tried[:] = tried_l
        self._c_ok[:] = ok_l
        for s, k in oor_n.items():
            if k:
                self._c_oor[s, links[s][2]] += k
        for s, d in lost:
            self._c_loss[s, d] += 1
        for s, d in expired:
            self._c_expired[s, d] += 1

    def _links(
        self, done: list[_Pkt], present: np.ndarray, no_loss: bool
    ) -> dict[int, tuple[np.ndarray, list[int], list[int]]]:
        """Per sender of ``done``: its receivers in range (as the loss model's array and as a list, ascending)
        and its present receivers out of range."""
        # A handful of agents: plain Python (the same comparisons as numpy's elementwise ones, NaN distances
        # out of range), once per sender.
        A = self.n_agents
        pres_l = present.tolist()
        known = self._pos_known.tolist()
        dist_rows = self._dist.tolist()
        r_max = self.cfg.comm_range_m
        links: dict[int, tuple[np.ndarray, list[int], list[int]]] = {}
        for p in done:
            s = p.src
            if s in links:
                continue
            rx = [d for d in range(A) if pres_l[d] and d != s]
            if not known[s]:
                # Sender position never seen: nobody can be placed in range of it.
                links[s] = (_NO_DST, [], rx)
                continue
            row = dist_rows[s]
            dl: list[int] = []
            oor: list[int] = []
            for d in rx:
                (dl if row[d] <= r_max else oor).append(d)
            links[s] = (_NO_DST if no_loss else np.array(dl, dtype=np.int64), dl, oor)  # (array: the loss model's)
        return links

    @staticmethod
    def _radio_losses(
        radio: Radio, done: list[_Pkt], links: dict[int, tuple[np.ndarray, list[int], list[int]]]
    ) -> tuple[list[bool], list[float]]:
        """The radio's loss terms of every (packet, receiver in range) row, in one computation (no draws)."""
        srcs: list[int] = []
        dsts: list[int] = []
        airs: list[float] = []
        for p in done:
            dl = links[p.src][1]
            srcs += [p.src] * len(dl)
            dsts += dl
            airs += [p.tx_end - p.tx_start] * len(dl)
        if not dsts:
            return [], []
        sen, pl = radio.packet_losses(
            np.array(srcs, dtype=np.int64), np.array(dsts, dtype=np.int64), np.array(airs, dtype=np.float64)
        )
        return sen.tolist(), pl.tolist()

    def _arrival_times(self, tx_end: float, n: int) -> list[float]:
        """``tx_end + _sample_latency(n)`` as a list; the uniform and fixed latencies in plain Python (the same
        IEEE operations, the same draws)."""
        cfg = self.cfg
        if cfg.jitter == "uniform" and n:
            lat, js = cfg.latency_s, cfg.jitter_s
            return [tx_end + (lat + js * u) for u in self._rng.random(n).tolist()]
        if cfg.jitter == "none":
            return [tx_end + cfg.latency_s] * n
        return (tx_end + self._sample_latency(n)).tolist()

    def _link_geometry(self) -> None:
        """Distances and PDR bins of every sender-receiver pair at the positions of this delivery."""
        pos = self._last_pos
        kernels = radio_kernels()
        if kernels is not None:  # the same differences, bins and flags compiled around numpy's hypot
            A = pos.shape[0]
            dx, dy = np.empty((A, A)), np.empty((A, A))
            kernels.agent_offsets(pos, dx, dy)
            self._dist = np.hypot(dx, dy)
            self._dist_bin, self._pos_known = np.empty((A, A), np.int64), np.empty(A, bool)
            kernels.distance_bins(self._dist, self._bins, pos, self._dist_bin, self._pos_known)
            return
        # Row i is exactly ``hypot(*(pos - pos[i]).T)``, what a per-sender computation gives.
        self._dist = np.hypot(pos[None, :, 0] - pos[:, None, 0], pos[None, :, 1] - pos[:, None, 1])
        self._dist_bin = np.searchsorted(self._bins, self._dist, side="right") - 1
        self._pos_known = np.isfinite(pos).all(axis=1)

    def _count_bins(self, src: int, dst: np.ndarray, n: int, ok: np.ndarray) -> None:
        """Receptions by distance bin: ``n`` attempted per receiver ``dst`` (R,), ``ok`` (R,) succeeded (counts or
        bools)."""
        nb = self._bins.size - 1
        tried, good = self._c_tried[src], self._c_ok[src]
        # A handful of receivers: plain integer updates beat bincount's fixed cost (same integers).
        for b, o in zip(self._dist_bin[src, dst].tolist(), np.asarray(ok).tolist(), strict=True):
            if 0 <= b < nb:
                tried[b] += n
                good[b] += int(o)

    def _stretch(self) -> np.ndarray:
        """(A,) factor on each agent's airtime for CSMA deferral to background traffic."""
        return self._radio.stretch if self._radio is not None else self._no_stretch

    def _gap(self, s: int) -> float:
        """DCC gap (seconds) station ``s`` leaves after a transmission (0 without DCC)."""
        r = self._radio
        return r.dcc.t_off(s) if r is not None and r.dcc is not None else 0.0

    def _busy_ratio(self, window_s: float) -> np.ndarray:
        """(A,) busy ratio of the window: sensed agents' airtime (and background load with the radio)."""
        # The last delivery's distances: ``_dist[i, j]`` is ``hypot(pos_j - pos_i)``, the same bits as
        # ``hypot(pos_i - pos_j)`` (negated differences, absolute values).
        if self._radio is not None:
            in_range = self._dist <= self.cfg.comm_range_m  # an unknown position (NaN) is in range of nobody
            return self._radio.busy_ratio(self._c_airtime, window_s, in_range)
        return sensed_busy_ratio(self._dist, self.cfg.comm_range_m, self._c_airtime, window_s, radio_kernels())


def _next_in_turn(ready_at: list[tuple[float, int]], start: float, last: int, n_agents: int) -> int:
    """The station that goes next among those ready at ``start`` (``ready_at``: (ready time, station) in station
    order): the first after ``last`` in round-robin order, as ``min(..., key=lambda s: (s - last - 1) % A)`` picks
    it (the first of equal keys), without its generator and key calls."""
    best, best_key = -1, n_agents
    for r, s in ready_at:
        if r == start:
            key = (s - last - 1) % n_agents
            if key < best_key:
                best, best_key = s, key
    return best


def sensed_busy_ratio(
    dist: np.ndarray, range_m: float, airtime: np.ndarray, window_s: float, kernels: ModuleType | None
) -> np.ndarray:
    """(A,) busy ratio of a window without a radio: the airtime share of the other agents within ``range_m``.

    Args:
        dist: (A, A) float64 sender-receiver distances (NaN: an unknown position, in range of nobody).
        range_m: the communication range, metres.
        airtime: (A,) float64 seconds each agent transmitted in the window.
        window_s: the window length, seconds.
        kernels: :mod:`refpts_env.comm._radio_kernels` to run compiled, or None: in numpy (the same floats).
    """
    if window_s <= 0.0:
        return np.zeros(len(airtime))
    if kernels is not None:  # the expression below per agent, compiled
        out = np.empty(len(airtime))
        kernels.sensed_busy_ratio(dist, float(range_m), airtime, float(window_s), out)
        return out
    in_range = dist <= range_m
    np.fill_diagonal(in_range, False)
    return np.minimum((in_range * (airtime / window_s)[:, None]).sum(axis=0), 1.0)


def decayed_feedback(decay: float, fb: np.ndarray, rep: ChannelReport, kernels: ModuleType | None) -> np.ndarray:
    """``decay * fb + [offered, sent, delivered, tried]``: the (4, A) feedback after window ``rep``.

    Args:
        decay: the weight of the past (``feedback_decay``).
        fb: (4, A) float64 feedback before the window.
        rep: the window's report (int64 counts, the channel's own).
        kernels: :mod:`refpts_env.comm._radio_kernels` to run compiled, or None: in numpy (the same floats).
    """
    if kernels is not None:
        out = np.empty(fb.shape)
        kernels.decayed_feedback(
            float(decay),
            fb,
            rep.packets_offered,
            rep.packets_sent,
            rep.packets_delivered,
            rep.dropped_loss,
            rep.dropped_expired,
            out,
        )
        return out
    delivered = rep.packets_delivered.sum(1)  # (integer sums: any grouping gives the same counts)
    tried = delivered + (rep.dropped_loss + rep.dropped_expired).sum(1)
    new = np.array([rep.packets_offered, rep.packets_sent, delivered, tried])  # (4, A)
    return decay * fb + new
