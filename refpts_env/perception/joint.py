"""Joint detection over shared views: the perception model of feature-level and raw-level fusion.

With feature maps (F-Cooper, M3CAD, Where2comm) or point clouds (early fusion) the ego runs *one*
detector over its own view and whatever parts of the senders' views arrived in time. This module
models that from the detector model the env already has, without training anything:

* **Evidence per viewpoint.** For each object the ego (its own :class:`~refpts_env.perception.detector.View`)
  and each sender whose data for the object's region arrived (``SharedView.covered``) contribute the
  object's visible fraction ``v_k`` from their own true pose (occlusion by vehicles and buildings), in
  their own range and field of view, times a weight ``w_k``: 1 for the ego, for senders with the same
  model (``model_id``) and for raw data of the ego's own sensor modality; ``1 - domain_gap`` for features
  of an unlike model (a shared model is what feature fusion needs; raw data of another modality: 0).
* **Combined before the detection draw.** Two ways evidence adds up in one head, and the joint head
  gets the better of the two for each object:

  - *partial views complete each other*: ``V = 1 - prod_k (1 - w_k v_k)`` (the union of independent
    visible parts) replaces the ego's visible fraction and the best viewpoint's range factor ``R`` the
    ego's, in the ego's own detection model: ``p_V = (1 - fn) p_max R V^x``, zero below the ego's
    occlusion threshold;
  - *each view's evidence is kept*: a head over the fused map fires at least where a head over any one
    view would, so ``p_U = 1 - prod_k (1 - w_k p_k)`` with ``p_k`` each viewpoint's own single-view
    detection probability (its sensor's range, field of view, occlusion and detector model: what its
    data holds about the object). With ``w = 1`` this is what box-level late fusion of independent
    detectors reaches, so joint detection with a shared model is never below late fusion's recall.

  ``p = max(p_V, p_U)``. With only the ego's view both are the ego's own detector: ``p`` equals its
  probability.
* **The ego's detections stay.** The ego's own draws are kept as they were (the same random stream, so
  nothing arriving gives exactly the ego-only result); an object the ego missed is detected with the
  conditional probability ``(p_joint - p_ego) / (1 - p_ego)``, from the ego's joint-detection stream.
* **Position noise of the best view.** A detection whose best viewpoint (largest ``w v R``) is a sender is
  measured with that sender's noise model from its pose, and placed with the two believed poses (so
  localization error misplaces it as it would misplace a warped feature map).
* **The ego's clutter, scores and classes.** False alarms are the ego's own; added detections take the
  ego head's score distribution and class confusion.
* **Never beyond the senders' sensors.** Only objects in a sender's view (range, field of view, not fully
  hidden) and in a delivered region count; late data counts as not delivered.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from refpts_env.geometry import wrap_angle
from refpts_env.perception.detector import Detector, View
from refpts_env.types import ObjectSet, Pose, WorldState


@dataclass(frozen=True, eq=False)
class SharedView:
    """One sender's data as it reached the ego this frame.

    Attributes:
        sender: the sender's agent index.
        detector: the sender's detector (its noise model for the best-view measurement).
        view: the sender's :class:`View` of this frame.
        covered: (K,) bool over ``view.rows``: the object's region of the data arrived in time.
        weight: evidence weight in [0, 1] (see the module docstring).
        believed: the sender's believed pose, with which the ego places its data.
    """

    sender: int
    detector: Detector
    view: View
    covered: np.ndarray
    weight: float
    believed: Pose


@dataclass
class JointStats:
    """Counts of one joint detection.

    Attributes:
        n_own: the ego's own detections.
        n_added: objects detected only thanks to the senders' data.
        n_remeasured: own detections measured from a better sender viewpoint.
        n_shared_objects: objects some delivered sender data covers.
    """

    n_own: int = 0
    n_added: int = 0
    n_remeasured: int = 0
    n_shared_objects: int = 0


@dataclass(frozen=True, eq=False)
class JointResult:
    """The joint detections (ego frame) and their counts."""

    objects: ObjectSet
    stats: JointStats = field(default_factory=JointStats)


def joint_detect(
    detector: Detector,
    own: ObjectSet,
    own_view: View,
    world: WorldState,
    ego_believed: Pose,
    shared: Sequence[SharedView],
    rng: np.random.Generator,
    extent: Callable[[np.ndarray], np.ndarray] | None = None,
) -> JointResult:
    """The ego's detections over its own view and the delivered parts of the senders' views.

    Args:
        detector: the ego's detector (its detection model, scores, classes, latency).
        own: the ego's own detections this frame (``detector.detect_view`` output).
        own_view: the ego's view this frame (same call).
        world: ground truth.
        ego_believed: the ego's believed pose.
        shared: what arrived from each sender (may be empty).
        rng: the ego's joint-detection stream (untouched when no sender data covers anything).
        extent: ``xy (M, 2) -> (M,) bool`` in the ego's true frame: where the joint head detects (its
            BEV grid); None = anywhere.

    Returns:
        The ego's own detections (re-measured where a sender's view is better) and the added ones.
    """
    stats = JointStats(n_own=len(own))
    use = [s for s in shared if s.weight > 0.0 and s.covered.any()]
    ego = own_view.agent
    ego_row = int(world.agent_rows[ego])
    rows_k = [s.view.rows[s.covered & (s.view.vis > 0.0)] for s in use]
    sender_rows = np.unique(np.concatenate(rows_k)) if rows_k else np.zeros(0, np.intp)
    sender_rows = sender_rows[sender_rows != ego_row]
    if sender_rows.size == 0:
        return JointResult(own, stats)
    rows = np.union1d(own_view.rows, sender_rows)
    n = rows.size
    # Evidence of each viewpoint (ego first) over the universe of rows: w v and the range factor.
    ev = np.zeros((len(use) + 1, n))
    rf = np.zeros((len(use) + 1, n))
    at = np.searchsorted(rows, own_view.rows)
    ev[0, at], rf[0, at] = own_view.vis, own_view.range_factor
    p_ego = np.zeros(n)
    p_ego[at] = own_view.p
    miss = 1.0 - p_ego  # prod_k (1 - w_k p_k): no viewpoint's own evidence fires
    for k, s in enumerate(use, start=1):
        ok = s.covered & (s.view.vis > 0.0) & (s.view.rows != ego_row)
        a = np.searchsorted(rows, s.view.rows[ok])
        ev[k, a], rf[k, a] = s.weight * s.view.vis[ok], s.view.range_factor[ok]
        miss[a] *= 1.0 - s.weight * s.view.p[ok]
    contrib = (ev[1:] > 0.0).any(axis=0)
    stats.n_shared_objects = int(contrib.sum())
    vis = 1.0 - np.prod(1.0 - ev, axis=0)
    rng_f = np.where(ev > 0.0, rf, 0.0).max(axis=0)
    p_joint = np.maximum(_joint_probability(detector, vis, rng_f), 1.0 - miss)
    detected = np.isin(world.ids[rows], own.gt_id[own.gt_id >= 0])
    inside = np.ones(n, bool) if extent is None else _inside(world, ego, rows, detector.cfg.latency_s, extent)
    cand = np.flatnonzero(contrib & ~detected & inside)
    with np.errstate(divide="ignore", invalid="ignore"):
        p_extra = np.clip((p_joint[cand] - p_ego[cand]) / (1.0 - p_ego[cand]), 0.0, 1.0)
    p_extra = np.where(p_ego[cand] < 1.0, p_extra, 0.0)
    hit = cand[rng.random(cand.size) < p_extra]
    best = np.argmax(ev * rf, axis=0)  # ties: the ego (index 0) first
    redo = np.flatnonzero(detected & contrib & (best > 0))
    views = [None, *use]
    meas = _measure_groups(detector, views, world, ego, ego_believed, rows, best, np.concatenate([redo, hit]), rng)
    out = _replace_measured(own, world.ids[rows[redo]], *(m[: redo.size] for m in meas))
    stats.n_remeasured = int(redo.size)
    if hit.size == 0:
        return JointResult(out, stats)
    added = _added(detector, own, world, ego, rows[hit], *(m[redo.size :] for m in meas), rng)
    stats.n_added = int(hit.size)
    return JointResult(ObjectSet.concat([out, added]), stats)


def _joint_probability(detector: Detector, vis: np.ndarray, range_factor: np.ndarray) -> np.ndarray:
    """The ego's detection model with the combined visible fraction and the best range factor."""
    cfg = detector.cfg
    if cfg.kind == "perfect":
        return (vis > 0.0).astype(np.float64)
    p = (1.0 - cfg.fn_rate) * cfg.p_max * range_factor
    if cfg.visibility_exponent > 0.0:
        p = p * vis**cfg.visibility_exponent
    ok = vis > 0.0
    if cfg.occlusion:
        ok &= vis >= cfg.occluded_visibility_threshold
    return np.where(ok, p, 0.0)


