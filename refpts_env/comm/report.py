"""Channel statistics over one reporting window: what was offered, sent, delivered and lost, by cause."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _zeros() -> np.ndarray:
    return np.zeros(0)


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
        airtime_s: (A,) seconds each agent's packets occupied the medium (put on air in the window).
        channel_busy_ratio: (A,) share of the window each agent sensed the medium busy: the other agents'
            transmissions it senses plus, with background stations, their load (Sepulcre et al. Eq. 34-35).
        pdr_bin_edges_m: edges of the distance bins of ``link_tried`` / ``link_ok``, metres.
        link_tried: (A, B) receptions attempted by each sender's packets per distance bin (in range).
        link_ok: (A, B) of those, receptions that were neither lost nor too late (``max_age_s``).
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
    airtime_s: np.ndarray = field(default_factory=_zeros)
    channel_busy_ratio: np.ndarray = field(default_factory=_zeros)
    pdr_bin_edges_m: tuple[float, ...] = ()
    link_tried: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int64))
    link_ok: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.int64))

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
        other drops, ``delivery_ratio`` of its packets over in-range links (left out when none was
        tried: ``infos`` hold no NaN). As a receiver: ``packets_received``/``bytes_received`` and
        ``aoi_mean_s`` over senders it has heard from (inf before it has heard from any).
        """
        aoi = self.aoi[:, i]
        aoi = aoi[np.isfinite(aoi)]
        d = int(self.packets_delivered[i].sum())
        tried = d + int(self.dropped_loss[i].sum()) + int(self.dropped_expired[i].sum())
        out: dict[str, float | int] = {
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
            "packets_received": int(self.packets_delivered[:, i].sum()),
            "bytes_received": int(self.bytes_delivered[:, i].sum()),
            "aoi_mean_s": float(aoi.mean()) if aoi.size else math.inf,
        }
        if tried:
            out["delivery_ratio"] = d / tried
        return out

    def agent_summaries(self) -> list[dict[str, float | int]]:
        """:meth:`agent_summary` of every agent (index ``i`` is agent ``i``'s), in one pass over the report.

        The counts are the same integer sums; ``aoi_mean_s`` is the mean of the finite entries of the agent's
        column summed in row order, which is numpy's own order of :meth:`agent_summary`'s ``mean`` for up to 7
        values (its pairwise summation starts at 8): a column with more finite entries takes that ``mean``.
        A report of other shapes or non-integer counts is summarized per agent.
        """
        a = len(self.packets_offered)
        mats = (
            self.packets_delivered,
            self.bytes_delivered,
            self.dropped_loss,
            self.dropped_expired,
            self.dropped_out_of_range,
        )
        vecs = (
            self.packets_offered,
            self.bytes_offered,
            self.packets_sent,
            self.bytes_sent,
            self.dropped_queue,
            self.dropped_expired_tx,
        )
        if (
            self.aoi.shape != (a, a)
            or self.aoi.dtype != np.float64
            or any(m.shape != (a, a) or m.dtype.kind not in "iu" for m in mats)
            or any(v.shape != (a,) or v.dtype.kind not in "iu" for v in vecs)
        ):
            return [self.agent_summary(i) for i in range(a)]
        # On lists: a handful of agents' rows cost less as Python int sums than as numpy reductions (integer
        # sums: any grouping gives the same counts, the ints int() gave).
        d, bdel, lost, exp, out_r = ([sum(r) for r in m.tolist()] for m in mats)
        rx_p, rx_b = ([sum(c) for c in zip(*m.tolist(), strict=True)] for m in mats[:2])
        off_p, off_b, sent_p, sent_b, queue, exp_tx = (v.tolist() for v in vecs)
        aoi_cols = list(zip(*self.aoi.tolist(), strict=True))
        out: list[dict[str, float | int]] = []
        for i in range(a):
            fin = [x for x in aoi_cols[i] if math.isfinite(x)]
            n = len(fin)
            if n == 0:
                aoi_mean = math.inf
            elif n <= 7:
                acc = 0.0
                for x in fin:  # numpy's order for up to 7 values (not sum(): Python 3.12 compensates)
                    acc += x
                aoi_mean = acc / n  # (the float64 division numpy's mean does)
            else:
                col = self.aoi[:, i]
                aoi_mean = float(col[np.isfinite(col)].mean())
            di = d[i]
            tried = di + lost[i] + exp[i]
            s: dict[str, float | int] = {
                "packets_offered": off_p[i],
                "bytes_offered": off_b[i],
                "packets_sent": sent_p[i],
                "bytes_sent": sent_b[i],
                "packets_delivered": di,
                "bytes_delivered": bdel[i],
                "packets_lost": lost[i],
                "dropped_queue": queue[i],
                "dropped_expired": exp[i] + exp_tx[i],
                "dropped_out_of_range": out_r[i],
                "packets_received": rx_p[i],
                "bytes_received": rx_b[i],
                "aoi_mean_s": aoi_mean,
            }
            if tried:
                s["delivery_ratio"] = di / tried
            out.append(s)
        return out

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

    def pdr_by_distance(self, i: int) -> dict[str, float]:
        """Agent ``i``'s packet delivery ratio per distance bin as a sender (``"0-50"``: ratio); bins it
        attempted nothing in are omitted (never NaN)."""
        out: dict[str, float] = {}
        e = self.pdr_bin_edges_m
        for b in range(len(e) - 1):
            n = int(self.link_tried[i, b]) if self.link_tried.size else 0
            if n:
                out[f"{e[b]:g}-{e[b + 1]:g}"] = int(self.link_ok[i, b]) / n
        return out

    def pdrs_by_distance(self) -> list[dict[str, float]]:
        """:meth:`pdr_by_distance` of every agent (index ``i`` is agent ``i``'s), the bin labels formed once."""
        a = len(self.packets_offered)
        e = self.pdr_bin_edges_m
        nb = len(e) - 1
        if nb <= 0 or not self.link_tried.size:
            return [{} for _ in range(a)]
        if self.link_tried.shape != (a, nb) or self.link_ok.shape != (a, nb):
            return [self.pdr_by_distance(i) for i in range(a)]
        # Each label a new string per agent, as pdr_by_distance makes them: a pickle of the infos stores a
        # string object met twice as a reference to the first, so shared labels would change its bytes.
        edges = [(f"{e[b]:g}", f"{e[b + 1]:g}") for b in range(nb)]
        tried, ok = self.link_tried.tolist(), self.link_ok.tolist()
        out: list[dict[str, float]] = []
        for ti, oi in zip(tried, ok, strict=True):
            row: dict[str, float] = {}
            for (lo, hi), t, k in zip(edges, ti, oi, strict=True):
                n = int(t)
                if n:
                    row[f"{lo}-{hi}"] = int(k) / n
            out.append(row)
        return out


__all__ = ["ChannelReport"]
