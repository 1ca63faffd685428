"""Cross-agent fusion of reference points (RefPtsFusion) and the late-fusion baseline."""

from refpts_env.fusion.align import CLASS_DEFAULT_SIZE, VisibleRegion, default_size
from refpts_env.fusion.association import assign
from refpts_env.fusion.config import METHODS, FusionConfig, PlausibilityConfig
from refpts_env.fusion.neighbors import radius_pairs
from refpts_env.fusion.nms import nms_bev, rotated_iou
from refpts_env.fusion.plausibility import SenderReport, motion_violation, range_violation
from refpts_env.fusion.query import fuse_queries, present_queries, split_query
from refpts_env.fusion.received import ReceivedRefPts
from refpts_env.fusion.refpts import ClearView, RefPtsFusion
from refpts_env.fusion.result import FusionResult, FusionStats

__all__ = [
    "CLASS_DEFAULT_SIZE",
    "METHODS",
    "ClearView",
    "FusionConfig",
    "FusionResult",
    "FusionStats",
    "PlausibilityConfig",
    "ReceivedRefPts",
    "RefPtsFusion",
    "SenderReport",
    "VisibleRegion",
    "assign",
    "default_size",
    "fuse_queries",
    "motion_violation",
    "nms_bev",
    "present_queries",
    "radius_pairs",
    "range_violation",
    "rotated_iou",
    "split_query",
]
