"""Configuration of the multi-object tracker."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from refpts_env.config import ConfigError, check_choice, check_range


@dataclass(frozen=True)
class TrackerConfig:
    """Constant-velocity Kalman tracker on fused reference points (world frame).

    Attributes:
        gate: ``euclidean``: centre distance to the predicted centre below ``gate_m``; ``mahalanobis``:
            squared Mahalanobis distance (predicted position covariance + measurement noise) below
            ``gate_chi2`` and centre distance below ``gate_m`` (a hard cap).
        gate_m: metres, see ``gate``.
        gate_chi2: chi-square gate with 2 degrees of freedom (11.8 = 99.7 %).
        assignment: ``hungarian`` (optimal) or ``greedy``.
        class_gating: only associate a detection with a track of the same (majority) class.
        size_weight: cost per unit of mean ``|log(size ratio)|`` over length and width, when both the
            track and the detection have a real size.
        max_size_ratio: pairs with a length or width ratio above this are not associated.
        n_confirm: hits for a tentative track to become confirmed.
        max_misses: consecutive misses a confirmed track survives (coasting); one more deletes it.
        max_misses_tentative: consecutive misses a tentative track survives.
        birth_min_score: detections below this score start no track.
        birth_exclusion_m: m; a V2V-only detection (``from_v2v``) left over after association starts
            no track if it lies this close to a track that another detection updated this frame: it is
            a second report of an object already explained (a sender's noisier point of a car the ego
            sees, beyond the fusion's ``tau_d``), not a new object. The ego's own leftovers always start
            tracks (its detector reports each object once; a car emerging beside a truck is new).
            Distinct cars' centres are >= ~3.2 m apart side by side (lane width) and >= ~5 m in line.
            0 disables.
        unknown_vel_gate_mps: m/s; a track born without a velocity and seen once (hit in the previous
            frame) accepts its second detection within ``gate_m + unknown_vel_gate_mps * dt``
            (two-point initialization): at rest it cannot predict where a moving object went, and with
            only ``gate_m`` any object faster than ``gate_m / dt`` (12.5 m/s at 5 Hz) would start a new
            track every frame. 0 disables.
        compensate_age: bring each detection to the frame time before association: ``pos + vel * age``
            with its own velocity when it has one (``has_vel``), else with the velocity of the track it
            is compared with (a detection's ``age`` is the time its position lags behind the frame,
            e.g. sensor latency or channel delay not compensated upstream).
        meas_pos_std: m, position measurement noise.
        meas_vel_std: m/s, velocity measurement noise (detections with ``has_vel``).
        accel_std: m/s^2, white-noise acceleration of the motion model.
        init_vel_std: m/s, velocity std of a track born without a velocity (velocity starts at 0).
        init_vel_std_known: m/s, velocity std of a track born from a supplied velocity.
        use_det_velocity: feed supplied velocities into the filter update (not only at birth).
        size_alpha: exponential smoothing weight of a new size measurement.
        coast_score_decay: the reported score is multiplied by this per consecutive miss.
        tentative_score_scale: factor on the score of tentative tracks (they are reported, ranked low,
            which helps AMOTA's recall sweep).
        v2v_tentative_score_scale: factor on the score of tracks that only V2V points support (no hit
            from the ego's own sensor) and have fewer than ``v2v_min_hits`` hits. A received point
            may be a sender's false alarm: ranked lower, such a track still counts for recall but
            stays below a planner's score threshold until more frames corroborate it.
        v2v_min_hits: hits a V2V-only track needs before its score is no longer scaled.
        report: ``all`` live tracks, or only ``confirmed`` ones.
        report_v2v_tentative: also report tentative tracks that only V2V points support (none of their
            hits from the ego's own sensor). Off, a single uncorroborated received point (a sender's
            clutter) never shows: such a track appears once a second frame confirms it.
        report_coasting: also report tracks that missed this frame (at their predicted position).
        yaw_min_speed: m/s; faster tracks take their yaw from the filter velocity.
    """

    gate: Literal["euclidean", "mahalanobis"] = "euclidean"
    gate_m: float = 2.5
    gate_chi2: float = 11.8
    assignment: Literal["hungarian", "greedy"] = "hungarian"
    class_gating: bool = True
    size_weight: float = 1.0
    max_size_ratio: float = 2.0
    n_confirm: int = 2
    max_misses: int = 3
    max_misses_tentative: int = 1
    birth_min_score: float = 0.0
    birth_exclusion_m: float = 3.0
    unknown_vel_gate_mps: float = 40.0
    compensate_age: bool = True
    meas_pos_std: float = 0.5
    meas_vel_std: float = 1.0
    accel_std: float = 3.0
    init_vel_std: float = 10.0
    init_vel_std_known: float = 1.0
    use_det_velocity: bool = True
    size_alpha: float = 0.3
    coast_score_decay: float = 0.7
    tentative_score_scale: float = 0.5
    v2v_tentative_score_scale: float = 1.0
    v2v_min_hits: int = 2
    report: Literal["all", "confirmed"] = "all"
    report_v2v_tentative: bool = True
    report_coasting: bool = True
    yaw_min_speed: float = 1.0

    def __post_init__(self) -> None:
        check_choice("tracker.gate", self.gate, ("euclidean", "mahalanobis"))
        check_choice("tracker.assignment", self.assignment, ("hungarian", "greedy"))
        check_choice("tracker.report", self.report, ("all", "confirmed"))
        check_range("tracker.gate_m", self.gate_m, 0.0, 100.0, lo_open=True)
        check_range("tracker.gate_chi2", self.gate_chi2, 0.0, 1000.0, lo_open=True)
        check_range("tracker.size_weight", self.size_weight, 0.0, 100.0)
        check_range("tracker.max_size_ratio", self.max_size_ratio, 1.0, 100.0, lo_open=True)
        for name in ("n_confirm", "max_misses", "max_misses_tentative", "v2v_min_hits"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"tracker.{name} must be an integer, got {v!r}")
        check_range("tracker.n_confirm", self.n_confirm, 1, 100)
        check_range("tracker.v2v_min_hits", self.v2v_min_hits, 1, 100)
        check_range("tracker.max_misses", self.max_misses, 0, 1000)
        check_range("tracker.max_misses_tentative", self.max_misses_tentative, 0, 1000)
        check_range("tracker.birth_min_score", self.birth_min_score, 0.0, 1.0)
        check_range("tracker.birth_exclusion_m", self.birth_exclusion_m, 0.0, 100.0)
        check_range("tracker.unknown_vel_gate_mps", self.unknown_vel_gate_mps, 0.0, 200.0)
        check_range("tracker.meas_pos_std", self.meas_pos_std, 0.0, 100.0, lo_open=True)
        check_range("tracker.meas_vel_std", self.meas_vel_std, 0.0, 100.0, lo_open=True)
        check_range("tracker.accel_std", self.accel_std, 0.0, 100.0, lo_open=True)
        check_range("tracker.init_vel_std", self.init_vel_std, 0.0, 1000.0, lo_open=True)
        check_range("tracker.init_vel_std_known", self.init_vel_std_known, 0.0, 1000.0, lo_open=True)
        check_range("tracker.size_alpha", self.size_alpha, 0.0, 1.0, lo_open=True)
        check_range("tracker.coast_score_decay", self.coast_score_decay, 0.0, 1.0)
        check_range("tracker.tentative_score_scale", self.tentative_score_scale, 0.0, 1.0)
        check_range("tracker.v2v_tentative_score_scale", self.v2v_tentative_score_scale, 0.0, 1.0)
        check_range("tracker.yaw_min_speed", self.yaw_min_speed, 0.0, 100.0)
