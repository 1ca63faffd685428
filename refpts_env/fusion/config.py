"""Configuration of cross-agent fusion: the table of methods (what each runs and sends) and their settings.

Reference-point methods (``refpts*``), box-level late fusion (``late``) and query-level fusion (``queries``)
send real bytes through the codec; feature-map (``bev_features``, ``bev_sparse``) and raw-data
(``raw_points``) methods send sized payloads (:mod:`refpts_env.comm.payloads`) and the receiver runs a
joint detection over the delivered views (:mod:`refpts_env.perception.joint`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

from refpts_env.config import ConfigError, check_choice, check_range

Assignment = Literal["hungarian", "greedy"]
ScoreMerge = Literal["ego", "max", "noisy_or"]
#: What the senders of a method put on the channel.
Sends = Literal["nothing", "refpts", "queries", "bev_dense", "bev_sparse", "raw_points"]
#: The GeoNetworking payload limit: a tile must fit one packet.
GN_MAX_PAYLOAD_BYTES = 1398


@dataclass(frozen=True)
class FusionMethod:
    """One entry of the fusion-method table: what the receivers run and what the senders send.

    Attributes:
        name: the value of ``fusion.method``.
        algorithm: what the receiver runs: ``none`` (own detections only), ``late`` (box-level
            NMS over own and received boxes), ``refpts`` (RefPtsFusion: association under
            ``tau_d``, visible-range test, multi-sender agreement; with queries, query fusion) or
            ``joint`` (one detection over the ego's view and the delivered parts of the senders' views).
        shares: the message level the senders send (a key of
            :data:`refpts_env.comm.message.LEVELS`), or None when no codec message is sent.
        uses_velocity: the receiver uses sender velocities.
        uses_size: the receiver uses sender sizes (and yaw).
        summary: one line for humans.
        sends: what goes on the channel: codec messages of reference points / boxes (``refpts``),
            the same with every object's query (``queries``), a dense BEV map (``bev_dense``), its
            confident cells (``bev_sparse``), the point cloud (``raw_points``), or ``nothing``.
    """

    name: str
    algorithm: Literal["none", "late", "refpts", "joint"]
    shares: str | None
    uses_velocity: bool
    uses_size: bool
    summary: str
    sends: Sends = "refpts"

    @property
    def sized(self) -> bool:
        """Whether the senders send a sized payload (feature map or point cloud) instead of codec messages."""
        return self.sends in ("bev_dense", "bev_sparse", "raw_points")


#: The fusion methods, by name: the only list of them in the package.
FUSION_METHODS: Mapping[str, FusionMethod] = MappingProxyType(
    {
        m.name: m
        for m in (
            FusionMethod("none", "none", None, False, False, "ego only: no V2V", "nothing"),
            FusionMethod("late", "late", "pos_vel_size", True, True, "box-level late fusion with BEV NMS"),
            FusionMethod("refpts", "refpts", "pos", False, False, "reference points: positions"),
            FusionMethod("refpts_v", "refpts", "pos_vel", True, False, "reference points + velocity"),
            FusionMethod("refpts_s", "refpts", "pos_size", False, True, "reference points + size"),
            FusionMethod("refpts_vs", "refpts", "pos_vel_size", True, True, "reference points + velocity + size"),
            FusionMethod("queries", "refpts", "pos_vel", True, False, "query fusion (UniV2X-like)", "queries"),
            FusionMethod("bev_features", "joint", None, True, True, "dense BEV features (M3CAD-like)", "bev_dense"),
            FusionMethod("bev_sparse", "joint", None, True, True, "confident BEV cells (Where2comm)", "bev_sparse"),
            FusionMethod("raw_points", "joint", None, True, True, "early fusion: raw sensor data", "raw_points"),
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
        certain_range_m: clear-view range (inside the visible region, closer than this, and not hidden behind
            the ego's own detections or the map's buildings: :class:`~refpts_env.fusion.trust.EgoView`).
        los_override_support: a point corroborated by at least this many distinct senders is kept anyway.
        check_trust: (d) per-sender trust learned online (:mod:`refpts_env.fusion.trust`): a sender's points
            the ego confirms (an own detection near) or contradicts (clear view, nothing near), and its claimed
            pose checked against the ego's detection of it. A sender not yet established is on probation: the
            points the ego contradicts are dropped one by one (counted as check (c) rejections).
        trust_quarantine: also quarantine a sender whose trust falls below ``trust_threshold``: all its points
            are dropped, also where the ego cannot see. Off by default: a liar may also be the only witness
            of a real hazard (``experiments/adversarial.py``: at the intersection the quarantined attacker was
            the one sender that saw the crossing car, and the ego hit it).
        trust_gate_m: an own detection within this distance (plus ``range_tol_frac`` times the point's range
            from its sender) confirms a point; none there contradicts it where the ego has a clear view.
        trust_decay: per-frame decay of each sender's evidence (0.9: about the last 10 frames count).
        trust_contradiction_weight: confirmations one contradiction outweighs.
        trust_threshold: trust (confirmed + 1) / (confirmed + 1 + weight x contradicted) below which a sender
            is quarantined ...
        trust_min_contradictions: ... once it has at least this much (decayed) contradiction evidence.
        trust_established: a sender with trust at least this and ``trust_min_confirmed`` (decayed)
            confirmations is established; until then it is on probation: each point the ego contradicts is dropped.
        trust_min_confirmed: see ``trust_established``.
        check_sender: (e) F2MD-style checks of each sender's claimed pose: farther than
            ``max_plausible_range_m`` from the ego, or moved faster than ``v_max`` / turned more than
            ``max_heading_change_deg`` since its previous message: the message's points are dropped.
        max_plausible_range_m: F2MD's maximum plausible range (417 m).
        max_heading_change_deg: F2MD's maximum heading change between two messages (90 degrees).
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
    check_trust: bool = True
    trust_quarantine: bool = False
    trust_gate_m: float = 2.5
    trust_decay: float = 0.9
    trust_contradiction_weight: float = 5.0
    trust_threshold: float = 0.5
    trust_min_contradictions: float = 2.0
    trust_established: float = 0.8
    trust_min_confirmed: float = 5.0
    check_sender: bool = True
    max_plausible_range_m: float = 417.0
    max_heading_change_deg: float = 90.0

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
        check_range("plausibility.trust_gate_m", self.trust_gate_m, 0.0, 50.0, lo_open=True)
        check_range("plausibility.trust_decay", self.trust_decay, 0.0, 1.0)
        check_range("plausibility.trust_contradiction_weight", self.trust_contradiction_weight, 0.0, 1000.0)
        check_range("plausibility.trust_threshold", self.trust_threshold, 0.0, 1.0)
        check_range("plausibility.trust_min_contradictions", self.trust_min_contradictions, 0.0, 1000.0)
        check_range("plausibility.trust_established", self.trust_established, 0.0, 1.0)
        check_range("plausibility.trust_min_confirmed", self.trust_min_confirmed, 0.0, 1000.0)
        check_range("plausibility.max_plausible_range_m", self.max_plausible_range_m, 0.0, 100_000.0, lo_open=True)
        check_range("plausibility.max_heading_change_deg", self.max_heading_change_deg, 0.0, 360.0, lo_open=True)


@dataclass(frozen=True)
class QueriesConfig:
    """Query-level fusion (``queries``, UniV2X-like): every shared detection carries its query.

    Each shared detection travels as its reference point (position and velocity) and its query.

    Attributes:
        query_dim: query width given to every agent's detector whose profile has none (a profile's own
            ``query_dim`` wins); even (query fusion splits a query into two halves, Eqs. 6-8). Default 262:
            with the paper layout's position and velocity (5 float32) a record is 267 float32 = 1,068 B,
            and 900 of them 961,200 B = 938.7 KB: UniV2X's 939 KB of the paper's Table 4.
        max_objects: objects of the "maximum payload per frame" arithmetic (the paper: 900 queries).
    """

    query_dim: int = 262
    max_objects: int = 900

    def __post_init__(self) -> None:
        check_range("fusion.queries.query_dim", self.query_dim, 2, 4096)
        if self.query_dim % 2:
            raise ConfigError(f"fusion.queries.query_dim must be even (two halves, Eqs. 6-8), got {self.query_dim}")
        check_range("fusion.queries.max_objects", self.max_objects, 1, 65535)


#: BEV presets: (cells along x, cells along y, cell metres, channels, bytes per value, tile cells x, tile cells y).
BEV_PRESETS: Mapping[str, tuple[int, int, float, int, int, int, int]] = MappingProxyType(
    {
        # BEVFormer's 200 x 200 grid over +-51.2 m, 256 float32 channels: exactly 40,000 KB (M3CAD, Table 4).
        "m3cad": (200, 200, 0.512, 256, 4, 1, 1),
        # OpenCOOD's compressed attentive fusion (its README: 126.8 Mb raw, 1.98 Mb compressed per frame):
        # 61,952 cells x 64 float32 channels is 126.8 Mb, one channel 1.98 Mb. Laid out here as
        # 352 x 176 cells of 0.4 m (140.8 m x 70.4 m); tiles of 16 x 16 cells (1,024 B).
        "opencood_compressed": (352, 176, 0.4, 1, 4, 16, 16),
    }
)


@dataclass(frozen=True)
class BevConfig:
    """The shared BEV feature map of ``bev_features`` (and the grid of ``bev_sparse``).

    Unset fields take the preset's value. A tile (``tile_cells`` cells of every channel, plus
    ``tile_header_bytes``) travels as one packet and must fit one: a lost or late tile is a lost region.

    Attributes:
        preset: ``"m3cad"`` (40,000 KB: 200 x 200 x 256 float32) or ``"opencood_compressed"`` (1.98 Mb).
        grid: cells along x (forward) and y (left), centred on the sender.
        cell_m: cell size, metres.
        channels: feature channels per cell.
        value_bytes: bytes per feature value (4 float32, 2 float16, 1 int8).
        tile_cells: cells per tile along x and y.
        tile_header_bytes: per tile (frame and tile index), bytes.
        order: tiles sent ``"center_out"`` (nearest the sender first) or ``"raster"``.
    """

    preset: str = "m3cad"
    grid: tuple[int, int] | None = None
    cell_m: float | None = None
    channels: int | None = None
    value_bytes: int | None = None
    tile_cells: tuple[int, int] | None = None
    tile_header_bytes: int = 4
    order: Literal["center_out", "raster"] = "center_out"

    def __post_init__(self) -> None:
        p = "fusion.bev."
        check_choice(p + "preset", self.preset, tuple(BEV_PRESETS))
        nx, ny, cell, ch, vb, tx, ty = self.resolved()
        for name, v in (("grid[0]", nx), ("grid[1]", ny)):
            check_range(p + name, v, 1, 100_000)
        check_range(p + "cell_m", cell, 0.0, 100.0, lo_open=True)
        check_range(p + "channels", ch, 1, 65_536)
        check_choice(p + "value_bytes", vb, (1, 2, 4, 8))
        check_range(p + "tile_cells[0]", tx, 1, nx)
        check_range(p + "tile_cells[1]", ty, 1, ny)
        check_range(p + "tile_header_bytes", self.tile_header_bytes, 0, 256)
        check_choice(p + "order", self.order, ("center_out", "raster"))
        tile = self.tile_bytes()
        if tile > GN_MAX_PAYLOAD_BYTES:
            raise ConfigError(
                f"{p}tile_cells: a tile of {tx} x {ty} cells x {ch} channels x {vb} B + {self.tile_header_bytes} B "
                f"is {tile} B, more than a packet ({GN_MAX_PAYLOAD_BYTES} B); use smaller tiles"
            )

    def resolved(self) -> tuple[int, int, float, int, int, int, int]:
        """(nx, ny, cell_m, channels, value_bytes, tile_x, tile_y) with the preset's values where unset."""
        nx, ny, cell, ch, vb, tx, ty = BEV_PRESETS[self.preset]
        if self.grid is not None:
            nx, ny = self.grid
        if self.tile_cells is not None:
            tx, ty = self.tile_cells
        return (
            int(nx),
            int(ny),
            float(cell if self.cell_m is None else self.cell_m),
            int(ch if self.channels is None else self.channels),
            int(vb if self.value_bytes is None else self.value_bytes),
            int(tx),
            int(ty),
        )

    def cell_bytes(self) -> int:
        """Feature bytes of one cell."""
        _, _, _, ch, vb, _, _ = self.resolved()
        return ch * vb

    def tile_bytes(self) -> int:
        """Largest tile payload (full tile + header), bytes."""
        _, _, _, _, _, tx, ty = self.resolved()
        return tx * ty * self.cell_bytes() + self.tile_header_bytes

    def map_bytes(self) -> int:
        """Bytes of the whole map (no tile headers)."""
        nx, ny, *_ = self.resolved()
        return nx * ny * self.cell_bytes()


