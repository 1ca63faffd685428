"""Channel statistics over one reporting window: what was offered, sent, delivered and lost, by cause."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from types import ModuleType

import numpy as np

from refpts_env.kernels import radio_kernels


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
            "aoi_mean_s": _aoi_mean_of(self.aoi[:, i]),
        }
        if tried:
            out["delivery_ratio"] = d / tried
        return out

    def agent_summaries(self) -> list[dict[str, float | int]]:
        """:meth:`agent_summary` of every agent (index ``i`` is agent ``i``'s), in one pass over the report.

        The counts are the same integer sums; ``aoi_mean_s`` is the mean of the finite entries of the agent's
        column summed in row order, which is numpy's own order of :meth:`agent_summary`'s ``mean`` for up to 7
        values (its pairwise summation starts at 8): a column with more finite entries takes that ``mean``.
        The sums run compiled for int64 counts (:func:`summary_columns`). A report of other shapes or
        non-integer counts is summarized per agent.
        """
        a = len(self.packets_offered)
        arrays = self.count_arrays()
        dtypes = {m.dtype for m in arrays}
        if (
            self.aoi.shape != (a, a)
            or self.aoi.dtype != np.float64
            or [m.shape for m in arrays] != [(a,)] * 6 + [(a, a)] * 5  # (6 vectors, then 5 matrices)
            or (dtypes != _INT64 and any(t.kind not in "iu" for t in dtypes))
        ):
            return [self.agent_summary(i) for i in range(a)]
        rows, aoi_mean = summary_columns(arrays, self.aoi, radio_kernels() if dtypes == _INT64 else None)
        out: list[dict[str, float | int]] = []
        for r, m in zip(rows, aoi_mean, strict=True):
            s: dict[str, float | int] = {
                "packets_offered": r[0],
                "bytes_offered": r[1],
                "packets_sent": r[2],
                "bytes_sent": r[3],
                "packets_delivered": r[4],
                "bytes_delivered": r[5],
                "packets_lost": r[6],
                "dropped_queue": r[7],
                "dropped_expired": r[8],
                "dropped_out_of_range": r[9],
                "packets_received": r[10],
                "bytes_received": r[11],
                "aoi_mean_s": m,
            }
            if r[12]:
                s["delivery_ratio"] = r[4] / r[12]
            out.append(s)
        return out

    def count_arrays(self) -> tuple[np.ndarray, ...]:
        """The per-agent count vectors then the per-link count matrices, in :func:`summary_columns`' order."""
        return (
            self.packets_offered,
            self.bytes_offered,
            self.packets_sent,
            self.bytes_sent,
            self.dropped_queue,
            self.dropped_expired_tx,
            self.packets_delivered,
            self.bytes_delivered,
            self.dropped_loss,
            self.dropped_expired,
            self.dropped_out_of_range,
        )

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
        if (
            self.link_tried.shape != (a, nb)
            or self.link_ok.shape != (a, nb)
            or self.link_tried.dtype.kind not in "iu"
            or self.link_ok.dtype.kind not in "iu"
        ):
            return [self.pdr_by_distance(i) for i in range(a)]
        # Integer tables: their tolist holds the ints int() gave. Each label a new string per agent, as
        # pdr_by_distance makes them: a pickle of the infos stores a string object met twice as a reference to
        # the first, so shared labels would change its bytes.
        labels = [f"{x:g}" for x in e]
        edges = list(itertools.pairwise(labels))
        out: list[dict[str, float]] = []
        for ti, oi in zip(self.link_tried.tolist(), self.link_ok.tolist(), strict=True):
            row: dict[str, float] = {}
            for b, n in enumerate(ti):
                if n:  # (most bins of most agents are empty)
                    lo, hi = edges[b]
                    row[f"{lo}-{hi}"] = oi[b] / n
            out.append(row)
        return out


_INT64 = {np.dtype(np.int64)}  # (the counts' dtypes the kernel takes)

#: What each row of :func:`summary_columns` holds, in order.
SUMMARY_COLUMNS: tuple[str, ...] = (
    "packets_offered",
    "bytes_offered",
    "packets_sent",
    "bytes_sent",
    "packets_delivered",
    "bytes_delivered",
    "packets_lost",
    "dropped_queue",
    "dropped_expired",  # on air and at the sender
    "dropped_out_of_range",
    "packets_received",
    "bytes_received",
    "tried",  # delivered + lost + expired on air: the delivery ratio's denominator
)


def summary_columns(
    counts: tuple[np.ndarray, ...], aoi: np.ndarray, kernels: ModuleType | None
) -> tuple[list[list[int]], list[float]]:
    """Every agent's integer summary (a row of ``SUMMARY_COLUMNS`` as Python ints) and ``aoi_mean_s``.

    Args:
        counts: a report's integer counts, :meth:`ChannelReport.count_arrays` (of shapes (A,) then (A, A)).
        aoi: its (A, A) float64 AoI matrix.
        kernels: :mod:`refpts_env.comm._radio_kernels` to run compiled (every count int64), or None: on lists.

    Both ways give the same ints (integer sums: any grouping gives the same counts) and the same AoI means
    (see :meth:`ChannelReport.agent_summaries`).
    """
    a = len(counts[0])
    if kernels is not None:
        table, aoi_mean = np.empty((a, len(SUMMARY_COLUMNS)), np.int64), np.empty(a)
        n_long = kernels.report_sums(*counts, aoi, table, aoi_mean)
        means = aoi_mean.tolist()
        if n_long:  # columns past 7 finite entries (NaN in aoi_mean): numpy's pairwise mean
            for i in np.flatnonzero(np.isnan(aoi_mean)).tolist():
                means[i] = _aoi_mean_of(aoi[:, i])
        return table.tolist(), means
    # On lists: a handful of agents' rows cost less as Python int sums than as numpy reductions.
    off_p, off_b, sent_p, sent_b, queue, exp_tx = (v.tolist() for v in counts[:6])
    d, bdel, lost, exp, out_r = ([sum(r) for r in m.tolist()] for m in counts[6:])
    rx_p, rx_b = ([sum(c) for c in zip(*m.tolist(), strict=True)] for m in counts[6:8])
    rows = [
        [op, ob, sp, sb, di, bd, li, q, ei + et, oo, rp, rb, di + li + ei]
        for op, ob, sp, sb, di, bd, li, q, ei, et, oo, rp, rb in zip(
            off_p, off_b, sent_p, sent_b, d, bdel, lost, queue, exp, exp_tx, out_r, rx_p, rx_b, strict=True
        )
    ]
    means = []
    for i, col in enumerate(aoi.T.tolist()):
        fin = [x for x in col if math.isfinite(x)]
        n = len(fin)
        if n == 0:
            means.append(math.inf)
        elif n <= 7:
            acc = 0.0
            for x in fin:  # numpy's order for up to 7 values (not sum(): Python 3.12 compensates)
                acc += x
            means.append(acc / n)  # (the float64 division numpy's mean does)
        else:
            means.append(_aoi_mean_of(aoi[:, i]))
    return rows, means


def _aoi_mean_of(col: np.ndarray) -> float:
    """``aoi_mean_s`` of :meth:`ChannelReport.agent_summary` from AoI column ``col``: its finite entries' mean."""
    fin = col[np.isfinite(col)]
    return float(fin.mean()) if fin.size else math.inf


__all__ = ["SUMMARY_COLUMNS", "ChannelReport", "summary_columns"]
