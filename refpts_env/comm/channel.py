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
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.special import ndtr, ndtri

from refpts_env.comm.loss import LossConfig, make_loss_model
from refpts_env.config import ConfigError, check_choice, check_range

#: Drop causes reported by :class:`ChannelReport`.
DROP_CAUSES: tuple[str, ...] = ("loss", "queue", "expired", "out_of_range")

_TRUNC_SIGMAS = 4.0  # "truncnormal" jitter is |N(0, jitter_s)| truncated at 4 sigma


class ChannelError(ValueError):
    """A call to the channel had bad arguments (names what was wrong)."""


@dataclass(frozen=True)
class ChannelConfig:
    """V2V channel parameters.

    Attributes:
        capacity_bps: PHY data rate in bit/s, > 0 (``inf`` = no airtime). Default 6 Mb/s,
            802.11p's usual default (its 10 MHz channel offers 3-27 Mb/s; OpenCOOD assumes 27).
        medium: "shared" (one medium, airtime shared by all senders) or "per_sender".
        overhead_bytes: bytes added below the payload per packet, counted on air. Default 44:
            GeoNetworking basic 4 + common 8 + single-hop-broadcast extended 28 + BTP-B 4.
        max_payload_bytes: largest payload accepted per packet (GeoNetworking: 1,398 B).
        comm_range_m: hard communication range, metres, > 0.
        latency_s: base latency per delivery (stack, MAC access, propagation), seconds >= 0.
        jitter: "none", "uniform" (``U[0, jitter_s]``) or "truncnormal" (``|N(0, jitter_s)|``
            truncated at 4 ``jitter_s``), added to ``latency_s`` per delivery.
        jitter_s: jitter scale, seconds >= 0.
        queue_limit_s: most airtime (seconds) allowed to wait in one station's transmit queue, > 0.
        queue_limit_bytes: most on-air bytes allowed to wait in one station's queue, > 0 (``inf`` = none).
        max_age_s: a packet older than this (``arrived_at - measured_at``) is useless and dropped.
            Default 0.2 s: one 5 Hz frame, after which a newer message supersedes it.
        feedback_decay: weight of the past in :meth:`Channel.recent_delivery_ratio`, in [0, 1)
            (each ``frame_report`` multiplies the accumulated counts by it; 0 = last window only).
        loss: the loss model (:class:`~refpts_env.comm.loss.LossConfig`).
    """

    capacity_bps: float = 6e6
    medium: Literal["shared", "per_sender"] = "shared"
    overhead_bytes: int = 44
    max_payload_bytes: int = 1398
    comm_range_m: float = 300.0
    latency_s: float = 0.002
    jitter: Literal["none", "uniform", "truncnormal"] = "uniform"
    jitter_s: float = 0.003
    queue_limit_s: float = 0.1
    queue_limit_bytes: float = math.inf
    max_age_s: float = 0.2
    feedback_decay: float = 0.5
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        check_range("ChannelConfig.capacity_bps", self.capacity_bps, 0.0, lo_open=True)
        check_choice("ChannelConfig.medium", self.medium, ("shared", "per_sender"))
        check_range("ChannelConfig.overhead_bytes", self.overhead_bytes, 0, 65535)
        check_range("ChannelConfig.max_payload_bytes", self.max_payload_bytes, 1, 65535)
        check_range("ChannelConfig.comm_range_m", self.comm_range_m, 0.0, lo_open=True)
        check_range("ChannelConfig.latency_s", self.latency_s, 0.0, 10.0)
        check_choice("ChannelConfig.jitter", self.jitter, ("none", "uniform", "truncnormal"))
        check_range("ChannelConfig.jitter_s", self.jitter_s, 0.0, 10.0)
        check_range("ChannelConfig.queue_limit_s", self.queue_limit_s, 0.0, lo_open=True)
        check_range("ChannelConfig.queue_limit_bytes", self.queue_limit_bytes, 0.0, lo_open=True)
        check_range("ChannelConfig.max_age_s", self.max_age_s, 0.0, lo_open=True)
        check_range("ChannelConfig.feedback_decay", self.feedback_decay, 0.0, 1.0, hi_open=True)
        if not isinstance(self.loss, LossConfig):
            raise ConfigError(f"ChannelConfig.loss must be a LossConfig, got {type(self.loss).__name__}")

    def airtime(self, payload_bytes: int | np.ndarray) -> float | np.ndarray:
        """Seconds on air for a packet of ``payload_bytes`` (overhead added)."""
        return (np.asarray(payload_bytes) + self.overhead_bytes) * 8.0 / self.capacity_bps

    def jitter_mean(self) -> float:
        """Mean of the jitter distribution, seconds (analytical)."""
        if self.jitter == "none" or self.jitter_s == 0.0:
            return 0.0
        if self.jitter == "uniform":
            return self.jitter_s / 2.0
        a = _TRUNC_SIGMAS
        # Half-normal truncated at a sigma: E = sigma * sqrt(2/pi) * (1 - exp(-a^2/2)) / (2 Phi(a) - 1).
        return self.jitter_s * math.sqrt(2.0 / math.pi) * (1.0 - math.exp(-a * a / 2)) / (2.0 * float(ndtr(a)) - 1.0)

    def jitter_max(self) -> float:
        """Largest possible jitter, seconds."""
        return {"none": 0.0, "uniform": self.jitter_s, "truncnormal": _TRUNC_SIGMAS * self.jitter_s}[self.jitter]


