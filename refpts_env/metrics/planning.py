"""Planning metrics: L2 of planned trajectories (UniAD and ST-P3 conventions) and open-loop plan collisions.

A plan is ``(K, 2)`` waypoints in the agent frame at ``times`` (default 0.5, 1.0, ..., 3.0 s
after the plan is made). Two L2 conventions are reported, as DESIGN.md asks:

* ``l2_{h}s`` (UniAD): the L2 error of the single waypoint at ``t == h``;
* ``l2_avg_{h}s`` (ST-P3): the mean L2 over every waypoint with ``t <= h``. On the 0.5 s grid
  that is t = 0.5, 1.0 for 1 s; 0.5 ... 2.0 (4 waypoints) for 2 s; all 6 for 3 s.

Open-loop collision (UniAD style): the ego footprint (a ``ego_length x ego_width`` box at each
waypoint, heading from the trajectory tangent) is tested with an oriented-box SAT against the
ground-truth boxes of the other objects *at the same future times* (interpolated from the
recorded world states). Steps where the oracle's own plan collides are masked out (neither
numerator nor denominator), as UniAD masks steps where the expert trajectory collides. Rates
come in the same two conventions: ``col_{h}s`` is the collision rate of the waypoint at ``h``,
``col_avg_{h}s`` the mean of the per-waypoint rates with ``t <= h``.

:class:`PlanningRecorder` is the per-episode accumulator the env/runner feeds once a frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from refpts_env.config import ConfigError
from refpts_env.geometry import local_to_world_xy, world_to_local_xy, wrap_angle
from refpts_env.types import PLAN_TIMES, Pose, WorldState

DEFAULT_TIMES: tuple[float, ...] = PLAN_TIMES
DEFAULT_HORIZONS: tuple[float, ...] = (1.0, 2.0, 3.0)
_TOL = 1e-6


def _traj(a: object, name: str, k: int | None = None) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or (k is not None and arr.shape[0] != k):
        want = f"({k}, 2)" if k is not None else "(K, 2)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def _horizon_index(times: np.ndarray, horizons: tuple[float, ...]) -> list[int]:
    idx = []
    for h in horizons:
        hit = np.flatnonzero(np.abs(times - h) < _TOL)
        if hit.size == 0:
            raise ValueError(f"horizon {h:g} s is not one of the plan times {tuple(times.tolist())}")
        idx.append(int(hit[0]))
    return idx


def _key(prefix: str, h: float) -> str:
    return f"{prefix}_{h:g}s"


def horizon_summary(
    per_step: np.ndarray,
    times: tuple[float, ...] = DEFAULT_TIMES,
    horizons: tuple[float, ...] = DEFAULT_HORIZONS,
    prefix: str = "l2",
) -> dict[str, float]:
    """Per-waypoint values -> ``{prefix}_{h}s`` (value at h) and ``{prefix}_avg_{h}s`` (mean over t <= h).

    A NaN waypoint makes the values that use it NaN (no silent partial averages).
    """
    t = np.asarray(times, dtype=np.float64)
    per_step = np.asarray(per_step, dtype=np.float64)
    if per_step.shape != t.shape:
        raise ValueError(f"per-step values must have shape {t.shape}, got {per_step.shape}")
    out: dict[str, float] = {}
    for h, i in zip(horizons, _horizon_index(t, horizons), strict=True):
        out[_key(prefix, h)] = float(per_step[i])
        out[_key(prefix + "_avg", h)] = float(np.mean(per_step[t <= h + _TOL]))
    return out


def l2_errors(plan: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """(K,) Euclidean distance between matching waypoints (NaN where ``ref`` is NaN)."""
    p = _traj(plan, "plan")
    r = _traj(ref, "ref", p.shape[0])
    return np.hypot(p[:, 0] - r[:, 0], p[:, 1] - r[:, 1])


def l2_at_horizons(
    plan: np.ndarray,
    ref: np.ndarray,
    times: tuple[float, ...] = DEFAULT_TIMES,
    horizons: tuple[float, ...] = DEFAULT_HORIZONS,
) -> dict[str, float]:
    """L2 between a plan and a reference at the same ``times`` in both conventions.

    Args:
        plan: (K, 2) planned waypoints.
        ref: (K, 2) reference waypoints (NaN rows = not available).
        times: (K,) waypoint times in s.
        horizons: each must be one of ``times``.

    Returns:
        ``{"l2_1s": ..., "l2_avg_1s": ..., "l2_2s": ..., ...}``: ``l2_{h}s`` is the error at
        ``t == h`` (UniAD), ``l2_avg_{h}s`` the mean over waypoints with ``t <= h`` (ST-P3).

    Raises:
        ValueError: on mismatched shapes or a horizon that is not a plan time.
    """
    if len(times) != np.asarray(plan).shape[0]:
        raise ValueError(f"plan has {np.asarray(plan).shape[0]} waypoints but {len(times)} times were given")
    return horizon_summary(l2_errors(plan, ref), times, horizons, "l2")


class L2Accumulator:
    """Averages :func:`l2_at_horizons` over frames; frames without a reference are skipped (and counted).

    Each key is averaged over the frames where it is finite, so a frame whose reference
    ends between 2 and 3 s still counts for the 1 s and 2 s values.
    """

    def __init__(self, times: tuple[float, ...] = DEFAULT_TIMES, horizons: tuple[float, ...] = DEFAULT_HORIZONS):
        _horizon_index(np.asarray(times, dtype=np.float64), horizons)
        self.times, self.horizons = tuple(times), tuple(horizons)
        self._sum: dict[str, float] = {}
        self._n: dict[str, int] = {}
        self.frames = 0
        self.skipped = 0

    def add(self, plan: np.ndarray | None, ref: np.ndarray | None) -> None:
        """Add one frame (either argument None -> skipped)."""
        if plan is None or ref is None:
            self.skipped += 1
            return
        self.frames += 1
        for k, v in l2_at_horizons(plan, ref, self.times, self.horizons).items():
            if np.isfinite(v):
                self._sum[k] = self._sum.get(k, 0.0) + v
                self._n[k] = self._n.get(k, 0) + 1

    def summary(self, prefix: str = "l2") -> dict[str, float]:
        """Mean per key (NaN where no frame contributed), keys renamed with ``prefix``."""
        out: dict[str, float] = {}
        for h in self.horizons:
            for base in ("l2", "l2_avg"):
                k = _key(base, h)
                n = self._n.get(k, 0)
                out[prefix + k[2:]] = self._sum[k] / n if n else float("nan")
        return out


def _pose_arr(pose: Pose | np.ndarray | tuple[float, float, float]) -> np.ndarray:
    if isinstance(pose, Pose):
        return np.array([pose.x, pose.y, pose.yaw], dtype=np.float64)
    arr = np.asarray(pose, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"pose must be a Pose or 3 finite numbers (x, y, yaw), got {pose!r}")
    return arr


def future_in_agent_frame(
    rec_times: np.ndarray,
    rec_poses: np.ndarray,
    t0: float,
    offsets: tuple[float, ...] = DEFAULT_TIMES,
) -> np.ndarray:
    """The agent's realized future positions at ``t0 + offsets``, in its frame at ``t0``.

    Args:
        rec_times: (T,) strictly increasing recording times.
        rec_poses: (T, 3) world poses ``(x, y, yaw)`` recorded at those times (true poses).
        t0: plan time (within the recorded range).
        offsets: (K,) future offsets in s.

    Returns:
        (K, 2) positions; positions are linearly interpolated in time between records, and
        rows beyond the last record are NaN.
    """
    t = np.asarray(rec_times, dtype=np.float64)
    p = np.asarray(rec_poses, dtype=np.float64)
    if t.ndim != 1 or p.shape != (t.shape[0], 3):
        raise ValueError(f"rec_times (T,) and rec_poses (T, 3) expected, got {t.shape} and {p.shape}")
    if t.size == 0 or np.any(np.diff(t) <= 0):
        raise ValueError("rec_times must be non-empty and strictly increasing")
    if not t[0] - _TOL <= t0 <= t[-1] + _TOL:
        raise ValueError(f"t0={t0} is outside the recorded times [{t[0]}, {t[-1]}]")
    yaw_u = np.unwrap(p[:, 2])
    x0, y0, yaw0 = np.interp(t0, t, p[:, 0]), np.interp(t0, t, p[:, 1]), np.interp(t0, t, yaw_u)
    tq = t0 + np.asarray(offsets, dtype=np.float64)
    fx, fy = np.interp(tq, t, p[:, 0]), np.interp(tq, t, p[:, 1])
    out = world_to_local_xy(np.stack([fx, fy], axis=1), Pose(float(x0), float(y0), float(yaw0)))
    out[tq > t[-1] + _TOL] = np.nan
    return out


def obb_overlap(
    a_xy: np.ndarray,
    a_yaw: np.ndarray,
    a_lw: np.ndarray,
    b_xy: np.ndarray,
    b_yaw: np.ndarray,
    b_lw: np.ndarray,
) -> np.ndarray:
    """Do oriented rectangles A and B overlap? Separating-axis test, broadcast over leading dims.

    Args:
        a_xy: (..., 2) centres; a_yaw: (...) headings; a_lw: (..., 2) length, width. Same for b.

    Returns:
        bool array of the broadcast shape; boxes that only touch do not overlap.
    """
    a_xy, b_xy = np.asarray(a_xy, np.float64), np.asarray(b_xy, np.float64)
    a_lw, b_lw = np.asarray(a_lw, np.float64), np.asarray(b_lw, np.float64)
    ca, sa = np.cos(a_yaw), np.sin(a_yaw)
    cb, sb = np.cos(b_yaw), np.sin(b_yaw)
    axes = ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb))
    d = b_xy - a_xy
    ahl, ahw = 0.5 * a_lw[..., 0], 0.5 * a_lw[..., 1]
    bhl, bhw = 0.5 * b_lw[..., 0], 0.5 * b_lw[..., 1]
    separated = np.zeros(np.broadcast_shapes(d.shape[:-1], np.shape(ca), np.shape(cb)), bool)
    for ux, uy in axes:
        dist = np.abs(d[..., 0] * ux + d[..., 1] * uy)
        ra = ahl * np.abs(ux * ca + uy * sa) + ahw * np.abs(-ux * sa + uy * ca)
        rb = bhl * np.abs(ux * cb + uy * sb) + bhw * np.abs(-ux * sb + uy * cb)
        separated |= dist >= ra + rb - 1e-12
    return ~separated


def plan_headings(plan: np.ndarray, start_yaw: float = 0.0) -> np.ndarray:
    """(K,) heading at each waypoint from the trajectory tangent (the plan starts at the origin).

    Central differences with the origin as the point before the first waypoint, a backward
    difference at the last; where the ego barely moves (< 1 cm) the previous heading is kept
    (``start_yaw`` before the first waypoint).
    """
    p = _traj(plan, "plan")
    pts = np.vstack([np.zeros((1, 2)), p])
    nxt = np.vstack([pts[2:], pts[-1:]])
    d = nxt - pts[:-1]
    moving = np.hypot(d[:, 0], d[:, 1]) > 0.01
    raw = np.arctan2(d[:, 1], d[:, 0])
    out = np.empty(p.shape[0])
    prev = start_yaw
    for k in range(p.shape[0]):  # K = 6: the hold-last-heading rule is sequential
        prev = float(raw[k]) if moving[k] else prev
        out[k] = prev
    return out


@dataclass(frozen=True, eq=False)
class Boxes:
    """Ground-truth BEV boxes of one instant (world frame).

    Attributes:
        ids: (N,) object ids (stable over the episode).
        xy: (N, 2) centres.
        yaw: (N,) headings.
        lw: (N, 2) length, width.
    """

    ids: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    lw: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, np.int64).reshape(-1)
        n = ids.shape[0]
        xy = np.asarray(self.xy, np.float64).reshape(n, 2) if n else np.zeros((0, 2))
        yaw = np.asarray(self.yaw, np.float64).reshape(-1)
        lw = np.asarray(self.lw, np.float64).reshape(n, 2) if n else np.zeros((0, 2))
        if yaw.shape != (n,):
            raise ValueError(f"Boxes.yaw must have {n} entries, got {yaw.shape}")
        for name, v in (("xy", xy), ("yaw", yaw), ("lw", lw)):
            if not np.all(np.isfinite(v)):
                raise ValueError(f"Boxes.{name} has non-finite values")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "yaw", yaw)
        object.__setattr__(self, "lw", lw)

    @classmethod
    def trusted(cls, ids: np.ndarray, xy: np.ndarray, yaw: np.ndarray, lw: np.ndarray) -> Boxes:
        """Boxes from arrays the env itself produced (a backend's ground truth), without the checks.

        For the per-frame recorders only: ``ids`` (N,) integers, ``xy`` and ``lw`` (N, 2), ``yaw``
        (N,), all finite; the fields get the constructor's dtypes, so the result equals
        ``Boxes(ids, xy, yaw, lw)`` (``tests/test_metrics_planning.py``).
        """
        obj = object.__new__(cls)
        ids = np.asarray(ids, np.int64).reshape(-1)
        n = ids.shape[0]
        # The instance dict in one store (not object.__setattr__ per field: built per ego and frame).
        obj.__dict__.update(
            ids=ids,
            xy=np.asarray(xy, np.float64).reshape(n, 2) if n else np.zeros((0, 2)),
            yaw=np.asarray(yaw, np.float64).reshape(-1),
            lw=np.asarray(lw, np.float64).reshape(n, 2) if n else np.zeros((0, 2)),
        )
        return obj

    @classmethod
    def from_world(cls, world: WorldState, exclude_ids: tuple[int, ...] | np.ndarray = ()) -> Boxes:
        """The boxes of a :class:`WorldState`, without ``exclude_ids`` (pass the ego's id)."""
        keep = ~np.isin(world.ids, np.asarray(exclude_ids, np.int64))
        return cls(world.ids[keep], world.pos[keep, :2], world.yaw[keep], world.size[keep, :2])


def _interp_boxes(b0: Boxes, b1: Boxes, w: float) -> Boxes:
    """Boxes at fraction ``w`` between two records: common ids interpolated, the others taken as they are."""
    if w <= _TOL:
        return b0
    if w >= 1.0 - _TOL:
        return b1
    _, i0, i1 = np.intersect1d(b0.ids, b1.ids, assume_unique=True, return_indices=True)
    xy = (1.0 - w) * b0.xy[i0] + w * b1.xy[i1]
    yaw = b0.yaw[i0] + w * wrap_angle(b1.yaw[i1] - b0.yaw[i0])
    only0 = np.setdiff1d(np.arange(len(b0.ids)), i0)
    only1 = np.setdiff1d(np.arange(len(b1.ids)), i1)
    # objects that appear or vanish between records: use the record closer in time
    extra = (b0, only0) if w < 0.5 else (b1, only1)
    return Boxes(
        np.concatenate([b0.ids[i0], extra[0].ids[extra[1]]]),
        np.concatenate([xy, extra[0].xy[extra[1]]]),
        np.concatenate([yaw, extra[0].yaw[extra[1]]]),
        np.concatenate([b0.lw[i0], extra[0].lw[extra[1]]]),
    )


def plan_collisions(
    plan_world: np.ndarray, headings_world: np.ndarray, ego_lw: tuple[float, float], boxes: list[Boxes | None]
) -> np.ndarray:
    """(K,) whether the ego footprint at waypoint k overlaps any box of ``boxes[k]`` (False where None)."""
    p = _traj(plan_world, "plan_world")
    out = np.zeros(p.shape[0], bool)
    lw = np.asarray(ego_lw, np.float64)
    for k, b in enumerate(boxes):
        if b is None or len(b.ids) == 0:
            continue
        out[k] = bool(np.any(obb_overlap(p[k], headings_world[k], lw, b.xy, b.yaw, b.lw)))
    return out


@dataclass(frozen=True)
class PlanningMetricsConfig:
    """Planning-metric settings.

    Attributes:
        times: waypoint times of the plans, s.
        horizons: report horizons (each one of ``times``), s.

    The ego's footprint in the open-loop collision test is its own box (``ego_size`` of each
    frame: the simulator's vehicle), not a setting.
    """

    times: tuple[float, ...] = DEFAULT_TIMES
    horizons: tuple[float, ...] = DEFAULT_HORIZONS

    def __post_init__(self) -> None:
        t = np.asarray(self.times, dtype=np.float64)
        if t.size == 0 or np.any(t <= 0) or np.any(np.diff(t) <= 0):
            raise ConfigError(f"planning.times must be positive and increasing, got {self.times}")
        try:
            _horizon_index(t, self.horizons)
        except ValueError as e:
            raise ConfigError(f"planning.horizons: {e}") from e


class BoxReach:
    """Frame by frame, whether a :class:`PlanningRecorder`'s summary can read that frame's ``others`` boxes.

    The summary reads boxes only at the waypoint times ``t_p + dt`` of the frames ``t_p`` with a plan: those of
    the frames from ``t_p`` up to the first frame at or after ``t_p + max(times)`` (within the lookup
    tolerance; interpolation reads that frame and the one before it). A caller may pass ``others=None`` for
    every other frame (not building the boxes): every metric stays the same. The latest plan's reach covers
    the rest of every earlier one's.

    Args:
        times: the recorder's waypoint times (``PlanningMetricsConfig.times``, increasing).
    """

    def __init__(self, times: tuple[float, ...]) -> None:
        self._span = float(times[-1])
        self._start: float | None = None  # the latest plan's time while its reach is open

    def needs(self, t: float, planned: bool) -> bool:
        """Whether the frame at ``t`` (after every earlier frame; ``planned``: it carries a plan) needs boxes."""
        if planned:
            self._start = t
        start = self._start
        if start is None:
            return False
        if t >= (start + self._span) - _TOL:  # the last frame its longest waypoint reads (as _boxes_at finds it)
            self._start = None
        return True


class PlanningRecorder:
    """Per-episode planning metrics: L2 vs the oracle plan, L2 vs the realized future, plan collisions.

    Feed :meth:`add_frame` every frame, then read :meth:`summary`. Inputs per frame:

    * ``t``: simulation time, s (strictly increasing);
    * ``plan``: (K, 2) the agent's plan in its frame at ``t`` (None if it has none);
    * ``oracle_plan``: (K, 2) the oracle's plan (from ``env.oracle_observation``), None if absent;
    * ``true_pose``: the agent's TRUE world pose at ``t`` (:class:`Pose` or ``(x, y, yaw)``):
      plans are placed in the world with it and the realized future is read from it;
    * ``others``: ground-truth :class:`Boxes` of every other object at ``t`` (the ego excluded),
      or None when not recorded (then that frame's future steps cannot be tested);
    * ``ego_size``: the ego's (length, width) at ``t``, m: its footprint along the plan.

    Collision steps whose future time lies beyond the recording, or whose oracle plan
    collides, are not counted; frames without an oracle plan are not masked.
    """

    def __init__(self, cfg: PlanningMetricsConfig | None = None) -> None:
        self.cfg = cfg or PlanningMetricsConfig()
        self._t: list[float] = []
        self._pose: list[np.ndarray] = []
        self._plan: list[np.ndarray | None] = []
        self._oracle: list[np.ndarray | None] = []
        self._others: list[Boxes | None] = []
        self._size: list[tuple[float, float]] = []

    def add_frame(
        self,
        t: float,
        plan: np.ndarray | None,
        oracle_plan: np.ndarray | None,
        true_pose: Pose | np.ndarray | tuple[float, float, float],
        others: Boxes | None = None,
        *,
        ego_size: tuple[float, float],
    ) -> None:
        """Record one frame (see the class docstring for the inputs)."""
        length, width = (float(v) for v in ego_size)
        if not (0.3 <= width <= length <= 30.0):
            raise ValueError(f"ego_size must be (length, width) with 0.3 <= width <= length <= 30 m, got {ego_size}")
        k = len(self.cfg.times)
        if not np.isfinite(t) or (self._t and t <= self._t[-1]):
            raise ValueError(f"frame time must be finite and increasing, got {t} after {self._t[-1:] or 'none'}")
        self._t.append(float(t))
        self._pose.append(_pose_arr(true_pose))
        self._plan.append(None if plan is None else _traj(plan, "plan", k).copy())
        self._oracle.append(None if oracle_plan is None else _traj(oracle_plan, "oracle_plan", k).copy())
        if others is not None and not isinstance(others, Boxes):
            raise TypeError(f"others must be Boxes or None, got {type(others).__name__}")
        self._others.append(others)
        self._size.append((length, width))

    def _boxes_at(self, t_arr: np.ndarray, tq: float, cache: dict[float, Boxes | None]) -> Boxes | None:
        key = round(tq, 6)
        if key in cache:
            return cache[key]
        res: Boxes | None = None
        if t_arr[0] - _TOL <= tq <= t_arr[-1] + _TOL:
            j = int(np.searchsorted(t_arr, tq - _TOL))
            j = min(j, len(t_arr) - 1)
            if abs(t_arr[j] - tq) <= _TOL:
                res = self._others[j]
            else:
                b0, b1 = self._others[j - 1], self._others[j]
                if b0 is not None and b1 is not None:
                    res = _interp_boxes(b0, b1, (tq - t_arr[j - 1]) / (t_arr[j] - t_arr[j - 1]))
        cache[key] = res
        return res

    def _to_world(self, plan: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy = local_to_world_xy(plan, Pose(float(pose[0]), float(pose[1]), float(pose[2])))
        return xy, plan_headings(plan) + pose[2]

    def summary(self) -> dict[str, float]:
        """Episode metrics.

        Returns:
            ``l2_oracle_{h}s`` / ``l2_oracle_avg_{h}s`` (plan vs oracle plan),
            ``l2_future_{h}s`` / ``l2_future_avg_{h}s`` (plan vs the realized true future),
            ``col_{h}s`` / ``col_avg_{h}s`` (open-loop collision rate, oracle-masked),
            ``frames`` (frames with a plan), ``col_masked_steps`` (steps masked by the oracle).
            Values with no data are NaN.
        """
        cfg = self.cfg
        times = np.asarray(cfg.times)
        acc_o = L2Accumulator(cfg.times, cfg.horizons)
        acc_f = L2Accumulator(cfg.times, cfg.horizons)
        hits = np.zeros(times.size)
        valid = np.zeros(times.size)
        masked = 0
        frames = 0
        if self._t:
            t_arr = np.asarray(self._t)
            poses = np.stack(self._pose)
            cache: dict[float, Boxes | None] = {}
            for i, plan in enumerate(self._plan):
                lw = self._size[i]
                if plan is None:
                    continue
                frames += 1
                acc_o.add(plan, self._oracle[i])
                acc_f.add(plan, future_in_agent_frame(t_arr, poses, t_arr[i], cfg.times))
                boxes = [self._boxes_at(t_arr, t_arr[i] + dt, cache) for dt in cfg.times]
                ok = np.array([b is not None for b in boxes])
                if not ok.any():
                    continue
                col = plan_collisions(*self._to_world(plan, poses[i]), lw, boxes)
                if self._oracle[i] is not None:
                    m = plan_collisions(*self._to_world(self._oracle[i], poses[i]), lw, boxes) & ok
                    masked += int(m.sum())
                    ok &= ~m
                hits += col & ok
                valid += ok
        out: dict[str, float] = {}
        out.update(acc_o.summary("l2_oracle"))
        out.update(acc_f.summary("l2_future"))
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = np.where(valid > 0, hits / np.maximum(valid, 1), np.nan)
        out.update(horizon_summary(rate, cfg.times, cfg.horizons, "col"))
        out["frames"] = float(frames)
        out["col_masked_steps"] = float(masked)
        return out
