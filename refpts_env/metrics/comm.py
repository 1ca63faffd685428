"""Communication metrics of an episode: bytes, packets and delivery of each evaluated ego."""

from __future__ import annotations

import math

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
)


class CommMetrics(EgoRecorder):
    """Bytes, packets and delivery of each ego over the episode."""

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._tot = {i: dict.fromkeys((*COMM_TOTALS, "frames"), 0) for i in self.egos}
        self._full = False

    def observe(self, record: FrameRecord) -> None:
        self._full |= record.pipeline == "full"
        for i, tot in self._tot.items():
            c = record.agents[i].comm
            for k in COMM_TOTALS:
                tot[k] += int(c.get(k, 0))
            tot["frames"] += 1

    def summary(self) -> Summary:
        if not self._full:
            return {}
        out: Summary = {}
        for i, tot in self._tot.items():
            frames = max(tot["frames"], 1)
            tried = tot["packets_delivered"] + tot["packets_lost"]
            out[self.names[i]] = {
                "comm_bytes_per_frame_rx": tot["bytes_received"] / frames,
                "comm_bytes_per_frame_tx": tot["bytes_sent"] / frames,
                "comm_packets_per_frame_rx": tot["packets_received"] / frames,
                "comm_packets_lost_tx": float(tot["packets_lost"]),
                "comm_delivery_ratio": tot["packets_delivered"] / tried if tried else math.nan,
            }
        return out


__all__ = ["COMM_TOTALS", "CommMetrics"]
