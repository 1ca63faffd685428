"""Communication metrics of an episode: bytes, packets, delivery, busy ratio and PDR by distance of each ego."""

from __future__ import annotations

import math

import numpy as np

from refpts_env.frame import FrameRecord
from refpts_env.metrics.recorder_base import EgoRecorder, Summary

#: Per-frame communication counters summed over an episode.
COMM_TOTALS: tuple[str, ...] = (
    "bytes_sent",
    "bytes_received",
    "packets_sent",
    "packets_received",
    "packets_lost",
    "packets_delivered",
    "bytes_offered",
    "bytes_delivered",
    "payload_bytes_due",
    "payload_bytes_in_time",
    "joint_added",
)


class CommMetrics(EgoRecorder):
    """Bytes, packets and delivery of each ego over the episode.

    Besides the per-frame means of bytes and packets: ``comm_bytes_per_frame_offered`` (payload it
    offered) and ``comm_bytes_per_frame_delivered`` (payload of its that reached receivers, summed over
    them), ``comm_channel_busy_ratio`` (mean over frames), ``comm_payload_delivered_frac`` (of what the
    other agents offered, the share that reached it by the fusion deadline; omitted when nothing was
    offered), ``comm_pdr_<lo>_<hi>`` (its packets' delivery ratio per distance bin, metres; bins it never
    attempted omitted) and ``comm_joint_added_per_frame`` (feature/raw schemes: objects its joint
    detection added).
    """

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._tot = {i: dict.fromkeys((*COMM_TOTALS, "frames"), 0) for i in self.egos}
        self._cbr = dict.fromkeys(self.egos, 0.0)
        # Every ego's link counts by distance bin summed over the frames (the report's (A, B) tables: one sum
        # per frame for all egos, the same integers as each ego's row summed on its own); None before any.
        self._pdr: tuple[np.ndarray, np.ndarray] | None = None
        self._edges: tuple[float, ...] = ()
        self._full = False

    def observe(self, record: FrameRecord) -> None:
        self._full |= record.pipeline == "full"
        rep = record.channel
        agents = record.agents
        for i, tot in self._tot.items():
            get = agents[i].comm.get
            for k in COMM_TOTALS:
                tot[k] += int(get(k, 0))
            tot["frames"] += 1
            self._cbr[i] += float(get("channel_busy_ratio", 0.0))
        if rep is not None and rep.link_tried.size and self._tot:
            tried, ok = self._pdr or (0, 0)
            self._pdr = (rep.link_tried + tried, rep.link_ok + ok)
            self._edges = rep.pdr_bin_edges_m

    def summary(self) -> Summary:
        if not self._full:
            return {}
        out: Summary = {}
        for i, tot in self._tot.items():
            frames = max(tot["frames"], 1)
            tried = tot["packets_delivered"] + tot["packets_lost"]
            row = {
                "comm_bytes_per_frame_rx": tot["bytes_received"] / frames,
                "comm_bytes_per_frame_tx": tot["bytes_sent"] / frames,
                "comm_packets_per_frame_rx": tot["packets_received"] / frames,
                "comm_packets_lost_tx": float(tot["packets_lost"]),
                "comm_delivery_ratio": tot["packets_delivered"] / tried if tried else math.nan,
                "comm_bytes_per_frame_offered": tot["bytes_offered"] / frames,
                "comm_bytes_per_frame_delivered": tot["bytes_delivered"] / frames,
                "comm_channel_busy_ratio": self._cbr[i] / frames,
                "comm_joint_added_per_frame": tot["joint_added"] / frames,
            }
            if tot["payload_bytes_due"] > 0:
                row["comm_payload_delivered_frac"] = tot["payload_bytes_in_time"] / tot["payload_bytes_due"]
            if self._pdr is not None:
                t, ok = self._pdr[0][i], self._pdr[1][i]
                e = self._edges
                for b in np.flatnonzero(t):
                    row[f"comm_pdr_{e[b]:g}_{e[b + 1]:g}"] = float(ok[b] / t[b])
            out[self.names[i]] = row
        return out


__all__ = ["COMM_TOTALS", "CommMetrics"]
