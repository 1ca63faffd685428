"""Plausibility checks on received reference points (defence against faulty or malicious senders).

(a) range: a point farther from the sender than anything it can sense; (b) motion: physically
impossible speed, or a displacement from the same sender's previous report that contradicts the
velocities it claimed (:class:`SenderHistory` keeps those reports); (c) line of sight: handled in
:mod:`refpts_env.fusion.refpts`, because it needs the association with the ego's own detections.

With numba, :func:`norm_exceeds` (:mod:`refpts_env.fusion._prepare_kernels`) and the row-wise parts of
:func:`motion_violation` with its common Hungarian cases (:mod:`refpts_env.fusion._association_kernels`) run
compiled; the numpy code is their reference and the path without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from refpts_env.frozen import frozen_record
from refpts_env.fusion.association import FEW_LIMITS, _hungarian, assign
from refpts_env.fusion.config import PlausibilityConfig
from refpts_env.fusion.neighbors import radius_pairs_xy
from refpts_env.kernels import association_kernels, prepare_kernels
from refpts_env.types import ObjectSet

if TYPE_CHECKING:
    from refpts_env.fusion.received import Message


@dataclass(frozen=True, eq=False)
class SenderReport:
    """What a sender claimed last time, in the world frame as the sender believed it."""

    measured_at: float
    xy: np.ndarray  # (N, 2)
    vel: np.ndarray | None  # (N, 2) or None if velocity was not sent
    origin: tuple[float, float] = (0.0, 0.0)  # the sender's believed position (line-of-sight origin)


def norm_exceeds(x: np.ndarray, y: np.ndarray, limit: float) -> np.ndarray:
    """(N,) bool ``np.hypot(x, y) > limit``, exactly, with ``hypot`` only where it could matter.

    ``hypot`` is a scalar libm call per element; the squared norm (vectorized) differs from it by a
    few ulps, so it settles every element except those within a relative 1e-9 of the limit.
    """
    hi, lo = norm_bounds(limit)
    kernels = prepare_kernels()
    if kernels is not None and _columns(x, y) and isinstance(hi, float):
        out, near = kernels.norm_exceeds(x, y, hi, lo)
        if not near:
            return out
    with np.errstate(over="ignore"):  # huge values square to inf: "exceeds", as hypot says
        n2 = x * x + y * y
    out = n2 > hi
    near = ((n2 >= lo) & ~out).nonzero()[0]
    if near.size:
        out[near] = np.hypot(x[near], y[near]) > limit
    return out


def _columns(x: object, y: object) -> bool:
    """``x`` and ``y`` are float64 arrays of one dimension and the same length (what the kernel takes)."""
    return (
        type(x) is np.ndarray
        and type(y) is np.ndarray
        and x.dtype == np.float64
        and y.dtype == np.float64
        and x.ndim == 1
        and x.shape == y.shape
    )


def norm_bounds(limit: float) -> tuple[float, float]:
    """:func:`norm_exceeds`' bounds of the squared norm: above the first it exceeds ``limit``; from the second
    up to the first ``hypot`` decides."""
    lim2 = limit * limit
    return lim2 * (1.0 + 1e-9), lim2 * (1.0 - 1e-9)


def range_violation(objects: ObjectSet, cfg: PlausibilityConfig) -> np.ndarray:
    """(N,) bool: points farther than the maximum sensing range from the sender (check a)."""
    return norm_exceeds(objects.pos[:, 0], objects.pos[:, 1], cfg.max_sensing_range_m)


def motion_violation(
    current: SenderReport, previous: SenderReport | None, cfg: PlausibilityConfig, assignment: str = "hungarian"
) -> np.ndarray:
    """(N,) bool: points of ``current`` whose motion is physically impossible (check b).

    A point fails if its claimed speed exceeds ``v_max``; or if, associated one-to-one with a point of
    the same sender's previous report (cost: distance to that point's constant-velocity prediction,
    gate ``v_max * dt + pos_tol``), its position differs from the trapezoidal prediction
    ``x_prev + 0.5 (v_prev + v_now) dt`` by more than ``pos_tol + 0.5 a_max dt^2`` across the sender's
    line of sight (plus ``range_tol_frac`` / ``cross_tol_frac`` times the point's range from the sender along /
    across it: an ellipse), or its velocity
    changed by more than ``a_max dt`` plus a velocity-noise allowance ``pos_tol / max(dt, 0.1)``.
    The check needs velocities in both reports: without them a jump cannot be told from an object
    that left and a new one that appeared. Known false alarm: an honest object vanishing while a new
    one appears within the gate of its prediction in the same frame.
    """
    kernels = association_kernels()  # (check (b)'s kernels live with the matching they call)
    if kernels is not None:
        done = _motion_compiled(kernels, current, previous, cfg, assignment)
        if done is not None:
            return done
    n = current.xy.shape[0]
    bad = np.zeros(n, bool)
    if current.vel is not None:
        bad |= norm_exceeds(current.vel[:, 0], current.vel[:, 1], cfg.v_max)
    if previous is None or previous.xy.shape[0] == 0 or n == 0:
        return bad
    dt = current.measured_at - previous.measured_at
    if not (0.0 < dt <= cfg.history_max_age_s):
        return bad
    radius = cfg.v_max * dt + cfg.pos_tol_m
    if current.vel is None or previous.vel is None:
        return bad
    # Column by column (row gathers of (N, 2) arrays are slow in numpy); the same arithmetic per element.
    cx, cy = current.xy[:, 0], current.xy[:, 1]
    px, py = previous.xy[:, 0], previous.xy[:, 1]
    pvx, pvy = previous.vel[:, 0], previous.vel[:, 1]
    i, j, d = radius_pairs_xy(cx, cy, px + pvx * dt, py + pvy * dt, radius, sort=False)
    if i.size == 0:
        return bad
    # Pairs in any order: ties by index give what the sorted pairs gave.
    r, c = assign(i, j, d, n, previous.xy.shape[0], assignment, check=False, ties="index")  # type: ignore[arg-type]
    vnx, vny = current.vel[:, 0][r], current.vel[:, 1][r]
    vpx, vpy = pvx[c], pvy[c]
    xr, yr = cx[r], cy[r]
    ex = xr - (px[c] + 0.5 * (vpx + vnx) * dt)  # error to the trapezoidal prediction
    ey = yr - (py[c] + 0.5 * (vpy + vny) * dt)
    tol = cfg.pos_tol_m + 0.5 * cfg.a_max * dt * dt
    lx, ly = xr - float(current.origin[0]), yr - float(current.origin[1])  # line of sight
    rng = np.hypot(lx, ly)
    den = np.maximum(rng, 1e-9)
    ux, uy = lx / den, ly / den
    along = ex * ux + ey * uy
    across = ex * uy - ey * ux
    # Elliptic tolerance: semi-axes tol + range_tol_frac * range (along) and tol + cross_tol_frac * range.
    a_tol = tol + cfg.range_tol_frac * rng
    c_tol = tol + cfg.cross_tol_frac * rng
    outside = (along / a_tol) ** 2 + (across / c_tol) ** 2 > 1.0
    dvx, dvy = vnx - vpx, vny - vpy
    acc = np.sqrt(dvx * dvx + dvy * dvy)  # what np.linalg.norm(axis=1) computes
    vel_tol = cfg.a_max * dt + cfg.pos_tol_m / max(dt, 0.1)
    bad[r] |= outside | (acc > vel_tol)
    return bad


def _f64(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    """Both arrays (None: absent) are float64 (the kernels' arithmetic is numpy's only for float64)."""
    # (the identity test first: this runs on every motion check, and float64's dtype is nearly always that one)
    return (a is None or a.dtype is _F64 or a.dtype == _F64) and (b is None or b.dtype is _F64 or b.dtype == _F64)


def _motion_compiled(
    kernels: ModuleType, current: SenderReport, previous: SenderReport | None, cfg: PlausibilityConfig, assignment: str
) -> np.ndarray | None:
    """:func:`motion_violation` with the row-wise steps compiled (``kernels.motion_pairs`` and ``motion_finish``),
    the association by :func:`assign` (the Hungarian one's common cases inside ``motion_pairs``); None where
    the numpy path must decide (a speed at its limit, pairs beyond the all-distances search, arrays that are
    not float64)."""
    n = current.xy.shape[0]
    cv = current.vel
    full = False
    dt = radius = tol = vel_tol = 0.0
    if previous is not None and previous.xy.shape[0] and n and cv is not None and previous.vel is not None:
        dt = current.measured_at - previous.measured_at
        if 0.0 < dt <= cfg.history_max_age_s:
            full = True
    if cv is None:
        return np.zeros(n, bool)  # (what every exit of the numpy path returns)
    if not _f64(current.xy, cv) or (full and not _f64(previous.xy, previous.vel)):  # type: ignore[union-attr]
        return None
    ox = oy = 0.0
    rng = _NO_ROWS
    if full:
        radius = cfg.v_max * dt + cfg.pos_tol_m
        m = previous.xy.shape[0]  # type: ignore[union-attr]
        if not 0.0 < radius < np.inf or n * m > _PAIRS_MAX or assignment not in ("hungarian", "greedy"):
            return None
        tol = cfg.pos_tol_m + 0.5 * cfg.a_max * dt * dt
        vel_tol = cfg.a_max * dt + cfg.pos_tol_m / max(dt, 0.1)
        ox, oy = float(current.origin[0]), float(current.origin[1])
        rng = np.hypot(current.xy[:, 0] - ox, current.xy[:, 1] - oy)
    v_hi, v_lo = norm_bounds(cfg.v_max)
    hung = assignment == "hungarian"
    par = np.array(
        [dt, radius, v_hi, v_lo, tol, cfg.range_tol_frac, cfg.cross_tol_frac, vel_tol, full, True, ox, oy, hung],
        float,
    )
    pxy = previous.xy if full else _NO_XY  # type: ignore[union-attr]
    pv = previous.vel if full else _NO_XY  # type: ignore[union-attr]
    bad, near, i, j, d, done = kernels.motion_pairs(current.xy, cv, pxy, pv, rng, par, FEW_LIMITS)
    if near:
        return None
    if not done:
        if hung and i.size:  # (assign's checks are moot: the kernel's distinct int64 pairs)
            r, c = _hungarian(i, j, d, n, pxy.shape[0], distinct=True, by_index=True)
        else:
            r, c = assign(i, j, d, n, pxy.shape[0], assignment, check=False, ties="index")  # type: ignore[arg-type]
        kernels.motion_finish(current.xy, cv, pxy, pv, rng, r, c, par, bad)
    return bad


_NO_ROWS = np.zeros(0)
_F64 = np.dtype(np.float64)
_NO_XY = np.zeros((0, 2))
#: The compiled check compares all distances up to this many (as radius_pairs_xy does at these sizes); any
#: search gives the same pairs, and the association with ``ties="index"`` does not depend on their order.
_PAIRS_MAX = 8192

#: A report's content as a dictionary key: measurement time, origin, position and velocity bytes.
ReportKey = tuple[float, tuple[float, float], bytes, bytes | None]


def report_key(report: SenderReport) -> ReportKey:
    """Everything :func:`motion_violation` reads of ``report``, as exact bytes (equal keys: equal inputs)."""
    vel = None if report.vel is None else report.vel.tobytes()
    return (report.measured_at, report.origin, report.xy.tobytes(), vel)


class MotionCheckCache:
    """Results of :func:`motion_violation` by the content of its two reports, shared by the receivers of one
    pipeline (one plausibility configuration and assignment).

    A broadcast reaches every receiver with the same points, so receivers that hold the same previous
    report of a sender check the same pair of reports: the check is a pure function of them, so it runs
    once per pair, not once per receiver. Keys are the reports' exact bytes (:func:`report_key`): a
    receiver that missed a message, or got only part of one, holds another report and gets its own
    result. The cached results are read-only.

    Args:
        max_entries: results kept (oldest dropped first); a frame needs one per sender and distinct pair.
    """

    def __init__(self, max_entries: int = 256) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self.max_entries = int(max_entries)
        self._setting: tuple[PlausibilityConfig, str] | None = None
        self._results: dict[tuple[ReportKey, ReportKey], np.ndarray] = {}
        self.hits = 0
        self.misses = 0

    def violation(
        self,
        current: SenderReport,
        current_key: ReportKey,
        previous: SenderReport,
        previous_key: ReportKey,
        cfg: PlausibilityConfig,
        assignment: str,
    ) -> np.ndarray:
        """``motion_violation(current, previous, cfg, assignment)``, from the cache when this pair was checked.

        Raises:
            ValueError: a cache used with two configurations or assignments.
        """
        if self._setting is None:
            self._setting = (cfg, assignment)
        elif cfg is not self._setting[0] or assignment != self._setting[1]:
            raise ValueError("a MotionCheckCache serves one plausibility configuration and assignment")
        key = (current_key, previous_key)
        bad = self._results.get(key)
        if bad is None:
            self.misses += 1
            bad = motion_violation(current, previous, cfg, assignment)
            bad.flags.writeable = False
            if len(self._results) >= self.max_entries:
                del self._results[next(iter(self._results))]
            self._results[key] = bad
        else:
            self.hits += 1
        return bad

    def clear(self) -> None:
        """Forget every result."""
        self._results.clear()


class SenderHistory:
    """Each sender's previous report (world frame, as the sender believed it), for check (b).

    Args:
        cache: results shared with other receivers' histories (None: every check runs here).
    """

    def __init__(self, cache: MotionCheckCache | None = None) -> None:
        self._last: dict[int, SenderReport] = {}
        self._keys: dict[int, ReportKey] = {}
        self._cache = cache

    def clear(self) -> None:
        """Forget every sender's report (episode reset)."""
        self._last.clear()
        self._keys.clear()

    def check(
        self,
        pts: ObjectSet,
        sid: np.ndarray,
        msgs: list[Message],
        has_vel: np.ndarray,
        cfg: PlausibilityConfig,
        assignment: str,
    ) -> np.ndarray:
        """(N,) bool: check (b) on the points of every message, then remember each newer report.

        Args:
            pts: the messages' points still in play, in the senders' frames, message by message.
            sid: (N,) the message of each row (non-decreasing).
            msgs: this frame's messages (one per sender); a message left without points still
                replaces its sender's report.
            has_vel: (len(msgs),) the message carries velocities.
            cfg: the plausibility settings.
            assignment: how points are associated with the previous report.

        The world-frame reports and the speed test are computed for all messages at once; only a
        message newer than its sender's usable last report needs :func:`motion_violation`.
        """
        wxy, wv = world_rows(pts.pos[:, :2], pts.vel, msgs, sid)
        bad = has_vel[sid] & norm_exceeds(wv[:, 0], wv[:, 1], cfg.v_max)
        counts = np.bincount(sid, minlength=len(msgs))
        return self.check_world(wxy, wv, bad, counts.tolist(), msgs, has_vel.tolist(), cfg, assignment)

    def check_world(
        self,
        wxy: np.ndarray,
        wv: np.ndarray,
        bad: np.ndarray,
        counts: list[int],
        msgs: list[Message],
        has_vel: list[bool],
        cfg: PlausibilityConfig,
        assignment: str,
    ) -> np.ndarray:
        """:meth:`check` from the world-frame rows (:func:`world_rows`) and their speed test.

        Args:
            wxy, wv: (N, 2) the points' world-frame positions and velocities, message by message.
            bad: (N,) the speed test (rows with velocities); updated in place and returned.
            counts: rows per message; has_vel: the message carries velocities.
            msgs, cfg, assignment: as for :meth:`check`.
        """
        last, keys, cache = self._last, self._keys, self._cache  # (looked up once, not per message)
        b = 0
        for k, m in enumerate(msgs):
            a = b
            b += counts[k]
            pose = m.pose
            report = frozen_record(  # (SenderReport(...) without the frozen __init__: one per message and receiver)
                SenderReport,
                measured_at=float(m.measured_at),
                xy=wxy[a:b],
                vel=wv[a:b] if has_vel[k] else None,
                origin=(float(pose.x), float(pose.y)),
            )
            prev = last.get(m.sender)
            if prev is None or m.measured_at > prev.measured_at:
                if cache is None:
                    if prev is not None:
                        bad[a:b] = motion_violation(report, prev, cfg, assignment)
                else:
                    key = report_key(report)
                    if prev is not None:
                        bad[a:b] = cache.violation(report, key, prev, keys[m.sender], cfg, assignment)
                    keys[m.sender] = key
                last[m.sender] = report
            # else: a repeat of what was already checked; the speed test above is all that applies.
        return bad


def world_rows(xy: np.ndarray, vel: np.ndarray, msgs: list[Message], sid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame positions and velocities of rows that each lie in the frame of their message's pose.

    :func:`refpts_env.geometry.local_to_world_xy` and :func:`~refpts_env.geometry.rotate_xy` written
    out row-wise, with each row's own pose: the same arithmetic element by element, so bit-identical
    to calling them per message (``tests/test_fusion.py`` compares them), but one pass for all
    senders instead of two calls per sender, which cost several times the whole check at 8 senders
    x 50 points.
    """
    yaw = np.array([m.pose.yaw for m in msgs])
    c, s = np.cos(yaw)[sid], np.sin(yaw)[sid]
    x, y = xy[:, 0], xy[:, 1]
    n = xy.shape[0]
    wxy = np.empty((n, 2))
    wxy[:, 0] = np.array([m.pose.x for m in msgs])[sid] + c * x - s * y
    wxy[:, 1] = np.array([m.pose.y for m in msgs])[sid] + s * x + c * y
    vx, vy = vel[:, 0], vel[:, 1]
    wv = np.empty((n, 2))
    wv[:, 0] = c * vx - s * vy
    wv[:, 1] = s * vx + c * vy
    return wxy, wv
