"""nuScenes tracking metrics (AMOTA, AMOTP, MOTAR, MOTA, MOTP, IDS, ...), computed as nuscenes-devkit 1.2.0 does.

Our own numpy/scipy implementation; the devkit is only the test oracle
(``tests/test_metrics_tracking.py`` compares every metric to 1e-9). The pipeline
follows ``nuscenes.eval.tracking`` step by step:

1. ``max_boxes_per_sample``: a frame with more predictions is an error (the devkit asserts).
2. ``filter_eval_boxes``: keep a box if ``||ego_offset[:2]|| < class_range[class]``;
   drop ground truth with ``num_pts == 0`` (no bike-rack filter: there is no map).
3. ``create_tracks``: each predicted box's score becomes its track's mean score
   (per scene and id, over the boxes left after filtering), then holes in every
   track (ground truth and predicted) are filled by interpolation, reproducing the
   devkit's weighting exactly (it gives the weight ``(t_right - t) / (t_right -
   t_left)`` to the *right* box, so a hole next to the left box takes mostly the
   right box's position).
4. Per class: the scores of matched predictions give 40 score thresholds at recall
   0.1 ... 1 (``np.interp`` as in the devkit; unreached recalls are NaN), each
   distinct threshold is evaluated with the CLEAR-MOT association of motmetrics
   (strict ``distance < dist_th_tp`` in BEV), and AMOTA / AMOTP average MOTAR / MOTP
   over the thresholds with unreached ones set to the worst value. The other
   metrics are reported at the threshold with the best MOTA (ties: the lowest
   threshold, i.e. the highest recall).
5. Overall: ``mt ml tp fp fn ids frag`` are summed over classes, the rest
   averaged, both ignoring NaN (classes without ground truth are NaN).

One deliberate difference: the devkit computes distances with scikit-learn's
``sqrt(|x|^2 - 2 x.y + |y|^2)``, which is off by up to ~1e-7 m when a prediction
sits exactly on its ground truth; we use the exact ``hypot`` of the difference.

Example:
    >>> rec = TrackingRecorder()
    >>> for t, (gt, tracks) in enumerate(frames):  # doctest: +SKIP
    ...     rec.add_frame("ego0", 0.2 * t, gt, tracks)
    >>> res = evaluate_tracking(rec)  # doctest: +SKIP
    >>> res.summary()["amota"]  # doctest: +SKIP
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, fields

import numpy as np

from refpts_env.config import ConfigError, check_range
from refpts_env.metrics._tracking_core import ClassFrame, match_pass, pass_metrics
from refpts_env.types import CLASS_NAMES, ObjectClass, ObjectSet

#: Metric names in the devkit's order (``nuscenes.eval.tracking.constants.TRACKING_METRICS``).
TRACKING_METRICS: tuple[str, ...] = (
    "amota",
    "amotp",
    "recall",
    "motar",
    "gt",
    "mota",
    "motp",
    "mt",
    "ml",
    "faf",
    "tp",
    "fp",
    "fn",
    "ids",
    "frag",
    "tid",
    "lgd",
)
#: Metrics summed over classes in the overall result; the others are averaged.
SUMMED_METRICS: frozenset[str] = frozenset({"mt", "ml", "tp", "fp", "fn", "ids", "frag"})
#: Per-threshold metrics (curves over the recall thresholds).
CURVE_METRICS: tuple[str, ...] = tuple(m for m in TRACKING_METRICS if m not in ("amota", "amotp"))

#: nuScenes evaluation ranges per class, metres from the ego (tracking_nips_2019).
NUSCENES_CLASS_RANGE: dict[str, float] = {
    "car": 50.0,
    "truck": 50.0,
    "bus": 50.0,
    "trailer": 50.0,
    "motorcycle": 40.0,
    "bicycle": 40.0,
    "pedestrian": 40.0,
}


class TrackingEvalError(ValueError):
    """Bad input to the tracking evaluation; the message names the frame and field."""


@dataclass(frozen=True)
class MetricWorst:
    """Values given to unreached recall thresholds (``TrackingConfig.metric_worst``).

    ``-1`` means "derive as the devkit does": ``ml`` = number of ground-truth tracks,
    ``gt`` / ``fn`` = number of ground-truth boxes, ``fp`` / ``ids`` / ``frag`` = NaN.
    """

    amota: float = 0.0
    amotp: float = 2.0
    recall: float = 0.0
    motar: float = 0.0
    mota: float = 0.0
    motp: float = 2.0
    mt: float = 0.0
    ml: float = -1.0
    faf: float = 500.0
    gt: float = -1.0
    tp: float = 0.0
    fp: float = -1.0
    fn: float = -1.0
    ids: float = -1.0
    frag: float = -1.0
    tid: float = 20.0
    lgd: float = 20.0

    def __post_init__(self) -> None:
        for f in fields(self):
            check_range(f"MetricWorst.{f.name}", getattr(self, f.name))


@dataclass(frozen=True)
class TrackingEvalConfig:
    """Settings of the nuScenes tracking evaluation (defaults: ``tracking_nips_2019``).

    Attributes:
        class_range: evaluated classes (nuScenes names, see ``CLASS_NAMES``) and their
            range from the ego in metres; boxes of other classes are ignored.
        dist_th_tp: BEV centre distance below which a pair may match, metres.
        min_recall: lowest recall threshold.
        num_thresholds: number of recall thresholds from ``min_recall`` to 1.
        max_boxes_per_sample: most predictions allowed in one frame.
        metric_worst: values for unreached recall thresholds.
        period: seconds per frame step in TID and LGD (the devkit hard-codes 0.5 s,
            nuScenes' keyframe period; set 0.2 for a 5 Hz episode to get seconds).
    """

    class_range: dict[str, float] = field(default_factory=lambda: dict(NUSCENES_CLASS_RANGE))
    dist_th_tp: float = 2.0
    min_recall: float = 0.1
    num_thresholds: int = 40
    max_boxes_per_sample: int = 500
    metric_worst: MetricWorst = field(default_factory=MetricWorst)
    period: float = 0.5

    def __post_init__(self) -> None:
        if not self.class_range:
            raise ConfigError("TrackingEvalConfig.class_range must name at least one class")
        for name, rng in self.class_range.items():
            if name not in CLASS_NAMES:
                raise ConfigError(f"TrackingEvalConfig.class_range: unknown class {name!r}; allowed: {CLASS_NAMES}")
            check_range(f"TrackingEvalConfig.class_range.{name}", rng, 0.0, None, lo_open=True)
        check_range("TrackingEvalConfig.dist_th_tp", self.dist_th_tp, 0.0, None, lo_open=True)
        check_range("TrackingEvalConfig.min_recall", self.min_recall, 0.0, 1.0, hi_open=True)
        check_range("TrackingEvalConfig.num_thresholds", self.num_thresholds, 1, 10_000)
        check_range("TrackingEvalConfig.max_boxes_per_sample", self.max_boxes_per_sample, 1, None)
        check_range("TrackingEvalConfig.period", self.period, 0.0, None, lo_open=True)
        if isinstance(self.num_thresholds, float) or isinstance(self.max_boxes_per_sample, float):
            raise ConfigError("TrackingEvalConfig.num_thresholds and max_boxes_per_sample must be integers")


def _arr(name: str, v: object, n: int | None, tail: tuple[int, ...], dtype: type) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise TrackingEvalError(f"FrameBoxes.{name}: cannot convert to {np.dtype(dtype).name}: {e}") from e
    if a.ndim == 0 and not tail:
        a = a.reshape(1)
    want = (n, *tail) if n is not None else None
    if a.ndim != 1 + len(tail) or a.shape[1:] != tail or (want is not None and a.shape != want):
        raise TrackingEvalError(f"FrameBoxes.{name} must have shape {want or ('N', *tail)}, got {a.shape}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise TrackingEvalError(f"FrameBoxes.{name} must be finite")
    return a


@dataclass(frozen=True, eq=False)
class FrameBoxes:
    """Ground-truth boxes or tracker output of one frame (structure of arrays).

    Attributes:
        ids: (N,) track / object ids, unique in the frame (an id is one track within a scene).
        cls: (N,) :class:`~refpts_env.types.ObjectClass` codes.
        xyz: (N, 3) box centres, the same frame for ground truth and predictions.
        score: (N,) tracking score (predictions; ignored for ground truth). Default 1.
        ego_offset: (N, 2) or (N, 3) offset of the box from the ego (the devkit's
            ``ego_translation``); the range filter uses its x-y norm. Default ``xyz``
            (boxes given in the ego's frame).
        num_pts: (N,) lidar points in the box; ground truth with 0 is dropped. Default 1.
        size: (N, 3) length, width, height (kept for completeness; not used by the metrics).
        yaw: (N,) heading (not used by the metrics).
        vel: (N, 2) velocity (not used by the metrics).
    """

    ids: np.ndarray
    cls: np.ndarray
    xyz: np.ndarray
    score: np.ndarray = None  # type: ignore[assignment]
    ego_offset: np.ndarray = None  # type: ignore[assignment]
    num_pts: np.ndarray = None  # type: ignore[assignment]
    size: np.ndarray = None  # type: ignore[assignment]
    yaw: np.ndarray = None  # type: ignore[assignment]
    vel: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        xyz = _arr("xyz", self.xyz, None, (3,), np.float64)
        n = xyz.shape[0]
        raw_ids = np.asarray(self.ids)
        if raw_ids.dtype.kind == "f" and np.array_equal(raw_ids, np.round(raw_ids)):
            raw_ids = raw_ids.astype(np.int64)  # integral floats are fine; exact int64 ids are kept as they are
        if raw_ids.dtype.kind not in "iu" and raw_ids.size:
            raise TrackingEvalError(f"FrameBoxes.ids must be integers, got dtype {raw_ids.dtype}")
        ids = _arr("ids", raw_ids, n, (), np.int64)
        if np.unique(ids).shape[0] != n:
            raise TrackingEvalError(f"FrameBoxes.ids must be unique within a frame, got {ids.tolist()}")
        cls = _arr("cls", self.cls, n, (), np.int64)
        if n and (cls.min() < 0 or cls.max() >= len(ObjectClass)):
            raise TrackingEvalError(f"FrameBoxes.cls must be ObjectClass codes 0..{len(ObjectClass) - 1}")
        score = np.ones(n) if self.score is None else _arr("score", self.score, n, (), np.float64)
        if self.ego_offset is None:
            off = xyz[:, :2].copy()
        else:
            off = np.asarray(self.ego_offset, dtype=np.float64)
            off = _arr("ego_offset", off, n, (off.shape[1] if off.ndim == 2 and off.shape[1] == 3 else 2,), np.float64)
        num_pts = np.ones(n, np.int64) if self.num_pts is None else _arr("num_pts", self.num_pts, n, (), np.int64)
        size = np.zeros((n, 3)) if self.size is None else _arr("size", self.size, n, (3,), np.float64)
        yaw = np.zeros(n) if self.yaw is None else _arr("yaw", self.yaw, n, (), np.float64)
        vel = np.zeros((n, 2)) if self.vel is None else _arr("vel", self.vel, n, (2,), np.float64)
        for k, v in (("xyz", xyz), ("ids", ids), ("cls", cls), ("score", score), ("ego_offset", off[:, :2])):
            object.__setattr__(self, k, v)
        for k, v in (("num_pts", num_pts), ("size", size), ("yaw", yaw), ("vel", vel)):
            object.__setattr__(self, k, v)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @classmethod
    def trusted(
        cls,
        ids: np.ndarray,
        cls_codes: np.ndarray,
        xyz: np.ndarray,
        score: np.ndarray,
        ego_offset: np.ndarray,
        size: np.ndarray,
        yaw: np.ndarray,
        vel: np.ndarray,
    ) -> FrameBoxes:
        """Boxes from arrays the env itself produced (ground truth, tracks), without the checks.

        For the per-frame recorders only: the arrays are a valid frame's (integer ``ids`` unique in
        the frame, ``cls`` codes, finite values, matching lengths; ``ego_offset`` (N, 2)), so the
        checks of the constructor are skipped; the fields get the constructor's dtypes and
        ``num_pts`` its default, so the result equals ``FrameBoxes(...)`` of the same arrays
        (``tests/test_metrics_tracking.py``).
        """
        obj = object.__new__(cls)
        f64 = np.float64
        xyz = np.asarray(xyz, f64)
        num_pts = np.empty(xyz.shape[0], np.int64)  # np.ones without its Python wrapper
        num_pts.fill(1)
        # The instance dict in one store (not object.__setattr__ per field: built twice per ego and frame).
        obj.__dict__.update(
            ids=np.asarray(ids, np.int64),
            cls=np.asarray(cls_codes, np.int64),
            xyz=xyz,
            score=np.asarray(score, f64),
            ego_offset=np.asarray(ego_offset, f64),
            num_pts=num_pts,
            size=np.asarray(size, f64),
            yaw=np.asarray(yaw, f64),
            vel=np.asarray(vel, f64),
        )
        return obj

    @classmethod
    def empty(cls) -> FrameBoxes:
        """No boxes."""
        return cls(ids=np.zeros(0, np.int64), cls=np.zeros(0, np.int64), xyz=np.zeros((0, 3)))

    @classmethod
    def from_objects(
        cls,
        objs: ObjectSet,
        ids: np.ndarray | None = None,
        ego_xy: tuple[float, float] | None = None,
        num_pts: np.ndarray | None = None,
    ) -> FrameBoxes:
        """Boxes from an :class:`~refpts_env.types.ObjectSet`.

        Args:
            objs: the objects (ground truth or tracks).
            ids: track ids; default ``objs.gt_id`` (ground truth).
            ego_xy: the ego's position in the objects' frame; default the origin
                (objects in the ego's own frame).
            num_pts: optional lidar point counts (ground truth).
        """
        off = objs.pos[:, :2] if ego_xy is None else objs.pos[:, :2] - np.asarray(ego_xy, np.float64)
        return cls(
            ids=objs.gt_id if ids is None else ids,
            cls=objs.cls,
            xyz=objs.pos,
            score=objs.score,
            ego_offset=off,
            num_pts=num_pts,
            size=objs.size,
            yaw=objs.yaw,
            vel=objs.vel,
        )


class TrackingRecorder:
    """Collects ground truth and tracker output frame by frame, for :func:`evaluate_tracking`.

    A *scene* is one continuous sequence (one episode seen by one ego); ids are
    matched within a scene only. Scenes may be interleaved (several egos recorded
    each step) but each scene's timestamps must increase.
    """

    def __init__(self) -> None:
        self._frames: list[tuple[str, float, FrameBoxes, FrameBoxes]] = []
        self._last_t: dict[str, float] = {}

    @property
    def n_frames(self) -> int:
        """Frames recorded so far (all scenes)."""
        return len(self._frames)

    def add_frame(self, scene: str, timestamp: float, gt: FrameBoxes, pred: FrameBoxes) -> None:
        """Record one frame.

        Args:
            scene: scene name.
            timestamp: seconds, strictly increasing within a scene.
            gt: ground-truth boxes.
            pred: tracker output (``score`` = tracking score).

        Raises:
            TrackingEvalError: on a bad timestamp or argument type.
        """
        if not isinstance(scene, str):
            raise TrackingEvalError(f"scene must be a str, got {type(scene).__name__}")
        if not isinstance(gt, FrameBoxes) or not isinstance(pred, FrameBoxes):
            raise TrackingEvalError("gt and pred must be FrameBoxes")
        t = float(timestamp)
        if not math.isfinite(t):
            raise TrackingEvalError(f"scene {scene!r}: timestamp must be finite, got {timestamp!r}")
        last = self._last_t.get(scene)
        if last is not None and not t > last:
            raise TrackingEvalError(f"scene {scene!r}: timestamp {t} does not follow {last}")
        self._last_t[scene] = t
        self._frames.append((scene, t, gt, pred))

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def scenes(self) -> tuple[str, ...]:
        """Scene names in order of first appearance."""
        return tuple(self._last_t)

    def frames(self) -> list[tuple[str, float, FrameBoxes, FrameBoxes]]:
        """All recorded frames ``(scene, timestamp, gt, pred)`` in recording order."""
        return list(self._frames)


@dataclass(frozen=True, eq=False)
class TrackingResult:
    """Tracking metrics per class and overall.

    Attributes:
        per_class: metric name -> class name -> value (NaN where the devkit gives NaN).
        overall: metric name -> value over classes.
        curves: class name -> per-threshold arrays (``confidence``, ``recall_hypo`` and
            every metric of ``CURVE_METRICS``), as the devkit's ``TrackingMetricData``.
        class_names: evaluated classes, sorted.
    """

    per_class: dict[str, dict[str, float]]
    overall: dict[str, float]
    curves: dict[str, dict[str, np.ndarray]]
    class_names: tuple[str, ...]

    def summary(self) -> dict[str, float]:
        """Overall metrics, in the devkit's order."""
        return {m: self.overall[m] for m in TRACKING_METRICS}

    def as_row(self, per_class: bool = False) -> dict[str, float]:
        """A flat row for a results table: overall metrics, plus ``"<class>/<metric>"`` if ``per_class``."""
        row = self.summary()
        if per_class:
            for c in self.class_names:
                row.update({f"{c}/{m}": self.per_class[m][c] for m in TRACKING_METRICS})
        return row


@dataclass(frozen=True, eq=False)
class _Boxes:
    """All boxes of one kind (gt or pred) after filtering and interpolation, in the devkit's order."""

    frame: np.ndarray  # global frame index (scene after scene, time order)
    key: np.ndarray  # dense (scene, id) index
    raw_id: np.ndarray
    cls: np.ndarray
    xy: np.ndarray
    score: np.ndarray


def _prepare(
    frames: list[tuple[int, float, FrameBoxes]],
    scene_of_frame: np.ndarray,
    cfg: TrackingEvalConfig,
    gt: bool,
) -> _Boxes:
    """Filter, average scores (predictions), interpolate holes; rows ordered as in the devkit's frame lists."""
    rng = np.full(len(ObjectClass), -np.inf)
    for name, r in cfg.class_range.items():
        rng[CLASS_NAMES.index(name)] = r
    parts = []
    for f, (_, _, b) in enumerate(frames):
        keep = np.sqrt(np.sum(b.ego_offset**2, axis=1)) < rng[b.cls]
        if gt:
            keep &= b.num_pts != 0
        n = int(np.count_nonzero(keep))
        parts.append((np.full(n, f, np.int64), b.ids[keep], b.cls[keep], b.xyz[keep, :2], b.score[keep]))
    frame = np.concatenate([p[0] for p in parts])
    raw_id = np.concatenate([p[1] for p in parts])
    cls = np.concatenate([p[2] for p in parts])
    xy = np.concatenate([p[3] for p in parts]).reshape(-1, 2)
    score = np.concatenate([p[4] for p in parts])
    times = np.array([t for _, t, _ in frames], np.float64)

    # Dense track key per (scene, id), numbered by first appearance (the devkit's dict order).
    scene = scene_of_frame[frame]
    pair = np.stack([scene, raw_id], axis=1) if frame.size else np.zeros((0, 2), np.int64)
    uniq, first, key = np.unique(pair, axis=0, return_index=True, return_inverse=True)
    key = key.reshape(-1)
    rank = np.empty(uniq.shape[0], np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(uniq.shape[0])
    key = rank[key]
    n_keys = uniq.shape[0]

    if not gt and n_keys:
        # Track score = mean of its boxes' scores (np.mean, boxes in time order, before interpolation).
        by_key = np.argsort(key, kind="stable")
        bounds = np.flatnonzero(np.r_[True, key[by_key][1:] != key[by_key][:-1], True])
        mean = np.empty(n_keys)
        sorted_scores = score[by_key]
        for k in range(n_keys):  # per track, to keep np.mean's summation order
            mean[k] = np.mean(sorted_scores[bounds[k] : bounds[k + 1]])
        score = mean[key]

    # Holes: consecutive boxes of a track more than one frame apart (frames of a scene are consecutive indices).
    by_key = np.argsort(key, kind="stable")
    k_s, f_s = key[by_key], frame[by_key]
    nxt = np.flatnonzero((k_s[1:] == k_s[:-1]) & (f_s[1:] - f_s[:-1] > 1))
    if nxt.size:
        left, right = by_key[nxt], by_key[nxt + 1]
        n_hole = frame[right] - frame[left] - 1
        li, ri = np.repeat(left, n_hole), np.repeat(right, n_hole)
        hole_f = frame[li] + 1 + (np.arange(n_hole.sum()) - np.repeat(np.cumsum(n_hole) - n_hole, n_hole))
        t_l, t_r, t = times[frame[li]], times[frame[ri]], times[hole_f]
        r = (t_r - t) / (t_r - t_l)  # the devkit's "right_ratio": weight on the right box
        i_xy = (1.0 - r)[:, None] * xy[li] + r[:, None] * xy[ri]
        i_score = (1.0 - r) * score[li] + r * score[ri]
        n0 = frame.shape[0]
        frame = np.r_[frame, hole_f]
        key = np.r_[key, key[ri]]
        raw_id = np.r_[raw_id, raw_id[ri]]
        cls = np.r_[cls, cls[ri]]
        xy = np.concatenate([xy, i_xy])
        score = np.r_[score, i_score]
        # Frame lists: the given boxes in order, then interpolated ones by track order.
        sub = np.r_[np.arange(n0), n0 + key[n0:]]
        is_interp = np.r_[np.zeros(n0, bool), np.ones(key.shape[0] - n0, bool)]
        order = np.lexsort((sub, is_interp, frame))
        frame, key, raw_id, cls, score = frame[order], key[order], raw_id[order], cls[order], score[order]
        xy = xy[order]
    return _Boxes(frame=frame, key=key, raw_id=raw_id, cls=cls, xy=xy, score=score)


def _class_frames(g: _Boxes, p: _Boxes, c: int, n_frames: int, dist_th: float) -> tuple[list[ClassFrame], int, int]:
    gm, pm = g.cls == c, p.cls == c
    gf, gk, gxy = g.frame[gm], g.key[gm], g.xy[gm]
    pf, pk, pxy, ps = p.frame[pm], p.key[pm], p.xy[pm], p.score[pm]
    _, gk = np.unique(gk, return_inverse=True)
    _, pk = np.unique(pk, return_inverse=True)
    n_g, n_p = int(gk.max(initial=-1)) + 1, int(pk.max(initial=-1)) + 1
    gb = np.searchsorted(gf, np.arange(n_frames + 1))
    pb = np.searchsorted(pf, np.arange(n_frames + 1))
    out = []
    for f in range(n_frames):
        g0, g1, p0, p1 = gb[f], gb[f + 1], pb[f], pb[f + 1]
        if g0 == g1 and p0 == p1:
            continue
        diff = gxy[g0:g1, None, :] - pxy[None, p0:p1, :]
        d = np.hypot(diff[..., 0], diff[..., 1])
        d[d >= dist_th] = np.nan
        out.append(ClassFrame(g=gk[g0:g1], p=pk[p0:p1], s=ps[p0:p1], d=d))
    return out, n_g, n_p


def _thresholds(scores: np.ndarray, gt_count: int, cfg: TrackingEvalConfig) -> np.ndarray:
    """TrackingEvaluation.compute_thresholds, returned in its (reversed) order."""
    n = cfg.num_thresholds
    if scores.size == 0:
        return np.full(n, np.nan)
    s = np.sort(scores)[::-1]
    rec = np.arange(1, s.size + 1) / gt_count
    rec_interp = np.linspace(cfg.min_recall, 1, n).round(12)
    thr = np.interp(rec_interp, rec, s, right=0)
    thr[rec_interp > np.max(rec)] = np.nan
    return thr[::-1].copy()


def _eval_class(
    g: _Boxes, p: _Boxes, c: int, n_frames: int, cfg: TrackingEvalConfig
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    nt = cfg.num_thresholds
    curves = {m: np.full(nt, np.nan) for m in ("confidence", "recall_hypo", *CURVE_METRICS)}
    gm = g.cls == c
    gt_count = int(np.count_nonzero(gm))
    if gt_count == 0:
        return {m: np.nan for m in TRACKING_METRICS}, curves
    frames, n_g, n_p = _class_frames(g, p, c, n_frames, cfg.dist_th_tp)
    thr = _thresholds(match_pass(frames, n_g, n_p, None).match_scores, gt_count, cfg)
    curves["confidence"] = thr
    curves["recall_hypo"] = np.linspace(cfg.min_recall, 1, nt).round(12)[::-1].copy()
    valid = ~np.isnan(thr)
    if not valid.any():
        worst = cfg.metric_worst
        n_tracks = np.unique(g.raw_id[gm]).shape[0]  # the devkit counts raw ids over all scenes
        for m in CURVE_METRICS:
            w = getattr(worst, m)
            if w == -1:
                w = {"ml": n_tracks, "gt": gt_count, "fn": gt_count}.get(m, np.nan)
            curves[m] = np.full(nt, float(w))
    else:
        by_thr: dict[float, dict[str, float]] = {}
        for t in np.unique(thr[valid]):
            by_thr[float(t)] = pass_metrics(match_pass(frames, n_g, n_p, float(t)), cfg.period)
        for i in np.flatnonzero(valid):
            vals = by_thr[float(thr[i])]
            for m in CURVE_METRICS:
                curves[m][i] = vals[m]
    out: dict[str, float] = {}
    mota = curves["mota"]
    if np.all(np.isnan(mota)):
        out.update({m: np.nan for m in CURVE_METRICS})
    else:
        best = int(np.nanargmax(mota))
        out.update({m: float(curves[m][best]) for m in CURVE_METRICS})
    for avg, src in (("amota", "motar"), ("amotp", "motp")):
        vals = curves[src].copy()
        if np.all(np.isnan(vals)):
            out[avg] = np.nan
        else:
            vals[np.isnan(vals)] = getattr(cfg.metric_worst, avg)
            out[avg] = float(np.nanmean(vals))
    return out, curves


def evaluate_tracking(recorder: TrackingRecorder, cfg: TrackingEvalConfig | None = None) -> TrackingResult:
    """Compute the nuScenes tracking metrics of everything ``recorder`` holds.

    Args:
        recorder: the recorded frames.
        cfg: evaluation settings; default nuScenes' ``tracking_nips_2019``.

    Returns:
        Per-class and overall metrics.

    Raises:
        TrackingEvalError: if nothing was recorded or a frame has more than
            ``cfg.max_boxes_per_sample`` predictions.
    """
    cfg = TrackingEvalConfig() if cfg is None else cfg
    if len(recorder) == 0:
        raise TrackingEvalError("the recorder holds no frames")
    scene_idx = {s: i for i, s in enumerate(recorder.scenes)}
    recs = sorted(recorder.frames(), key=lambda r: scene_idx[r[0]])  # stable: time order within a scene
    for scene, t, _, pred in recs:
        if len(pred) > cfg.max_boxes_per_sample:
            raise TrackingEvalError(
                f"scene {scene!r} t={t}: {len(pred)} predictions, more than max_boxes_per_sample="
                f"{cfg.max_boxes_per_sample}"
            )
    scene_of_frame = np.array([scene_idx[r[0]] for r in recs], np.int64)
    g = _prepare([(s, t, gt) for s, t, gt, _ in recs], scene_of_frame, cfg, gt=True)
    p = _prepare([(s, t, pr) for s, t, _, pr in recs], scene_of_frame, cfg, gt=False)

    names = tuple(sorted(cfg.class_range))
    per_class: dict[str, dict[str, float]] = {m: {} for m in TRACKING_METRICS}
    curves: dict[str, dict[str, np.ndarray]] = {}
    for name in names:
        vals, curves[name] = _eval_class(g, p, CLASS_NAMES.index(name), len(recs), cfg)
        for m in TRACKING_METRICS:
            per_class[m][name] = vals[m]
    overall: dict[str, float] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmean of all-NaN is NaN, as in the devkit
        for m in TRACKING_METRICS:
            data = np.array([per_class[m][c] for c in names], np.float64)
            overall[m] = float(np.nansum(data) if m in SUMMED_METRICS else np.nanmean(data))
    return TrackingResult(per_class=per_class, overall=overall, curves=curves, class_names=names)
