"""Detectors: ground truth -> noisy, incomplete, cluttered detections in an agent's frame.

Output frame: the agent's *true* pose at ``world.time`` (x forward, y left); the sensor
is bolted to the car and localization error is applied elsewhere. With a processing
latency ``L`` the detections describe the world ``L`` seconds ago: object positions are
back-propagated by their velocity (``p - v * L``), expressed in the agent's current
frame, and ``age = L``, so a consumer that predicts ``pos + vel * age`` recovers the
present.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from refpts_env.geometry import wrap_angle
from refpts_env.perception.config import DetectorConfig
from refpts_env.perception.queries import model_hash, noisy_queries, object_embedding, random_queries
from refpts_env.perception.visibility import polygon_segments, segments_in_frame, visible_fraction
from refpts_env.types import ObjectClass, ObjectSet, Pose, WorldState

#: Occluders may stick out of the range circle by up to half a long truck.
_OCCLUDER_MARGIN_M = 10.0
_VEHICLE_CLASSES = np.array([ObjectClass.CAR, ObjectClass.TRUCK, ObjectClass.BUS, ObjectClass.TRAILER], np.int16)
# Plausible false-alarm / ghost boxes: cars (nuScenes mean ~4.6 x 1.9 x 1.7 m) and trucks.
_FP_TRUCK_PROB = 0.15
_FP_SIZE_MEAN = np.array([[4.6, 1.85, 1.6], [12.0, 2.5, 3.6]])  # rows: car, truck
_FP_SIZE_STD = np.array([[0.3, 0.08, 0.0], [2.0, 0.05, 0.0]])
_FP_CLS = np.array([ObjectClass.CAR, ObjectClass.TRUCK], np.int16)
_FP_ALONG_M = 25.0  # "near traffic" false alarms lie within +-25 m along a real vehicle's heading
_LANE_M = 3.5  # ... in its lane or an adjacent one


def _agent_row(world: WorldState, agent: int) -> int:
    if isinstance(agent, bool) or not isinstance(agent, (int, np.integer)):
        raise TypeError(f"agent must be an integer possible-agent index, got {agent!r}")
    n = world.agent_rows.shape[0]
    if not 0 <= agent < n:
        raise ValueError(f"agent {agent} out of range: the world has {n} possible agents")
    r = int(world.agent_rows[agent])
    if r < 0:
        raise KeyError(f"agent {agent} is not present in the world")
    if not (np.isfinite(world.pos[r]).all() and np.isfinite(world.yaw[r])):
        raise ValueError(f"agent {agent} has a non-finite pose {world.pos[r]}, yaw {world.yaw[r]}")
    return r


def _local(world: WorldState, r: int, latency: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """All objects' (x, y) in row ``r``'s frame (positions back-propagated by ``latency``)."""
    xy = world.pos[:, :2]
    if latency > 0.0:
        xy = xy - world.vel * latency
    yaw = float(world.yaw[r])
    c, s = math.cos(yaw), math.sin(yaw)
    dx = xy[:, 0] - world.pos[r, 0]
    dy = xy[:, 1] - world.pos[r, 1]
    return c * dx + s * dy, -s * dx + c * dy, c, s


def ground_truth_in_frame(world: WorldState, agent: int, range_m: float) -> ObjectSet:
    """Every other object within ``range_m`` of ``agent``, exactly, in its true frame, nearest first.

    Used by the perfect-perception observation and the oracle planner. Score 1,
    ``gt_id`` = object id, ``source`` = agent, ``age`` = 0.

    Raises:
        ValueError: ``range_m`` not positive, or ``agent`` out of range / with a non-finite pose.
        KeyError: ``agent`` is not present.
    """
    if not range_m > 0.0:
        raise ValueError(f"range_m must be > 0, got {range_m!r}")
    r = _agent_row(world, agent)
    lx, ly, c, s = _local(world, r, 0.0)
    d2 = lx * lx + ly * ly
    keep = d2 <= range_m * range_m
    keep[r] = False
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(d2[idx], kind="stable")]
    return _exact(world, idx, lx, ly, c, s, agent, 0.0)


def _exact(
    world: WorldState, idx: np.ndarray, lx: np.ndarray, ly: np.ndarray, c: float, s: float, agent: int, age: float
) -> ObjectSet:
    v = world.vel[idx]
    n = idx.shape[0]
    return ObjectSet(
        pos=np.stack([lx[idx], ly[idx], world.pos[idx, 2]], axis=1),
        vel=np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], axis=1),
        size=world.size[idx],
        yaw=wrap_angle(world.yaw[idx] - math.atan2(s, c)),
        score=np.ones(n),
        cls=world.cls[idx],
        gt_id=world.ids[idx],
        source=np.full(n, agent, np.int16),
        age=np.full(n, age),
    )


@dataclass(frozen=True, eq=False)
class View:
    """What one sensor could detect in one frame, before any random draw (for joint detection).

    Attributes:
        agent: the sensor's agent index.
        rows: (K,) world rows of the objects in its range and field of view (itself excluded).
        dist: (K,) their distances, metres.
        vis: (K,) visible fraction (1 without occlusion), not thresholded.
        range_factor: (K,) the logistic range factor of the detection probability (1 without fall-off).
        p: (K,) single-view detection probability (0 where too occluded to be detectable).
    """

    agent: int
    rows: np.ndarray
    dist: np.ndarray
    vis: np.ndarray
    range_factor: np.ndarray
    p: np.ndarray


class _Frame(NamedTuple):
    """One ``detect`` call's agent frame: its world row, every object's local (x, y), and its heading."""

    r: int
    lx: np.ndarray
    ly: np.ndarray
    c: float  # cos / sin of the agent's yaw (as _local computed them)
    s: float
    yaw: float


class Detector:
    """One agent's detector. Stateless between frames apart from a cache of static occluders.

    Args:
        cfg: the detector's configuration (see :class:`DetectorConfig`).
    """

    def __init__(self, cfg: DetectorConfig) -> None:
        if not isinstance(cfg, DetectorConfig):
            raise TypeError(f"cfg must be a DetectorConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self._full_fov = cfg.fov_deg >= 360.0
        self._half_fov = math.radians(cfg.fov_deg) / 2.0
        self._mount = math.radians(cfg.mount_yaw_deg)
        self._mount_c, self._mount_s = math.cos(self._mount), math.sin(self._mount)
        self._cos_half = math.cos(self._half_fov)
        self._yaw_std = math.radians(cfg.yaw_std_deg)
        self._model = model_hash(cfg.model_id)
        self._gather2 = (cfg.range_m + (_OCCLUDER_MARGIN_M if cfg.occlusion else 0.0)) ** 2
        self._noisy = any(
            getattr(cfg, n) > 0.0
            for n in (
                "range_std_m",
                "range_std_per_m",
                "range_std_per_m2",
                "cross_std_m",
                "cross_std_per_m",
                "vel_std_mps",
                "vel_std_per_m",
                "size_std_frac",
                "yaw_std_deg",
            )
        )
        self._occ_src: tuple[np.ndarray, ...] | None = None
        self._occ_seg = np.zeros((0, 4))

    # ------------------------------------------------------------------ public

    def detect(self, world: WorldState, agent: int, rng: np.random.Generator) -> ObjectSet:
        """Detections of possible agent ``agent`` in its local frame (see module docstring).

        Args:
            world: ground truth.
            agent: possible-agent index (row ``world.agent_rows[agent]``); never reports itself.
            rng: this detector's random stream.

        Returns:
            An :class:`ObjectSet` with ``gt_id`` (-1 for false alarms and ghosts),
            ``source = agent``, ``age = latency_s`` and ``query`` when ``query_dim > 0``.

        Raises:
            ValueError / KeyError / TypeError: bad ``agent`` (out of range, absent, non-finite pose).
        """
        return self._detect(world, agent, rng, False)[0]

    def detect_view(self, world: WorldState, agent: int, rng: np.random.Generator) -> tuple[ObjectSet, View]:
        """:meth:`detect` (the same draws, the same result) and the sensor's :class:`View` of the frame."""
        out, view = self._detect(world, agent, rng, True)
        assert view is not None
        return out, view

    def measure(
        self, world: WorldState, agent: int, rows: np.ndarray, latency_s: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Noisy boxes of world ``rows`` seen by this sensor from agent ``agent``'s true pose.

        Positions describe the world ``latency_s`` ago (back-propagated by velocity), in the agent's true
        frame; the noise is this sensor's at each object's distance.

        Returns:
            (pos (k, 3), vel (k, 2), size (k, 3), yaw relative to the agent (k,)).
        """
        r = _agent_row(world, agent)
        f = _Frame(r, *_local(world, r, latency_s), float(world.yaw[r]))
        rows = np.asarray(rows, dtype=np.intp)
        return self._measure(world, f, rows, np.hypot(f.lx[rows], f.ly[rows]), rng)

    def true_scores(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Confidences of ``n`` true detections of this detector's head (Beta ``score_tp``, 1 unless ``sensor``)."""
        cfg = self.cfg
        return rng.beta(cfg.score_tp[0], cfg.score_tp[1], n) if cfg.kind == "sensor" else np.ones(n)

    def classify(self, cls: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """This detector's class for true classes ``cls`` (vehicle classes confused with ``class_confusion``)."""
        return self._confuse(np.asarray(cls).astype(np.int16), rng)

    def queries_for(self, gt_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
        """This detector's (noisy) queries of the objects ``gt_ids``; None when it emits none."""
        cfg = self.cfg
        if not cfg.query_dim:
            return None
        emb = object_embedding(np.asarray(gt_ids), self._model, cfg.query_dim)
        return emb if cfg.kind == "perfect" else noisy_queries(emb, cfg.query_noise_std, rng)

    def _detect(
        self, world: WorldState, agent: int, rng: np.random.Generator, want_view: bool
    ) -> tuple[ObjectSet, View | None]:
        cfg = self.cfg
        r = _agent_row(world, agent)
        f = _Frame(r, *_local(world, r, cfg.latency_s), float(world.yaw[r]))
        near_idx, nd, tgt = self._candidates(world, f)
        if cfg.kind == "perfect":
            out = _exact(world, near_idx[tgt], f.lx, f.ly, f.c, f.s, agent, 0.0)
            if cfg.query_dim:
                out = out.with_(query=object_embedding(out.gt_id, self._model, cfg.query_dim))
            ones = np.ones(tgt.shape[0])
            return out, (View(agent, near_idx[tgt], nd[tgt], ones, ones, ones) if want_view else None)
        vis_all = self._visibility(world, f, near_idx, tgt)
        view = None
        if want_view:
            rf = self._range_factor(nd[tgt])
            p = np.broadcast_to(self._detect_prob(nd[tgt], vis_all), vis_all.shape).astype(np.float64)
            if cfg.occlusion:
                p = np.where((vis_all > 0.0) & (vis_all >= cfg.occluded_visibility_threshold), p, 0.0)
            view = View(agent, near_idx[tgt], nd[tgt], vis_all, rf, p)
        tgt, vis = self._visible(tgt, vis_all)
        # Random draws, in this order: hits, measurement noise, class confusion, scores, shifts,
        # false alarms, ghosts, queries.
        parts = [self._true_positives(world, f, near_idx[tgt], nd[tgt], vis, rng)]
        parts += self._false_positives(world, f, agent, near_idx, nd, tgt.shape[0], rng)
        return self._assemble(parts, agent, rng), view

    # ----------------------------------------------------------------- detect steps

    def _candidates(self, world: WorldState, f: _Frame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Objects that matter to this frame and, among them, the targets in range and FOV.

        Returns:
            ``near_idx``: world rows within the gather radius (possible occluders included, the
            agent excluded); ``nd``: their distances; ``tgt``: positions within ``near_idx`` in view.
        """
        cfg = self.cfg
        lx, ly = f.lx, f.ly
        d2 = lx * lx + ly * ly
        near = d2 <= self._gather2
        near[f.r] = False
        near_idx = np.flatnonzero(near)
        nd = np.sqrt(d2[near_idx])
        if not self._full_fov:
            off = np.abs(wrap_angle(np.arctan2(ly[near_idx], lx[near_idx]) - self._mount))
            if cfg.occlusion:
                # Occluders matter only where they reach into the FOV (angular radius of their box).
                rad = 0.5 * np.hypot(world.size[near_idx, 0], world.size[near_idx, 1])
                keep = off <= self._half_fov + np.arcsin(np.minimum(rad / np.maximum(nd, 1e-9), 1.0))
                near_idx, nd, off = near_idx[keep], nd[keep], off[keep]
        in_view = (nd <= cfg.range_m) & (nd >= cfg.min_range_m)
        if not self._full_fov:
            in_view &= off <= self._half_fov
        return near_idx, nd, np.flatnonzero(in_view)

    def _visibility(self, world: WorldState, f: _Frame, near_idx: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        """Visible fraction of every target (all 1 without occlusion)."""
        cfg = self.cfg
        if not (cfg.occlusion and tgt.shape[0]):
            return np.ones(tgt.shape[0])
        size = world.size[near_idx]
        return visible_fraction(
            np.column_stack([f.lx[near_idx], f.ly[near_idx]]),
            world.yaw[near_idx] - f.yaw,
            size[:, 0],
            size[:, 1],
            tgt,
            cfg.visibility_rays,
            self._segments(world, f.r),
        )

    def _visible(self, tgt: np.ndarray, vis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The targets visible enough to be detectable, and their visible fractions."""
        cfg = self.cfg
        if not (cfg.occlusion and tgt.shape[0]):
            return tgt, vis
        ok = (vis > 0.0) & (vis >= cfg.occluded_visibility_threshold)
        return tgt[ok], vis[ok]

    def _range_factor(self, dist: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        if not math.isfinite(cfg.p_range50_m):
            return np.ones(dist.shape[0])
        return 1.0 / (1.0 + np.exp((dist - cfg.p_range50_m) / cfg.p_range_scale_m))

    def _detect_prob(self, dist: np.ndarray, vis: np.ndarray) -> np.ndarray | float:
        """Detection probability at ``dist`` with visible fraction ``vis`` (the model of :class:`DetectorConfig`)."""
        cfg = self.cfg
        p = (1.0 - cfg.fn_rate) * cfg.p_max
        if math.isfinite(cfg.p_range50_m):
            p = p / (1.0 + np.exp((dist - cfg.p_range50_m) / cfg.p_range_scale_m))
        if cfg.visibility_exponent > 0.0:
            p = p * vis**cfg.visibility_exponent
        return p

    def _true_positives(
        self,
        world: WorldState,
        f: _Frame,
        cand: np.ndarray,
        dist: np.ndarray,
        vis: np.ndarray,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, ...]:
        """Detection draw over the detectable world rows ``cand`` (at ``dist``), then their noisy boxes.

        Returns:
            (pos, vel, size, yaw rel., score, cls, gt_id) arrays of the detected objects.
        """
        cfg = self.cfg
        p = self._detect_prob(dist, vis)
        hit = rng.random(cand.shape[0]) < p
        rows = cand[hit]
        k = rows.shape[0]
        pos, vel, size, yaw = self._measure(world, f, rows, dist[hit], rng)
        cls = self._confuse(world.cls[rows].astype(np.int16), rng)
        score = rng.beta(cfg.score_tp[0], cfg.score_tp[1], k) if cfg.kind == "sensor" else np.ones(k)
        if cfg.shift_fraction > 0.0 and k:
            sh = rng.random(k) < cfg.shift_fraction
            pos[:, 0] = np.where(sh, pos[:, 0] + cfg.shift_offset_m[0], pos[:, 0])
            pos[:, 1] = np.where(sh, pos[:, 1] + cfg.shift_offset_m[1], pos[:, 1])
        return pos, vel, size, yaw, score, cls, world.ids[rows].astype(np.int64)

    def _measure(
        self, world: WorldState, f: _Frame, rows: np.ndarray, dist: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Boxes of the detected world ``rows`` in the agent's frame, with range bias and measurement noise.

        Returns:
            (pos (k, 3), vel (k, 2), size (k, 3), yaw relative to the agent (k,)).
        """
        cfg = self.cfg
        k = rows.shape[0]
        c, s = f.c, f.s
        x, y = f.lx[rows], f.ly[rows]
        z = world.pos[rows, 2].copy()
        wv = world.vel[rows]
        vx, vy = c * wv[:, 0] + s * wv[:, 1], -s * wv[:, 0] + c * wv[:, 1]
        size = world.size[rows].copy()
        yaw = world.yaw[rows] - f.yaw
        if cfg.range_bias_frac != 0.0:
            x, y = x * (1.0 + cfg.range_bias_frac), y * (1.0 + cfg.range_bias_frac)
        if self._noisy and k:
            nz = rng.standard_normal((k, 9))
            inv = 1.0 / np.maximum(dist, 1e-9)
            ux, uy = f.lx[rows] * inv, f.ly[rows] * inv  # line of sight
            sr = cfg.range_std_m + (cfg.range_std_per_m + cfg.range_std_per_m2 * dist) * dist
            sc = cfg.cross_std_m + cfg.cross_std_per_m * dist
            er, ec = sr * nz[:, 0], sc * nz[:, 1]
            x = x + ux * er - uy * ec
            y = y + uy * er + ux * ec
            z += sc * nz[:, 2]
            sv = cfg.vel_std_mps + cfg.vel_std_per_m * dist
            vx = vx + sv * nz[:, 3]
            vy = vy + sv * nz[:, 4]
            size *= 1.0 + cfg.size_std_frac * nz[:, 5:8]
            np.maximum(size, 0.05, out=size)
            yaw = yaw + self._yaw_std * nz[:, 8]
        pos = np.empty((k, 3))
        pos[:, 0], pos[:, 1], pos[:, 2] = x, y, z
        vel = np.empty((k, 2))
        vel[:, 0], vel[:, 1] = vx, vy
        return pos, vel, size, yaw

    def _confuse(self, cls: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Swap a vehicle class for another vehicle class with probability ``class_confusion``."""
        k = cls.shape[0]
        if not (self.cfg.class_confusion > 0.0 and k):
            return cls
        u = rng.random((k, 2))
        swap = u[:, 0] < self.cfg.class_confusion
        nv = _VEHICLE_CLASSES.shape[0]
        off = 1 + (u[:, 1] * (nv - 1)).astype(np.intp)  # uniform over the other vehicle classes
        at = np.argmax(_VEHICLE_CLASSES[None, :] == cls[:, None], axis=1)  # 0 (car) if not a vehicle
        return np.where(swap, _VEHICLE_CLASSES[(at + off) % _VEHICLE_CLASSES.shape[0]], cls)

    def _false_positives(
        self,
        world: WorldState,
        f: _Frame,
        agent: int,
        near_idx: np.ndarray,
        nd: np.ndarray,
        n_view: int,
        rng: np.random.Generator,
    ) -> list[tuple[np.ndarray, ...]]:
        """False alarms and ghosts, each part as (pos, vel, size, yaw rel., score, cls, gt_id = -1).

        False alarms: Poisson clutter + ``fp_rate`` per detectable object in view (``n_view``),
        stochastically rounded.
        """
        cfg = self.cfg
        parts = []
        n_fp = int(rng.poisson(cfg.clutter_rate)) if cfg.clutter_rate > 0.0 else 0
        if cfg.fp_rate > 0.0:
            m = cfg.fp_rate * n_view
            n_fp += math.floor(m) + int(rng.random() < m - math.floor(m))
        if n_fp:
            fp = self._plausible(world, f.r, near_idx, nd, f.lx, f.ly, f.c, f.s, n_fp, rng)
            fs = rng.beta(cfg.score_fp[0], cfg.score_fp[1], n_fp) if cfg.kind == "sensor" else np.ones(n_fp)
            parts.append((*fp[:4], fs, fp[4], np.full(n_fp, -1, np.int64)))
        if cfg.n_ghosts:
            gh = self._ghosts(world, f.r, agent, near_idx, nd, f.lx, f.ly, f.c, f.s, rng)
            parts.append((*gh[:4], np.full(cfg.n_ghosts, cfg.ghost_score), gh[4], np.full(cfg.n_ghosts, -1, np.int64)))
        return parts

    def _assemble(self, parts: list[tuple[np.ndarray, ...]], agent: int, rng: np.random.Generator) -> ObjectSet:
        """Concatenate the parts into one :class:`ObjectSet`, with queries when ``query_dim > 0``."""
        cfg = self.cfg
        if len(parts) == 1:
            pos, vel, size, yaw, score, cls, gid = parts[0]
        else:
            pos, vel, size, yaw, score, cls, gid = (np.concatenate(a) for a in zip(*parts, strict=True))
        n = pos.shape[0]
        query = self._queries(gid, rng) if cfg.query_dim else None
        # Every part is built here with ObjectSet's dtypes and shapes: skip the re-validation.
        return ObjectSet.from_canonical(
            {
                "pos": pos,
                "vel": vel,
                "size": size,
                "yaw": wrap_angle(yaw),
                "score": score,
                "cls": cls,
                "query": query,
                "gt_id": gid,
                "source": np.full(n, agent, np.int16),
                "age": np.full(n, cfg.latency_s),
            }
        )

    def _queries(self, gid: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(n, query_dim) queries of detections ``gid`` (-1: false alarm), drawn from a side stream of ``rng``."""
        cfg = self.cfg
        # Query noise comes from a copy of the stream jumped far ahead, which leaves ``rng`` where it
        # was: a detector with queries draws the same detections as the same detector without them,
        # so a query scheme and ``none`` see the same own detections (paired comparisons).
        qrng = _side_stream(rng)
        query = np.empty((gid.shape[0], cfg.query_dim), np.float32)
        real = gid >= 0
        query[real] = noisy_queries(object_embedding(gid[real], self._model, cfg.query_dim), cfg.query_noise_std, qrng)
        query[~real] = random_queries(int((~real).sum()), cfg.query_dim, qrng)
        return query

    # ----------------------------------------------------------------- helpers

    def _segments(self, world: WorldState, r: int) -> np.ndarray | None:
        if not world.occluders:
            return None
        # Occluders are static per scenario: convert the polygons once, keyed by the tuple's identity.
        if self._occ_src is not world.occluders:
            self._occ_seg = polygon_segments(world.occluders)
            self._occ_src = world.occluders
        return segments_in_frame(
            self._occ_seg, Pose(float(world.pos[r, 0]), float(world.pos[r, 1]), float(world.yaw[r])), self.cfg.range_m
        )

    def _in_view(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        d2 = x * x + y * y
        ok = (d2 <= self.cfg.range_m**2) & (d2 >= self.cfg.min_range_m**2)
        if not self._full_fov:
            # Bearing within the FOV <=> projection on the mount direction >= d cos(half FOV).
            ok &= x * self._mount_c + y * self._mount_s >= np.sqrt(d2) * self._cos_half
        return ok

    def _plausible(
        self,
        world: WorldState,
        r: int,
        near_idx: np.ndarray,
        nd: np.ndarray,
        lx: np.ndarray,
        ly: np.ndarray,
        c: float,
        s: float,
        n: int,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, ...]:
        """``n`` plausible boxes inside the FOV: (pos, vel, size, yaw rel., cls) arrays."""
        cfg = self.cfg
        u = rng.random((n, 7))  # one draw per call: r^2, bearing, yaw, base, along, lane, truck
        g = rng.standard_normal((n, 3))  # length, width, height (lateral jitter reuses the height draw)
        # Uniform over the FOV's area (fallback and "uniform" placement).
        r2lo, r2hi = cfg.min_range_m**2, cfg.range_m**2
        rad = np.sqrt(r2lo + (r2hi - r2lo) * u[:, 0])
        half = math.pi if self._full_fov else self._half_fov
        th = self._mount + half * (2.0 * u[:, 1] - 1.0)
        x, y = rad * np.cos(th), rad * np.sin(th)
        yaw = math.pi * (2.0 * u[:, 2] - 1.0)
        vel = np.zeros((n, 2))
        if cfg.fp_placement == "near_traffic":
            # Beside a base vehicle (the agent itself or traffic in range), in its lane or a neighbour.
            base = np.append(near_idx[nd <= cfg.range_m], r)
            b = base[(u[:, 3] * base.shape[0]).astype(np.intp)]
            byaw = world.yaw[b] - world.yaw[r]
            along = _FP_ALONG_M * (2.0 * u[:, 4] - 1.0)
            lat = _LANE_M * np.floor(3.0 * u[:, 5] - 1.0) + 0.3 * g[:, 2]
            cb, sb = np.cos(byaw), np.sin(byaw)
            tx = lx[b] + cb * along - sb * lat
            ty = ly[b] + sb * along + cb * lat
            ok = self._in_view(tx, ty)
            x, y, yaw = np.where(ok, tx, x), np.where(ok, ty, y), np.where(ok, byaw, yaw)
            wv = world.vel[b]
            vel[:, 0] = np.where(ok, c * wv[:, 0] + s * wv[:, 1], 0.0)
            vel[:, 1] = np.where(ok, -s * wv[:, 0] + c * wv[:, 1], 0.0)
        ti = (u[:, 6] < _FP_TRUCK_PROB).astype(np.intp)  # 0 car, 1 truck
        size = _FP_SIZE_MEAN[ti] + _FP_SIZE_STD[ti] * g
        np.maximum(size, 0.5, out=size)
        np.minimum(size[:, 0], 18.0, out=size[:, 0])  # no truck longer than a road train's unit
        pos = np.empty((n, 3))
        pos[:, 0], pos[:, 1] = x, y
        pos[:, 2] = world.pos[r, 2] - 0.5 * world.size[r, 2] + 0.5 * size[:, 2]  # on the agent's ground
        cls = _FP_CLS[ti]
        return pos, vel, size, yaw, cls

    def _ghosts(
        self,
        world: WorldState,
        r: int,
        agent: int,
        near_idx: np.ndarray,
        nd: np.ndarray,
        lx: np.ndarray,
        ly: np.ndarray,
        c: float,
        s: float,
        rng: np.random.Generator,
    ) -> tuple[np.ndarray, ...]:
        cfg = self.cfg
        n = cfg.n_ghosts
        pos, vel, size, yaw, cls = self._plausible(world, r, near_idx, nd, lx, ly, c, s, n, rng)
        t = cfg.ghost_target_agent
        tr = int(world.agent_rows[t]) if cfg.ghost_region == "agent" and t < world.agent_rows.shape[0] else -1
        if tr >= 0 and t != agent:
            # Just ahead of the target agent, in its frame, then into the sender's frame.
            tyaw = float(world.yaw[tr]) - float(world.yaw[r])
            ct, st = math.cos(tyaw), math.sin(tyaw)
            jit = rng.normal(0.0, 1.0, (n, 2)) * cfg.ghost_spread_m
            ax, ay = cfg.ghost_ahead_m + jit[:, 0], cfg.ghost_lateral_m + jit[:, 1]
            pos[:, 0] = lx[tr] + ct * ax - st * ay
            pos[:, 1] = ly[tr] + st * ax + ct * ay
            yaw = np.full(n, tyaw)
            wv = world.vel[tr]
            vel = np.tile([c * wv[0] + s * wv[1], -s * wv[0] + c * wv[1]], (n, 1))
        elif cfg.ghost_spread_m > 0.0:
            pos[:, :2] += rng.normal(0.0, cfg.ghost_spread_m, (n, 2))
        if cfg.ghost_stationary:
            vel = np.zeros((n, 2))
        return pos, vel, size, yaw, cls


def _side_stream(rng: np.random.Generator) -> np.random.Generator:
    """A generator derived from ``rng``'s current state without advancing ``rng``.

    ``jumped()`` copies the bit generator 2**128 steps ahead (PCG64, Philox, MT19937): the side draws never
    overlap the main stream's and differ every frame, since the main state does. Bit generators without
    ``jumped`` (SFC64) spawn a child of their seed sequence instead, which does not advance ``rng`` either.
    """
    bg = rng.bit_generator
    if hasattr(bg, "jumped"):
        return np.random.Generator(bg.jumped())
    return rng.spawn(1)[0]
