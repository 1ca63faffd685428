"""What a sensor has on each candidate: the input of the simulated backbone (numpy, no torch).

A *candidate* is a ground-truth object the sensor has evidence for (in range and field of view,
visible at least ``occluded_visibility_threshold``) or a clutter return. The profile's own detector,
run with every detectable object kept (``p_max = 1``, no fall-off) and ``clutter_scale`` times its
clutter, measures their boxes (noise, bias, latency, class confusion: all of the profile's model)
and reports its view of the frame (:meth:`~refpts_env.perception.detector.Detector.detect_view`:
each target's true distance and visible fraction).
Each candidate then gets:

* its **evidence** ``e``: for a true object the profile's detection probability at its distance and
  visible fraction (the same formula as :class:`~refpts_env.perception.config.DetectorConfig`); for
  clutter the same formula at its distance with a drawn apparent visibility;
* its **latent appearance**, a unit vector: for a true object a pure function of its id and true
  class (:func:`object_appearance`: the same for every sensor that sees it); for clutter a random,
  partly vehicle-like vector;
* the appearance **observed** with noise of norm ``noise_floor + noise_gain * (1 / e - 1)``.

Background queries (``gt_id`` -1, like clutter) fill the pool up to ``pool_size``: car-sized boxes
uniform over the field of view, a random appearance, a uniform visible fraction and evidence below
0.1 (so their observation is nearly all noise).

The features handed to the backbone are ``[sqrt(m) * appearance_obs, one-hot observed class,
visible fraction, distance / range]``. Random draws come from the detector's stream, after the
detector's own, in this order: clutter visibility and vehicle-likeness, clutter appearance,
background placement, background appearance, observation noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from refpts_env.config import ConfigError
from refpts_env.perception.config import DetectorConfig
from refpts_env.perception.detector import Detector
from refpts_env.perception.queries import QueryPerceptionConfig, model_hash, object_embedding
from refpts_env.types import ObjectClass, ObjectSet, WorldState

N_CLASSES = len(ObjectClass)
_APPEARANCE_KEY = model_hash("refpts-env/appearance")
_PROTOTYPE_KEY = model_hash("refpts-env/class-prototypes")
_WITHIN_CLASS = 0.7  # spread of appearances around their class prototype
_CLUTTER_FULLY_VISIBLE = 0.6  # share of clutter returns that look fully visible
_CLUTTER_VEHICLE_LIKE = 0.8  # clutter appearances lean towards a vehicle prototype by up to this
_BG_SIZE = np.array([4.6, 1.85, 1.6])  # a background query's box: a car's (nuScenes mean)
_BG_MAX_EVIDENCE = 0.1  # a background query's evidence is uniform below this


def object_appearance(gt_ids: np.ndarray, cls: np.ndarray, dim: int) -> np.ndarray:
    """(N, dim) unit latent appearances: the class prototype plus a per-object variation.

    A pure function of (id, true class, dim): every sensor observes the same latent for an object.
    """
    proto = object_embedding(np.asarray(cls, np.int64), _PROTOTYPE_KEY, dim)
    a = proto + _WITHIN_CLASS * object_embedding(gt_ids, _APPEARANCE_KEY, dim)
    return (a / np.linalg.norm(a, axis=1, keepdims=True)).astype(np.float32)


def feature_width(qcfg: QueryPerceptionConfig) -> int:
    """Width of the backbone's input features."""
    return qcfg.appearance_dim + N_CLASSES + 2


@dataclass(frozen=True, eq=False)
class Candidates:
    """One frame's query pool of one sensor (sensor frame), before the scoring head.

    Attributes:
        objects: the candidates' measured boxes, then the background queries' (``gt_id`` -1 for clutter
            and background; ``score`` is the profile's raw score, 0 for background).
        features: (N, F) float32 backbone inputs (see the module docstring).
        evidence: (N,) evidence strength ``e`` in [0, 1].
        visibility: (N,) visible fraction (apparent, for clutter and background).
        n_candidates: rows before the background queries.
    """

    objects: ObjectSet
    features: np.ndarray
    evidence: np.ndarray
    visibility: np.ndarray
    n_candidates: int

    def __len__(self) -> int:
        return len(self.objects)