@dataclass(frozen=True)
class SparseConfig:
    """``bev_sparse`` (Where2comm-like): only the cells a confident detection of the sender covers.

    The map grid and channels are ``fusion.bev``'s. Cells are selected from the sender's detections
    (a cell's confidence is the highest score of the boxes, grown by ``margin_m``, covering it).

    Attributes:
        threshold: cells at or above this confidence are sent.
        top_fraction: if > 0, the most confident fraction of all cells instead of ``threshold``.
        margin_m: boxes are grown by this much on each side, metres.
        value_bytes: bytes per feature value after quantization (4 float32, 2 float16, 1 int8).
        index_bytes: bytes naming a sent cell inside its tile.
    """

    threshold: float = 0.5
    top_fraction: float = 0.0
    margin_m: float = 0.5
    value_bytes: int = 4
    index_bytes: int = 2

    def __post_init__(self) -> None:
        p = "fusion.sparse."
        check_range(p + "threshold", self.threshold, 0.0, 1.0)
        check_range(p + "top_fraction", self.top_fraction, 0.0, 1.0)
        check_range(p + "margin_m", self.margin_m, 0.0, 10.0)
        check_choice(p + "value_bytes", self.value_bytes, (1, 2, 4, 8))
        check_range(p + "index_bytes", self.index_bytes, 0, 8)


