"""Attack metrics: ghosts and phantom tracks the ego accepted through V2V, and the checks' rejections.

A phantom is something the ego believes in that is not there: farther than ``radius_m`` from every
ground-truth object but the ego itself. Measured at two stages:

* ``ghost_accepted_per_frame``: V2V-only fused points (before tracking) that are phantoms;
* ``phantom_tracks_per_frame``: the ego's *confirmed* tracks that are phantoms and lie in its path: in
  the ego's true frame, ahead by at most ``lane_ahead_m`` and within half its lane's width of its centre
  line (what makes a planner brake for nothing); ``phantom_tracks_any_per_frame``: confirmed phantom tracks
  anywhere within the evaluation range.

``fusion_n_rejected_plausibility_per_frame`` counts the received points the plausibility and misbehaviour
checks rejected ((a) range, (b) motion, (c) line of sight, (d) trust quarantine, (e) sender checks). With
no attacker every one of them is an honest point: that is the checks' cost (``honest`` rows of
``experiments/adversarial.py``). For attack studies; not in the default set of recorders.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from refpts_env.frame import FrameRecord
from refpts_env.geometry import local_to_world_xy, world_to_local_xy
from refpts_env.metrics.recorder_base import EgoRecorder, Summary
from refpts_env.types import WorldState


def _far_from_truth(xy: np.ndarray, world: WorldState, ego: int, radius: float) -> np.ndarray:
    """(N,) bool: world-frame points farther than ``radius`` from every real object but the ego."""
    others = np.ones(len(world), bool)
    others[int(world.agent_rows[ego])] = False
    gt = world.pos[others, :2]
    if len(gt) == 0:
        return np.ones(len(xy), bool)
    d = np.hypot(xy[:, None, 0] - gt[None, :, 0], xy[:, None, 1] - gt[None, :, 1]).min(axis=1)
    return d > radius


class GhostMetrics(EgoRecorder):
    """Ghost points and phantom tracks the ego accepted, and the checks' rejections (see the module doc)."""

    radius_m = 2.0
    lane_ahead_m = 60.0
    default_lane_width_m = 3.5

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._c = {i: Counter() for i in self.egos}

    def observe(self, record: FrameRecord) -> None:
        w = record.world
        for i in self.egos:
            a = record.agents[i]
            if a.fused is None or int(w.agent_rows[i]) < 0:
                continue
            c = self._c[i]
            c["frames"] += 1
            c["rejected"] += a.fused.stats.n_rejected_plausibility
            v2v = a.fused.from_v2v
            if v2v.any():
                xy = local_to_world_xy(a.fused.objects.pos[v2v, :2], a.believed_pose)
                c["ghosts"] += int(_far_from_truth(xy, w, i, self.radius_m).sum())
            tr = a.tracks
            if tr is None or not tr.confirmed.any():
                continue
            xy = tr.objects.pos[tr.confirmed, :2]
            far = _far_from_truth(xy, w, i, self.radius_m)
            c["phantoms_any"] += int(far.sum())
            if far.any():
                local = world_to_local_xy(xy[far], w.agent_pose(i))
                lw = float(w.agents.lane_width[i])
                half = 0.5 * (lw if np.isfinite(lw) and lw > 0 else self.default_lane_width_m)
                ahead = (local[:, 0] > 0.0) & (local[:, 0] <= self.lane_ahead_m) & (np.abs(local[:, 1]) <= half)
                c["phantoms_lane"] += int(ahead.sum())

    def summary(self) -> Summary:
        out: Summary = {}
        for i, c in self._c.items():
            n = max(c["frames"], 1)
            out[self.names[i]] = {
                "ghost_accepted_per_frame": c["ghosts"] / n,
                "phantom_tracks_per_frame": c["phantoms_lane"] / n,
                "phantom_tracks_any_per_frame": c["phantoms_any"] / n,
                "fusion_n_rejected_plausibility_per_frame": c["rejected"] / n,
            }
        return out


__all__ = ["GhostMetrics"]
