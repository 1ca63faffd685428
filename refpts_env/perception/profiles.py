"""Named detector profiles resembling real sensors, plus the paper's ground-truth senders.

Figures are object-level (after the detection model), chosen from public sources:

* 128-beam roof lidar (Hesai Pandar128 / Velodyne VLS-128: ~200 m at 10 % reflectivity,
  +-2-3 cm ranging); object-level centre error of lidar detectors on nuScenes
  (CenterPoint mATE ~0.25-0.3 m, mostly within 50 m) -> 0.05 m + 0.002 m/m.
* 32/64-beam lidar (VLP-32C/HDL-64-class): sparse beyond ~60 m.
* Monocular camera 3D detection (FCOS3D / nuScenes camera track: mATE ~0.7-0.8 m,
  mAVE ~1.3 m/s; depth error grows faster than linearly with distance, with a few-%
  systematic depth bias); ~70 deg front camera, ~100 ms inference latency.
* Automotive radar (Continental ARS 408-21: 250 m far beam +-9 deg, 70 m near +-45 deg,
  range accuracy ~0.4 m, Doppler ~0.1 km/h, ~72 ms cycle); modelled as one 90 deg x 180 m
  sector with poor lateral/size accuracy, good velocity, more clutter, weak classes.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from refpts_env.config import ConfigError
from refpts_env.perception.config import DetectorConfig


def _profiles() -> dict[str, DetectorConfig]:
    p: dict[str, DetectorConfig] = {
        "lidar_long": DetectorConfig(
            kind="sensor",
            range_m=120.0,
            min_range_m=1.0,
            fov_deg=360.0,
            occlusion=True,
            occluded_visibility_threshold=0.15,
            p_max=0.98,
            p_range50_m=115.0,
            p_range_scale_m=6.0,
            visibility_exponent=0.7,
            clutter_rate=0.3,
            range_std_m=0.05,
            range_std_per_m=0.002,
            cross_std_m=0.05,
            cross_std_per_m=0.002,
            vel_std_mps=0.25,
            vel_std_per_m=0.003,
            size_std_frac=0.05,
            yaw_std_deg=2.0,
            score_tp=(9.0, 1.5),
            score_fp=(2.0, 5.0),
            latency_s=0.05,
            model_id="lidar_centerpoint",
        ),
        "lidar_short": DetectorConfig(
            kind="sensor",
            range_m=60.0,
            min_range_m=1.0,
            fov_deg=360.0,
            occlusion=True,
            occluded_visibility_threshold=0.2,
            p_max=0.95,
            p_range50_m=55.0,
            p_range_scale_m=4.0,
            visibility_exponent=0.8,
            clutter_rate=0.5,
            range_std_m=0.08,
            range_std_per_m=0.004,
            cross_std_m=0.08,
            cross_std_per_m=0.004,
            vel_std_mps=0.35,
            vel_std_per_m=0.006,
            size_std_frac=0.07,
            yaw_std_deg=3.0,
            score_tp=(7.0, 2.0),
            score_fp=(2.0, 4.0),
            latency_s=0.05,
            model_id="lidar_pointpillars",
        ),
        "camera_mono": DetectorConfig(
            kind="sensor",
            range_m=80.0,
            min_range_m=2.0,
            fov_deg=70.0,
            occlusion=True,
            occluded_visibility_threshold=0.25,
            p_max=0.92,
            p_range50_m=65.0,
            p_range_scale_m=8.0,
            visibility_exponent=1.5,
            clutter_rate=0.5,
            range_std_m=0.1,
            range_std_per_m=0.02,
            range_std_per_m2=0.0005,  # 0.7 m at 20 m, 2.4 m at 50 m, 4.9 m at 80 m
            cross_std_m=0.05,
            cross_std_per_m=0.003,
            range_bias_frac=-0.03,
            vel_std_mps=0.8,
            vel_std_per_m=0.02,
            size_std_frac=0.1,
            yaw_std_deg=5.0,
            score_tp=(4.0, 2.0),
            score_fp=(2.0, 3.0),
            latency_s=0.1,
            class_confusion=0.05,
            model_id="camera_fcos3d",
        ),
        "radar": DetectorConfig(
            kind="sensor",
            range_m=180.0,
            min_range_m=0.5,
            fov_deg=90.0,
            occlusion=True,
            occluded_visibility_threshold=0.05,  # multipath under vehicles: sees partly occluded cars
            p_max=0.9,
            p_range50_m=170.0,
            p_range_scale_m=10.0,
            visibility_exponent=0.5,
            clutter_rate=2.0,
            range_std_m=0.25,
            range_std_per_m=0.002,
            cross_std_m=0.3,
            cross_std_per_m=0.01,  # ~0.6 deg azimuth of the cluster centroid
            vel_std_mps=0.1,
            vel_std_per_m=0.001,
            size_std_frac=0.3,
            yaw_std_deg=10.0,
            score_tp=(3.0, 2.0),
            score_fp=(2.0, 2.0),
            latency_s=0.07,
            class_confusion=0.2,
            model_id="radar_ars408",
        ),
        "perfect": DetectorConfig(kind="perfect", range_m=120.0),
        "gt": DetectorConfig(kind="gt_fnfp", range_m=120.0),
    }
    # The paper's Table 2 senders.
    for fn in (10, 20, 40, 60):
        p[f"gt_fn{fn}"] = DetectorConfig(kind="gt_fnfp", range_m=120.0, fn_rate=fn / 100)
    for fp in (10, 30, 50):
        p[f"gt_fp{fp}"] = DetectorConfig(kind="gt_fnfp", range_m=120.0, fp_rate=fp / 100)
    p["adversarial_ghost"] = DetectorConfig(kind="adversarial", range_m=120.0, n_ghosts=3, ghost_spread_m=1.0)
    p["adversarial_ghost_ahead"] = DetectorConfig(
        kind="adversarial", range_m=120.0, n_ghosts=1, ghost_region="agent", ghost_target_agent=0, ghost_ahead_m=15.0
    )
    p["adversarial_shift"] = DetectorConfig(
        kind="adversarial", range_m=120.0, shift_offset_m=(0.0, 3.5), shift_fraction=0.5
    )
    return p


#: Built-in detector profiles by name (read-only).
PROFILES: Mapping[str, DetectorConfig] = MappingProxyType(_profiles())


def get_profile(name: str, extra: Mapping[str, DetectorConfig] | None = None) -> DetectorConfig:
    """The profile called ``name`` (``extra`` profiles, e.g. from a scenario, take precedence).

    Raises:
        ConfigError: unknown name; the message lists the known ones.
    """
    if extra and name in extra:
        return extra[name]
    try:
        return PROFILES[name]
    except KeyError:
        known = sorted({*PROFILES, *(extra or {})})
        raise ConfigError(f"unknown detector profile {name!r}; known profiles: {', '.join(known)}") from None
