"""Multi-object tracker on fused reference points, in the world frame as the ego believes it.

Tracks are kept as structure-of-arrays (one row per track); prediction, gating and the Kalman
update are batched over tracks. Life cycle: every unmatched detection starts a tentative track;
``n_confirm`` hits confirm it; a track missing more than ``max_misses`` (tentative:
``max_misses_tentative``) consecutive frames is deleted, coasting on its prediction until then.

A detection's ``age`` (the time its position lags behind the frame: sensor latency, an undelayed
channel delay) is compensated before association, by its own velocity if it has one, else by the
velocity of the track it is compared with. A track born without a velocity opens a wider gate for
its second detection in the next frame (two-point initialization, ``unknown_vel_gate_mps``).

A supplied velocity (``has_vel``) initializes a new track's velocity with a small covariance, so a
newly introduced object is predicted where it will be (the paper's Fig. 4); without it a track
starts at rest with a large velocity covariance and lags until it has been seen twice. A supplied
size (``has_size``) penalizes size-inconsistent pairs in the association cost.

The tracker never reads ``gt_id`` for decisions; it only carries the last associated detection's
``gt_id`` through for attribution in metrics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from refpts_env.geometry import wrap_angle
from refpts_env.kernels import kalman_kernels
from refpts_env.tracking import gating
from refpts_env.tracking.config import TrackerConfig
from refpts_env.tracking.gating import _ALL_PAIRS_MAX, _assign_stages, associate, within
from refpts_env.tracking.kalman import cv_model, predict, update
from refpts_env.tracking.state import N_CLASSES, PackedTracks, TrackState
from refpts_env.types import ObjectSet


@dataclass(frozen=True, eq=False)
class Tracks:
    """Tracks reported for one frame.

    Attributes:
        ids: (N,) int64 stable track ids (never reused within an episode).
        objects: world-frame states: pos, vel (filter velocity), size (smoothed), yaw, score (tracking
            score), cls (majority class), gt_id (of the last associated detection, attribution only),
            source (of the last associated detection), age (seconds since last associated).
        confirmed: (N,) bool.
        age_s: (N,) seconds since birth.
        hits: (N,) associated detections so far.
        misses: (N,) consecutive frames without a detection (0 = updated this frame).
    """

    ids: np.ndarray
    objects: ObjectSet
    confirmed: np.ndarray
    age_s: np.ndarray
    hits: np.ndarray
    misses: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])


class Tracker:
    """Constant-velocity Kalman multi-object tracker (one per ego).

    Args:
        cfg: tracker configuration.
    """

    def __init__(self, cfg: TrackerConfig | None = None) -> None:
        cfg = TrackerConfig() if cfg is None else cfg
        if not isinstance(cfg, TrackerConfig):
            raise TypeError(f"cfg must be a TrackerConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self._r2 = np.eye(2) * cfg.meas_pos_std**2
        self._r4 = np.diag([cfg.meas_pos_std**2] * 2 + [cfg.meas_vel_std**2] * 2)
        # The new tracks' covariance diagonal, as ``_birth`` computes it (index: born with a velocity).
        self._pos_var = float(cfg.meas_pos_std**2)
        self._vel_var = np.array([cfg.init_vel_std, cfg.init_vel_std_known], dtype=np.float64) ** 2
        self._models: dict[float, tuple[np.ndarray, np.ndarray]] = {}  # cv_model per step length
        # The configuration as the compiled path passes it (the kernels' argument types: float, int, bool).
        self._euclidean = cfg.gate == "euclidean"
        self._young = cfg.unknown_vel_gate_mps > 0.0
        self._compensate = bool(cfg.compensate_age)
        self._use_vel = bool(cfg.use_det_velocity)
        self._gate_m, self._size_weight = float(cfg.gate_m), float(cfg.size_weight)
        self._log_ratio = float(np.log(cfg.max_size_ratio))
        self._alpha, self._min_score = float(cfg.size_alpha), float(cfg.birth_min_score)
        self._exclusion_m = float(cfg.birth_exclusion_m)
        self._n_confirm, self._max_misses = int(cfg.n_confirm), int(cfg.max_misses)
        self._max_misses_tentative = int(cfg.max_misses_tentative)
        self._filtered = cfg.report == "confirmed" or not cfg.report_v2v_tentative or not cfg.report_coasting
        self._tentative_scale, self._weak_scale = float(cfg.tentative_score_scale), float(cfg.v2v_tentative_score_scale)
        self._weak_hits, self._yaw_min_speed = int(cfg.v2v_min_hits), float(cfg.yaw_min_speed)
        # The coasting factors ``coast_score_decay ** misses`` of every miss count a live track can have, by the
        # report's own numpy power (element by element: the same values as on the tracks' misses).
        n_misses = max(cfg.max_misses, cfg.max_misses_tentative) + 1
        self._decay_of = cfg.coast_score_decay ** np.arange(n_misses, dtype=np.int64).astype(np.float64)
        self.reset()

    def reset(self) -> None:
        """Drop all tracks and restart ids at 0."""
        # The tracks: a TrackState on the numpy path, None while the compiled path keeps them packed (``_pk``).
        self._s: TrackState | None = TrackState.empty()
        self._pk: PackedTracks | None = None
        self._next_id = 0
        self._t: float | None = None
        self._works: dict[tuple[int, int, bool], tuple[np.ndarray, ...]] = {}  # see _work
        self._flag_arrays: dict[tuple[bool, int], np.ndarray] = {}  # scalar flags' arrays (compiled path)

    @property
    def num_tracks(self) -> int:
        """Live tracks (tentative and confirmed)."""
        return self._pk.n if self._s is None else len(self._s)

    def update(
        self,
        objects_world: ObjectSet,
        has_vel: np.ndarray | bool,
        t: float,
        has_size: np.ndarray | bool = True,
        from_v2v: np.ndarray | bool = False,
    ) -> Tracks:
        """Advance to time ``t`` and associate this frame's detections.

        Args:
            objects_world: detections / fused points in the world frame (as the ego believes it).
            has_vel: (N,) or scalar, which rows carry a real velocity.
            t: frame time, seconds; must not decrease.
            has_size: (N,) or scalar, which rows carry a real size (else class defaults: no size cost).
            from_v2v: (N,) or scalar, which rows exist only thanks to received points (the fusion's
                ``from_v2v``); a track none of whose hits came from the ego's own sensor is hidden
                while tentative when ``report_v2v_tentative`` is off.

        Returns:
            The reported tracks after the update.

        Raises:
            ValueError: on time going backwards, mismatched flag shapes or non-finite detections.
        """
        t = float(t)
        kernels = kalman_kernels()
        if kernels is not None:
            if self._pk is None:
                self._pk, self._s = PackedTracks.from_state(self._s), None
            return self._update_compiled(objects_world, has_vel, t, has_size, from_v2v, kernels)
        if self._s is None:  # the tracks the compiled path left, as arrays of their own
            self._s, self._pk = self._pk.state().copy(), None
        cfg = self.cfg
        det = objects_world
        hv, hs, fv, hv_any, fv_any = self._checked(det, t, has_vel, has_size, from_v2v)
        dt = 0.0 if self._t is None else t - self._t
        self._t = t
        s = self._s
        nt, nd = len(s), len(det)
        if nt and dt > 0:
            s.x, s.p = predict(s.x, s.p, *self._model(dt))
        age = np.maximum(det.age, 0.0) if cfg.compensate_age else np.zeros(nd)
        # Detections with their own velocity are brought to time t here; the others per pair. (With
        # no such row ``np.where`` would add zeros: ``+ 0.0`` is the same sum, -0.0 included.)
        if not hv_any:
            fwd = det.pos[:, :2] + 0.0
            lagged = _any(age)
        else:
            fwd = det.pos[:, :2] + np.where(hv[:, None], det.vel * age[:, None], 0.0)
            lagged = _any(age[~hv])
        hs_all = has_size is True
        ti, di = associate(s, det, hs, hv, age, fwd, dt, cfg, lagged=lagged, hs_all=hs_all)
        if ti.size:
            self._update_matched(s, det, ti, di, fwd, hv, hs, fv, age, t, (hv_any, fv_any, lagged, hs_all))
        if ti.size == nt:  # every track updated: no misses, none deleted
            s.misses[:] = 0
        else:
            s.misses += 1
            s.misses[ti] = 0
            keep = s.misses <= np.where(s.confirmed, cfg.max_misses, cfg.max_misses_tentative)
            if not _all(keep):
                s = s.select(keep)
        if di.size < nd:
            s = self._births(s, det, ti, di, fwd, hv, hs, fv, t)
        s.confirmed |= s.hits >= cfg.n_confirm
        self._s = s
        return self._report(t)

    def _update_compiled(
        self,
        det: ObjectSet,
        has_vel: np.ndarray | bool,
        t: float,
        has_size: np.ndarray | bool,
        from_v2v: np.ndarray | bool,
        kernels: ModuleType,
    ) -> Tracks:
        """:meth:`update` on the compiled kernels: the same tracks, ids and report.

        A small frame under the euclidean gate (at most ``_ALL_PAIRS_MAX`` pairs) takes two calls around the
        distances (numpy's ``hypot``): ``frame_start`` (checks, prediction, ``fwd``, gates, offsets) and
        ``frame_match`` (gate, then when the gated pairs are one-to-one the matched update, misses and births'
        rows; pairs in conflict go to the assignment and then ``frame_finish`` does those); larger frames go
        through :func:`associate`.
        """
        cfg = self.cfg
        hv, hs, fv, hv_any, fv_any = self._flags(det, t, has_vel, has_size, from_v2v, self._flag_arrays)
        dt = 0.0 if self._t is None else t - self._t
        pk = self._pk
        nt, nd = pk.n, hv.shape[0]
        if nt + nd > pk.cap:  # room for every detection to start a track: births and deaths then stay in place
            pk.reserve(nt + nd)
        gate_kernels = gating.kalman_kernels()  # None where gating runs on numpy (tests)
        dense = bool(nt and nd and nt * nd <= _ALL_PAIRS_MAX and self._euclidean and gate_kernels is not None)
        moved = bool(nt and dt > 0)
        f, q = self._model(dt) if moved else _NO_MODEL
        work = self._work(nt, nd, dense)
        age, fwd, diff, gate, clamp = work[:5]
        if dense:
            young_on = self._young and dt > 0.0
            wide = cfg.gate_m + cfg.unknown_vel_gate_mps * dt
        else:
            young_on, wide = False, 0.0
        hs_all = has_size is True
        fb, pb, ib, bb, sb = pk.f, pk.p, pk.i, pk.b, pk.src
        flags = kernels.frame_start_packed(
            det.pos, det.vel, det.size, det.score, det.yaw, det.cls, N_CLASSES, det.age, hv, hv_any,
            self._compensate, fb, pb, ib, bb, sb, nt, f, q, moved, young_on, self._gate_m, wide, gate, dense, diff,
            hs, hs_all, clamp, age, fwd,
        )  # fmt: skip
        if flags & 3:  # nothing changed: the numpy path's errors (1: a value is not finite, 2: a class code)
            if flags & 3 == 1:
                _refuse_non_finite(det)
            raise ValueError(f"objects_world.cls must be in [0, {N_CLASSES - 1}]")
        self._t = t
        lagged = flags & 4 != 0
        if dense:
            # The logs of the clamped sizes (np.log(np.maximum(size[:, :2], 1e-3)) of tracks and detections).
            logs = np.log(clamp) if flags & 16 else _NO_LOG
            pairs, cost, wide_p, keep, idx = work[5:]
            m, status, kept, n_new = kernels.frame_match_packed(
                np.hypot(diff[0], diff[1]), gate, flags & 8 != 0, self._gate_m, cfg.class_gating, logs,
                self._log_ratio, self._gate_m, self._size_weight, pairs, cost, wide_p, fwd, hv, age, lagged or hv_any,
                hv_any and self._use_vel, self._r2, self._r4, det.pos, det.vel, det.size, det.yaw, det.cls, det.score,
                det.gt_id, det.source, hs, hs_all, fv, fv_any, self._alpha, t, fb, pb, ib, bb, sb, nt,
                self._n_confirm, self._max_misses, self._max_misses_tentative, self._min_score, self._exclusion_m,
                keep, idx, self._pos_var, self._vel_var, self._next_id,
            )  # fmt: skip
            if status != 2:  # the gated pairs were the matches: the tracks are updated, compacted, born
                pk.n = kept + n_new
                self._next_id += n_new
                return self._report_compiled(t, kernels, kept > m)
            ti, di = _assign_stages(pairs[0, :m], pairs[1, :m], cost[:m], wide_p[:m], nt, nd, cfg, row_major=True)
            any_flags = (hv_any, fv_any, lagged)
            return self._finish_compiled(kernels, det, ti, di, fwd, hv, age, hs, hs_all, fv, any_flags, t, keep, idx)
        if nt == 0 or nd == 0:  # nothing to associate: straight to the misses, deaths and births
            return self._finish_compiled(
                kernels, det, _NO_ROWS, _NO_ROWS, fwd, hv, age, hs, hs_all, fv, (hv_any, fv_any, lagged), t,
                np.empty(nt, _BOOL), np.empty(nd, _I64),
            )  # fmt: skip
        s = pk.state()  # views: the updates below write the blocks
        ti, di = associate(s, det, hs, hv, age, fwd, dt, cfg, lagged=lagged, hs_all=hs_all)
        if ti.size:
            self._update_matched(s, det, ti, di, fwd, hv, hs, fv, age, t, (hv_any, fv_any, lagged, hs_all))
        # Misses, deletions and births compiled (the same tracks in the same order); the matched tracks'
        # misses and confirmation are done (``update_matched``), the new ones' by ``compact``.
        if ti.size < nt or di.size < nd:
            self._rebuild_compiled(s, det, ti, di, fwd, hv, hs, fv, t, kernels)
        return self._report_compiled(t, kernels, None)

    # ------------------------------------------------------------------ internals
    def _finish_compiled(
        self,
        kernels: ModuleType,
        det: ObjectSet,
        ti: np.ndarray,
        di: np.ndarray,
        fwd: np.ndarray,
        hv: np.ndarray,
        age: np.ndarray,
        hs: np.ndarray,
        hs_all: bool,
        fv: np.ndarray,
        any_flags: tuple[bool, bool, bool],
        t: float,
        keep: np.ndarray,
        idx: np.ndarray,
    ) -> Tracks:
        """The compiled update from the matches (tracks ``ti`` ascending, detections ``di``) on: one
        ``frame_finish_packed`` call (matched update, misses, deaths, births, compaction; ``keep`` (nt,) and ``idx``
        (nd,) its work arrays), then the report. ``any_flags``: any ``hv``, any ``fv``, ``lagged``."""
        hv_any, fv_any, lagged = any_flags
        pk = self._pk
        kept, n_new = kernels.frame_finish_packed(
            ti, di, fwd, hv, age, lagged or hv_any, hv_any and self._use_vel, self._r2, self._r4, det.pos,
            det.vel, det.size, det.yaw, det.cls, det.score, det.gt_id, det.source, hs, hs_all, fv, fv_any,
            self._alpha, t, pk.f, pk.p, pk.i, pk.b, pk.src, pk.n, self._n_confirm, self._max_misses,
            self._max_misses_tentative, self._min_score, self._exclusion_m, keep, idx, self._pos_var,
            self._vel_var, self._next_id,
        )  # fmt: skip
        pk.n = kept + n_new
        self._next_id += n_new
        return self._report_compiled(t, kernels, kept > ti.size)

    def _flags(
        self,
        det: ObjectSet,
        t: float,
        has_vel: np.ndarray | bool,
        has_size: np.ndarray | bool,
        from_v2v: np.ndarray | bool,
        cache: dict[tuple[bool, int], np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, bool]:
        """The input's type, time and per-row flags checked (before anything changes): the flags, any ``has_vel``,
        any ``from_v2v``. With ``cache``, a scalar flag's array comes from it (only for callers that never
        write the flags nor hand them out: the compiled path)."""
        if not isinstance(det, ObjectSet):
            raise TypeError(f"objects_world must be an ObjectSet, got {type(det).__name__}")
        if not math.isfinite(t):
            raise ValueError(f"t must be finite, got {t}")
        if self._t is not None and t < self._t:
            raise ValueError(f"time went backwards: t={t} < previous {self._t}")
        n = len(det)
        if cache is None:
            hv = _flag(has_vel, n, "has_vel")
            hs = _flag(has_size, n, "has_size")
            fv = _flag(from_v2v, n, "from_v2v")
        else:
            hv = _flag_cached(has_vel, n, "has_vel", cache)
            hs = _flag_cached(has_size, n, "has_size", cache)
            fv = _flag_cached(from_v2v, n, "from_v2v", cache)
        hv_any = bool(has_vel) if isinstance(has_vel, bool) else _any(hv)
        fv_any = bool(from_v2v) if isinstance(from_v2v, bool) else _any(fv)
        return hv, hs, fv, hv_any, fv_any

    def _checked(
        self,
        det: ObjectSet,
        t: float,
        has_vel: np.ndarray | bool,
        has_size: np.ndarray | bool,
        from_v2v: np.ndarray | bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, bool]:
        """:meth:`_flags`, then the values checked (finite, class codes in range), in numpy."""
        flags = self._flags(det, t, has_vel, has_size, from_v2v)
        # A sum of finite values is finite unless it overflows; any inf or NaN makes it non-finite.
        # So a finite total proves every value finite; otherwise the exact per-row test decides.
        total = 0.0
        with np.errstate(over="ignore"):  # an overflow only sends a valid set to the exact test
            for a in (det.pos, det.vel, det.size, det.score, det.yaw):
                total += float(_add_reduce(a, axis=None))
        if not math.isfinite(total):
            _refuse_non_finite(det)
        if len(det):
            cls = det.cls
            if cls.dtype == np.int16:  # negative codes wrap to >= 32768 as uint16: one reduction
                bad = int(_max_reduce(cls.view(np.uint16))) >= N_CLASSES
            else:
                bad = cls.min() < 0 or cls.max() >= N_CLASSES
            if bad:
                raise ValueError(f"objects_world.cls must be in [0, {N_CLASSES - 1}]")
        return flags

    def _work(self, nt: int, nd: int, dense: bool) -> tuple[np.ndarray, ...]:
        """The compiled path's work arrays for ``nt`` tracks and ``nd`` detections, kept per shape (every kernel
        writes what it reads of them first; none is handed out): ``age``, ``fwd``, and for the dense gate the
        offsets, gates, clamped sizes, pairs, costs, wide flags, kept tracks and birth rows (else empty)."""
        key = (nt, nd, dense)
        work = self._works.get(key)
        if work is None:
            if len(self._works) >= 16:  # frames come in a few shapes; bound the cache anyway
                self._works.clear()
            n = nt * nd
            if dense:
                work = (
                    np.empty(nd), np.empty((nd, 2)), np.empty((2, nt, nd)), np.empty(nt), np.empty((nt + nd, 2)),
                    np.empty((2, n), np.int64), np.empty(n), np.empty(n, bool), np.empty(nt, bool),
                    np.empty(nd, np.int64),
                )  # fmt: skip
            else:
                work = (np.empty(nd), np.empty((nd, 2)), _NO_DIFF, _NO_GATE, _NO_LOG)
            self._works[key] = work
        return work

    def _model(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``cv_model(dt)``, cached per step length."""
        model = self._models.get(dt)
        if model is None:
            if len(self._models) >= 16:  # frames come at a few fixed rates; bound the cache anyway
                self._models.clear()
            model = self._models[dt] = cv_model(dt, self.cfg.accel_std)
        return model

    def _update_matched(
        self,
        s: TrackState,
        det: ObjectSet,
        ti: np.ndarray,
        di: np.ndarray,
        fwd: np.ndarray,
        hv: np.ndarray,
        hs: np.ndarray,
        fv: np.ndarray,
        age: np.ndarray,
        t: float,
        any_flags: tuple[bool, bool, bool, bool],
    ) -> None:
        """Kalman update and bookkeeping of tracks ``ti`` with their detections ``di`` (in place).

        ``any_flags``: whether any row has ``hv``, any has ``fv``, whether a detection without a
        velocity lags (``age > 0``), and whether every row has ``hs``.
        """
        cfg = self.cfg
        hv_any, fv_any, lagged, hs_all = any_flags
        kernels = kalman_kernels()
        if kernels is not None:  # all of it compiled, row by row (tracking._kernels.update_matched: the same values)
            kernels.update_matched(
                ti, di, s.x, s.p, fwd, hv, age, lagged or hv_any, hv_any and bool(cfg.use_det_velocity), det.vel,
                self._r2, self._r4, det.pos, det.size, det.yaw, det.cls, det.score, det.gt_id, det.source, hs, hs_all,
                fv, fv_any, float(cfg.size_alpha), float(t), s.z, s.size, s.has_size, s.yaw, s.votes, s.score_sum,
                s.hits, s.own_hits, s.last_t, s.gt_id, s.source, s.misses, s.confirmed, int(cfg.n_confirm),
            )  # fmt: skip
            return
        # Every track matched (``ti`` ascending, so ``ti`` is ``0..nt-1``): whole arrays, no gathers;
        # and detections in their own order too (the steady state of a stable scene): no gathers either.
        full = ti.size == len(s)
        tsel = slice(None) if full else ti
        ident = full and di.size == len(det) and di.tolist() == list(range(di.size))
        dsel = slice(None) if ident else di
        if lagged:
            comp = s.x[tsel, 2:4] * age[dsel, None]
            zxy = fwd[dsel] + (np.where(hv[dsel, None], 0.0, comp) if hv_any else comp)
        elif hv_any:
            zxy = fwd[dsel] + np.where(hv[dsel, None], 0.0, s.x[tsel, 2:4] * age[dsel, None])
        else:
            # ``age`` is all zero here: the compensation would add (signed) zeros to ``fwd`` (track
            # velocities are finite), which change no value, and ``fwd`` is ``pos + 0.0`` here, never
            # -0.0 (a zero stays +0.0).
            zxy = fwd[dsel]
        # Rows with a supplied velocity update position and velocity, the others position only.
        use_v = hv[dsel] & cfg.use_det_velocity if hv_any else None
        n_v = 0 if use_v is None else int(use_v.sum())
        if 0 < n_v < ti.size:
            for mask, with_vel in ((~use_v, False), (use_v, True)):
                self._kalman(s, ti[mask], di[mask], zxy[mask], det, with_vel)
        else:
            self._kalman(s, tsel, dsel, zxy, det, n_v > 0)
        s.z[tsel] = det.pos[dsel, 2]
        real = None if hs_all else hs[dsel]
        had = s.has_size if full else s.has_size[ti]
        size_t, size_d = s.size[tsel], (det.size if ident else det.size.take(di, axis=0))
        if _all(had):  # the weight of every row is ``size_alpha``: the same products as an array of it
            a = cfg.size_alpha
            blend = a * size_d + (1 - a) * size_t
        else:
            a_col = np.where(had, cfg.size_alpha, 1.0)[:, None]
            blend = a_col * size_d + (1 - a_col) * size_t
        if real is None or _all(real):
            s.size[tsel] = blend
            s.has_size[tsel] = True
        else:
            # A track without a real size follows the (default) size until a real one arrives.
            s.size[tsel] = np.where(real[:, None], blend, np.where(had[:, None], size_t, size_d))
            s.has_size[tsel] = had | real
        s.yaw[tsel] = det.yaw[dsel]
        s.votes[ti, det.cls[dsel]] += 1
        s.score_sum[tsel] += det.score[dsel]
        s.hits[tsel] += 1
        s.own_hits[tsel] += ~fv[dsel] if fv_any else 1
        s.last_t[tsel] = t
        s.gt_id[tsel] = det.gt_id[dsel]
        s.source[tsel] = det.source[dsel]

    def _kalman(
        self,
        s: TrackState,
        tt: np.ndarray | slice,
        dd: np.ndarray | slice,
        zz: np.ndarray,
        det: ObjectSet,
        with_vel: bool,
    ) -> None:
        """Kalman update of tracks ``tt`` (rows or all) with positions ``zz`` (and velocities of ``dd``)."""
        if with_vel:
            z4 = np.empty((zz.shape[0], 4))  # np.column_stack without its Python overhead
            z4[:, :2], z4[:, 2:] = zz, det.vel[dd]
            x, p = update(s.x[tt], s.p[tt], z4, self._r4)
        else:
            x, p = update(s.x[tt], s.p[tt], zz, self._r2)
        if isinstance(tt, slice):
            s.x, s.p = x, p
        else:
            s.x[tt], s.p[tt] = x, p

    def _rebuild_compiled(
        self,
        s: TrackState,
        det: ObjectSet,
        ti: np.ndarray,
        di: np.ndarray,
        fwd: np.ndarray,
        hv: np.ndarray,
        hs: np.ndarray,
        fv: np.ndarray,
        t: float,
        kernels: ModuleType,
    ) -> None:
        """``update``'s misses, deletions (``select``) and :meth:`_births` in compiled passes on the packed tracks
        (``s``: their views), in place: the same tracks, values and ids, the survivors in their order then the new
        tracks in detection order."""
        cfg = self.cfg
        pk = self._pk
        nt, nd = len(s), len(det)
        if ti.size == nt:  # every track updated (their misses are 0 already): none deleted
            keep, kept = np.ones(nt, bool), nt
        else:
            keep = np.empty(nt, bool)
            kept = kernels.age_misses(ti, s.misses, s.confirmed, cfg.max_misses, cfg.max_misses_tentative, keep)
        n_new = 0
        idx = _NO_ROWS
        if di.size < nd:
            idx = np.empty(nd, np.int64)
            exclude = cfg.birth_exclusion_m > 0.0 and ti.size > 0
            n_new = kernels.birth_rows(
                nd, di, det.score, cfg.birth_min_score, fv, exclude, float(cfg.birth_exclusion_m), s.x, ti, fwd, idx
            )
        pk.n = kernels.compact(
            keep, kept, idx[:n_new], pk.f, pk.p, pk.i, pk.b, pk.src, nt, fwd, hv, hs, fv, det.vel, det.pos, det.size,
            det.yaw, det.cls, det.score, det.gt_id, det.source, self._pos_var, self._vel_var, self._next_id, t,
            self._n_confirm <= 1,
        )  # fmt: skip
        self._next_id += n_new

    def _births(
        self,
        s: TrackState,
        det: ObjectSet,
        ti: np.ndarray,
        di: np.ndarray,
        fwd: np.ndarray,
        hv: np.ndarray,
        hs: np.ndarray,
        fv: np.ndarray,
        t: float,
    ) -> TrackState:
        """``s`` with a new track for every unmatched detection that may start one."""
        cfg = self.cfg
        new = np.ones(len(det), bool)
        new[di] = False
        new &= det.score >= cfg.birth_min_score
        if cfg.birth_exclusion_m > 0.0 and ti.size and _any(new & fv):
            # V2V-only leftovers next to a track updated this frame are duplicates of its object (the
            # ego's own detector reports each object once, so its own leftovers are always new).
            # (Tracks hit this frame are exactly those with no misses now.)
            cand = _flatnonzero(new & fv)
            new[cand[within(s.x[s.misses == 0, :2], fwd[cand], cfg.birth_exclusion_m)]] = False
        if not _any(new):
            return s
        idx = _flatnonzero(new)
        return s.extend(self._birth(det, idx, fwd[idx], hv[idx], hs[idx], fv[idx], t))

    def _birth(
        self, det: ObjectSet, idx: np.ndarray, xy: np.ndarray, hv: np.ndarray, hs: np.ndarray, fv: np.ndarray, t: float
    ) -> TrackState:
        """New tracks from rows ``idx`` of ``det`` at positions ``xy``; ``hv``, ``hs``, ``fv``: those rows' flags."""
        cfg = self.cfg
        n = idx.size
        vel = np.where(hv[:, None], det.vel[idx], 0.0)
        p = np.zeros((n, 4, 4))
        p[:, 0, 0] = p[:, 1, 1] = cfg.meas_pos_std**2
        p[:, 2, 2] = p[:, 3, 3] = np.where(hv, cfg.init_vel_std_known, cfg.init_vel_std) ** 2
        votes = np.zeros((n, N_CLASSES), np.int64)
        votes[np.arange(n), det.cls[idx]] = 1
        ids = self._next_id + np.arange(n, dtype=np.int64)
        self._next_id += n
        x = np.empty((n, 4))
        x[:, :2], x[:, 2:] = xy, vel
        return TrackState(
            ids=ids,
            x=x,
            p=p,
            z=det.pos[idx, 2],
            size=det.size[idx],
            has_size=hs,
            yaw=det.yaw[idx],
            votes=votes,
            score_sum=det.score[idx],
            hits=np.ones(n, np.int64),
            own_hits=(~fv).astype(np.int64),
            misses=np.zeros(n, np.int64),
            born=np.full(n, t),
            born_vel=hv,
            last_t=np.full(n, t),
            gt_id=det.gt_id[idx],
            source=det.source[idx],
            confirmed=np.zeros(n, bool),
        )

    def _shown(self, s: TrackState) -> TrackState:
        """The tracks of ``s`` the report shows (``report``, ``report_v2v_tentative``, ``report_coasting``)."""
        cfg = self.cfg
        show = None  # all
        if cfg.report == "confirmed":
            show = s.confirmed
        elif not cfg.report_v2v_tentative:
            show = s.confirmed | (s.own_hits > 0)
        if not cfg.report_coasting:
            show = s.misses == 0 if show is None else show & (s.misses == 0)
        if show is not None and not _all(show):
            s = s.select(show)
        return s

    def _report(self, t: float) -> Tracks:
        cfg = self.cfg
        s = self._shown(self._s)
        # Every array handed out is a fresh one: the state is updated in place next frame.
        vel = s.x[:, 2:4].copy()
        pos = np.empty((len(s), 3))
        pos[:, :2], pos[:, 2] = s.x[:, :2], s.z
        # (hits >= 1 for every live track; factors that are 1.0 exactly are skipped: x * 1.0 == x.)
        score = s.score_sum / s.hits
        if _any(s.misses):
            score = score * cfg.coast_score_decay ** s.misses.astype(np.float64)
        if not _all(s.confirmed):
            score = np.where(s.confirmed, score, score * cfg.tentative_score_scale)
        if cfg.v2v_tentative_score_scale != 1.0:
            # Few uncorroborated received points rank below the ego's own first sightings.
            weak = (s.own_hits == 0) & (s.hits < cfg.v2v_min_hits)
            score = np.where(weak, score * cfg.v2v_tentative_score_scale, score)
        score = score.clip(0.0, 1.0)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        yaw = _wrap_angle(np.where(speed > cfg.yaw_min_speed, np.arctan2(vel[:, 1], vel[:, 0]), s.yaw))
        return _tracks(s, pos, vel, yaw, score, s.cls, t - s.last_t, t - s.born)

    def _report_compiled(self, t: float, kernels: ModuleType, coasting: bool | None) -> Tracks:
        """:meth:`_report` of the packed tracks with its arithmetic in one compiled call (``report_packed``, or
        ``report_all`` on the shown tracks where the report leaves some out: the same values); ``coasting``:
        whether some live track missed this frame (None: not known)."""
        pk = self._pk
        if self._filtered:
            return self._report_shown(t, kernels, self._shown(pk.state()))
        n = pk.n
        if coasting is None:
            coasting = _any(pk.i[:n, 3])
        # The reported velocity first: its speed and heading in numpy, on the columns of a contiguous copy as the
        # numpy path passes them (report_all writes the same values into it again).
        vel = pk.f[:n, 2:4].copy()
        vx, vy = vel[:, 0], vel[:, 1]
        speed, heading = np.hypot(vx, vy), np.arctan2(vy, vx)
        empty, n3 = np.empty, (n, 3)  # (dtype objects: np.empty converts a type on every call)
        pos, score, cls, yaw, age, age_s = empty(n3), empty(n), empty(n, _I16), empty(n), empty(n), empty(n)
        size, gt_id, source, ids = empty(n3), empty(n, _I64), empty(n, _I16), empty(n, _I64)
        confirmed, hits, misses = empty(n, _BOOL), empty(n, _I64), empty(n, _I64)
        inside = kernels.report_packed(
            pk.f, pk.i, pk.b, n, self._decay_of, coasting, self._tentative_scale, self._weak_scale, self._weak_hits,
            speed, heading, self._yaw_min_speed, t, pos, vel, score, cls, yaw, age, age_s, size, gt_id, source, pk.src,
            ids, confirmed, hits, misses,
        )  # fmt: skip
        if inside < 0:  # misses beyond every limit (never left by update): the powers per track, as _report_shown
            return self._report_shown(t, kernels, pk.state())
        if not inside:
            yaw = wrap_angle(yaw)
        return _tracks_of(ids, pos, vel, size, yaw, score, cls, gt_id, source, age, confirmed, age_s, hits, misses)

    def _report_shown(self, t: float, kernels: ModuleType, s: TrackState) -> Tracks:
        """:meth:`_report` of the shown tracks ``s``, its arithmetic compiled (``report_all``: the same values)."""
        cfg = self.cfg
        n = s.ids.shape[0]
        decay = cfg.coast_score_decay ** s.misses.astype(np.float64) if _any(s.misses) else _NO_DECAY
        vel = s.x[:, 2:4].copy()
        speed, heading = np.hypot(vel[:, 0], vel[:, 1]), np.arctan2(vel[:, 1], vel[:, 0])
        pos, score, cls = np.empty((n, 3)), np.empty(n), np.empty(n, np.int16)
        yaw, age, age_s = np.empty(n), np.empty(n), np.empty(n)
        if not kernels.report_all(
            s.x, s.z, s.score_sum, s.hits, decay, s.confirmed, s.own_hits, self._tentative_scale, self._weak_scale,
            self._weak_hits, s.votes, speed, heading, s.yaw, self._yaw_min_speed, s.last_t, s.born, t, pos, vel,
            score, cls, yaw, age, age_s,
        ):  # fmt: skip
            yaw = wrap_angle(yaw)
        return _tracks(s, pos, vel, yaw, score, cls, age, age_s)


