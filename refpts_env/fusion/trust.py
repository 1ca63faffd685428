"""Misbehaviour detection: what the ego can see itself, per-sender trust learned online, F2MD-style sender checks.

Plausibility checks (a) range and (b) motion judge each sender on its own. A liar whose points are
plausible on their own, such as a phantom stopped car placed ahead of the ego, passes both. What
gives it away is the ego's own sensor: where the ego has a clear view, a real car is seen, and a
phantom is not. Three pieces:

* :class:`EgoView`: where the ego has a clear view. Inside its detector's region and closer than
  ``certain_range_m``, and not hidden (line of sight, across a car's width) behind anything the ego
  detected itself or behind a building of the static map. Called on ego-frame points, it says where
  the ego has a clear view and *sees nothing* within ``trust_gate_m``: a contradiction. It also serves
  check (c). For the trust evidence a sender's point counts as seen when an own detection lies in an
  ellipse around it, ``trust_gate_m`` plus ``range_tol_frac`` (along the sender's line of sight) or
  ``cross_tol_frac`` (across it) times the point's range from its sender.
* Per-sender trust (:class:`MisbehaviourScreen`, ``check_trust``): every frame each sender's points are
  confirmed (an ego detection near) or contradicted (clear view, nothing near); the sender's claimed
  pose is checked the same way against the ego's detections of that sender. Evidence decays by
  ``trust_decay`` per frame; trust = (confirmed + 1) / (confirmed + 1 + ``trust_contradiction_weight``
  x contradicted). With ``trust_quarantine`` (off by default), a sender with trust below ``trust_threshold``
  and at least ``trust_min_contradictions`` contradictions is quarantined: all its points are dropped
  (counted as check (c) rejections), also where the ego cannot see, until its evidence decays; off, because
  a liar may be the only witness of a real hazard. A sender that has not yet earned trust (at least
  ``trust_min_confirmed`` confirmations and trust at least ``trust_established``) is on probation: the
  points the ego contradicts are dropped one by one; an established sender's are kept (they are what
  V2V is for: objects the ego missed). An ego whose sensor has not detected anything yet this
  episode is no witness (a blind sensor would otherwise condemn every honest sender): it collects no
  evidence, and its evidence does not decay, until it has.
* Sender checks after F2MD (``check_sender``; VeReMi: range and speed checks catch different attacks):
  a claimed sender position farther than ``max_plausible_range_m`` from the ego (counted as range
  rejections), or one that moved faster than ``v_max`` or turned more than ``max_heading_change_deg``
  since the sender's previous message (counted as motion rejections), drops the message's points and
  counts as a contradiction.

Cost: the ego's own missed detections in clear view are contradictions of honest senders; the study
``experiments/adversarial.py`` reports honest points rejected per frame beside the attacks stopped.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from refpts_env.fusion._arrays import any_set
from refpts_env.fusion.align import VisibleRegion, deg2rad
from refpts_env.fusion.config import PlausibilityConfig
from refpts_env.fusion.neighbors import radius_pairs_xy
from refpts_env.fusion.received import ReceivedRefPts
from refpts_env.fusion.result import FusionStats
from refpts_env.geometry import box_corners, world_to_local_xy, wrap_angle
from refpts_env.kernels import f64, trust_kernels
from refpts_env.types import ObjectSet, Pose

if TYPE_CHECKING:
    from refpts_env.fusion.prepare import Senders

#: Half the width of the object whose line of sight is tested (a car: three rays across 1.8 m).
HALF_WIDTH_M = 0.9
#: A sender's claimed pose is checked against the ego's detections only from messages at most this old
#: (this frame's: older ones describe where the sender was, not where the ego sees it now).
POSE_MAX_AGE_S = 0.15
_EPS = 1e-9
#: Up to this many (point, detection) pairs the dense tests are as fast as the sparse ones ...
_DENSE_PAIRS = 8192
#: ... and up to this many (ray, segment) pairs.
_DENSE_RAYS = 16384
_NEXT_CORNER = np.array([1, 2, 3, 0])
_TWO_PI = 2.0 * np.pi
_BATCH_SENDERS = 4  # from this many senders the batched norms of the sender checks cost less than the loop
_COMPILED_SENDERS = 2  # ... and from this many senders their compiled verdicts (one sender: the loop is as fast)
_FLOATS = (float, np.float64)
_F64 = np.dtype(np.float64)
_NO_FRAME = (0.0, 0.0, 1.0, 0.0)  # evidence_rows' frame of claims already in the ego frame
_NAN = float("nan")
_FLOAT_TYPES = frozenset(_FLOATS)  # the types of the sender checks' inputs that sender_verdicts takes
_I64 = np.dtype(np.int64)  # coordinate types whose arithmetic here is numpy's float64 arithmetic


def _segments(own: ObjectSet, occluders_local: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Blocking segments (K, 2) starts and ends: each own detection's box edges, each polygon's edges."""
    starts, ends = [], []
    if len(own):
        kernels = trust_kernels()
        if kernels is not None:
            a, b = kernels.box_edges(f64(own.pos), np.cos(own.yaw), np.sin(own.yaw), f64(own.size))
        else:
            c = box_corners(own.pos[:, :2], own.yaw, own.size[:, 0], own.size[:, 1])  # (N, 4, 2)
            a, b = c.reshape(-1, 2), c.take(_NEXT_CORNER, axis=1).reshape(-1, 2)  # np.roll(c, -1, axis=1)
        if not occluders_local:
            return a, b
        starts.append(a)
        ends.append(b)
    for poly in occluders_local:
        starts.append(poly)
        ends.append(np.roll(poly, -1, axis=0))
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(starts), np.concatenate(ends)


def _owner(own: ObjectSet) -> np.ndarray:
    """(K,) which own detection each box edge belongs to (-1 for the static map)."""
    return np.repeat(np.arange(len(own)), 4)


