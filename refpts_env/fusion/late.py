"""The late-fusion baseline: box-level fusion of own and received boxes by BEV non-maximum suppression."""

from __future__ import annotations

import numpy as np

from refpts_env.fusion.config import FusionConfig
from refpts_env.fusion.nms import nms_bev
from refpts_env.fusion.prepare import Senders, concat_points
from refpts_env.fusion.result import FusionResult, FusionStats
from refpts_env.types import ObjectSet


def late_fusion(
    own: ObjectSet, own_vel: np.ndarray, senders: Senders, cfg: FusionConfig, ego_index: int, st: FusionStats
) -> FusionResult:
    """Own and aligned sender boxes together, suppressed by score-ordered BEV NMS.

    A kept sender box that suppressed one of the ego's boxes was seen by the ego's sensor too: it
    takes the ego's ``source`` and is not ``from_v2v``. Sender boxes whose NMS group holds an ego box
    count as matched; the other groups as added (their extra members as merged).
    """
    n_own = len(own)
    allb = concat_points([own, senders.obj])
    has_vel = np.concatenate([own_vel, senders.has_vel[senders.group]])
    has_size = np.concatenate([np.ones(n_own, bool), senders.has_size[senders.group]])
    keep, suppressor = nms_bev(
        allb.pos[:, :2],
        allb.yaw,
        allb.size,
        allb.score,
        criterion=cfg.late_nms,
        iou_threshold=cfg.late_iou_threshold,
        center_threshold_m=cfg.late_center_threshold_m,
    )
    seen_by_own = np.zeros(len(allb), bool)
    seen_by_own[suppressor[:n_own]] = True
    seen = seen_by_own[keep]
    out = allb.select(keep)
    out = out.updated(source=np.where(seen, ego_index, out.source).astype(np.int16))
    support = np.bincount(suppressor, minlength=len(allb))[keep]
    st.n_suppressed = len(allb) - len(keep)
    s_root_seen = seen_by_own[suppressor[n_own:]]
    st.n_matched = int(s_root_seen.sum())
    st.n_added = int((~seen).sum())
    st.n_merged = int((~s_root_seen).sum()) - st.n_added
    return FusionResult(out, has_vel[keep], has_size[keep], ~seen, support.astype(np.int64), st)