def _tracks(
    s: TrackState,
    pos: np.ndarray,
    vel: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray,
    cls: np.ndarray,
    age: np.ndarray,
    age_s: np.ndarray,
) -> Tracks:
    """The report of tracks ``s`` with the arrays computed for it; every array handed out is a fresh one (the
    state is updated in place next frame): the others are copied."""
    return _tracks_of(
        s.ids.copy(), pos, vel, s.size.copy(), yaw, score, cls, s.gt_id.copy(), s.source.copy(), age,
        s.confirmed.copy(), age_s, s.hits.copy(), s.misses.copy(),
    )  # fmt: skip


def _tracks_of(
    ids: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray,
    cls: np.ndarray,
    gt_id: np.ndarray,
    source: np.ndarray,
    age: np.ndarray,
    confirmed: np.ndarray,
    age_s: np.ndarray,
    hits: np.ndarray,
    misses: np.ndarray,
) -> Tracks:
    """The report of these arrays (each a fresh one, with ObjectSet's and Tracks' shapes and dtypes)."""
    objects = ObjectSet.from_canonical(
        {
            "pos": pos,
            "vel": vel,
            "size": size,
            "yaw": yaw,
            "score": score,
            "cls": cls,
            "query": None,
            "gt_id": gt_id,
            "source": source,
            "age": age,
        }
    )
    out = object.__new__(Tracks)
    # The instance state the frozen dataclass's __init__ leaves, stored at once (as ObjectSet.from_canonical).
    out.__dict__.update(ids=ids, objects=objects, confirmed=confirmed, age_s=age_s, hits=hits, misses=misses)
    return out


