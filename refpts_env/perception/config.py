"""Detector and localization configs (frozen, validated, buildable from TOML).

One :class:`DetectorConfig` describes any of the four detector kinds; fields a kind
does not use must keep their defaults, so a config never carries a setting that is
silently ignored.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

from refpts_env.config import ConfigError, check_choice, check_range

DetectorKind = Literal["sensor", "perfect", "gt_fnfp", "adversarial"]
_KINDS: tuple[str, ...] = ("sensor", "perfect", "gt_fnfp", "adversarial")

# Fields the "perfect" kind honours; every other field must keep its default there.
_PERFECT_FIELDS = frozenset({"kind", "range_m", "min_range_m", "fov_deg", "mount_yaw_deg", "query_dim", "model_id"})
# Attack fields: only the "adversarial" kind may change them.
_ATTACK_FIELDS = (
    "n_ghosts",
    "ghost_region",
    "ghost_target_agent",
    "ghost_ahead_m",
    "ghost_lateral_m",
    "ghost_spread_m",
    "ghost_stationary",
    "ghost_score",
    "shift_offset_m",
    "shift_fraction",
)


def _check_beta(name: str, ab: tuple[float, float]) -> None:
    check_range(f"{name}[0]", ab[0], 0.0, 1000.0, lo_open=True)
    check_range(f"{name}[1]", ab[1], 0.0, 1000.0, lo_open=True)


@dataclass(frozen=True)
class DetectorConfig:
    """One on-board detector (sensor + model), or a ground-truth-based stand-in.

    Detection probability of a ground-truth object at distance ``d`` with visible
    fraction ``v``::

        p = (1 - fn_rate) * p_max * 1 / (1 + exp((d - p_range50_m) / p_range_scale_m)) * v ** visibility_exponent

    and objects with ``v < occluded_visibility_threshold`` (or ``v == 0``) are never
    detected. False alarms per frame: ``Poisson(clutter_rate)`` plus ``fp_rate`` times
    the number of detectable ground-truth objects in view, rounded stochastically.
    Position noise is split along the line of sight (range) and across it::

        std_range = range_std_m + range_std_per_m * d + range_std_per_m2 * d**2
        std_cross = cross_std_m + cross_std_per_m * d

    Attributes:
        kind: ``"sensor"`` (the model above, Beta-distributed scores), ``"gt_fnfp"`` (the
            paper's Section 4.3 sender: ground truth in range/FOV with controlled FN/FP
            rates, score 1, no noise unless configured), ``"adversarial"`` (``gt_fnfp``
            plus ghost injection and/or shifting of real objects), ``"perfect"`` (every
            object in range and FOV exactly, no occlusion, score 1).
        range_m: maximum detection range (object centre), metres.
        min_range_m: objects nearer than this are not detected, metres.
        fov_deg: horizontal field of view (360 = spinning lidar), degrees.
        mount_yaw_deg: direction of the FOV centre relative to the vehicle heading, degrees CCW.
        occlusion: whether nearer vehicles and static occluders hide objects.
        occluded_visibility_threshold: objects with a visible fraction below this are undetectable.
        visibility_rays: rays cast across each object's angular extent to measure visibility.
        p_max: detection probability of a near, fully visible object.
        p_range50_m: distance where the range factor of ``p`` is 0.5 (inf = no fall-off).
        p_range_scale_m: width of the logistic fall-off, metres.
        visibility_exponent: exponent on the visible fraction in ``p``.
        clutter_rate: mean number of Poisson false alarms per frame inside the FOV.
        fp_placement: ``"near_traffic"`` puts false alarms beside real traffic (road-like,
            falling back to uniform when there is none in range), ``"uniform"`` uniformly over
            the FOV area.
        range_std_m, range_std_per_m, range_std_per_m2: position noise along the line of sight.
        cross_std_m, cross_std_per_m: position noise across the line of sight (also used for z).
        range_bias_frac: systematic range scaling; a measured range is ``d * (1 + bias)``.
        vel_std_mps, vel_std_per_m: velocity noise per component, ``a + b * d``.
        size_std_frac: relative size noise (each of l, w, h scaled by ``1 + N(0, s)``).
        yaw_std_deg: heading noise, degrees.
        score_tp, score_fp: Beta(a, b) parameters of true-detection / false-alarm scores (``"sensor"``).
        latency_s: processing latency; a detection describes the world ``latency_s`` ago.
        class_confusion: probability that a detection's class is replaced by another vehicle class.
        query_dim: dimension of synthetic feature queries (0 = none).
        query_noise_std: relative noise added to a query (norm of noise / norm of embedding, expected).
        model_id: detectors with the same ``model_id`` (homogeneous) emit the same embedding per object.
        fn_rate: probability that each detectable ground-truth object is dropped.
        fp_rate: false positives per detectable ground-truth object in view.
        n_ghosts: ghost objects injected per frame (``"adversarial"`` only).
        ghost_region: ``"fov"`` (at plausible positions in the sender's view) or ``"agent"``
            (just ahead of possible agent ``ghost_target_agent``; falls back to ``"fov"`` when
            that agent is absent or is the sender itself).
        ghost_target_agent: possible-agent index whose lane the ghosts are put in.
        ghost_ahead_m, ghost_lateral_m: ghost centre ahead of / left of the target agent, metres.
        ghost_spread_m: std of Gaussian scatter of ghost positions, metres.
        ghost_stationary: ghosts report zero velocity (a phantom stopped car) instead of
            the target's (or the sender's) velocity.
        ghost_score: confidence reported for ghosts.
        shift_offset_m: (dx, dy) offset in the sender frame added to shifted real objects.
        shift_fraction: fraction of real detections shifted by ``shift_offset_m``.
    """

    kind: DetectorKind = "sensor"
    range_m: float = 100.0
    min_range_m: float = 0.0
    fov_deg: float = 360.0
    mount_yaw_deg: float = 0.0
    occlusion: bool = False
    occluded_visibility_threshold: float = 0.0
    visibility_rays: int = 7
    p_max: float = 1.0
    p_range50_m: float = math.inf
    p_range_scale_m: float = 10.0
    visibility_exponent: float = 0.0
    clutter_rate: float = 0.0
    fp_placement: Literal["near_traffic", "uniform"] = "near_traffic"
    range_std_m: float = 0.0
    range_std_per_m: float = 0.0
    range_std_per_m2: float = 0.0
    cross_std_m: float = 0.0
    cross_std_per_m: float = 0.0
    range_bias_frac: float = 0.0
    vel_std_mps: float = 0.0
    vel_std_per_m: float = 0.0
    size_std_frac: float = 0.0
    yaw_std_deg: float = 0.0
    score_tp: tuple[float, float] = (8.0, 2.0)
    score_fp: tuple[float, float] = (2.0, 5.0)
    latency_s: float = 0.0
    class_confusion: float = 0.0
    query_dim: int = 0
    query_noise_std: float = 0.0
    model_id: str = "default"
    fn_rate: float = 0.0
    fp_rate: float = 0.0
    n_ghosts: int = 0
    ghost_region: Literal["fov", "agent"] = "fov"
    ghost_target_agent: int = 0
    ghost_ahead_m: float = 15.0
    ghost_lateral_m: float = 0.0
    ghost_spread_m: float = 0.0
    ghost_stationary: bool = True
    ghost_score: float = 1.0
    shift_offset_m: tuple[float, float] = (0.0, 0.0)
    shift_fraction: float = 0.0

    def __post_init__(self) -> None:
        p = "detector."
        check_choice(p + "kind", self.kind, _KINDS)
        check_range(p + "range_m", self.range_m, 0.0, 1000.0, lo_open=True)
        check_range(p + "min_range_m", self.min_range_m, 0.0, self.range_m, hi_open=True)
        check_range(p + "fov_deg", self.fov_deg, 0.0, 360.0, lo_open=True)
        check_range(p + "mount_yaw_deg", self.mount_yaw_deg, -180.0, 180.0)
        if not isinstance(self.occlusion, bool):
            raise ConfigError(f"{p}occlusion must be true or false, got {self.occlusion!r}")
        check_range(p + "occluded_visibility_threshold", self.occluded_visibility_threshold, 0.0, 1.0)
        check_range(p + "visibility_rays", self.visibility_rays, 1, 64)
        if isinstance(self.visibility_rays, float):
            raise ConfigError(f"{p}visibility_rays must be an integer, got {self.visibility_rays!r}")
        check_range(p + "p_max", self.p_max, 0.0, 1.0)
        check_range(p + "p_range50_m", self.p_range50_m, 0.0, None, lo_open=True)
        check_range(p + "p_range_scale_m", self.p_range_scale_m, 0.0, 1000.0, lo_open=True)
        check_range(p + "visibility_exponent", self.visibility_exponent, 0.0, 10.0)
        check_range(p + "clutter_rate", self.clutter_rate, 0.0, 1000.0)
        check_choice(p + "fp_placement", self.fp_placement, ("near_traffic", "uniform"))
        for name in ("range_std_m", "cross_std_m", "vel_std_mps"):
            check_range(p + name, getattr(self, name), 0.0, 100.0)
        for name in ("range_std_per_m", "cross_std_per_m", "vel_std_per_m"):
            check_range(p + name, getattr(self, name), 0.0, 1.0)
        check_range(p + "range_std_per_m2", self.range_std_per_m2, 0.0, 0.1)
        check_range(p + "range_bias_frac", self.range_bias_frac, -0.5, 0.5)
        check_range(p + "size_std_frac", self.size_std_frac, 0.0, 1.0)
        check_range(p + "yaw_std_deg", self.yaw_std_deg, 0.0, 180.0)
        _check_beta(p + "score_tp", self.score_tp)
        _check_beta(p + "score_fp", self.score_fp)
        check_range(p + "latency_s", self.latency_s, 0.0, 2.0)
        check_range(p + "class_confusion", self.class_confusion, 0.0, 1.0)
        check_range(p + "query_dim", self.query_dim, 0, 4096)
        if isinstance(self.query_dim, float):
            raise ConfigError(f"{p}query_dim must be an integer, got {self.query_dim!r}")
        check_range(p + "query_noise_std", self.query_noise_std, 0.0, 10.0)
        if not isinstance(self.model_id, str) or not self.model_id:
            raise ConfigError(f"{p}model_id must be a non-empty string, got {self.model_id!r}")
        check_range(p + "fn_rate", self.fn_rate, 0.0, 1.0)
        check_range(p + "fp_rate", self.fp_rate, 0.0, 100.0)
        check_range(p + "n_ghosts", self.n_ghosts, 0, 1000)
        check_choice(p + "ghost_region", self.ghost_region, ("fov", "agent"))
        check_range(p + "ghost_target_agent", self.ghost_target_agent, 0, 100_000)
        check_range(p + "ghost_ahead_m", self.ghost_ahead_m, -1000.0, 1000.0)
        check_range(p + "ghost_lateral_m", self.ghost_lateral_m, -1000.0, 1000.0)
        check_range(p + "ghost_spread_m", self.ghost_spread_m, 0.0, 100.0)
        check_range(p + "ghost_score", self.ghost_score, 0.0, 1.0)
        if len(self.shift_offset_m) != 2:
            raise ConfigError(f"{p}shift_offset_m must have 2 entries, got {self.shift_offset_m!r}")
        for i, v in enumerate(self.shift_offset_m):
            check_range(f"{p}shift_offset_m[{i}]", v, -1000.0, 1000.0)
        check_range(p + "shift_fraction", self.shift_fraction, 0.0, 1.0)
        self._check_kind_fields()

    def _check_kind_fields(self) -> None:
        defaults = {f.name: f.default for f in dataclasses.fields(self)}
        changed = [n for n, d in defaults.items() if getattr(self, n) != d]
        if self.kind == "perfect":
            bad = [n for n in changed if n not in _PERFECT_FIELDS]
            if bad:
                raise ConfigError(
                    f"detector.{bad[0]} is not used by kind 'perfect' (exact, no noise/occlusion); "
                    f"perfect honours only: {', '.join(sorted(_PERFECT_FIELDS))}"
                )
        if self.kind != "adversarial":
            bad = [n for n in changed if n in _ATTACK_FIELDS]
            if bad:
                raise ConfigError(f"detector.{bad[0]} is an attack setting; it needs kind 'adversarial'")
        if self.kind != "sensor":
            bad = [n for n in changed if n in ("score_tp", "score_fp")]
            if bad:
                raise ConfigError(f"detector.{bad[0]} is used only by kind 'sensor' (other kinds report score 1)")


@dataclass(frozen=True)
class LocalizationConfig:
    """An agent's own pose error (GNSS/INS + map matching).

    The believed pose is ``true + bias + white``: white noise i.i.d. per frame, bias a
    first-order Gauss-Markov (AR(1)) process with stationary std ``bias_*`` and time
    constant ``bias_tau_s``. Defaults (0.2 m, 0.2 deg white) are typical of RTK-aided
    INS with lidar map matching.

    Attributes:
        pos_std_m: white position noise per axis, metres.
        yaw_std_deg: white heading noise, degrees.
        bias_pos_std_m: stationary std of the slowly varying position bias per axis, metres.
        bias_yaw_std_deg: stationary std of the heading bias, degrees.
        bias_tau_s: bias correlation time, seconds.
    """

    pos_std_m: float = 0.2
    yaw_std_deg: float = 0.2
    bias_pos_std_m: float = 0.0
    bias_yaw_std_deg: float = 0.0
    bias_tau_s: float = 10.0

    def __post_init__(self) -> None:
        check_range("localization.pos_std_m", self.pos_std_m, 0.0, 100.0)
        check_range("localization.yaw_std_deg", self.yaw_std_deg, 0.0, 180.0)
        check_range("localization.bias_pos_std_m", self.bias_pos_std_m, 0.0, 100.0)
        check_range("localization.bias_yaw_std_deg", self.bias_yaw_std_deg, 0.0, 180.0)
        check_range("localization.bias_tau_s", self.bias_tau_s, 0.0, 1e6, lo_open=True)