def ray_hits(targets: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(M, K) bool: the segment from the origin to target i crosses segment ``a[k] -> b[k]`` strictly
    before the target (vectorized 2-D segment intersection; parallel segments never cross)."""
    d = b - a  # (K, 2)
    den = targets[:, None, 0] * d[None, :, 1] - targets[:, None, 1] * d[None, :, 0]  # r x s
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[None, :, 0] * d[None, :, 1] - a[None, :, 1] * d[None, :, 0]) / den  # along the ray
        u = (a[None, :, 0] * targets[:, None, 1] - a[None, :, 1] * targets[:, None, 0]) / den  # along the edge
    return (np.abs(den) > _EPS) & (t > _EPS) & (t < 1.0 - 1e-6) & (u >= 0.0) & (u <= 1.0)


def _edge_bounds(a: np.ndarray, b: np.ndarray, t_max: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Per segment: a lower bound of its distance from the origin, and the error bound ``E`` of a crossing.

    Where :func:`ray_hits` says a ray to ``T`` (``|T| <= t_max``) crosses segment ``a -> b``, the
    computed ``t``, ``u`` put a point on the segment (``u`` in [0, 1]) within ``E`` of the point
    ``t T`` (``0 < t < 1``) of the ray: exactly, ``a D + U d - N T = 0`` for the cross products
    ``N = a x d``, ``D = T x d``, ``U = a x T``; each is computed within ``2 sqrt(2) eps`` times the
    product of its operands' norms (eps = 2^-53), and ``|D| > 1e-9`` for a crossing, so
    ``E <= 8.5 eps |a| |T| |d| / 1e-9 < 1e-6 |a| |T| |d|``. With a margin on every term, a
    segment whose distance from the origin exceeds ``|T| + E``, or whose directions (as seen from the
    origin, widened by ``asin(E / distance)``) miss ``T``'s, is never crossed: the ray tests can
    skip it and still say exactly what :func:`ray_hits` says. None: some bound is not finite.
    """
    la = np.hypot(a[:, 0], a[:, 1])
    lb = np.hypot(b[:, 0], b[:, 1])
    ld = np.hypot(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])
    err = 1e-6 * (np.maximum(la, lb) + 1.0) * (t_max + 1.0) * (ld + 1.0) + 1e-9
    low = np.minimum(la, lb) - 0.5 * ld - 1e-9 * (la + lb + ld) - 1e-12  # every point of the segment is farther
    if not (np.isfinite(err).all() and np.isfinite(low).all()):
        return None
    return low, err


