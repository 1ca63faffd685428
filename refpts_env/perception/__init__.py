"""Perception: heterogeneous noisy detectors, occlusion, localization noise, adversarial senders."""

from refpts_env.perception.config import DetectorConfig, DetectorKind, LocalizationConfig
from refpts_env.perception.detector import Detector, ground_truth_in_frame
from refpts_env.perception.localization import Localizer, localize
from refpts_env.perception.profiles import PROFILES, get_profile
from refpts_env.perception.queries import object_embedding
from refpts_env.perception.visibility import visible_fraction

__all__ = [
    "PROFILES",
    "Detector",
    "DetectorConfig",
    "DetectorKind",
    "LocalizationConfig",
    "Localizer",
    "get_profile",
    "ground_truth_in_frame",
    "localize",
    "object_embedding",
    "visible_fraction",
]
