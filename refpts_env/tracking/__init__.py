"""Multi-object tracking on fused reference points (constant-velocity Kalman, Hungarian association)."""

from refpts_env.tracking.config import TrackerConfig
from refpts_env.tracking.kalman import cv_model, predict, update
from refpts_env.tracking.tracker import Tracker, Tracks

__all__ = ["Tracker", "TrackerConfig", "Tracks", "cv_model", "predict", "update"]