@dataclass(frozen=True)
class RawSensor:
    """A sensor's raw data per frame, for ``raw_points``.

    Attributes:
        modality: ``"lidar"``, ``"radar"`` or ``"camera"``; the ego uses raw data of its own modality only.
        points_per_frame: returns (or pixels) per frame within the sensor's range.
        bytes_per_point: bytes per return (lidar x, y, z, intensity float32: 16) or pixel (RGB8: 3).
    """

    modality: Literal["lidar", "radar", "camera"] = "lidar"
    points_per_frame: int = 345_600
    bytes_per_point: int = 16

    def __post_init__(self) -> None:
        check_choice("fusion.raw_points.sensors.modality", self.modality, ("lidar", "radar", "camera"))
        check_range("fusion.raw_points.sensors.points_per_frame", self.points_per_frame, 0, 100_000_000)
        check_range("fusion.raw_points.sensors.bytes_per_point", self.bytes_per_point, 1, 1024)

    def frame_bytes(self) -> int:
        """Raw bytes per frame."""
        return self.points_per_frame * self.bytes_per_point


def _raw_sensors() -> dict[str, RawSensor]:
    return {
        # Hesai Pandar128: ~3.46 M points/s single return at 10 Hz: one sweep per frame.
        "lidar_long": RawSensor("lidar", 345_600, 16),
        # Velodyne VLP-32C: ~600 k points/s single return at 10 Hz.
        "lidar_short": RawSensor("lidar", 60_000, 16),
        # One 1600 x 900 RGB image (nuScenes camera resolution), uncompressed.
        "camera_mono": RawSensor("camera", 1_440_000, 3),
        # Continental ARS 408-21: up to 250 detections per cycle (x, y, radial speed, RCS as float32).
        "radar": RawSensor("radar", 250, 16),
        # Any other profile (ground-truth senders, perfect, adversarial): the 128-beam lidar.
        "default": RawSensor("lidar", 345_600, 16),
    }