def _refuse_non_finite(det: ObjectSet) -> None:
    """Raise if a row of ``det`` holds a value that is not finite (the exact per-row test)."""
    finite = np.all(np.isfinite(det.pos), axis=1) & np.all(np.isfinite(det.vel), axis=1)
    finite &= np.all(np.isfinite(det.size), axis=1) & np.isfinite(det.score) & np.isfinite(det.yaw)
    if not _all(finite):
        raise ValueError(f"objects_world has {int((~finite).sum())} rows with non-finite values")


_NO_MODEL = (np.zeros((4, 4)), np.zeros((4, 4)))
_NO_DIFF = np.zeros((2, 0, 0))
_NO_GATE = np.zeros(0)
_NO_LOG = np.zeros((0, 2))
_NO_DECAY = np.zeros(0)
_NO_ROWS = np.zeros(0, np.int64)
_I64, _I16, _BOOL = np.dtype(np.int64), np.dtype(np.int16), np.dtype(bool)
_add_reduce = np.add.reduce
_max_reduce = np.maximum.reduce
_min_reduce = np.minimum.reduce
_TWO_PI = 2.0 * np.pi


def _wrap_angle(a: np.ndarray) -> np.ndarray:
    """:func:`~refpts_env.geometry.wrap_angle` of a float64 array, fewer calls for angles already in (-pi, pi].

    There ``b = pi - a`` lies in ``[0, 2 pi)``, where ``wrap_angle`` takes ``b`` itself (neither of its
    two corrections applies) and returns ``pi - b``; every other input goes to ``wrap_angle``.
    """
    b = np.pi - a
    if b.size and _min_reduce(b) >= 0.0 and _max_reduce(b) < _TWO_PI:
        return np.pi - b
    return wrap_angle(a)