def hit_pairs(targets: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``ray_hits(targets, a, b).nonzero()`` without the dense (M, K) matrix (any order).

    Only the pairs the bounds of :func:`_edge_bounds` cannot rule out are tested, each with
    :func:`ray_hits`' arithmetic (element for element the same operations, so the same booleans).
    Candidates come from each segment's window of directions over the rays sorted by direction;
    segments near the origin (too wide a window) pair with every ray. Falls back to the dense
    test where a bound is not finite.
    """
    n_r, n_k = len(targets), len(a)
    if n_r == 0 or n_k == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    tx, ty = targets[:, 0], targets[:, 1]
    tn = np.hypot(tx, ty)
    t_max = float(tn.max())
    bounds = _edge_bounds(a, b, t_max) if np.isfinite(t_max) else None
    if bounds is None:
        r, k = ray_hits(targets, a, b).nonzero()
        return r, k
    low, err = bounds
    reach = (low <= t_max * (1.0 + 1e-9) + err).nonzero()[0]  # segments some ray may reach
    if reach.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo_k, err_k = low[reach], err[reach]
    ax, ay, bx, by = a[reach, 0], a[reach, 1], b[reach, 0], b[reach, 1]
    th_a = np.arctan2(ay, ax)
    span = np.arctan2(by, bx) - th_a
    span = np.where(span > np.pi, span - 2.0 * np.pi, np.where(span < -np.pi, span + 2.0 * np.pi, span))
    with np.errstate(invalid="ignore", divide="ignore"):
        half = 0.5 * np.abs(span) + np.arcsin(np.minimum(err_k / lo_k, 1.0)) + 1e-9
    narrow = (lo_k > 2.0 * err_k) & (half < 3.0)  # the window is a proper arc (< 2 pi)
    th = np.arctan2(ty, tx)
    order = th.argsort()
    ths = th[order]
    ext = np.concatenate([ths - 2.0 * np.pi, ths, ths + 2.0 * np.pi])  # windows may wrap around +-pi
    nk = narrow.nonzero()[0]
    mid = th_a[nk] + 0.5 * span[nk]
    s0 = ext.searchsorted(mid - half[nk], "left")
    cnt = ext.searchsorted(mid + half[nk], "right") - s0
    ends = cnt.cumsum()
    total = int(ends[-1]) if ends.size else 0
    ri = (order[(np.arange(total) + (s0 - (ends - cnt)).repeat(cnt)) % n_r]) if total else np.zeros(0, np.int64)
    ki = nk.repeat(cnt)
    wide = (~narrow).nonzero()[0]
    if wide.size:
        ri = np.concatenate([ri, np.tile(np.arange(n_r), wide.size)])
        ki = np.concatenate([ki, wide.repeat(n_r)])
    keep = (lo_k[ki] <= tn[ri] * (1.0 + 1e-9) + err_k[ki]).nonzero()[0]  # within that ray's reach
    ri, ki = ri[keep], reach[ki[keep]]
    # ray_hits' arithmetic on the candidate pairs.
    px, py = tx[ri], ty[ri]
    a0, a1 = a[ki, 0], a[ki, 1]
    d = b - a
    d0, d1 = d[ki, 0], d[ki, 1]
    den = px * d1 - py * d0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a0 * d1 - a1 * d0) / den
        u = (a0 * py - a1 * px) / den
    hit = ((np.abs(den) > _EPS) & (t > _EPS) & (t < 1.0 - 1e-6) & (u >= 0.0) & (u <= 1.0)).nonzero()[0]
    return ri[hit], ki[hit]


def near_matrix(xy: np.ndarray, own_xy: np.ndarray, gate: float | np.ndarray) -> np.ndarray:
    """(M, N) bool: own detection j lies within ``gate`` (scalar or (M,)) of point i."""
    if len(own_xy) == 0:
        return np.zeros((len(xy), 0), bool)
    d2 = (xy[:, None, 0] - own_xy[None, :, 0]) ** 2 + (xy[:, None, 1] - own_xy[None, :, 1]) ** 2
    g = np.asarray(gate, float).reshape(-1, 1) if np.ndim(gate) else float(gate)
    return d2 < g * g


def near_any(xy: np.ndarray, own_xy: np.ndarray, gate: float) -> np.ndarray:
    """(M,) bool ``near_matrix(xy, own_xy, gate).any(axis=1)`` (scalar ``gate``), sparse when large.

    Large inputs take the candidate pairs of a radius query (the gate widened by a margin far above
    rounding) and test them with :func:`near_matrix`'s arithmetic, so the booleans are the same.
    """
    m, n = len(xy), len(own_xy)
    if n == 0:
        return np.zeros(m, bool)
    if m * n <= _DENSE_PAIRS:
        kernels = trust_kernels()
        if kernels is None:
            return near_matrix(xy, own_xy, gate).any(axis=1)
        out = np.empty(m, bool)
        g = float(gate)
        kernels.near_any(f64(xy), f64(own_xy), g * g, out)
        return out
    g = float(gate)
    x, y, ox, oy = xy[:, 0], xy[:, 1], own_xy[:, 0], own_xy[:, 1]
    i, j, _ = radius_pairs_xy(x, y, ox, oy, g * (1.0 + 1e-7) + 1e-9, sort=False)
    out = np.zeros(m, bool)
    out[i[((x[i] - ox[j]) ** 2 + (y[i] - oy[j]) ** 2 < g * g).nonzero()[0]]] = True
    return out


class EgoView:
    """Where the ego has a clear view this frame, from its own detections and the static map.

    Args:
        region: the ego detector's visible region.
        own: the ego's detections (ego frame).
        ego_pose: the ego's believed pose (to bring the map's occluders into the ego frame).
        occluders: static occluder polygons, world frame (buildings of the map); may be empty.
        cfg: the plausibility settings (``certain_range_m``, ``trust_gate_m``).
    """

    def __init__(
        self,
        region: VisibleRegion,
        own: ObjectSet,
        ego_pose: Pose | None,
        occluders: Sequence[np.ndarray],
        cfg: PlausibilityConfig,
    ) -> None:
        self.region = region
        self.own = own
        self.cfg = cfg
        self._pose = ego_pose
        self._occluders = occluders
        self._edges: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # built on first use
        self._own_xy = own.pos[:, :2]

    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Blocking segments' starts, ends and owners (see :func:`_segments`, :func:`_owner`), built once."""
        if self._edges is None:
            own, pose = self.own, self._pose
            local = [world_to_local_xy(np.asarray(p, float), pose) for p in self._occluders] if pose else []
            a, b = _segments(own, local)
            owner = _owner(own)
            if len(a) > owner.size:
                owner = np.concatenate([owner, np.full(len(a) - owner.size, -1)])
            self._edges = (a, b, owner)
        return self._edges

    def _edge_buffers(
        self,
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], bool, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """The blocking segments for ``screen_evidence``: ``(edges, build, boxes)``. Where they are not built yet
        and there is no static map, ``edges`` are empty buffers (4N rows) for the kernel to fill from ``boxes``
        (the own boxes' centres, yaw's cosine and sine, sizes) only if a ray test needs them (``build``);
        else :meth:`_segments` (built once)."""
        if self._edges is None and not (self._occluders and self._pose):
            own, n4 = self.own, 4 * len(self.own)
            boxes = (f64(own.pos), np.cos(own.yaw), np.sin(own.yaw), f64(own.size))
            return (np.empty((n4, 2)), np.empty((n4, 2)), np.empty(n4, np.int64)), True, boxes
        a, b, owner = self._segments()
        return (f64(a), f64(b), owner), False, _NO_BOXES

    def visible(self, xy: np.ndarray) -> np.ndarray:
        """(M,) bool: a car-sized object at each ego-frame point would be in clear view of the ego.

        Inside the region, closer than ``certain_range_m``, and no ray (centre and both sides) blocked by
        an own detection other than one near that point itself, or by the static map.
        """
        xy, rng, ok = self._in_range(xy)
        idx = ok.nonzero()[0]
        if idx.size == 0:
            return ok
        a, b, owner = self._segments()
        if len(a) == 0:
            return ok
        p = xy[idx]
        kernels = trust_kernels()
        if kernels is not None:
            out = np.empty(idx.size, bool)
            g = float(self.cfg.trust_gate_m)
            kernels.blocked(f64(p), f64(rng[idx]), HALF_WIDTH_M, f64(a), f64(b), owner, f64(self._own_xy), g, out)
            ok[idx[out]] = False
            return ok
        return self._visible_numpy(ok, idx, p, rng, a, b, owner)

    def _in_range(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`visible`'s points as (M, 2) floats, their ranges, and whether each is inside the region and
        the certain range (before the ray tests)."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        rng = np.hypot(xy[:, 0], xy[:, 1])
        return xy, rng, self._ranged(xy, rng)

    def _ranged(self, xy: np.ndarray, rng: np.ndarray) -> np.ndarray:
        """:meth:`_in_range`'s test of float64 points (M, 2) whose ranges ``np.hypot(x, y)`` the caller has."""
        region = self.region  # (a VisibleRegion reuses the ranges; any other region decides itself)
        inside = region.contains_ranged(xy, rng) if type(region) is VisibleRegion else region.contains(xy)
        return inside & (rng < self.cfg.certain_range_m) & (rng > 0.5)

    def _visible_numpy(
        self,
        ok: np.ndarray,
        idx: np.ndarray,
        p: np.ndarray,
        rng: np.ndarray,
        a: np.ndarray,
        b: np.ndarray,
        owner: np.ndarray,
    ) -> np.ndarray:
        """:meth:`visible`'s ray tests in numpy, dense or on the crossings alone (no numba; the kernel's reference)."""
        m = idx.size
        side = np.column_stack([-p[:, 1], p[:, 0]]) / np.maximum(rng[idx], _EPS)[:, None] * HALF_WIDTH_M
        targets = np.concatenate([p, p + side, p - side])
        if 3 * m * len(a) <= _DENSE_RAYS:
            hit = ray_hits(targets, a, b).reshape(3, m, -1)
            own_edge = owner >= 0
            if own_edge.all():  # (no static map: no masked gather and write-back of the hits)
                hit &= ~near_matrix(p, self._own_xy, self.cfg.trust_gate_m)[:, owner][None]
            elif own_edge.any():  # edges of an own detection near the target do not hide it (it is the target)
                near = near_matrix(p, self._own_xy, self.cfg.trust_gate_m)  # (m, N)
                hit[:, :, own_edge] &= ~near[:, owner[own_edge]][None]
            ok[idx[hit.any(axis=(0, 2))]] = False
            return ok
        # The same test on the crossings alone (hit_pairs), the own-edge exception pair by pair.
        r, k = hit_pairs(targets, a, b)
        pt = r % m
        o = owner[k]
        e = (o >= 0).nonzero()[0]
        if e.size:
            g = float(self.cfg.trust_gate_m)
            pe, oe = pt[e], o[e]
            near = (p[pe, 0] - self._own_xy[oe, 0]) ** 2 + (p[pe, 1] - self._own_xy[oe, 1]) ** 2 < g * g
            if near.any():
                blocks = np.ones(r.size, bool)
                blocks[e[near]] = False
                pt = pt[blocks]
        ok[idx[pt]] = False
        return ok

    def seen_near(self, xy: np.ndarray, gate: float | np.ndarray | None = None) -> np.ndarray:
        """(M,) bool: an own detection lies within ``gate`` (default ``trust_gate_m``) of each point."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        g = self.cfg.trust_gate_m if gate is None else gate
        if not np.ndim(g):
            return near_any(xy, self._own_xy, float(g))
        near = near_matrix(xy, self._own_xy, g)
        return near.any(axis=1) if near.shape[1] else np.zeros(len(xy), bool)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        """(M,) bool: clear view and nothing seen within ``trust_gate_m``: the ego contradicts a point there."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        kernels = trust_kernels()
        n = len(self._own_xy)
        if kernels is not None and n > 0 and len(xy) * n <= _DENSE_PAIRS:  # (seen_near's dense compiled test)
            # Both tests in one compiled call (no sender points: evidence's ellipses test none).
            pts, rng, ok = self._in_range(xy)
            a, b, owner = self._segments() if ok.any() else _NO_EDGES
            vis, seen = np.empty(len(pts), bool), np.empty(len(pts), bool)
            g = float(self.cfg.trust_gate_m)
            kernels.evidence(
                pts, f64(rng), ok, HALF_WIDTH_M, f64(a), f64(b), owner, f64(self._own_xy), g, g * g, 0,
                _NO_EDGES[0], _NO_EDGES[0], _NO_R, 0.0, 0.0, 0.0, vis, seen, _NO_NEAR,
            )  # fmt: skip
            return vis & ~seen
        return self.visible(xy) & ~self.seen_near(xy)


@dataclass
class _Trust:
    """One sender's decayed evidence and its last plausible claimed pose (and when it was claimed)."""

    confirmed: float = 0.0
    contradicted: float = 0.0
    last_t: float = -np.inf
    last_pose: tuple[float, float, float] | None = None

    def score(self, weight: float) -> float:
        return (self.confirmed + 1.0) / (self.confirmed + 1.0 + weight * self.contradicted)


def _quarantined(s: _Trust, cfg: PlausibilityConfig) -> bool:
    """:meth:`MisbehaviourScreen.quarantined` of a sender with state ``s``."""
    return (
        cfg.trust_quarantine
        and s.contradicted >= cfg.trust_min_contradictions
        and s.score(cfg.trust_contradiction_weight) < cfg.trust_threshold
    )


def _established(s: _Trust, cfg: PlausibilityConfig) -> bool:
    """:meth:`MisbehaviourScreen.established` of a sender with state ``s``."""
    return s.confirmed >= cfg.trust_min_confirmed and s.score(cfg.trust_contradiction_weight) >= cfg.trust_established


class MisbehaviourScreen:
    """Per-ego state of the misbehaviour checks: each sender's trust and last claimed pose.

    Args:
        cfg: the plausibility settings.
    """

    def __init__(self, cfg: PlausibilityConfig) -> None:
        self.cfg = cfg
        self._senders: dict[int, _Trust] = {}
        self._witness = False

    def reset(self) -> None:
        """Forget every sender (episode reset)."""
        self._senders.clear()
        self._witness = False

    def trust(self, sender: int) -> float:
        """A sender's current trust in [0, 1] (1 / (1 + 0) = 1 for a sender never judged)."""
        s = self._senders.get(int(sender))
        return 1.0 if s is None else s.score(self.cfg.trust_contradiction_weight)

    def quarantined(self, sender: int) -> bool:
        """Whether the sender's points are dropped now."""
        s = self._senders.get(int(sender))
        return s is not None and _quarantined(s, self.cfg)

    def established(self, sender: int) -> bool:
        """Whether the sender has earned enough confirmed trust that the ego's misses do not count against
        its points (else it is on probation: points the ego contradicts are dropped)."""
        s = self._senders.get(int(sender))
        return s is not None and _established(s, self.cfg)

    def _standing(self, ids: list[int]) -> tuple[list[int], list[int]]:
        """The senders of ``ids`` (Python ints) that are :meth:`quarantined`, and those of the others that are
        not :meth:`established` (on probation), in one pass over the senders' state."""
        cfg = self.cfg
        trusts = self._senders
        bad: list[int] = []
        probation: list[int] = []
        # _quarantined's and _established's tests inline (the same operations, the score only where they take it)
        quarantine, min_contra, threshold = cfg.trust_quarantine, cfg.trust_min_contradictions, cfg.trust_threshold
        min_conf, established, weight = cfg.trust_min_confirmed, cfg.trust_established, cfg.trust_contradiction_weight
        for sid in ids:
            s = trusts.get(sid)
            if s is None:
                probation.append(sid)
                continue
            conf, contra = s.confirmed, s.contradicted
            if quarantine and contra >= min_contra and (conf + 1.0) / (conf + 1.0 + weight * contra) < threshold:
                bad.append(sid)
            elif not (conf >= min_conf and (conf + 1.0) / (conf + 1.0 + weight * contra) >= established):
                probation.append(sid)
        return bad, probation

    def screen(
        self,
        senders: Senders,
        received: Sequence[ReceivedRefPts],
        own: ObjectSet,
        ego_pose: Pose,
        view: Callable[[np.ndarray], np.ndarray],
        st: FusionStats,
        now: float | None = None,
    ) -> Senders | None:
        """Judge this frame's senders and drop the points of implausible messages and quarantined senders.

        Args:
            senders: the prepared points (ego frame; ``obj.source`` is each point's sender).
            received: this frame's received entries (for the senders' claimed poses).
            own: the ego's detections (ego frame).
            ego_pose: the ego's believed pose.
            view: where the ego would contradict a point (an :class:`EgoView`, or any ``xy -> bool`` clear-view
                callable; only an :class:`EgoView` also judges the senders' claimed poses).
            st: this frame's counts (sender checks add to range/motion, quarantine to line of sight).
            now: current time, seconds (None: the newest ``measured_at`` received).

        Returns:
            The points kept (None: none left).
        """
        cfg = self.cfg
        src = senders.obj.source.astype(np.int64)
        if now is None:
            now = max((float(r.measured_at) for r in received), default=0.0)
        poses = _claimed_poses(received, now, cfg.history_max_age_s)
        drop = self._sender_checks(poses, ego_pose, src, st) if cfg.check_sender else np.zeros(len(src), bool)
        if cfg.check_trust:
            fresh = {k: v for k, v in poses.items() if now - v[0] <= POSE_MAX_AGE_S}
            g_src = _group_sources(senders, src)
            contra = self._collect(senders, src, g_src, poses, fresh, own, ego_pose, view)
            ids = sorted(set(g_src)) if g_src is not None else np.unique(src).tolist()
            bad, probation = self._standing(ids)
            kernels = trust_kernels()
            if kernels is not None and g_src is not None and (bad or probation):
                kept = _kept_compiled(kernels, senders, drop, contra, g_src, bad, probation, st)
                if kept is not _UNDECIDED:
                    return kept  # type: ignore[return-value]
            if bad:
                q = _rows_of(src, bad, senders.group, g_src) & ~drop
                st.n_rejected_los += int(np.count_nonzero(q))
                drop |= q
            # On probation (not established yet): the points the ego contradicts are dropped one by one.
            if probation and any_set(contra):
                q = contra & _rows_of(src, probation, senders.group, g_src) & ~drop
                st.n_rejected_los += int(np.count_nonzero(q))
                drop |= q
        if not any_set(drop):
            return senders
        keep = (~drop).nonzero()[0]
        return take_senders(senders, keep) if keep.size else None

    def _sender_checks(
        self, poses: dict[int, tuple[float, Pose]], ego_pose: Pose, src: np.ndarray, st: FusionStats
    ) -> np.ndarray:
        """F2MD-style checks of each sender's claimed pose; (M,) bool points of failing senders."""
        cfg = self.cfg
        drop = np.zeros(len(src), bool)
        verdicts = self._pose_verdicts(poses, ego_pose)
        for k, (sid, (t, p)) in enumerate(poses.items()):
            s = self._senders.get(sid)
            if s is None:
                s = self._senders[sid] = _Trust()
            if verdicts is not None:
                far, jump = verdicts[k]
            else:
                far = np.hypot(p.x - ego_pose.x, p.y - ego_pose.y) > cfg.max_plausible_range_m
                jump = False
                if s.last_pose is not None and 0.0 < t - s.last_t <= cfg.history_max_age_s:
                    dt = t - s.last_t
                    x0, y0, yaw0 = s.last_pose
                    moved = np.hypot(p.x - x0, p.y - y0) > cfg.v_max * dt + cfg.pos_tol_m
                    turned = abs(float(wrap_angle(p.yaw - yaw0))) > np.deg2rad(cfg.max_heading_change_deg)
                    jump = bool(moved or turned)
            if t > s.last_t and not (far or jump):  # an implausible pose never becomes the reference
                s.last_pose, s.last_t = (p.x, p.y, p.yaw), t
            if far or jump:
                rows = src == sid
                n = int(np.count_nonzero(rows & ~drop))
                if far:
                    st.n_rejected_range += n
                else:
                    st.n_rejected_motion += n
                drop |= rows
                s.contradicted += 1.0
        return drop

    def _pose_verdicts(self, poses: dict[int, tuple[float, Pose]], ego_pose: Pose) -> list[tuple[bool, bool]] | None:
        """Per sender of ``poses`` (in order) :meth:`_sender_checks`' ``(far, jump)`` for all senders at once: one
        ``sender_verdicts`` call (from ``_COMPILED_SENDERS`` senders), or without numba (from ``_BATCH_SENDERS``)
        its norms in two ``np.hypot`` calls instead of two per sender (the same element-wise values); None where
        there are fewer senders, or a coordinate, time or limit is not a float (the per-sender loop then decides).

        Reads each sender's state as :meth:`_sender_checks` finds it: senders are distinct, and each
        sender's own update comes after its verdict.
        """
        kernels = trust_kernels()
        if len(poses) < (_BATCH_SENDERS if kernels is None else _COMPILED_SENDERS):
            return None
        flat = self._verdict_inputs(poses, ego_pose)
        if flat is None:
            return None
        if kernels is None:
            return _numpy_verdicts(flat)
        out = np.empty((len(poses), 2), bool)
        kernels.sender_verdicts(np.array(flat), out)
        return list(map(tuple, out.tolist()))

    def _verdict_inputs(self, poses: dict[int, tuple[float, Pose]], ego_pose: Pose) -> list[float] | None:
        """``sender_verdicts``' inputs as one list: the limits (range, reference age, speed, position tolerance,
        heading change in radians), the ego's position, then per sender of ``poses`` ``(x, y, yaw, t, x0, y0,
        yaw0, t0)``: its claimed pose and time, its state's reference pose and time (NaN where it has none: no
        motion test). None where one is not a float (then the per-sender loop's arithmetic decides)."""
        cfg = self.cfg
        heading = cfg.max_heading_change_deg
        if type(heading) not in _FLOATS:
            return None
        flat = [cfg.max_plausible_range_m, cfg.history_max_age_s, cfg.v_max, cfg.pos_tol_m, deg2rad(heading)]
        flat += (ego_pose.x, ego_pose.y)
        trusts = self._senders
        for sid, (t, p) in poses.items():
            s = trusts.get(sid)
            ref = None if s is None else s.last_pose
            if ref is None:
                flat += (p.x, p.y, p.yaw, t, _NAN, _NAN, _NAN, _NAN)
            else:
                flat += (p.x, p.y, p.yaw, t, *ref, s.last_t)
        return flat if set(map(type, flat)) <= _FLOAT_TYPES else None

    def _dense_tests(
        self,
        kernels: ModuleType,
        view: EgoView,
        pos: np.ndarray,
        src: np.ndarray,
        poses: dict[int, tuple[float, Pose]],
        fresh: dict[int, tuple[float, Pose]],
        own: ObjectSet,
        ego_pose: Pose,
    ) -> tuple[list[list[float]], np.ndarray] | None:
        """:meth:`_collect`'s evidence, compiled: the points (``pos``, ego frame) and the senders' claimed positions
        (``poses``, brought into the ego frame in the same call), their lines of sight in one buffer
        (``evidence_rows``) for one ``np.hypot``, then one ``screen_evidence`` call for the clear view, the three
        dense tests (the kernels that :meth:`EgoView.visible`, :meth:`EgoView.seen_near` and
        :func:`_near_along_any` call, on their inputs) and the counts, the ``fresh`` claims' included.

        Returns:
            ``(counts, contra)``: per sender id the confirmed and contradicted counts, and the contradicted
            points; None where a sender id is negative (the numpy path decides).
        """
        ids = list(poses)
        claimed, to_local, frame = _claims(ids, poses, ego_pose)
        if _all_around(view):
            return self._all_around_tests(kernels, view, pos, src, ids, fresh, own, claimed, to_local, frame)
        m = pos.shape[0]
        ms = m + claimed.shape[0]
        buf = np.empty((ms + m, 2))
        id_arr = np.array(ids, np.int64)
        top = kernels.evidence_rows(f64(pos), claimed, to_local, *frame, src, id_arr, buf)
        if top < -1:
            return None
        h = np.hypot(buf[:, 0], buf[:, 1])  # the ranges of the points and claimed positions, the lines of sight
        mode, ok = _range_mode(view, buf[:ms], h[:ms])
        tail, edges = self._evidence_tail(view, own, src, id_arr, ids, fresh)
        contra, counts = np.empty(m, bool), np.zeros((2, max(top, 0) + 1))
        range_m = float(view.region.range_m) if mode == 1 else 0.0
        if kernels.screen_evidence(buf, h, m, ok, mode, range_m, *tail, contra, counts):
            view._edges = edges  # (built for the rays: the view's segments from now on)
        return counts.tolist(), contra

    def _evidence_tail(
        self,
        view: EgoView,
        own: ObjectSet,
        src: np.ndarray,
        id_arr: np.ndarray,
        ids: list[int],
        fresh: dict[int, tuple[float, Pose]],
    ) -> tuple[tuple, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """``screen_evidence``'s (and ``screen_all_around``'s) arguments from ``certain_m`` to ``fresh``, and the
        blocking segments among them (the view's once the kernel has built them)."""
        edges, build, boxes = view._edge_buffers()
        cfg, vcfg = self.cfg, view.cfg  # (the view's gate; the ellipses: the screen's)
        tail = (
            float(vcfg.certain_range_m), HALF_WIDTH_M, *edges, build, *boxes, f64(view.own.pos),
            float(vcfg.trust_gate_m), f64(own.pos), float(cfg.trust_gate_m), float(cfg.range_tol_frac),
            float(cfg.cross_tol_frac), src, id_arr, np.array([sid in fresh for sid in ids], bool),
        )  # fmt: skip
        return tail, edges

    def _all_around_tests(
        self,
        kernels: ModuleType,
        view: EgoView,
        pos: np.ndarray,
        src: np.ndarray,
        ids: list[int],
        fresh: dict[int, tuple[float, Pose]],
        own: ObjectSet,
        claimed: np.ndarray,
        to_local: bool,
        frame: tuple[float, float, float, float],
    ) -> tuple[list[list[float]], np.ndarray] | None:
        """:meth:`_dense_tests` of a full-circle region whose segments need no map (see :func:`_all_around`):
        ``evidence_rows``, the ``np.hypot`` and ``screen_evidence`` in one ``screen_all_around`` call."""
        tail, edges = self._evidence_tail(view, own, src, np.array(ids, np.int64), ids, fresh)
        contra = np.empty(pos.shape[0], bool)
        top, built, counts = kernels.screen_all_around(
            f64(pos), claimed, to_local, *frame, float(view.region.range_m), *tail, contra
        )
        if top < -1:
            return None
        if built:
            view._edges = edges  # (built for the rays: the view's segments from now on)
        return counts.tolist(), contra

    def _numpy_evidence(
        self,
        senders: Senders,
        src: np.ndarray,
        g_src: list[int] | None,
        poses: dict[int, tuple[float, Pose]],
        fresh: dict[int, tuple[float, Pose]],
        own_xy: np.ndarray,
        ego_pose: Pose,
        view: Callable[[np.ndarray], np.ndarray],
    ) -> tuple[list[float], list[float], np.ndarray]:
        """:meth:`_collect`'s evidence without the compiled call: per sender id the confirmed and contradicted
        counts, and the contradicted points (the reference of :meth:`_dense_tests`)."""
        cfg = self.cfg
        xy = senders.obj.pos[:, :2]
        ids = list(poses)
        where = _claims_local(ids, poses, ego_pose)
        ego_view = isinstance(view, EgoView)
        m = len(xy)
        # (the groups' senders are the rows' senders: every group has rows)
        top = src.max(initial=0) if g_src is None else max(0, *g_src)
        n_g = int(max(top, max(ids, default=0))) + 1
        near = _near_along_any(xy, own_xy, _origins(senders, src, g_src, ids, where), cfg)  # (origins: ego frame)
        if ego_view:  # one visibility pass and one seen-near pass for the points and the senders themselves
            both = np.concatenate([xy, where])
            vis = view.visible(both)  # type: ignore[attr-defined]
            seen = view.seen_near(both)  # type: ignore[attr-defined]  # (row by row: the same as for each part)
            contra = vis[:m] & ~seen[:m] & ~near
        else:
            contra = np.asarray(view(xy), bool) & ~near
        # Python floats: the same sums as float64 arrays, without numpy scalars in the senders' state.
        conf_n, contra_n = _evidence_counts(src, near, contra, n_g)
        if ego_view and ids:  # the sender itself: where the ego should see it, does it?
            vis_s, seen_s = vis[m:].tolist(), seen[m:].tolist()
            for k, sid in enumerate(ids):
                if vis_s[k] and sid in fresh:
                    conf_n[sid] += float(seen_s[k])
                    contra_n[sid] += float(not seen_s[k])
        return conf_n, contra_n, contra

    def _collect(
        self,
        senders: Senders,
        src: np.ndarray,
        g_src: list[int] | None,
        poses: dict[int, tuple[float, Pose]],
        fresh: dict[int, tuple[float, Pose]],
        own: ObjectSet,
        ego_pose: Pose,
        view: Callable[[np.ndarray], np.ndarray],
    ) -> np.ndarray:
        """Decay every sender's evidence, then add this frame's confirmations and contradictions (the
        claimed poses of ``fresh`` messages are checked against the ego's detections).

        Returns:
            (M,) bool: the points the ego contradicts (all False while it is no witness).
        """
        cfg = self.cfg
        self._witness |= len(own) > 0
        if not self._witness:  # a sensor that never detected anything is no witness (a blind one condemns all)
            return np.zeros(len(src), bool)
        for s in self._senders.values():
            s.confirmed *= cfg.trust_decay
            s.contradicted *= cfg.trust_decay
        own_xy = own.pos[:, :2]
        xy = senders.obj.pos[:, :2]
        ids = list(poses)
        ego_view = isinstance(view, EgoView)
        m = len(xy)
        kernels = trust_kernels()
        dense = None
        if ego_view and kernels is not None and _dense_evidence(m + len(ids), m, view, own_xy):  # type: ignore[arg-type]
            dense = self._dense_tests(kernels, view, senders.obj.pos, src, poses, fresh, own, ego_pose)  # type: ignore[arg-type]
        if dense is not None:
            (conf_n, contra_n), contra = dense
        else:
            conf_n, contra_n, contra = self._numpy_evidence(senders, src, g_src, poses, fresh, own_xy, ego_pose, view)
        trusts = self._senders
        for sid in set(np.unique(src).tolist() if g_src is None else g_src) | set(ids):
            s = trusts.get(sid)
            if s is None:
                s = trusts[sid] = _Trust()
            s.confirmed += conf_n[sid]
            s.contradicted += contra_n[sid]
        return contra


_NO_EDGES = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64))
_NO_BOXES = (np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros((0, 3)))  # screen_evidence's boxes: none to build
_NO_R, _NO_NEAR = np.zeros(0), np.zeros(0, bool)
_UNDECIDED = object()  # _kept_compiled: the numpy path decides
_NO_CLAIM = np.full((1, 2), np.nan)  # _origins' row for a sender without a claimed pose