@dataclass(frozen=True, eq=False)
class Delivery:
    """One packet arriving at one receiver.

    Attributes:
        src: sender index.
        dst: receiver index.
        packet: the exact bytes offered (payload only).
        sent_at: time its transmission started on air (after queueing), seconds.
        arrived_at: ``airtime end + latency``, seconds.
        measured_at: the measurement time the sender attached, seconds.
    """

    src: int
    dst: int
    packet: bytes
    sent_at: float
    arrived_at: float
    measured_at: float

    @property
    def age(self) -> float:
        """Age of the information at arrival, ``arrived_at - measured_at``."""
        return self.arrived_at - self.measured_at


@dataclass(frozen=True, eq=False)
class ChannelReport:
    """Channel statistics over one reporting window (since the previous ``frame_report``).

    Sender-side quantities are (A,) vectors (a broadcast has no single receiver before it is
    on air); receiver-side ones are (A, A) matrices indexed ``[src, dst]``. Drops are counted
    when decided (queue/expired-at-sender at queue time, the others when airtime ends).

    Attributes:
        t_start: start of the window (time of the previous report, 0 at first).
        t_end: end of the window: the latest time the channel has seen.
        packets_offered: (A,) packets given to ``send``.
        bytes_offered: (A,) payload bytes given to ``send``.
        packets_sent: (A,) packets put on air.
        bytes_sent: (A,) on-air bytes (payload + overhead) put on air.
        dropped_queue: (A,) packets dropped from a full transmit queue (stalest first).
        dropped_expired_tx: (A,) packets discarded at the head of the queue as already too old.
        packets_delivered: (A, A) packets returned by ``deliver``.
        bytes_delivered: (A, A) payload bytes returned by ``deliver``.
        dropped_loss: (A, A) packets lost by the loss model.
        dropped_expired: (A, A) packets that arrived older than ``max_age_s``.
        dropped_out_of_range: (A, A) packets whose receiver was present but out of range.
        aoi: (A, A) age of information at ``t_end``: ``t_end`` minus the newest ``measured_at``
            delivered on the link so far (this episode); ``inf`` if nothing was ever delivered.
    """

    t_start: float
    t_end: float
    packets_offered: np.ndarray
    bytes_offered: np.ndarray
    packets_sent: np.ndarray
    bytes_sent: np.ndarray
    dropped_queue: np.ndarray
    dropped_expired_tx: np.ndarray
    packets_delivered: np.ndarray
    bytes_delivered: np.ndarray
    dropped_loss: np.ndarray
    dropped_expired: np.ndarray
    dropped_out_of_range: np.ndarray
    aoi: np.ndarray

    def delivery_ratio(self) -> np.ndarray:
        """(A, A) delivered / (delivered + lost + expired) among in-range receivers; NaN where none tried."""
        tried = self.packets_delivered + self.dropped_loss + self.dropped_expired
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(tried > 0, self.packets_delivered / np.maximum(tried, 1), np.nan)

    def total_delivery_ratio(self) -> float:
        """Delivery ratio over all in-range links in the window (NaN if nothing was tried)."""
        d = int(self.packets_delivered.sum())
        tried = d + int(self.dropped_loss.sum()) + int(self.dropped_expired.sum())
        return d / tried if tried else math.nan

    def agent_summary(self, i: int) -> dict[str, float | int]:
        """Agent ``i``'s view of the window, for its ``infos`` entry.

        As a sender: ``packets_offered``/``bytes_offered`` (payload), ``packets_sent``/``bytes_sent``
        (on air, incl. overhead), ``packets_delivered``/``bytes_delivered`` (payload, summed over
        receivers, so a broadcast reaching 3 agents counts 3), ``packets_lost`` (loss model) and the
        other drops, ``delivery_ratio`` of its packets over in-range links. As a receiver:
        ``packets_received``/``bytes_received`` and ``aoi_mean_s`` over senders it has heard from.
        """
        aoi = self.aoi[:, i]
        aoi = aoi[np.isfinite(aoi)]
        d = int(self.packets_delivered[i].sum())
        tried = d + int(self.dropped_loss[i].sum()) + int(self.dropped_expired[i].sum())
        return {
            "packets_offered": int(self.packets_offered[i]),
            "bytes_offered": int(self.bytes_offered[i]),
            "packets_sent": int(self.packets_sent[i]),
            "bytes_sent": int(self.bytes_sent[i]),
            "packets_delivered": d,
            "bytes_delivered": int(self.bytes_delivered[i].sum()),
            "packets_lost": int(self.dropped_loss[i].sum()),
            "dropped_queue": int(self.dropped_queue[i]),
            "dropped_expired": int(self.dropped_expired[i].sum() + self.dropped_expired_tx[i]),
            "dropped_out_of_range": int(self.dropped_out_of_range[i].sum()),
            "delivery_ratio": d / tried if tried else math.nan,
            "packets_received": int(self.packets_delivered[:, i].sum()),
            "bytes_received": int(self.bytes_delivered[:, i].sum()),
            "aoi_mean_s": float(aoi.mean()) if aoi.size else math.inf,
        }

    def as_dict(self) -> dict[str, float | int]:
        """Scalar totals for the env's ``infos`` (bytes, packets, drops by cause, delivery ratio, AoI)."""
        finite = self.aoi[np.isfinite(self.aoi)]
        return {
            "bytes_offered": int(self.bytes_offered.sum()),
            "bytes_sent": int(self.bytes_sent.sum()),
            "bytes_delivered": int(self.bytes_delivered.sum()),
            "packets_offered": int(self.packets_offered.sum()),
            "packets_sent": int(self.packets_sent.sum()),
            "packets_delivered": int(self.packets_delivered.sum()),
            "dropped_loss": int(self.dropped_loss.sum()),
            "dropped_queue": int(self.dropped_queue.sum()),
            "dropped_expired": int(self.dropped_expired.sum() + self.dropped_expired_tx.sum()),
            "dropped_out_of_range": int(self.dropped_out_of_range.sum()),
            "delivery_ratio": self.total_delivery_ratio(),
            "aoi_mean_s": float(finite.mean()) if finite.size else math.inf,
        }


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