def _flag(v: np.ndarray | bool, n: int, name: str) -> np.ndarray:
    if v is True or v is False:  # the usual scalar: no array conversion
        if not v:
            return np.zeros(n, bool)
        a = np.empty(n, bool)  # np.ones without its Python wrapper
        a.fill(True)
        return a
    if type(v) is np.ndarray and v.dtype is _BOOL and v.shape == (n,):  # the usual array: asarray would return it
        return v
    a = np.asarray(v, dtype=bool)
    if a.ndim == 0:
        return np.full(n, bool(a))
    if a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or shape ({n},), got {a.shape}")
    return a


def _flag_cached(v: np.ndarray | bool, n: int, name: str, cache: dict[tuple[bool, int], np.ndarray]) -> np.ndarray:
    """:func:`_flag`, a scalar's array taken from ``cache`` (filled on first use; the caller never writes it)."""
    if v is True or v is False:
        a = cache.get((v, n))
        if a is None:
            if len(cache) >= 32:
                cache.clear()
            a = cache[(v, n)] = _flag(v, n, name)
        return a
    return _flag(v, n, name)


def _any(a: np.ndarray) -> bool:
    """``a.any()``: count_nonzero skips the ufunc-reduction machinery (several times cheaper on small arrays)."""
    return np.count_nonzero(a) > 0


def _all(a: np.ndarray) -> bool:
    """``a.all()``, the same way as :func:`_any`."""
    return np.count_nonzero(a) == a.size


def _flatnonzero(a: np.ndarray) -> np.ndarray:
    """``np.flatnonzero`` of a 1-D array, without its ravel and wrapper."""
    return a.nonzero()[0]