def _numpy_verdicts(flat: list[float]) -> list[tuple[bool, bool]]:
    """``sender_verdicts`` without numba (its reference) on :meth:`MisbehaviourScreen._verdict_inputs`' list:
    per sender ``(far, jump)``, the norms in two ``np.hypot`` calls, the heading change by wrap_angle's float
    formula (Python's float ``%``)."""
    max_range, max_age, v_max, pos_tol, limit, ex, ey = flat[:7]
    rows = [flat[i : i + 8] for i in range(7, len(flat), 8)]
    far = (np.hypot(np.array([r[0] - ex for r in rows]), np.array([r[1] - ey for r in rows])) > max_range).tolist()
    jump = [False] * len(rows)
    prior = [(k, r) for k, r in enumerate(rows) if 0.0 < r[3] - r[7] <= max_age]  # (NaN: no reference)
    if prior:
        moved = np.hypot(np.array([r[0] - r[4] for _, r in prior]), np.array([r[1] - r[5] for _, r in prior]))
        for (k, r), dist in zip(prior, moved.tolist(), strict=True):
            turn = abs(float(np.pi - (np.pi - (r[2] - r[6])) % _TWO_PI))
            jump[k] = dist > v_max * (r[3] - r[7]) + pos_tol or turn > limit
    return list(zip(far, jump, strict=True))