@dataclass(slots=True)
class _Arrival:
    arrived_at: float
    pkt: _Pkt
    dst: int


class Channel:
    """Broadcast V2V channel for ``n_agents`` agents (indices of ``possible_agents``).

    Args:
        cfg: the channel configuration.
        n_agents: number of possible agents A (fixed for the episode).
        rng: the channel's own generator (e.g. ``SeedStreams(seed).generator("channel")``).

    See the module docstring for the time semantics.
    """

    def __init__(self, cfg: ChannelConfig, n_agents: int, rng: np.random.Generator) -> None:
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
        self._reset_counters()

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
        datas = []
        for i, p in enumerate(packets):
            if not isinstance(p, (bytes, bytearray, memoryview)):
                raise ChannelError(f"packets[{i}] must be bytes, got {type(p).__name__}")
            b = bytes(p)
            if not 1 <= len(b) <= self.cfg.max_payload_bytes:
                raise ChannelError(f"packets[{i}] has {len(b)} B; allowed 1..{self.cfg.max_payload_bytes}")
            datas.append(b)
        for b in datas:
            self._queues[src].append(_Pkt(src, b, len(b) + self.cfg.overhead_bytes, float(measured_at), now, self._seq))
            self._seq += 1
            self._c_offered_p[src] += 1
            self._c_offered_b[src] += len(b)
        self._advance(now)
        self._enforce_limit(src)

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
        if not np.isfinite(pos[pres, :2]).all():
            raise ChannelError("positions of present agents must be finite")
        self._last_pos[pres] = pos[pres, :2]
        self._advance(now)
        self._resolve(now, pres)
        due = [a for a in self._arrivals if a.arrived_at <= now]
        self._arrivals = [a for a in self._arrivals if a.arrived_at > now]
        due.sort(key=lambda a: (a.arrived_at, a.pkt.seq, a.dst))
        out = []
        for a in due:
            p = a.pkt
            out.append(Delivery(p.src, a.dst, p.data, p.tx_start, a.arrived_at, p.measured_at))
            self._c_deliv_p[p.src, a.dst] += 1
            self._c_deliv_b[p.src, a.dst] += len(p.data)
            if p.measured_at > self._newest_measured[p.src, a.dst]:
                self._newest_measured[p.src, a.dst] = p.measured_at
        return out

    def frame_report(self) -> ChannelReport:
        """Statistics since the previous call (then the per-window counters reset)."""
        rep = ChannelReport(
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
        )
        self._t_report = self._now
        tried = rep.packets_delivered.sum(1) + rep.dropped_loss.sum(1) + rep.dropped_expired.sum(1)
        new = np.stack([rep.packets_offered, rep.packets_sent, rep.packets_delivered.sum(1), tried])
        self._fb = self.cfg.feedback_decay * self._fb + new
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
        offered, sent, delivered, tried = self._fb[:, self._check_agent(src, "src")]
        on_air = min(1.0, sent / offered) if offered > 0 else 1.0  # backlog may be sent a window later
        rx = delivered / tried if tried > 0 else 1.0
        return float(on_air * rx)

    def backlog_s(self, src: int) -> float:
        """Airtime (seconds) waiting (not yet on air) in the transmit queue of ``src``, at the last time seen."""
        q = self._queues[self._check_agent(src, "src")]
        return sum(p.air_bytes for p in q) * 8.0 / self.cfg.capacity_bps

    @property
    def pending(self) -> int:
        """Packets not yet resolved or returned (queued, on air, or in flight to a receiver)."""
        return sum(len(q) for q in self._queues) + len(self._on_air) + len(self._arrivals)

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

    def _check_time(self, now: float) -> float:
        if (
            isinstance(now, bool)
            or not isinstance(now, (int, float, np.floating, np.integer))
            or not math.isfinite(now)
        ):
            raise ChannelError(f"now must be a finite number of seconds, got {now!r}")
        if now < self._now:
            raise ChannelError(f"time went backwards: now={now} < last time seen {self._now}")
        self._now = float(now)
        return self._now

    def _check_agent(self, i: int, name: str) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < self.n_agents:
            raise ChannelError(f"{name} must be an agent index in [0, {self.n_agents}), got {i!r}")
        return int(i)

    def _advance(self, t: float) -> None:
        """Put on air every queued packet whose transmission can begin by ``t``.

        On a shared medium, stations with a packet ready when the medium frees up take
        turns packet by packet (round robin, as 802.11 DCF is fair per packet in the long
        run); without contention packets go in offer order.
        """
        cfg = self.cfg
        A = self.n_agents
        for k, stations in enumerate(self._servers):
            while True:
                busy = float(self._busy_until[k])
                ready_at = [(max(self._queues[s][0].offered_at, busy), s) for s in stations if self._queues[s]]
                if not ready_at:
                    break
                start = min(r[0] for r in ready_at)
                if start > t:
                    break
                last = int(self._last_served[k])
                s = min((s for r, s in ready_at if r == start), key=lambda s: (s - last - 1) % A)
                p = self._queues[s].popleft()
                end = start + p.air_bytes * 8.0 / cfg.capacity_bps
                if end + cfg.latency_s - p.measured_at > cfg.max_age_s:
                    self._c_expired_tx[p.src] += 1  # cannot arrive in time: do not waste airtime
                    continue
                p.tx_start, p.tx_end = start, end
                self._busy_until[k] = end
                self._last_served[k] = s
                self._on_air.append(p)
                self._c_sent_p[p.src] += 1
                self._c_sent_b[p.src] += p.air_bytes

    def _enforce_limit(self, q: int) -> None:
        """Drop the stalest waiting packets until the backlog of station ``q``'s queue fits both limits."""
        queue = self._queues[q]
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
        return cfg.latency_s + cfg.jitter_s * ndtri(0.5 + u * (ndtr(_TRUNC_SIGMAS) - 0.5))

    def _resolve(self, now: float, present: np.ndarray) -> None:
        """Decide range, loss and arrival of every packet whose airtime ended by ``now``."""
        done = [p for p in self._on_air if p.tx_end <= now]
        if not done:
            return
        self._on_air = [p for p in self._on_air if p.tx_end > now]
        done.sort(key=lambda p: (p.tx_end, p.seq))
        cfg = self.cfg
        idx = np.arange(self.n_agents)
        for p in done:
            rx = present & (idx != p.src)
            src_pos = self._last_pos[p.src]
            if not np.isfinite(src_pos).all():
                # Sender position never seen: nobody can be placed in range of it.
                self._c_oor[p.src, rx] += 1
                continue
            dist = np.hypot(*(self._last_pos - src_pos).T)
            in_range = rx & (dist <= cfg.comm_range_m)
            self._c_oor[p.src, rx & ~in_range] += 1
            dst = idx[in_range]
            if dst.size == 0:
                continue
            lost = self._loss.lost(p.src, dst, dist[in_range], self._rng)
            self._c_loss[p.src, dst[lost]] += 1
            kept = dst[~lost]
            arrive = p.tx_end + self._sample_latency(kept.size)
            late = arrive - p.measured_at > cfg.max_age_s
            self._c_expired[p.src, kept[late]] += 1
            self._arrivals.extend(
                _Arrival(float(t), p, int(d)) for t, d in zip(arrive[~late], kept[~late], strict=True)
            )