@dataclass(frozen=True)
class RawPointsConfig:
    """``raw_points`` (early fusion): each sender sends its sensor's raw data, in polar tiles.

    Attributes:
        sensors: raw data per detector profile name (``default`` for the others).
        tile_header_bytes: per tile, bytes.
    """

    sensors: dict[str, RawSensor] = field(default_factory=_raw_sensors)
    tile_header_bytes: int = 4

    def __post_init__(self) -> None:
        if "default" not in self.sensors:
            raise ConfigError("fusion.raw_points.sensors must have a 'default' entry")
        check_range("fusion.raw_points.tile_header_bytes", self.tile_header_bytes, 0, 256)

    def sensor(self, profile: str) -> RawSensor:
        """The raw data of the detector profile ``profile``."""
        return self.sensors.get(profile, self.sensors["default"])


@dataclass(frozen=True)
class JointConfig:
    """The joint detection of the feature- and raw-level methods (:mod:`refpts_env.perception.joint`).

    Attributes:
        domain_gap: evidence lost when fusing the features of an unlike model (different ``model_id``):
            an object's visible fraction from such a sender counts ``1 - domain_gap``. Default 0.5:
            heterogeneous-encoder studies (MPDA, Xu et al., ICRA 2023; HEAL, Lu et al., ICLR 2024) find
            features of an unlike encoder fused without adaptation give far less than a shared model's
            gain; half is a middle value. Raw data needs no shared model (the ego's own detector reads it)
            but only of the ego's sensor modality.
    """

    domain_gap: float = 0.5

    def __post_init__(self) -> None:
        check_range("fusion.joint.domain_gap", self.domain_gap, 0.0, 1.0)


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
            the cosine agreement of the semantic halves (0 disables). Only without a scoring head: with
            one, the head scores fused and received queries.
        min_score: own rows scoring below this are not fused, and fused rows left below it are dropped,
            whatever the method (0 keeps all). Query perception sets it to its ``det_threshold``: its
            detectors report their whole query pool, and rows below the threshold are no detections.
        late_nms: late fusion suppression criterion, rotated BEV ``iou`` or centre distance (``center``).
        late_iou_threshold: IoU above which the lower-scoring box is suppressed.
        late_center_threshold_m: centre distance below which the lower-scoring box is suppressed.
        plausibility: checks against misbehaving senders.
        queries: query-level fusion settings (``queries``).
        bev: the BEV feature map (``bev_features``, grid of ``bev_sparse``).
        sparse: the cell selection of ``bev_sparse``.
        raw_points: raw data per sensor (``raw_points``).
        joint: the joint detection of the feature- and raw-level methods.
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
    min_score: float = 0.0
    late_nms: Literal["iou", "center"] = "iou"
    late_iou_threshold: float = 0.15
    late_center_threshold_m: float = 2.0
    plausibility: PlausibilityConfig = field(default_factory=PlausibilityConfig)
    queries: QueriesConfig = field(default_factory=QueriesConfig)
    bev: BevConfig = field(default_factory=BevConfig)
    sparse: SparseConfig = field(default_factory=SparseConfig)
    raw_points: RawPointsConfig = field(default_factory=RawPointsConfig)
    joint: JointConfig = field(default_factory=JointConfig)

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
        check_range("fusion.min_score", self.min_score, 0.0, 1.0)
        check_range("fusion.late_iou_threshold", self.late_iou_threshold, 0.0, 1.0, lo_open=True, hi_open=True)
        check_range("fusion.late_center_threshold_m", self.late_center_threshold_m, 0.0, 50.0, lo_open=True)
        if not isinstance(self.plausibility, PlausibilityConfig):
            raise TypeError("fusion.plausibility must be a PlausibilityConfig")
        for name, tp in (
            ("queries", QueriesConfig),
            ("bev", BevConfig),
            ("sparse", SparseConfig),
            ("raw_points", RawPointsConfig),
            ("joint", JointConfig),
        ):
            if not isinstance(getattr(self, name), tp):
                raise ConfigError(f"fusion.{name} must be a {tp.__name__}")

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