def _all_around(view: EgoView) -> bool:
    """``view``'s region is a full circle (ranged in the kernel) and its segments are built or need no map:
    :meth:`EgoView._edge_buffers` has no side effect, so it may come before ``evidence_rows``' verdict."""
    region = view.region
    return (
        type(region) is VisibleRegion
        and not region.fov_deg < 360.0
        and (view._edges is not None or not (view._occluders and view._pose))
    )


def _range_mode(view: EgoView, xy: np.ndarray, rng: np.ndarray) -> tuple[int, np.ndarray]:
    """``screen_evidence``'s ``range_mode`` and ``ok`` for :meth:`EgoView._ranged` of points ``xy`` (ranges
    ``rng``): a full-circle region's test is made there (1, a buffer), a sector's bearings here and its range
    tests there (2, the region's test), any other region's here (0, :meth:`EgoView._ranged`)."""
    region = view.region
    if type(region) is not VisibleRegion:
        return 0, view._ranged(xy, rng)
    if not region.fov_deg < 360.0:  # (no bearings: compiled)
        return 1, np.empty(len(rng), bool)
    return 2, region.contains_ranged(xy, rng)  # (a fresh array: the kernel writes into it)


def _evidence_counts(src: np.ndarray, near: np.ndarray, contra: np.ndarray, n_g: int) -> list[list[float]]:
    """Per sender (``src``, ``n_g`` of them) the points confirmed (``near``) and contradicted, as float lists
    (the reference of ``evidence_counts``' counts)."""
    return [np.bincount(src[x], minlength=n_g).astype(float).tolist() for x in (near, contra)]


