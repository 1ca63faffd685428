"""Attack metrics: ghosts the ego accepted through V2V, and the plausibility checks' rejections."""

from __future__ import annotations

from collections import Counter

import numpy as np

from refpts_env.frame import FrameRecord
from refpts_env.geometry import local_to_world_xy
from refpts_env.metrics.recorder_base import EgoRecorder, Summary


class GhostMetrics(EgoRecorder):
    """V2V-only fused points far from every real object (ghosts the ego accepted) and plausibility rejections.

    Per frame with a fusion result: ``ghost_accepted_per_frame`` counts the ego's V2V-only fused
    points farther than ``radius_m`` from every ground-truth object but the ego itself;
    ``fusion_n_rejected_plausibility_per_frame`` the received points the plausibility checks
    rejected. For attack studies (``experiments/adversarial.py``); not in the default set.
    """

    radius_m = 2.0

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._c = {i: Counter() for i in self.egos}

    def observe(self, record: FrameRecord) -> None:
        w = record.world
        for i in self.egos:
            a = record.agents[i]
            if a.fused is None:
                continue
            c = self._c[i]
            c["frames"] += 1
            c["rejected"] += a.fused.stats.n_rejected_plausibility
            v2v = a.fused.from_v2v
            if v2v.any():
                xy = local_to_world_xy(a.fused.objects.pos[v2v, :2], a.believed_pose)
                others = np.ones(len(w), bool)
                others[int(w.agent_rows[i])] = False
                gt = w.pos[others, :2]
                d = np.hypot(xy[:, None, 0] - gt[None, :, 0], xy[:, None, 1] - gt[None, :, 1]).min(axis=1)
                c["ghosts"] += int((d > self.radius_m).sum())

    def summary(self) -> Summary:
        out: Summary = {}
        for i, c in self._c.items():
            n = max(c["frames"], 1)
            out[self.names[i]] = {
                "ghost_accepted_per_frame": c["ghosts"] / n,
                "fusion_n_rejected_plausibility_per_frame": c["rejected"] / n,
            }
        return out


__all__ = ["GhostMetrics"]
