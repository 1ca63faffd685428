"""Configuration of the V2V channel, its call errors and its delivery record (see :mod:`refpts_env.comm.channel`)."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.special import ndtr

from refpts_env.comm.background import BackgroundConfig
from refpts_env.comm.contention import ContentionConfig
from refpts_env.comm.dcc import DccConfig
from refpts_env.comm.loss import LossConfig
from refpts_env.comm.propagation import PropagationConfig
from refpts_env.config import ConfigError, check_choice, check_range
from refpts_env.frozen import frozen_record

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
        phy_preamble_s: fixed airtime per packet on top of its bytes (802.11p preamble + signal field:
            40 us; default 0 keeps airtime = bytes / rate).
        penetration: share of the background vehicles that are V2X stations, in [0, 1] (used when
            ``background.model`` is not ``"none"``). Default 0.3: a mid-2020s European fleet share of
            C-ITS-equipped new cars is far lower; 0.3 is the middle of the 10-50 % market-penetration range
            that V2X studies sweep (e.g. the C2C-CC deployment scenarios), so that the load is felt.
        propagation: path loss, shadowing, buildings and blocking vehicles, packet errors
            (:class:`~refpts_env.comm.propagation.PropagationConfig`; off by default).
        background: background stations and what they send (:class:`~refpts_env.comm.background.BackgroundConfig`).
        contention: collision losses from the background load (:class:`~refpts_env.comm.contention.ContentionConfig`).
        dcc: ETSI reactive DCC gaps for the agents (:class:`~refpts_env.comm.dcc.DccConfig`).
        pdr_bin_edges_m: distance bins (metres) of the reported PDR by distance, ascending.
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
    phy_preamble_s: float = 0.0
    penetration: float = 0.3
    propagation: PropagationConfig = field(default_factory=PropagationConfig)
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    contention: ContentionConfig = field(default_factory=ContentionConfig)
    dcc: DccConfig = field(default_factory=DccConfig)
    pdr_bin_edges_m: tuple[float, ...] = (0.0, 50.0, 100.0, 200.0, 300.0, 500.0, 1000.0)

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
        check_range("ChannelConfig.phy_preamble_s", self.phy_preamble_s, 0.0, 0.01)
        check_range("ChannelConfig.penetration", self.penetration, 0.0, 1.0)
        for name, tp in (
            ("propagation", PropagationConfig),
            ("background", BackgroundConfig),
            ("contention", ContentionConfig),
            ("dcc", DccConfig),
        ):
            if not isinstance(getattr(self, name), tp):
                raise ConfigError(f"ChannelConfig.{name} must be a {tp.__name__}")
        if self.contention.model != "none" and not self.propagation.enabled:
            raise ConfigError(
                f"ChannelConfig.contention.model {self.contention.model!r} needs a propagation model: "
                "set comm.channel.propagation.model to '3gpp' or 'winner_b1'"
            )
        e = self.pdr_bin_edges_m
        if len(e) < 2 or any(not b > a for a, b in itertools.pairwise(e)) or e[0] < 0:
            raise ConfigError(f"ChannelConfig.pdr_bin_edges_m must be >= 2 ascending distances >= 0, got {e!r}")

    @property
    def radio_on(self) -> bool:
        """Whether any physical-layer model runs (propagation, background stations or DCC)."""
        return self.propagation.enabled or self.background.enabled or self.dcc.enabled

    def airtime(self, payload_bytes: int | np.ndarray) -> float | np.ndarray:
        """Seconds on air for a packet of ``payload_bytes`` (overhead and preamble added)."""
        return (np.asarray(payload_bytes) + self.overhead_bytes) * 8.0 / self.capacity_bps + self.phy_preamble_s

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


def new_delivery(src: int, dst: int, packet: bytes, sent_at: float, arrived_at: float, measured_at: float) -> Delivery:
    """``Delivery(src, dst, packet, sent_at, arrived_at, measured_at)`` built as a :func:`frozen_record` (half the
    frozen ``__init__``'s cost; the same instance)."""
    return frozen_record(
        Delivery, src=src, dst=dst, packet=packet, sent_at=sent_at, arrived_at=arrived_at, measured_at=measured_at
    )


__all__ = ["DROP_CAUSES", "ChannelConfig", "ChannelError", "Delivery", "new_delivery"]