def _dense_evidence(t: int, m: int, view: EgoView, own_xy: np.ndarray) -> bool:
    """Whether :meth:`EgoView.seen_near` of ``t`` points and :func:`_near_along_any` of ``m`` take their dense
    compiled tests (own detections on both sides, few pairs), so that one call can make them and the
    clear-view test."""
    n_view, n_own = len(view._own_xy), len(own_xy)
    return n_view > 0 and t * n_view <= _DENSE_PAIRS and n_own > 0 and m * n_own <= _DENSE_PAIRS


def _group_sources(senders: Senders, src: np.ndarray) -> list[int] | None:
    """Each group's sender (``src`` of its rows), or None where a group's rows name several."""
    sizes = senders.sizes
    if not sizes:
        return []
    kernels = trust_kernels()
    group = senders.group
    if kernels is not None and src.dtype == _I64 and group.dtype == _I64:
        sz = np.array(sizes)  # (int64 only where every size is an integer: no float or bool cast)
        if sz.dtype == _I64:
            out = np.empty(len(sizes), np.int64)
            status = kernels.group_sources(src, group, sz, out)
            if status < 2:
                return out.tolist() if status == 0 else None
    g_src = src[list(itertools.accumulate(sizes[:-1], initial=0))]  # each group's first row
    if not (g_src[senders.group] == src).all():  # (group has one entry per row of src)
        return None
    return g_src.tolist()