def _inside(
    world: WorldState, ego: int, rows: np.ndarray, latency: float, extent: Callable[[np.ndarray], np.ndarray]
) -> np.ndarray:
    """Which rows lie where the joint head detects (ego's true frame, as of ``latency`` ago)."""
    r = int(world.agent_rows[ego])
    xy = world.pos[rows, :2] - world.vel[rows] * latency - world.pos[r, :2]
    c, s = np.cos(world.yaw[r]), np.sin(world.yaw[r])
    local = np.column_stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]])
    return np.asarray(extent(local), dtype=bool)


def _measure_groups(
    detector: Detector,
    views: list[SharedView | None],
    world: WorldState,
    ego: int,
    ego_believed: Pose,
    rows: np.ndarray,
    best: np.ndarray,
    which: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Boxes of ``rows[which]`` in the ego frame, each measured from its best viewpoint (groups in view order)."""
    m = which.size
    pos, vel, size, yaw = np.zeros((m, 3)), np.zeros((m, 2)), np.zeros((m, 3)), np.zeros(m)
    lat = detector.cfg.latency_s
    for k in np.unique(best[which]):
        sel = np.flatnonzero(best[which] == k)
        rr = rows[which[sel]]
        v = views[int(k)]
        if v is None:
            p, ve, sz, yw = detector.measure(world, ego, rr, lat, rng)
        else:
            p, ve, sz, yw = v.detector.measure(world, v.sender, rr, lat, rng)
            p, ve, yw = _sender_to_ego(p, ve, yw, v.believed, ego_believed)
        pos[sel], vel[sel], size[sel], yaw[sel] = p, ve, sz, yw
    return pos, vel, size, yaw


def _sender_to_ego(
    pos: np.ndarray, vel: np.ndarray, yaw: np.ndarray, sender: Pose, ego: Pose
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sender-frame boxes into the ego frame through the two believed poses."""
    cs, ss = np.cos(sender.yaw), np.sin(sender.yaw)
    wx = sender.x + cs * pos[:, 0] - ss * pos[:, 1] - ego.x
    wy = sender.y + ss * pos[:, 0] + cs * pos[:, 1] - ego.y
    d = sender.yaw - ego.yaw
    ce, se = np.cos(ego.yaw), np.sin(ego.yaw)
    cd, sd = np.cos(d), np.sin(d)
    out = np.column_stack([ce * wx + se * wy, -se * wx + ce * wy, pos[:, 2] + sender.z - ego.z])
    v = np.column_stack([cd * vel[:, 0] - sd * vel[:, 1], sd * vel[:, 0] + cd * vel[:, 1]])
    return out, v, yaw + d


def _replace_measured(
    own: ObjectSet, ids: np.ndarray, pos: np.ndarray, vel: np.ndarray, size: np.ndarray, yaw: np.ndarray
) -> ObjectSet:
    """``own`` with the detections of objects ``ids`` re-measured."""
    if ids.size == 0:
        return own
    order = np.argsort(ids)
    at = order[np.searchsorted(ids, own.gt_id, sorter=order).clip(0, ids.size - 1)]
    mine = (own.gt_id >= 0) & (ids[at] == own.gt_id)
    idx = np.flatnonzero(mine)
    src = at[idx]
    p, v, s, y = own.pos.copy(), own.vel.copy(), own.size.copy(), own.yaw.copy()
    p[idx], v[idx], s[idx], y[idx] = pos[src], vel[src], size[src], wrap_angle(yaw[src])
    return own.updated(pos=p, vel=v, size=s, yaw=y)


def _added(
    detector: Detector,
    own: ObjectSet,
    world: WorldState,
    ego: int,
    rows: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    rng: np.random.Generator,
) -> ObjectSet:
    """The added detections: best-view boxes, the ego head's scores, classes and queries."""
    k = rows.size
    score = detector.true_scores(k, rng)
    cls = detector.classify(world.cls[rows], rng)
    gid = world.ids[rows].astype(np.int64)
    query = detector.queries_for(gid, rng) if own.query is not None else None
    return ObjectSet(
        pos=pos,
        vel=vel,
        size=size,
        yaw=wrap_angle(yaw),
        score=score,
        cls=cls,
        query=query,
        gt_id=gid,
        source=np.full(k, ego, np.int16),
        age=np.full(k, detector.cfg.latency_s),
    )


__all__ = ["JointResult", "JointStats", "SharedView", "joint_detect"]
