"""Configuration of cross-agent fusion (RefPtsFusion and the late-fusion baseline)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

from refpts_env.config import ConfigError, check_choice, check_range

Assignment = Literal["hungarian", "greedy"]
ScoreMerge = Literal["ego", "max", "noisy_or"]


@dataclass(frozen=True)
class FusionMethod:
    """One entry of the fusion-method table: what the receivers run and what the senders send.

    Attributes:
        name: the value of ``fusion.method``.
        algorithm: what the receiver runs: ``none`` (own detections only), ``late`` (box-level
            NMS over own and received boxes) or ``refpts`` (RefPtsFusion: association under
            ``tau_d``, visible-range test, multi-sender agreement).
        shares: the message level the senders send (a key of
            :data:`refpts_env.comm.message.LEVELS`), or None when nothing is sent.
        uses_velocity: the receiver uses sender velocities.
        uses_size: the receiver uses sender sizes (and yaw).
        summary: one line for humans.
    """

    name: str
    algorithm: Literal["none", "late", "refpts"]
    shares: str | None
    uses_velocity: bool
    uses_size: bool
    summary: str


#: The fusion methods, by name: the only list of them in the package.
FUSION_METHODS: Mapping[str, FusionMethod] = MappingProxyType(
    {
        m.name: m
        for m in (
            FusionMethod("none", "none", None, False, False, "ego only: no V2V"),
            FusionMethod("late", "late", "pos_vel_size", True, True, "box-level late fusion with BEV NMS"),
            FusionMethod("refpts", "refpts", "pos", False, False, "reference points: positions"),
            FusionMethod("refpts_v", "refpts", "pos_vel", True, False, "reference points + velocity"),
            FusionMethod("refpts_s", "refpts", "pos_size", False, True, "reference points + size"),
            FusionMethod("refpts_vs", "refpts", "pos_vel_size", True, True, "reference points + velocity + size"),
        )
    }
)
#: Names of the fusion methods, in table order.
METHODS: tuple[str, ...] = tuple(FUSION_METHODS)


@dataclass(frozen=True)
class PlausibilityConfig:
    """Checks against misbehaving (faulty or malicious) senders; each one switchable.

    Attributes:
        check_range: (a) reject points farther than ``max_sensing_range_m`` from the sender's believed pose.
        max_sensing_range_m: the farthest a sender can plausibly perceive anything.
        check_motion: (b) reject physically impossible motion: a claimed speed above ``v_max``, or a point
            matched to the same sender's previous report whose displacement disagrees with the claimed
            velocities beyond ``pos_tol_m + 0.5 * a_max * dt**2``, or whose velocity changed faster than
            ``a_max``.
        v_max: m/s, the fastest plausible road user.
        a_max: m/s^2, the largest plausible acceleration magnitude.
        pos_tol_m: position noise allowance for the motion check (detection plus localization noise).
        range_tol_frac: extra allowance along the sender's line of sight, as a fraction of the point's
            distance from the sender: depth errors grow with range (a monocular camera's are several
            % of the range), so honest far points jump back and forth along the line of sight.
        cross_tol_frac: extra allowance across the line of sight, as a fraction of the range (bearing
            noise: 0.02 is about 1.1 degrees, a radar cluster centroid's azimuth error).
        history_max_age_s: a sender's previous report older than this is not compared against.
        check_line_of_sight: (c) reject a sender-only point where the ego has a clear, unoccluded view and
            sees nothing. Off by default: it also removes true objects the ego's detector merely missed.
        certain_range_m: default clear-view range (inside the visible region and closer than this).
        los_override_support: a point corroborated by at least this many distinct senders is kept anyway.
    """

    check_range: bool = True
    max_sensing_range_m: float = 200.0
    check_motion: bool = True
    v_max: float = 60.0
    a_max: float = 12.0
    pos_tol_m: float = 1.5
    range_tol_frac: float = 0.1
    cross_tol_frac: float = 0.02
    history_max_age_s: float = 1.0
    check_line_of_sight: bool = False
    certain_range_m: float = 30.0
    los_override_support: int = 2

    def __post_init__(self) -> None:
        check_range("plausibility.max_sensing_range_m", self.max_sensing_range_m, 0.0, 2000.0, lo_open=True)
        check_range("plausibility.v_max", self.v_max, 0.0, 200.0, lo_open=True)
        check_range("plausibility.a_max", self.a_max, 0.0, 200.0, lo_open=True)
        check_range("plausibility.pos_tol_m", self.pos_tol_m, 0.0, 50.0)
        check_range("plausibility.range_tol_frac", self.range_tol_frac, 0.0, 1.0)
        check_range("plausibility.cross_tol_frac", self.cross_tol_frac, 0.0, 1.0)
        check_range("plausibility.history_max_age_s", self.history_max_age_s, 0.0, 60.0, lo_open=True)
        check_range("plausibility.certain_range_m", self.certain_range_m, 0.0, 1000.0)
        check_range("plausibility.los_override_support", self.los_override_support, 1, 64)


@dataclass(frozen=True)
class FusionConfig:
    """How one ego fuses its own detections with received reference points.

    Attributes:
        method: ``none`` (ego only), ``late`` (box-level late fusion with BEV NMS), ``refpts`` (positions),
            ``refpts_v`` (+ velocity), ``refpts_s`` (+ size), ``refpts_vs`` (+ both).
        tau_d: m, association distance threshold of Eq. 2 (strict ``<``).
        assignment: one-to-one association, optimal (``hungarian``) or ``greedy`` by distance.
        size_weight: cost per unit of mean ``|log(size ratio)|`` over length and width (size variants only).
        max_size_ratio: pairs whose length or width ratio exceeds this are not associated (size variants only).
        score_merge: combined confidence of a matched/merged point: keep the ego's (``ego``; senders merged
            among themselves then use ``max``), ``max``, or ``noisy_or`` = 1 - prod(1 - s).
        fill_missing_velocity: a matched ego point without velocity takes the senders' (velocity variants).
        compensate_delay: propagate late sender points by velocity x age when velocity is used; likewise
            the ego's own detections by their own velocity x latency when ``ego_velocity``. Points without
            a velocity keep their lag in ``age`` (the tracker compensates it with its track velocity), and
            association compares them with the ego's points moved back by the ego's velocity estimate.
        ego_velocity: the ego's own detections carry velocity estimates (every built-in sensor profile
            estimates velocity, as CenterPoint-like detectors do); ``fuse(own_has_vel=...)`` overrides it.
        max_age_s: received points older than this are dropped (counted as stale).
        self_filter: drop received points that describe the ego itself (senders see the ego; its own
            detector never reports it, so such a point would become a phantom car on the ego's spot).
        self_box_m: half length and half width of the zone around the ego's centre (ego frame, where
            the ego was when the point was measured) inside which a received point is the ego itself.
        query_lambda: lambda of Eq. 7, in (0, 1].
        use_queries: apply selective top-K query fusion when ego and sender both carry queries.
        query_score_gain: beta; a matched ego score becomes s + beta * max(0, cos) * (1 - s), cos being
            the cosine agreement of the semantic halves (0 disables).
        late_nms: late fusion suppression criterion, rotated BEV ``iou`` or centre distance (``center``).
        late_iou_threshold: IoU above which the lower-scoring box is suppressed.
        late_center_threshold_m: centre distance below which the lower-scoring box is suppressed.
        plausibility: checks against misbehaving senders.
    """

    method: str = "refpts_vs"
    tau_d: float = 2.0
    assignment: Assignment = "hungarian"
    size_weight: float = 1.0
    max_size_ratio: float = 2.5
    score_merge: ScoreMerge = "noisy_or"
    fill_missing_velocity: bool = True
    compensate_delay: bool = True
    ego_velocity: bool = True
    max_age_s: float = 1.0
    self_filter: bool = False
    self_box_m: tuple[float, float] = (5.0, 2.5)
    query_lambda: float = 0.5
    use_queries: bool = True
    query_score_gain: float = 0.2
    late_nms: Literal["iou", "center"] = "iou"
    late_iou_threshold: float = 0.15
    late_center_threshold_m: float = 2.0
    plausibility: PlausibilityConfig = field(default_factory=PlausibilityConfig)

    def __post_init__(self) -> None:
        check_choice("fusion.method", self.method, METHODS)
        check_choice("fusion.assignment", self.assignment, ("hungarian", "greedy"))
        check_choice("fusion.score_merge", self.score_merge, ("ego", "max", "noisy_or"))
        check_choice("fusion.late_nms", self.late_nms, ("iou", "center"))
        check_range("fusion.tau_d", self.tau_d, 0.0, 50.0, lo_open=True)
        check_range("fusion.size_weight", self.size_weight, 0.0, 100.0)
        check_range("fusion.max_size_ratio", self.max_size_ratio, 1.0, 100.0, lo_open=True)
        check_range("fusion.max_age_s", self.max_age_s, 0.0, 60.0)
        if len(self.self_box_m) != 2:
            raise ConfigError(f"fusion.self_box_m must have 2 entries, got {self.self_box_m!r}")
        for i, v in enumerate(self.self_box_m):
            check_range(f"fusion.self_box_m[{i}]", v, 0.0, 50.0)
        check_range("fusion.query_lambda", self.query_lambda, 0.0, 1.0, lo_open=True)
        check_range("fusion.query_score_gain", self.query_score_gain, 0.0, 1.0)
        check_range("fusion.late_iou_threshold", self.late_iou_threshold, 0.0, 1.0, lo_open=True, hi_open=True)
        check_range("fusion.late_center_threshold_m", self.late_center_threshold_m, 0.0, 50.0, lo_open=True)
        if not isinstance(self.plausibility, PlausibilityConfig):
            raise TypeError("fusion.plausibility must be a PlausibilityConfig")

    @property
    def spec(self) -> FusionMethod:
        """The table entry of :attr:`method`."""
        return FUSION_METHODS[self.method]

    @property
    def uses_velocity(self) -> bool:
        """Whether the method uses sender velocities (``late`` uses whatever boxes carry)."""
        return FUSION_METHODS[self.method].uses_velocity

    @property
    def uses_size(self) -> bool:
        """Whether the method uses sender sizes (and yaw)."""
        return FUSION_METHODS[self.method].uses_size