def _kept_compiled(
    kernels: ModuleType,
    senders: Senders,
    drop: np.ndarray,
    contra: np.ndarray,
    g_src: list[int],
    bad: list[int],
    probation: list[int],
    st: FusionStats,
) -> Senders | object | None:
    """:meth:`MisbehaviourScreen.screen`'s drops by standing (``bad``: quarantined senders, every point;
    ``probation``: the points the ego contradicts) after the sender checks' (``drop``), and the points kept,
    in one ``screen_keep`` call over the groups (senders ``g_src``); ``_UNDECIDED`` where a group is not one
    of ``g_src``'s (the numpy path decides)."""
    bad_s, prob_s = set(bad), set(probation)
    standing = np.array([1 if s in bad_s else 2 if s in prob_s else 0 for s in g_src], np.int8)
    m = drop.shape[0]
    keep, counts = np.empty(m, np.int64), np.empty(len(g_src), np.int64)
    n, n_los = kernels.screen_keep(drop, contra, senders.group, standing, keep, counts)
    if n < 0:
        return _UNDECIDED
    st.n_rejected_los += n_los
    if n == m:
        return senders
    rows = keep[:n]
    return _taken(senders, rows, senders.group[rows], counts) if n else None


def _rows_of(src: np.ndarray, ids: list[int], group: np.ndarray, g_src: list[int] | None) -> np.ndarray:
    """(M,) bool ``np.isin(src, ids)``, through the groups' senders when known (G values, not M)."""
    if g_src is None:
        return np.isin(src, ids)
    chosen = set(ids)
    return np.array([s in chosen for s in g_src], bool)[group]


def _origins(
    senders: Senders, src: np.ndarray, g_src: list[int] | None, ids: list[int], where: np.ndarray
) -> np.ndarray:
    """(M, 2) each point's sender's claimed position ``where[ids.index(src)]`` (NaN: no claim)."""
    if g_src is None:
        origin = np.full((len(src), 2), np.nan)
        for k, sid in enumerate(ids):
            origin[src == sid] = where[k]
        return origin
    # One gather of whole rows (values copied, not computed): where's rows, then a NaN row for no claim.
    at = {sid: k for k, sid in enumerate(ids)}
    n = len(ids)
    rows = np.array([at.get(sid, n) for sid in g_src], np.int64)[senders.group]
    return np.concatenate([where, _NO_CLAIM]).take(rows, axis=0)


def _claimed_xy(ids: list[int], poses: dict[int, tuple[float, Pose]]) -> np.ndarray:
    """(S, 2) the claimed positions of senders ``ids`` (world frame, as ``np.array`` types them)."""
    return np.array([[poses[k][1].x, poses[k][1].y] for k in ids])


def _claims_local(ids: list[int], poses: dict[int, tuple[float, Pose]], ego_pose: Pose) -> np.ndarray:
    """(S, 2) the claimed positions of senders ``ids`` in the ego frame."""
    return world_to_local_xy(_claimed_xy(ids, poses), ego_pose) if ids else np.zeros((0, 2))


def _claims(
    ids: list[int], poses: dict[int, tuple[float, Pose]], ego_pose: Pose
) -> tuple[np.ndarray, bool, tuple[float, float, float, float]]:
    """``evidence_rows``' claims: the world-frame positions and the ego frame ``(x, y, cos, sin)`` that
    :func:`world_to_local_xy`'s compiled path would take them to, or (where it would not take that path) the
    positions already in the ego frame, and whether they are still to be transformed."""
    if ids:
        xy = _claimed_xy(ids, poses)
        c, s = np.cos(ego_pose.yaw), np.sin(ego_pose.yaw)
        if xy.dtype == _F64 and xy.ndim == 2 and (type(c) is np.float64 or np.ndim(c) == 0):  # (its float args)
            return xy, True, (float(ego_pose.x), float(ego_pose.y), float(c), float(s))
    return f64(_claims_local(ids, poses, ego_pose)), False, _NO_FRAME