class EvidenceModel:
    """Candidates with evidence for one detector profile (kind ``"sensor"``).

    Args:
        cfg: the detector profile.
        qcfg: the query-perception settings (clutter scale, appearance width, noise).

    Raises:
        ConfigError: the profile is not of kind ``"sensor"`` (ground-truth senders have no evidence).
    """

    def __init__(self, cfg: DetectorConfig, qcfg: QueryPerceptionConfig) -> None:
        if cfg.kind != "sensor":
            raise ConfigError(f"query perception needs detectors of kind 'sensor', got {cfg.kind!r} ({cfg.model_id})")
        self.cfg = cfg
        self.qcfg = qcfg
        self.detector = Detector(
            replace(
                cfg,
                p_max=1.0,
                fn_rate=0.0,
                p_range50_m=math.inf,
                visibility_exponent=0.0,
                clutter_rate=min(cfg.clutter_rate * qcfg.clutter_scale, 1000.0),
                fp_rate=min(cfg.fp_rate * qcfg.clutter_scale, 100.0),
                query_dim=0,
            )
        )

    def evidence_of(self, dist: np.ndarray, vis: np.ndarray) -> np.ndarray:
        """The profile's detection probability at ``dist`` with visible fraction ``vis``."""
        c = self.cfg
        e = np.full(dist.shape, (1.0 - c.fn_rate) * c.p_max)
        if math.isfinite(c.p_range50_m):
            e = e / (1.0 + np.exp((dist - c.p_range50_m) / c.p_range_scale_m))
        if c.visibility_exponent > 0.0:
            e = e * vis**c.visibility_exponent
        return e

    def candidates(self, world: WorldState, agent: int, rng: np.random.Generator) -> Candidates:
        """This frame's candidates of possible agent ``agent`` (its frame), with their features."""
        c, q = self.cfg, self.qcfg
        objs, view = self.detector.detect_view(world, agent, rng)
        n = len(objs)
        real = objs.gt_id >= 0
        dist = np.hypot(objs.pos[:, 0], objs.pos[:, 1])
        vis = np.ones(n)
        ri = real.nonzero()[0]
        if ri.size:  # the true distance and visible fraction of each detected object, from the sensor's view
            rows = _world_rows(world, objs.gt_id[ri])
            at = _positions(view.rows, rows)
            dist[ri] = view.dist[at]
            vis[ri] = view.vis[at]
        ci = (~real).nonzero()[0]
        m = q.appearance_dim
        app = np.empty((n, m), np.float32)
        if ri.size:
            app[ri] = object_appearance(objs.gt_id[ri], world.cls[rows], m)
        if ci.size:
            u = rng.random((ci.size, 3))
            vis[ci] = np.where(u[:, 0] < _CLUTTER_FULLY_VISIBLE, 1.0, 0.15 + 0.85 * u[:, 1])
            g = rng.standard_normal((ci.size, m)) / math.sqrt(m)
            lean = _CLUTTER_VEHICLE_LIKE * u[:, 2]
            a = lean[:, None] * object_embedding(objs.cls[ci].astype(np.int64), _PROTOTYPE_KEY, m) + g
            app[ci] = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
        e = self.evidence_of(dist, vis)
        n_cand = n
        n_bg = max(0, q.pool_size - n)
        if n_bg:
            bg, bg_app, bg_vis, bg_e = self._background(world, agent, n_bg, rng)
            objs = ObjectSet.concat([objs, bg])
            app, vis, e = np.concatenate([app, bg_app]), np.concatenate([vis, bg_vis]), np.concatenate([e, bg_e])
            dist = np.concatenate([dist, np.hypot(bg.pos[:, 0], bg.pos[:, 1])])
            n += n_bg
        sigma = q.noise_floor + q.noise_gain * (1.0 / np.maximum(e, q.min_evidence) - 1.0)
        obs = app + (sigma / math.sqrt(m))[:, None] * rng.standard_normal((n, m))
        feats = np.zeros((n, feature_width(q)), np.float32)
        feats[:, :m] = obs * math.sqrt(m)
        feats[np.arange(n), m + objs.cls.astype(np.intp)] = 1.0
        feats[:, m + N_CLASSES] = vis
        feats[:, m + N_CLASSES + 1] = dist / c.range_m
        return Candidates(objs, feats, e, vis, n_cand)

    def _background(
        self, world: WorldState, agent: int, n: int, rng: np.random.Generator
    ) -> tuple[ObjectSet, np.ndarray, np.ndarray, np.ndarray]:
        """``n`` background queries: uniform over the field of view, car-sized, no evidence to speak of.

        Returns:
            ``(rows, appearance, visible fraction, evidence)``.
        """
        c, m = self.cfg, self.qcfg.appearance_dim
        u = rng.random((n, 5))  # r^2, bearing, yaw, visibility, evidence
        r2lo, r2hi = c.min_range_m**2, c.range_m**2
        rad = np.sqrt(r2lo + (r2hi - r2lo) * u[:, 0])
        half = math.pi if c.fov_deg >= 360.0 else math.radians(c.fov_deg) / 2.0
        th = math.radians(c.mount_yaw_deg) + half * (2.0 * u[:, 1] - 1.0)
        r = int(world.agent_rows[agent])
        z = world.pos[r, 2] - 0.5 * world.size[r, 2] + 0.5 * _BG_SIZE[2]
        rows = ObjectSet.from_canonical(
            {
                "pos": np.column_stack([rad * np.cos(th), rad * np.sin(th), np.full(n, z)]),
                "vel": np.zeros((n, 2)),
                "size": np.tile(_BG_SIZE, (n, 1)),
                "yaw": math.pi * (2.0 * u[:, 2] - 1.0),
                "score": np.zeros(n),
                "cls": np.zeros(n, np.int16),
                "query": None,
                "gt_id": np.full(n, -1, np.int64),
                "source": np.full(n, agent, np.int16),
                "age": np.full(n, c.latency_s),
            }
        )
        g = rng.standard_normal((n, m))
        app = (g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        return rows, app, u[:, 3], _BG_MAX_EVIDENCE * u[:, 4]


def _world_rows(world: WorldState, gt_ids: np.ndarray) -> np.ndarray:
    """World rows of the objects with ids ``gt_ids`` (all present)."""
    return _positions(world.ids, gt_ids)


def _positions(keys: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Index in ``keys`` (distinct) of each of ``values`` (all present)."""
    order = np.argsort(keys, kind="stable")
    return order[np.searchsorted(keys[order], values)]
