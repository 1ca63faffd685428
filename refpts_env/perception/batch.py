"""Detection of every agent of a frame in one pass over the world state.

:class:`DetectorBatch` gives, for several agents at once, exactly what each agent's
:meth:`Detector.detect <refpts_env.perception.detector.Detector.detect>` (or ``detect_view``)
gives: the shared geometry (local frames, ranges, bearings, field-of-view culling, occlusion)
is computed for all agents in a few numpy calls over concatenated arrays, while each agent
still draws from its own stream the same numbers, in the same order and count, as its own
``detect`` would. Per element the arithmetic is the single-agent code's, operation for
operation, so every detection is bit-identical (``tests/test_detect_batch.py``).

With numba the geometry, the culling, the occlusion test, the thresholds and the boxes run in compiled
passes (:mod:`refpts_env.perception._kernels`, through :func:`refpts_env.kernels.perception_kernels`) that
do the numpy path's operations in its order; the trigonometric and exponential functions and every random
draw stay in numpy. Without numba the numpy path runs; the two give the same bits
(``tests/test_detect_batch.py`` compares them).

Detectors the batch does not cover (``perfect`` and ``adversarial`` kinds, other detector
classes such as the query detector) run their own ``detect`` inside :meth:`DetectorBatch.detect_all`,
as do all agents when two of them share a bit generator (their draws would interleave).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import ModuleType
from typing import Any, NamedTuple

import numpy as np

from refpts_env.geometry import wrap_angle
from refpts_env.kernels import perception_kernels
from refpts_env.perception.detector import (
    _FP_ALONG_M,
    _FP_CLS,
    _FP_SIZE_MEAN,
    _FP_SIZE_STD,
    _FP_TRUCK_PROB,
    _LANE_M,
    _VEHICLE_CLASSES,
    Detector,
    View,
    _agent_row,
)
from refpts_env.perception.visibility import visible_fraction_grouped
from refpts_env.types import ObjectSet, WorldState

# Columns of the per-detector parameter table (every value computed as Detector computes it).
_PARAMS = (
    "range",  # range_m
    "min_range",  # min_range_m
    "full",  # 1.0 for a 360 deg FOV
    "half_fov",
    "mount",
    "mount_c",
    "mount_s",
    "cos_half",
    "gather2",  # squared gather radius (range + occluder margin)
    "r2lo",  # min_range_m ** 2
    "r2hi",  # range_m ** 2
    "r2d",  # r2hi - r2lo
    "fp_half",  # half-angle of uniform false alarms (pi for 360 deg)
    "p0",  # (1 - fn_rate) * p_max
    "p50",
    "p_scale",
    "occ",  # 1.0 with occlusion
    "thr",  # occluded_visibility_threshold
    "rs0",
    "rs1",
    "rs2",
    "cs0",
    "cs1",
    "rbf",  # 1 + range_bias_frac
    "vs0",
    "vs1",
    "ssf",
    "yaw_std",
    "cc",  # class_confusion
    "lat",
    "noisy",
    "near_traffic",
)
_P = {name: i for i, name in enumerate(_PARAMS)}
# The columns the compiled true-positive and false-alarm kernels read (perception._kernels), in their order.
_TP_COLS = [_P[n] for n in ("rbf", "noisy", "rs0", "rs1", "rs2", "cs0", "cs1", "vs0", "vs1", "ssf", "yaw_std", "cc")]
_FP_COLS = [
    _P[n]
    for n in (
        "mount",
        "fp_half",
        "r2lo",
        "r2d",
        "r2hi",
        "range",
        "near_traffic",
        "full",
        "mount_c",
        "mount_s",
        "cos_half",
    )
]
_SEL_COLS = [_P[n] for n in ("full", "occ", "half_fov", "range", "min_range", "p50", "p_scale")]
_VIS_COLS = [_P[n] for n in ("p0", "thr", "occ")]
_NO_CU = np.zeros((0, 2))
_EMPTY = np.zeros(0)


class _Tables(NamedTuple):
    """The parameter tables of one list of agents (rows in the agents' order), contiguous for the kernels."""

    ai: np.ndarray  # (A,) the agents
    pa: np.ndarray  # (A, P) every parameter
    tp: np.ndarray  # (A, 12) the true-positive kernel's (_TP_COLS)
    fp: np.ndarray  # (A, 11) the false-alarm kernels' (_FP_COLS)
    sel: np.ndarray  # (A, 7) select's (_SEL_COLS)
    vis: np.ndarray  # (A, 4) visible's (_VIS_COLS, then 1.0 where the agent has a visibility exponent)
    gather2: np.ndarray
    mount: np.ndarray
    lat: np.ndarray
    src: np.ndarray  # (A,) int16 the agents (the detections' source)
    full: np.ndarray  # (A,) bool: 360 deg field of view
    occ: np.ndarray  # (A,) bool: occlusion
    fov: bool  # some agent's field of view is limited
    cull: bool  # ... and it occludes (its occluders are culled to the FOV)
    groups: list[tuple[int, list[int]]]  # (ray count, the occluding agents with it), ascending counts
    any_cc: bool  # some agent confuses classes


_MAX_TABLES = 64  # agent lists remembered (an episode sees a few: agents leave, the list shrinks)


def _batchable(det: Any) -> bool:
    """Whether ``det`` is a plain :class:`Detector` of a kind the batch reproduces."""
    return type(det) is Detector and det.cfg.kind in ("sensor", "gt_fnfp")


def _row(det: Detector) -> list[float]:
    cfg = det.cfg
    r2lo, r2hi = cfg.min_range_m**2, cfg.range_m**2
    vals = {
        "range": cfg.range_m,
        "min_range": cfg.min_range_m,
        "full": float(det._full_fov),
        "half_fov": det._half_fov,
        "mount": det._mount,
        "mount_c": det._mount_c,
        "mount_s": det._mount_s,
        "cos_half": det._cos_half,
        "gather2": det._gather2,
        "r2lo": r2lo,
        "r2hi": r2hi,
        "r2d": r2hi - r2lo,
        "fp_half": math.pi if det._full_fov else det._half_fov,
        "p0": (1.0 - cfg.fn_rate) * cfg.p_max,
        "p50": cfg.p_range50_m,
        "p_scale": cfg.p_range_scale_m,
        "occ": float(cfg.occlusion),
        "thr": cfg.occluded_visibility_threshold,
        "rs0": cfg.range_std_m,
        "rs1": cfg.range_std_per_m,
        "rs2": cfg.range_std_per_m2,
        "cs0": cfg.cross_std_m,
        "cs1": cfg.cross_std_per_m,
        "rbf": 1.0 + cfg.range_bias_frac,
        "vs0": cfg.vel_std_mps,
        "vs1": cfg.vel_std_per_m,
        "ssf": cfg.size_std_frac,
        "yaw_std": det._yaw_std,
        "cc": cfg.class_confusion,
        "lat": cfg.latency_s,
        "noisy": float(det._noisy),
        "near_traffic": float(cfg.fp_placement == "near_traffic"),
    }
    return [float(vals[n]) for n in _PARAMS]


class DetectorBatch:
    """The detectors of a scene's agents, run together (one :meth:`detect_all` per frame).

    Args:
        detectors: detector ``i`` belongs to possible agent ``i`` (as ``FramePipeline.detectors``).
            Each needs ``detect(world, agent, rng)``; ``detect_view`` too for ``want_view``.
    """

    def __init__(self, detectors: Sequence[Any]) -> None:
        self.detectors = tuple(detectors)
        self._batch = [_batchable(d) for d in self.detectors]
        rows = [_row(d) if ok else [0.0] * len(_PARAMS) for d, ok in zip(self.detectors, self._batch, strict=True)]
        self._par = np.array(rows, dtype=np.float64).reshape(len(self.detectors), len(_PARAMS))
        has_ex = [
            float(ok and d.cfg.visibility_exponent > 0.0) for d, ok in zip(self.detectors, self._batch, strict=True)
        ]
        self._has_ex = np.array(has_ex, np.float64).reshape(-1, 1)
        self._tables: dict[tuple[int, ...], _Tables] = {}

    def _table(self, agents: list[int]) -> _Tables:
        """The parameter tables of ``agents`` (built once per list of agents)."""
        key = tuple(agents)
        tab = self._tables.get(key)
        if tab is None:
            ai = np.array(agents, dtype=np.intp)
            pa = self._par[ai]

            def cols(c: list[int] | int) -> np.ndarray:
                return np.ascontiguousarray(pa[:, c])

            vis = np.ascontiguousarray(np.concatenate([pa[:, _VIS_COLS], self._has_ex[ai]], axis=1))
            dets = [self.detectors[a] for a in agents]
            full, occ = pa[:, _P["full"]] > 0.0, pa[:, _P["occ"]] > 0.0
            rays = sorted({d.cfg.visibility_rays for d, o in zip(dets, occ, strict=True) if o})
            groups = [(k, [j for j, d in enumerate(dets) if occ[j] and d.cfg.visibility_rays == k]) for k in rays]
            tab = _Tables(
                ai,
                pa,
                cols(_TP_COLS),
                cols(_FP_COLS),
                cols(_SEL_COLS),
                vis,
                *(cols(_P[n]) for n in ("gather2", "mount", "lat")),
                ai.astype(np.int16),
                full,
                occ,
                not full.all(),
                bool((~full & occ).any()) and not full.all(),
                groups,
                any(d.cfg.class_confusion > 0.0 for d in dets),
            )
            if len(self._tables) >= _MAX_TABLES:
                self._tables.clear()
            self._tables[key] = tab
        return tab

    def detect_all(
        self,
        world: WorldState,
        agents: Sequence[int],
        rngs: Sequence[np.random.Generator],
        want_view: bool = False,
    ) -> tuple[list[ObjectSet], list[View | None]]:
        """Each agent's detections, as ``[detectors[a].detect(world, a, rngs[j]) for j, a in enumerate(agents)]``.

        Args:
            world: ground truth.
            agents: possible-agent indices; agent ``a`` is seen by ``detectors[a]``.
            rngs: each agent's detector stream (``rngs[j]`` for ``agents[j]``), advanced exactly as its
                own ``detect`` call would advance it.
            want_view: also return each agent's :class:`View` (as ``detect_view``); else Nones.

        Returns:
            (detections per agent, views per agent), both in the order of ``agents``.

        Raises:
            ValueError: ``agents`` and ``rngs`` differ in length, or an agent has no detector.
            TypeError: a stream is not a :class:`numpy.random.Generator`.
            TypeError / ValueError / KeyError: as :meth:`Detector.detect` for a bad agent.
        """
        agents = list(agents)
        rngs = list(rngs)
        if len(agents) != len(rngs):
            raise ValueError(f"got {len(agents)} agents and {len(rngs)} random streams")
        for r in rngs:
            if not isinstance(r, np.random.Generator):
                raise TypeError(f"rngs must be numpy Generators, got {type(r).__name__}")
        n_det = len(self.detectors)
        if not self._agents_ok(world, agents):
            for a in agents:
                _agent_row(world, a)  # the same checks, in the same order, as detect
                if a >= n_det:
                    raise ValueError(f"agent {a} has no detector: the batch holds {n_det}")
        out: list[ObjectSet | None] = [None] * len(agents)
        views: list[View | None] = [None] * len(agents)
        shared = len({id(r.bit_generator) for r in rngs}) < len(rngs)
        batch = [] if shared else [j for j, a in enumerate(agents) if self._batch[a]]
        for j, a in enumerate(agents):
            if shared or not self._batch[a]:
                det = self.detectors[a]
                if want_view:
                    out[j], views[j] = det.detect_view(world, a, rngs[j])
                else:
                    out[j] = det.detect(world, a, rngs[j])
        if batch:
            res, vws = self._run(world, [agents[j] for j in batch], [rngs[j] for j in batch], want_view)
            for k, j in enumerate(batch):
                out[j], views[j] = res[k], vws[k]
        return out, views  # type: ignore[return-value]

    def _agents_ok(self, world: WorldState, agents: list[int]) -> bool:
        """Whether every agent passes ``_agent_row``'s checks and has a detector (checked at once; where some
        agent fails, the caller's loop raises the first agent's error, as ``detect`` would)."""
        agent_rows = world.agent_rows
        n = min(agent_rows.shape[0], len(self.detectors))
        if not all(type(a) is int and 0 <= a < n for a in agents):
            return False
        if not agents:
            return True
        # The few rows and values as Python numbers (math.isfinite of a float64 item is np.isfinite of it).
        listed = agent_rows.tolist()
        r = [listed[a] for a in agents]
        if not min(r) >= 0:
            return False
        finite = math.isfinite
        return all(map(finite, world.pos[r].ravel().tolist())) and all(map(finite, world.yaw[r].ravel().tolist()))

    # ------------------------------------------------------------------ the batched detect

    def _run(
        self, world: WorldState, agents: list[int], rngs: list[np.random.Generator], want_view: bool
    ) -> tuple[list[ObjectSet], list[View | None]]:
        n_a = len(agents)
        dets = [self.detectors[a] for a in agents]
        tab = self._table(agents)
        ai, pa = tab.ai, tab.pa  # pa (A, P)
        rows = world.agent_rows[ai].astype(np.intp)
        yaw_r = world.yaw[rows]
        yl = yaw_r.tolist()
        c_a = np.array([math.cos(v) for v in yl])
        s_a = np.array([math.sin(v) for v in yl])

        lat = tab.lat
        full, occ = tab.full, tab.occ
        kernels = perception_kernels()
        if kernels is not None and not all(
            a.dtype == np.float64 for a in (world.pos, world.vel, world.size, world.yaw)
        ):
            kernels = None  # compiled for float64 worlds (numpy promotes other dtypes its own way)
        if kernels is not None:
            # lx, ly, the candidates, the culling and the targets in two compiled passes (the trigonometry in numpy).
            lx, ly, ag, obj, nd, tgt, t_ag, t_nd, t_arg, m_starts, t_starts, boxes = self._candidates_compiled(
                kernels, world, tab, yaw_r, rows, c_a, s_a, lat
            )
            t_bounds = t_starts.tolist()
        else:
            # Every object in every agent's frame (as _local): positions back-propagated by each latency.
            pos2 = world.pos[:, :2]
            xy = pos2[None] - world.vel[None] * lat[:, None, None]
            if not (lat > 0.0).all():
                xy[lat <= 0.0] = pos2
            dx = xy[:, :, 0] - world.pos[rows, 0][:, None]
            dy = xy[:, :, 1] - world.pos[rows, 1][:, None]
            lx = c_a[:, None] * dx + s_a[:, None] * dy
            ly = (-s_a)[:, None] * dx + c_a[:, None] * dy

            # Candidates (as Detector._candidates), flattened agent after agent, rows ascending.
            d2 = lx * lx + ly * ly
            near = d2 <= pa[:, _P["gather2"]][:, None]
            near[np.arange(n_a), rows] = False
            ag, obj = np.nonzero(near)
            nd = np.sqrt(d2[ag, obj])
            pm = pa[ag]  # (M, P) each candidate's agent parameters
            off = None
            if not full.all():
                off = np.abs(wrap_angle(np.arctan2(ly[ag, obj], lx[ag, obj]) - pm[:, _P["mount"]]))
                cull = ~full & occ
                if cull.any():
                    # Occluders matter only where they reach into the FOV (angular radius of their box).
                    rad = 0.5 * np.hypot(world.size[obj, 0], world.size[obj, 1])
                    keep = off <= pm[:, _P["half_fov"]] + np.arcsin(np.minimum(rad / np.maximum(nd, 1e-9), 1.0))
                    keep |= ~cull[ag]
                    ag, obj, nd, off, pm = ag[keep], obj[keep], nd[keep], off[keep], pm[keep]
            in_view = (nd <= pm[:, _P["range"]]) & (nd >= pm[:, _P["min_range"]])
            if off is not None:
                in_view &= (pm[:, _P["full"]] > 0.0) | (off <= pm[:, _P["half_fov"]])
            tgt = np.flatnonzero(in_view)  # into the candidates
            t_ag = ag[tgt]
            t_nd = nd[tgt]
            m_starts = np.searchsorted(ag, np.arange(n_a + 1))
            t_starts = np.searchsorted(t_ag, np.arange(n_a + 1))
            tp = pm[tgt]  # (T, P)

        # Visible fractions (as Detector._visibility) of the occluding agents' targets.
        vis = np.ones(tgt.shape[0])
        if tab.groups and tgt.shape[0]:
            if kernels is None:
                xy = np.empty((obj.shape[0], 2))  # (B, 2) like Detector's column_stack (strided columns)
                xy[:, 0] = lx[ag, obj]
                xy[:, 1] = ly[ag, obj]
                size = world.size[obj]
                boxes = (xy, world.yaw[obj] - yaw_r[ag], size[:, 0], size[:, 1])
            self._visibility(world, dets, rows, tab.groups, ag, boxes, tgt, t_ag, m_starts, vis)
        # Detection probability (as _detect_prob and _range_factor); exp(-inf) = 0 gives p0 exactly without fall-off.
        if kernels is not None:
            e = np.exp(t_arg)
            w = np.empty(e.shape[0])
            for j, d in enumerate(dets):
                ex = d.cfg.visibility_exponent
                if ex > 0.0:
                    a, b = t_bounds[j], t_bounds[j + 1]
                    w[a:b] = vis[a:b] ** ex  # ``**`` with a scalar, as Detector (0.5 is a sqrt there)
            n_t = e.shape[0]
            p, ok = np.empty(n_t), np.empty(n_t, bool)
            vt, p_vis = np.empty(n_t, np.intp), np.empty(n_t)
            v_starts = np.empty(n_a + 1, np.intp)
            n_v = kernels.visible(t_ag, tgt, e, vis, w, tab.vis, p, ok, vt, p_vis, v_starts)
            vt, p_vis = vt[:n_v], p_vis[:n_v]
        else:
            e = np.exp((t_nd - tp[:, _P["p50"]]) / tp[:, _P["p_scale"]])
            p = tp[:, _P["p0"]] / (1.0 + e)
            for j, d in enumerate(dets):
                ex = d.cfg.visibility_exponent
                if ex > 0.0:
                    a, b = int(t_starts[j]), int(t_starts[j + 1])
                    p[a:b] = p[a:b] * vis[a:b] ** ex  # ``**`` with a scalar, as Detector (0.5 is a sqrt there)
            ok = (vis > 0.0) & (vis >= tp[:, _P["thr"]])
            ok |= tp[:, _P["occ"]] <= 0.0
            vt = tgt[ok]  # visible targets, into the candidates
            p_vis = p[ok]
            v_starts = np.searchsorted(ag[vt], np.arange(n_a + 1))
        view_list: list[View | None] = [None] * n_a
        if want_view:
            rf = 1.0 / (1.0 + e)
            pv = np.where(ok, p, 0.0)
            t_obj = obj[tgt]
            for j, a in enumerate(agents):
                s0, s1 = int(t_starts[j]), int(t_starts[j + 1])
                fin = math.isfinite(dets[j].cfg.p_range50_m)
                view_list[j] = View(
                    a,
                    t_obj[s0:s1],
                    t_nd[s0:s1],
                    vis[s0:s1],
                    rf[s0:s1] if fin else np.ones(s1 - s0),
                    pv[s0:s1] if dets[j].cfg.occlusion else p[s0:s1].copy(),
                )
        v_bounds = v_starts.tolist()

        # Draws, per agent in Detector's order: hits | noise, class confusion, scores, false-alarm counts |
        # false alarms. Each pass depends only on the agent's own earlier draws.
        u_hit = np.empty(vt.shape[0])
        for j, r in enumerate(rngs):
            r.random(out=u_hit[v_bounds[j] : v_bounds[j + 1]])
        if kernels is not None:
            h, h_ag, h_starts = (
                np.empty(vt.shape[0], np.intp),
                np.empty(vt.shape[0], np.intp),
                np.empty(n_a + 1, np.intp),
            )
            n_hit = kernels.hits(u_hit, p_vis, vt, v_starts, h, h_ag, h_starts)
            h, h_ag = h[:n_hit], h_ag[:n_hit]
        else:
            h = vt[u_hit < p_vis]  # detected candidates
            h_ag = ag[h]
            h_starts = np.searchsorted(h_ag, np.arange(n_a + 1))
            n_hit = h.shape[0]
        h_bounds = h_starts.tolist()
        nz = np.zeros((n_hit, 9))
        cu = np.zeros((n_hit, 2)) if tab.any_cc else None
        score_tp = np.ones(n_hit)
        n_fp = [0] * n_a
        f_bounds = [0] * (n_a + 1)
        for j, (d, r) in enumerate(zip(dets, rngs, strict=True)):
            cfg = d.cfg
            a, b = h_bounds[j], h_bounds[j + 1]
            k = b - a
            if d._noisy and k:
                r.standard_normal(out=nz[a:b])
            if cu is not None and cfg.class_confusion > 0.0 and k:
                r.random(out=cu[a:b])
            if cfg.kind == "sensor":
                score_tp[a:b] = r.beta(cfg.score_tp[0], cfg.score_tp[1], k)
            nf = int(r.poisson(cfg.clutter_rate)) if cfg.clutter_rate > 0.0 else 0
            if cfg.fp_rate > 0.0:
                m = cfg.fp_rate * (v_bounds[j + 1] - v_bounds[j])
                nf += math.floor(m) + int(r.random() < m - math.floor(m))
            n_fp[j] = nf
            f_bounds[j + 1] = f_bounds[j] + nf
        f_starts = np.array(f_bounds, np.intp)
        n_f = f_bounds[-1]
        fu = np.empty((n_f, 7))
        fg = np.empty((n_f, 3))
        score_fp = np.ones(n_f)
        for j, (d, r) in enumerate(zip(dets, rngs, strict=True)):
            if n_fp[j]:
                a, b = f_bounds[j], f_bounds[j + 1]
                r.random(out=fu[a:b])
                r.standard_normal(out=fg[a:b])
                if d.cfg.kind == "sensor":
                    score_fp[a:b] = r.beta(d.cfg.score_fp[0], d.cfg.score_fp[1], n_fp[j])

        f_ag = np.array([j for j in range(n_a) for _ in range(n_fp[j])], np.intp)
        counts = [h_bounds[j + 1] - h_bounds[j] + n_fp[j] for j in range(n_a)]
        o_bounds = [h + f for h, f in zip(h_bounds, f_bounds, strict=True)]
        n_o = o_bounds[-1]
        pos = np.empty((n_o, 3))
        vel = np.empty((n_o, 2))
        size = np.empty((n_o, 3))
        yaw = np.empty(n_o)
        score = np.empty(n_o)
        cls = np.empty(n_o, np.int16)
        gid = np.empty(n_o, np.int64)
        out = (pos, vel, size, yaw, cls, gid, score)
        if kernels is not None:
            source, age = np.empty(n_o, np.int16), np.empty(n_o)
            out += (source, age)
            # Each agent's true positives, then its false alarms, written in place (the same bits).
            self._boxes_compiled(
                kernels, world, tab, c_a, s_a, yaw_r, rows, obj, nd, m_starts, lx, ly, h, h_ag, nz, cu, score_tp,
                h_starts, f_starts, f_ag, fu, fg, score_fp, out,
            )  # fmt: skip
            if not kernels.wrap_in_place(yaw):
                yaw = wrap_angle(yaw)
        else:
            # True positives (as _true_positives / _measure / _confuse).
            tpos, tvel, tsize, tyaw, tcls, tgid = self._true_boxes(
                world, pa, c_a, s_a, yaw_r, ag, obj, nd, lx, ly, h, h_ag, nz, cu
            )
            # False alarms (as _plausible).
            fpos, fvel, fsize, fyaw, fcls = self._plausible(
                world, pa, c_a, s_a, yaw_r, rows, ag, obj, nd, m_starts, lx, ly, f_ag, fu, fg
            )
            # Assemble: each agent's true positives, then its false alarms.
            o_starts = np.array(o_bounds, np.intp)
            tp_at = np.arange(n_hit) + (o_starts[:-1] - h_starts[:-1])[h_ag]
            fp_at = np.arange(n_f) + (o_starts[:-1] + np.diff(h_starts) - f_starts[:-1])[f_ag]
            pos[tp_at], pos[fp_at] = tpos, fpos
            vel[tp_at], vel[fp_at] = tvel, fvel
            size[tp_at], size[fp_at] = tsize, fsize
            yaw[tp_at], yaw[fp_at] = tyaw, fyaw
            score[tp_at], score[fp_at] = score_tp, score_fp
            cls[tp_at], cls[fp_at] = tcls, fcls
            gid[tp_at], gid[fp_at] = tgid, -1
            yaw = wrap_angle(yaw)
            source = np.repeat(np.array(agents, np.int16), counts)
            age = np.repeat(lat, counts)
        res = []
        for j, d in enumerate(dets):
            a, b = o_bounds[j], o_bounds[j + 1]
            g = gid[a:b]
            res.append(
                ObjectSet.from_canonical(
                    {
                        "pos": pos[a:b],
                        "vel": vel[a:b],
                        "size": size[a:b],
                        "yaw": yaw[a:b],
                        "score": score[a:b],
                        "cls": cls[a:b],
                        "query": d._queries(g, rngs[j]) if d.cfg.query_dim else None,
                        "gt_id": g,
                        "source": source[a:b],
                        "age": age[a:b],
                    }
                )
            )
        return res, view_list

    @staticmethod
    def _visibility(
        world: WorldState,
        dets: list[Detector],
        rows: np.ndarray,
        groups: list[tuple[int, list[int]]],
        ag: np.ndarray,
        boxes: tuple[np.ndarray, ...],
        tgt: np.ndarray,
        t_ag: np.ndarray,
        m_starts: np.ndarray,
        vis: np.ndarray,
    ) -> None:
        """Fill ``vis`` for the targets of occluding agents (one grouped pass per ray count).

        ``groups``: (ray count, the occluding agents with it); ``boxes``: the candidates' ``(xy (B, 2), yaw,
        length, width)`` in their agent's frame.
        """
        for k, grp in groups:
            if len(grp) == len(dets):
                b_idx = None
                starts = m_starts
                t_sel = None
                t_loc = tgt
                t_grp = t_ag
            else:
                sel = np.isin(ag, grp)
                b_idx = np.flatnonzero(sel)
                # Boxes of the group's agents, renumbered; their targets likewise.
                gi = np.cumsum(sel) - 1
                t_sel = np.flatnonzero(np.isin(t_ag, grp))
                t_loc = gi[tgt[t_sel]]
                t_grp = np.searchsorted(np.array(grp), t_ag[t_sel])
                cnt = np.array([m_starts[j + 1] - m_starts[j] for j in grp], dtype=np.intp)
                starts = np.concatenate([[0], np.cumsum(cnt)]).astype(np.intp)
            xy, yaw, length, width = boxes if b_idx is None else (b[b_idx] for b in boxes)
            segs = [dets[j]._segments(world, int(rows[j])) for j in grp]
            v = visible_fraction_grouped(
                xy,
                yaw,
                length,
                width,
                starts,
                t_loc,
                t_grp,
                k,
                segs if any(s is not None for s in segs) else None,
            )
            if t_sel is None:
                vis[:] = v
            else:
                vis[t_sel] = v

    def _candidates_compiled(
        self,
        kernels: ModuleType,
        world: WorldState,
        tab: _Tables,
        yaw_r: np.ndarray,
        rows: np.ndarray,
        c_a: np.ndarray,
        s_a: np.ndarray,
        lat: np.ndarray,
    ) -> tuple[np.ndarray, ...]:
        """The local frames, candidates and targets of :meth:`_run`'s numpy path, compiled (the same bits).

        Returns:
            ``(lx, ly, ag, obj, nd, tgt, t_ag, t_nd, t_arg, m_starts, t_starts, boxes)`` as the numpy path computes
            them, ``t_arg`` the targets' ``(nd - p50) / p_scale``, ``boxes`` the candidates' ``(xy, yaw, length,
            width)`` in their agent's frame.
        """
        pa = tab.pa
        n_a, n = rows.shape[0], world.pos.shape[0]
        cap = n_a * n
        lx = np.empty((n_a, n))
        ly = np.empty((n_a, n))
        ag = np.empty(cap, np.intp)
        obj = np.empty(cap, np.intp)
        nd = np.empty(cap)
        lxc = np.empty(cap)
        lyc = np.empty(cap)
        fov, cull = tab.fov, tab.cull
        # The boxes' half diagonals (the angular radius of an occluder that may reach into a limited FOV).
        rad = 0.5 * np.hypot(world.size[:, 0], world.size[:, 1]) if cull else _EMPTY
        q = np.empty(cap) if cull else _EMPTY
        m = kernels.candidates(
            world.pos, world.vel, rows, c_a, s_a, lat, tab.gather2, rad, lx, ly, ag, obj, nd, lxc, lyc, q
        )
        ag, obj, nd = ag[:m], obj[:m], nd[:m]
        off = asn = _EMPTY
        if fov:
            # The bearings off the mount direction, wrapped (their absolute value is taken in select).
            off = np.arctan2(lyc[:m], lxc[:m])
            if not kernels.wrap_off(off, ag, tab.mount):
                off = wrap_angle(off - pa[ag, _P["mount"]])
            if cull:
                asn = np.arcsin(q[:m])
        tgt, t_ag = np.empty(m, np.intp), np.empty(m, np.intp)
        t_nd, t_arg = np.empty(m), np.empty(m)
        m_starts = np.empty(n_a + 1, np.intp)
        t_starts = np.empty(n_a + 1, np.intp)
        bxy, byaw, blen, bwid = np.empty((m, 2)), np.empty(m), np.empty(m), np.empty(m)
        k, t = kernels.select(
            ag, obj, nd, off, asn, tab.sel, n_a, m_starts, tgt, t_starts, t_ag, t_nd, t_arg, lxc, lyc, world.yaw,
            yaw_r, world.size, bxy, byaw, blen, bwid,
        )  # fmt: skip
        boxes = (bxy[:k], byaw[:k], blen[:k], bwid[:k])
        return lx, ly, ag[:k], obj[:k], nd[:k], tgt[:t], t_ag[:t], t_nd[:t], t_arg[:t], m_starts, t_starts, boxes

    def _boxes_compiled(
        self,
        kernels: ModuleType,
        world: WorldState,
        tab: _Tables,
        c_a: np.ndarray,
        s_a: np.ndarray,
        yaw_r: np.ndarray,
        rows: np.ndarray,
        obj: np.ndarray,
        nd: np.ndarray,
        m_starts: np.ndarray,
        lx: np.ndarray,
        ly: np.ndarray,
        h: np.ndarray,
        h_ag: np.ndarray,
        nz: np.ndarray,
        cu: np.ndarray | None,
        score_tp: np.ndarray,
        h_starts: np.ndarray,
        f_starts: np.ndarray,
        f_ag: np.ndarray,
        fu: np.ndarray,
        fg: np.ndarray,
        score_fp: np.ndarray,
        out: tuple[np.ndarray, ...],
    ) -> None:
        """:meth:`_true_boxes`, :meth:`_plausible` and their assembly into ``out`` (pos, vel, size, raw yaw, cls,
        gt_id, score, source, age; each agent's detections, then its false alarms), compiled; the cosines and
        sines of the false alarms' bearings and bases' headings in numpy."""
        wpos, wvel, wsize, wyaw = world.pos, world.vel, world.size, world.yaw
        kernels.true_boxes(
            h_ag, h, obj, nd, lx, ly, tab.tp, c_a, s_a, yaw_r, wpos, wvel, wsize, wyaw, world.cls,
            world.ids, nz, _NO_CU if cu is None else cu, _VEHICLE_CLASSES, score_tp, tab.src, tab.lat, f_starts, *out,
        )  # fmt: skip
        n_f = f_ag.shape[0]
        if not n_f:
            return
        fpar = tab.fp
        th = np.empty(n_f)
        base = np.empty(n_f, np.intp)
        byaw = np.empty(n_f)
        kernels.fp_bases(f_ag, fu, fpar, m_starts, obj, nd, rows, wyaw, yaw_r, th, base, byaw)
        kernels.fp_boxes(
            f_ag, fu, fg, fpar, np.cos(th), np.sin(th), base, byaw, np.cos(byaw), np.sin(byaw), lx, ly, c_a, s_a,
            rows, wpos, wsize, wvel, _FP_SIZE_MEAN, _FP_SIZE_STD, _FP_CLS, _FP_TRUCK_PROB, _FP_ALONG_M, _LANE_M,
            score_fp, tab.src, tab.lat, h_starts, *out,
        )  # fmt: skip

    @staticmethod
    def _true_boxes(
        world: WorldState,
        pa: np.ndarray,
        c_a: np.ndarray,
        s_a: np.ndarray,
        yaw_r: np.ndarray,
        ag: np.ndarray,
        obj: np.ndarray,
        nd: np.ndarray,
        lx: np.ndarray,
        ly: np.ndarray,
        h: np.ndarray,
        h_ag: np.ndarray,
        nz: np.ndarray,
        cu: np.ndarray | None,
    ) -> tuple[np.ndarray, ...]:
        """Noisy boxes of the detected candidates ``h`` (as Detector._measure and _confuse)."""
        k = h.shape[0]
        hr = obj[h]
        dist = nd[h]
        hp = pa[h_ag]
        c, s = c_a[h_ag], s_a[h_ag]
        lxr, lyr = lx[h_ag, hr], ly[h_ag, hr]
        z = world.pos[hr, 2]
        wv = world.vel[hr]
        vx, vy = c * wv[:, 0] + s * wv[:, 1], (-s) * wv[:, 0] + c * wv[:, 1]
        size = world.size[hr]
        yaw = world.yaw[hr] - yaw_r[h_ag]
        x, y = lxr * hp[:, _P["rbf"]], lyr * hp[:, _P["rbf"]]  # x 1.0 is exact without a range bias
        noisy = hp[:, _P["noisy"]] > 0.0
        if k and noisy.any():
            inv = 1.0 / np.maximum(dist, 1e-9)
            ux, uy = lxr * inv, lyr * inv  # line of sight
            sr = hp[:, _P["rs0"]] + (hp[:, _P["rs1"]] + hp[:, _P["rs2"]] * dist) * dist
            sc = hp[:, _P["cs0"]] + hp[:, _P["cs1"]] * dist
            er, ec = sr * nz[:, 0], sc * nz[:, 1]
            nx = x + ux * er - uy * ec
            ny = y + uy * er + ux * ec
            nzz = z + sc * nz[:, 2]
            sv = hp[:, _P["vs0"]] + hp[:, _P["vs1"]] * dist
            nvx = vx + sv * nz[:, 3]
            nvy = vy + sv * nz[:, 4]
            nsize = size * (1.0 + hp[:, _P["ssf"], None] * nz[:, 5:8])
            np.maximum(nsize, 0.05, out=nsize)
            nyaw = yaw + hp[:, _P["yaw_std"]] * nz[:, 8]
            if noisy.all():
                x, y, z, vx, vy, size, yaw = nx, ny, nzz, nvx, nvy, nsize, nyaw
            else:
                x, y, z = np.where(noisy, nx, x), np.where(noisy, ny, y), np.where(noisy, nzz, z)
                vx, vy = np.where(noisy, nvx, vx), np.where(noisy, nvy, vy)
                size, yaw = np.where(noisy[:, None], nsize, size), np.where(noisy, nyaw, yaw)
        pos = np.empty((k, 3))
        pos[:, 0], pos[:, 1], pos[:, 2] = x, y, z
        vel = np.empty((k, 2))
        vel[:, 0], vel[:, 1] = vx, vy
        cls = world.cls[hr].astype(np.int16)
        if cu is not None and k:
            swap = cu[:, 0] < hp[:, _P["cc"]]
            nv = _VEHICLE_CLASSES.shape[0]
            off = 1 + (cu[:, 1] * (nv - 1)).astype(np.intp)
            at = np.argmax(_VEHICLE_CLASSES[None, :] == cls[:, None], axis=1)
            cls = np.where(swap, _VEHICLE_CLASSES[(at + off) % nv], cls)
        return pos, vel, size, yaw, cls, world.ids[hr].astype(np.int64)

    @staticmethod
    def _plausible(
        world: WorldState,
        pa: np.ndarray,
        c_a: np.ndarray,
        s_a: np.ndarray,
        yaw_r: np.ndarray,
        rows: np.ndarray,
        ag: np.ndarray,
        obj: np.ndarray,
        nd: np.ndarray,
        m_starts: np.ndarray,
        lx: np.ndarray,
        ly: np.ndarray,
        f_ag: np.ndarray,
        u: np.ndarray,
        g: np.ndarray,
    ) -> tuple[np.ndarray, ...]:
        """False-alarm boxes from their draws ``u`` (n, 7) and ``g`` (n, 3) (as Detector._plausible)."""
        n = f_ag.shape[0]
        fp = pa[f_ag]
        rad = np.sqrt(fp[:, _P["r2lo"]] + fp[:, _P["r2d"]] * u[:, 0])
        th = fp[:, _P["mount"]] + fp[:, _P["fp_half"]] * (2.0 * u[:, 1] - 1.0)
        x, y = rad * np.cos(th), rad * np.sin(th)
        yaw = math.pi * (2.0 * u[:, 2] - 1.0)
        vel = np.zeros((n, 2))
        nt = fp[:, _P["near_traffic"]] > 0.0
        if n and nt.any():
            # Base vehicles per agent: its candidates within range (ascending rows), then itself.
            in_r = np.flatnonzero(nd <= pa[ag, _P["range"]])
            n_a = rows.shape[0]
            base = np.concatenate([obj[in_r], rows])
            order = np.argsort(np.concatenate([ag[in_r], np.arange(n_a)]), kind="stable")
            base = base[order]
            nb = np.bincount(ag[in_r], minlength=n_a) + 1
            b_start = np.cumsum(nb) - nb
            b = base[b_start[f_ag] + (u[:, 3] * nb[f_ag]).astype(np.intp)]
            byaw = world.yaw[b] - yaw_r[f_ag]
            along = _FP_ALONG_M * (2.0 * u[:, 4] - 1.0)
            lat = _LANE_M * np.floor(3.0 * u[:, 5] - 1.0) + 0.3 * g[:, 2]
            cb, sb = np.cos(byaw), np.sin(byaw)
            tx = lx[f_ag, b] + cb * along - sb * lat
            ty = ly[f_ag, b] + sb * along + cb * lat
            d2 = tx * tx + ty * ty
            ok = (d2 <= fp[:, _P["r2hi"]]) & (d2 >= fp[:, _P["r2lo"]])
            full = fp[:, _P["full"]] > 0.0
            if not full.all():
                # Bearing within the FOV <=> projection on the mount direction >= d cos(half FOV).
                proj = tx * fp[:, _P["mount_c"]] + ty * fp[:, _P["mount_s"]]
                ok &= full | (proj >= np.sqrt(d2) * fp[:, _P["cos_half"]])
            ok &= nt
            x, y, yaw = np.where(ok, tx, x), np.where(ok, ty, y), np.where(ok, byaw, yaw)
            wv = world.vel[b]
            c, s = c_a[f_ag], s_a[f_ag]
            vel[:, 0] = np.where(ok, c * wv[:, 0] + s * wv[:, 1], 0.0)
            vel[:, 1] = np.where(ok, (-s) * wv[:, 0] + c * wv[:, 1], 0.0)
        ti = (u[:, 6] < _FP_TRUCK_PROB).astype(np.intp)  # 0 car, 1 truck
        size = _FP_SIZE_MEAN[ti] + _FP_SIZE_STD[ti] * g
        np.maximum(size, 0.5, out=size)
        np.minimum(size[:, 0], 18.0, out=size[:, 0])
        pos = np.empty((n, 3))
        pos[:, 0], pos[:, 1] = x, y
        ground = world.pos[rows, 2] - 0.5 * world.size[rows, 2]
        pos[:, 2] = ground[f_ag] + 0.5 * size[:, 2]
        return pos, vel, size, yaw, _FP_CLS[ti]


def detect_all(
    detectors: Sequence[Any],
    world: WorldState,
    agents: Sequence[int],
    rngs: Sequence[np.random.Generator],
    want_view: bool = False,
) -> tuple[list[ObjectSet], list[View | None]]:
    """One-shot :meth:`DetectorBatch.detect_all` (build a :class:`DetectorBatch` once to run it every frame)."""
    return DetectorBatch(detectors).detect_all(world, agents, rngs, want_view)