def _claimed_poses(received: Sequence[ReceivedRefPts], now: float, max_age_s: float) -> dict[int, tuple[float, Pose]]:
    """Each sender's newest (measured_at, claimed pose) of this frame, from entries neither from the future nor
    older than ``max_age_s``."""
    out: dict[int, tuple[float, Pose]] = {}
    for r in received:
        t = float(r.measured_at)
        if not (now - max_age_s <= t <= now + 1e-9):
            continue
        sid = int(r.sender)
        if sid not in out or t > out[sid][0]:
            out[sid] = (t, r.sender_pose)
    return out


def _near_along(xy: np.ndarray, own_xy: np.ndarray, origin: np.ndarray, cfg: PlausibilityConfig) -> np.ndarray:
    """(M, N) bool: own detection j within point i's gate: an ellipse around the point with semi-axes
    ``trust_gate_m + range_tol_frac * r`` along its sender's line of sight and ``trust_gate_m +
    cross_tol_frac * r`` across it (r: the point's range from its sender; depth errors grow with range)."""
    if len(own_xy) == 0:
        return np.zeros((len(xy), 0), bool)
    los = xy - origin
    r = np.hypot(los[:, 0], los[:, 1])
    r = np.where(np.isfinite(r), r, 0.0)
    den = np.maximum(r, 1e-9)
    ux, uy = np.where(r > 0, los[:, 0] / den, 1.0), np.where(r > 0, los[:, 1] / den, 0.0)
    ex = own_xy[None, :, 0] - xy[:, None, 0]
    ey = own_xy[None, :, 1] - xy[:, None, 1]
    along = ex * ux[:, None] + ey * uy[:, None]
    across = ex * uy[:, None] - ey * ux[:, None]
    a = (cfg.trust_gate_m + cfg.range_tol_frac * r)[:, None]
    c = (cfg.trust_gate_m + cfg.cross_tol_frac * r)[:, None]
    return (along / a) ** 2 + (across / c) ** 2 < 1.0


def _near_along_any(xy: np.ndarray, own_xy: np.ndarray, origin: np.ndarray, cfg: PlausibilityConfig) -> np.ndarray:
    """(M,) bool ``_near_along(xy, own_xy, origin, cfg).any(axis=1)``, sparse when large.

    Large inputs take the candidate pairs of one radius query (the largest semi-axis, widened by a
    margin far above rounding: a point inside an ellipse is within its larger semi-axis) and test
    them with :func:`_near_along`'s arithmetic, so the booleans are the same.
    """
    m, n = len(xy), len(own_xy)
    if n == 0:
        return np.zeros(m, bool)
    kernels = trust_kernels() if m * n <= _DENSE_PAIRS else None
    if kernels is None and m * n <= _DENSE_PAIRS:
        return _near_along(xy, own_xy, origin, cfg).any(axis=1)
    los = xy - origin
    r = np.hypot(los[:, 0], los[:, 1])
    if kernels is not None:  # dense, compiled: _near_along's arithmetic pair by pair
        out = np.empty(m, bool)
        g, rt, ct = float(cfg.trust_gate_m), float(cfg.range_tol_frac), float(cfg.cross_tol_frac)
        kernels.near_along_any(f64(xy), f64(own_xy), los, r, g, rt, ct, out)
        return out
    r = np.where(np.isfinite(r), r, 0.0)
    den = np.maximum(r, 1e-9)
    ux, uy = np.where(r > 0, los[:, 0] / den, 1.0), np.where(r > 0, los[:, 1] / den, 0.0)
    a = cfg.trust_gate_m + cfg.range_tol_frac * r
    c = cfg.trust_gate_m + cfg.cross_tol_frac * r
    reach = float(max(a.max(), c.max()))
    if not np.isfinite(reach):
        return _near_along(xy, own_xy, origin, cfg).any(axis=1)
    x, y, ox, oy = xy[:, 0], xy[:, 1], own_xy[:, 0], own_xy[:, 1]
    i, j, _ = radius_pairs_xy(x, y, ox, oy, reach * (1.0 + 1e-7) + 1e-9, sort=False)
    ex = ox[j] - x[i]
    ey = oy[j] - y[i]
    ui, vi = ux[i], uy[i]
    along = ex * ui + ey * vi
    across = ex * vi - ey * ui
    out = np.zeros(m, bool)
    out[i[((along / a[i]) ** 2 + (across / c[i]) ** 2 < 1.0).nonzero()[0]]] = True
    return out


def take_senders(senders: Senders, rows: np.ndarray) -> Senders | None:
    """The prepared points at ``rows`` (ascending), senders left without points dropped."""
    if rows.size == 0:
        return None
    g = senders.group[rows]
    return _taken(senders, rows, g, np.bincount(g, minlength=len(senders.sizes)))


def _taken(senders: Senders, rows: np.ndarray, g: np.ndarray, counts: np.ndarray) -> Senders:
    """:func:`take_senders` of (non-empty) ``rows`` whose groups ``g`` and per-group counts are known."""
    n_g = len(senders.sizes)
    cls = type(senders)  # (the prepared points' class: no import of prepare here)
    sizes = counts.tolist()
    if g.dtype == _I64 and all(sizes):  # every sender keeps points: the groups keep their numbers
        queries_all = senders.queries
        if any(q is not None for q in queries_all):
            starts = list(itertools.accumulate(senders.sizes[:-1], initial=0))
            queries_all = [
                None if q is None else q.take(rows[g == k] - starts[k], axis=0) for k, q in enumerate(queries_all)
            ]
        else:
            queries_all = [None] * n_g
        return cls.record(
            senders.obj.take(rows), g, sizes, senders.has_vel.copy(), senders.has_size.copy(), queries_all
        )
    present = counts.nonzero()[0]
    starts = list(itertools.accumulate(senders.sizes[:-1], initial=0))  # each group's first row
    queries: list[np.ndarray | None] = []
    for k in present.tolist():
        q = senders.queries[k]
        queries.append(None if q is None else q.take(rows[g == k] - starts[k], axis=0))
    renum = np.cumsum(counts > 0) - 1
    return cls.record(
        senders.obj.take(rows),
        renum[g],
        counts[present].tolist(),
        senders.has_vel[present],
        senders.has_size[present],
        queries,
    )


__all__ = ["EgoView", "MisbehaviourScreen", "hit_pairs", "near_any", "near_matrix", "ray_hits", "take_senders"]
