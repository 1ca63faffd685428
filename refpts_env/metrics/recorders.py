"""Metric recorders: each one observes frame records and summarizes an episode per evaluated ego.

The env, the runner (:func:`refpts_env.rollout`) and every study feed the same recorders the
same :class:`~refpts_env.frame.FrameRecord` stream, so a metric has one definition. A recorder
is built from the scenario (its settings are the scenario's ``[metrics]`` tables), reset at
every episode, fed every record, and asked for a summary: ``{ego name: {metric: value}}``.
Which recorders run is ``metrics.recorders`` (names of :data:`RECORDERS`), the pattern of
Waymax's metric registry.

Built-in recorders and their row keys:

* ``safety``: closed-loop collisions (with who could see the other party), TTC, hard braking,
  progress (:class:`~refpts_env.metrics.safety.SafetyRecorder`; unprefixed keys);
* ``tracking``: nuScenes tracking metrics of the ego's tracks (``track_*``);
* ``detection``: precision/recall/AP of the fused detections before tracking (``det_*``);
* ``comm``: bytes, packets and delivery ratio received and sent (``comm_*``);
* ``fusion``: the ego's fusion counters summed and per frame (``fusion_*``);
* ``planning``: L2 of the ego's plans vs the reference plan and the realized future, open-loop
  plan collisions (``plan_*``; only for egos whose policy reported plans);
* ``ghosts`` (not in the default set): V2V-only fused points far from every real object, and
  plausibility rejections, per frame (attack studies).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import replace
from types import MappingProxyType

import numpy as np

from refpts_env.frame import FrameRecord
from refpts_env.geometry import local_to_world_xy
from refpts_env.infos import fusion_counts
from refpts_env.metrics.adversarial import GhostMetrics
from refpts_env.metrics.comm import COMM_TOTALS, CommMetrics
from refpts_env.metrics.detection import DetectionCounter
from refpts_env.metrics.planning import Boxes, BoxReach, PlanningRecorder
from refpts_env.metrics.recorder_base import EgoRecorder, EpisodeSpec, Recorder, Summary, row_metrics
from refpts_env.metrics.safety import SafetyRecorder, collision_partners, lead_ttc_from_world
from refpts_env.metrics.tracking import FrameBoxes, TrackingRecorder, evaluate_tracking


def _speed(record: FrameRecord, i: int) -> float:
    col = record.columns()
    return col.speed[i] if col.rows[i] >= 0 else 0.0


def v2v_ground_truth(record: FrameRecord, i: int, radius_m: float = 2.5) -> np.ndarray:
    """Ids of ground-truth objects that ego ``i``'s fused picture holds only through V2V (metrics only).

    Received points carry no ground-truth id (it is never transmitted), so a V2V-only point is
    attributed to the ground-truth object whose centre lies within ``radius_m`` of it.
    """
    a = record.agents[i]
    world = record.world
    fused = a.fused
    if fused is None or not fused.from_v2v.any() or len(world) == 0:
        return np.zeros(0, np.int64)
    xy = local_to_world_xy(fused.objects.pos[fused.from_v2v, :2], a.believed_pose)
    d = np.hypot(xy[:, None, 0] - world.pos[None, :, 0], xy[:, None, 1] - world.pos[None, :, 1])
    return world.ids[(d < radius_m).any(axis=0)]


#: No ids (read-only: shared by every frame without a collision).
_NO_IDS = np.zeros(0, np.int64)
_NO_IDS.flags.writeable = False
_SAFETY_UNITS = {"min_ttc": "s", "first_collision_time": "s"}
_SAFETY_COUNTS = (
    "collisions",
    "collisions_own_sensor",
    "collisions_v2v_only",
    "collisions_unseen",
    "first_collision_other",
    "hard_brakes",
    "route_done",
)
_TRACK_UNITS = {"amotp": "m", "motp": "m", "tid": "s", "lgd": "s"}
_TRACK_COUNTS = ("gt", "mt", "ml", "tp", "fp", "fn", "ids", "frag")


class SafetyMetrics(EgoRecorder):
    """Closed-loop safety of each evaluated ego (``metrics.safety`` settings)."""

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._rec = {i: SafetyRecorder(self.cfg.metrics.safety) for i in self.egos}
        self._last_speed: dict[int, float] = {}

    def observe(self, record: FrameRecord) -> None:
        world = record.world
        dt = self.cfg.frame_dt
        for i in self.egos:
            if record.index == 0:
                self._last_speed[i] = _speed(record, i)
            row = int(world.agent_rows[i])
            if not record.agents[i].alive or row < 0:
                continue
            speed = _speed(record, i)
            accel = (speed - self._last_speed[i]) / dt if world.time > 0 else 0.0
            self._last_speed[i] = speed
            partners = collision_partners(world.collisions, int(world.ids[row]))
            if partners.size == 0:  # no contact: add_frame reads what the ego saw only at a new one
                own = v2v = _NO_IDS
            elif record.pipeline == "ground_truth":  # perfect perception: the ego sees everything in range
                near = np.hypot(*(world.pos[:, :2] - world.pos[row, :2]).T) <= self.cfg.observation.range_m
                own, v2v = world.ids[near], np.zeros(0, np.int64)
            else:
                dets = record.agents[i].detections
                own, v2v = dets.gt_id[dets.gt_id >= 0], v2v_ground_truth(record, i)
            self._rec[i].add_frame(
                float(world.time),
                float(world.agents.odometer[i]),
                float(accel),
                collided_with=partners,
                seen_own=own,
                seen_v2v=v2v,
                ttc=lead_ttc_from_world(world, i),
                route_done=bool(world.agents.route_done[i]),
            )

    def summary(self) -> Summary:
        out: Summary = {}
        for i, r in self._rec.items():
            m = r.summary()
            first = r.events[0] if r.events else None
            vis = first.visibility if first else "none"
            m.pop("frames")
            m.pop("first_collision_visibility")
            row = row_metrics("", m, _SAFETY_UNITS, _SAFETY_COUNTS)
            row["first_collision_visibility"] = vis  # own_sensor | v2v_only | unseen | none
            out[self.names[i]] = row
        return out


def _eval_boxes(record: FrameRecord, i: int, eval_range_m: float) -> tuple[FrameBoxes, np.ndarray]:
    """Ground truth within ``eval_range_m`` of ego ``i`` (itself excluded) and the row mask.

    Computed once per record, ego and range (:meth:`FrameRecord.derived`): the tracking and the
    detection metrics both evaluate against it. Treat the result as read-only.
    """
    return record.derived(("eval_boxes", i, eval_range_m), lambda: _compute_eval_boxes(record, i, eval_range_m))


def _compute_eval_boxes(record: FrameRecord, i: int, eval_range_m: float) -> tuple[FrameBoxes, np.ndarray]:
    world = record.world
    row = int(world.agent_rows[i])
    pos = world.pos
    off = pos[:, :2] - np.array([float(pos[row, 0]), float(pos[row, 1])])  # the ego's true position
    keep = np.hypot(off[:, 0], off[:, 1]) <= eval_range_m
    keep[row] = False
    idx = keep.nonzero()[0]  # (np.flatnonzero of the 1-D mask, without its ravel and wrapper)
    gt = FrameBoxes.trusted(
        ids=world.ids.take(idx),
        cls_codes=world.cls.take(idx),
        xyz=pos.take(idx, axis=0),
        score=np.ones(idx.size),
        ego_offset=off.take(idx, axis=0),
        size=world.size.take(idx, axis=0),
        yaw=world.yaw.take(idx),
        vel=world.vel.take(idx, axis=0),
    )
    return gt, keep


def _evaluated(record: FrameRecord, i: int) -> bool:
    """Ego ``i`` ran the full pipeline this frame (it is in the simulation and has tracks)."""
    return record.pipeline == "full" and record.world.agent_rows[i] >= 0 and record.agents[i].tracks is not None


class TrackingMetrics(EgoRecorder):
    """nuScenes tracking metrics of each ego's tracks within ``metrics.eval_range_m`` (``metrics.tracking``)."""

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._rec = {i: TrackingRecorder() for i in self.egos}
        self._scenes = {i: f"ep{self.seed}:{self.names[i]}" for i in self.egos}  # (formatted once per episode)
        # TID/LGD count frames times a period; ours is the frame period, not nuScenes' 0.5 s.
        self._eval = replace(self.cfg.metrics.tracking, period=self.cfg.frame_dt)

    def observe(self, record: FrameRecord) -> None:
        for i in self.egos:
            if not _evaluated(record, i):
                continue
            gt, _ = _eval_boxes(record, i, self.cfg.metrics.eval_range_m)
            a = record.agents[i]
            o, bp = a.tracks.objects, a.believed_pose
            pred = FrameBoxes.trusted(
                ids=a.tracks.ids,
                cls_codes=o.cls,
                xyz=o.pos,
                score=o.score,
                ego_offset=o.pos[:, :2] - np.array([bp.x, bp.y]),
                size=o.size,
                yaw=o.yaw,
                vel=o.vel,
            )
            self._rec[i].add_frame(self._scenes[i], record.time, gt, pred)

    def summary(self) -> Summary:
        out: Summary = {}
        for i, r in self._rec.items():
            if r.n_frames:
                res = evaluate_tracking(r, self._eval)
                out[self.names[i]] = row_metrics("track_", res.summary(), _TRACK_UNITS, _TRACK_COUNTS)
        return out


class DetectionMetrics(EgoRecorder):
    """Per-frame detection quality of each ego's fused points before tracking (``metrics.detection``)."""

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._rec = {i: DetectionCounter(self.cfg.metrics.detection) for i in self.egos}
        self._full = False

    def observe(self, record: FrameRecord) -> None:
        rng = self.cfg.metrics.eval_range_m
        self._full |= record.pipeline == "full"
        for i in self.egos:
            if not _evaluated(record, i):
                continue
            gt, _ = _eval_boxes(record, i, rng)
            a = record.agents[i]
            fused = a.fused.objects
            near = np.hypot(fused.pos[:, 0], fused.pos[:, 1]) <= rng
            fxy = local_to_world_xy(fused.pos[near, :2], a.believed_pose) if near.any() else np.zeros((0, 2))
            # gt.xyz holds world.pos[keep] (as float64, as the counter reads it): no second boolean gather.
            self._rec[i].add(fxy, fused.score[near], gt.xyz[:, :2])

    def summary(self) -> Summary:
        if not self._full:
            return {}
        units = {"mean_pos_error": "m"}
        counts = ("tp", "fp", "fn", "frames")
        return {self.names[i]: row_metrics("det_", r.summary(), units, counts) for i, r in self._rec.items()}


class FusionMetrics(EgoRecorder):
    """Each ego's fusion counters (:class:`~refpts_env.fusion.FusionStats`): sum and mean per frame."""

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._tot = {i: Counter() for i in self.egos}
        self._frames = Counter()

    def observe(self, record: FrameRecord) -> None:
        for i in self.egos:
            f = record.agents[i].fused
            if f is not None:
                self._tot[i].update(fusion_counts(f.stats))
                self._frames[i] += 1

    def summary(self) -> Summary:
        out: Summary = {}
        for i in self.egos:
            if not self._frames[i]:
                continue
            n = self._frames[i]
            m: dict[str, float] = {}
            for k, v in self._tot[i].items():
                m[f"fusion_{k}"] = int(v)
                m[f"fusion_{k}_per_frame"] = v / n
            out[self.names[i]] = m
        return out


class PlanningMetrics(EgoRecorder):
    """Planning L2 and open-loop plan collisions of each ego's reported plans (``metrics.planning``).

    A record carries the decision its step carried out, made on the previous frame: the plan is
    scored against that frame's state (the reference plan from the same state, the realized
    future after it, the ground-truth boxes then).
    """

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._rec = {i: PlanningRecorder(self.cfg.metrics.planning) for i in self.egos}
        self._planned: set[int] = set()
        self._prev: FrameRecord | None = None
        # Per ego, which frames' boxes its summary can read (the others are not built).
        self._reach = {i: BoxReach(self.cfg.metrics.planning.times) for i in self.egos}

    def observe(self, record: FrameRecord) -> None:
        prev, self._prev = self._prev, record
        if prev is None:
            return
        world = prev.world
        for i in self.egos:
            d = record.agents[i].decision
            row = int(world.agent_rows[i])
            if d is None or row < 0:
                continue
            if d.plan is not None or d.reference_plan is not None:
                self._planned.add(i)
            boxes = _others(prev, row) if self._reach[i].needs(float(world.time), d.plan is not None) else None
            size = (float(world.size[row, 0]), float(world.size[row, 1]))
            self._rec[i].add_frame(world.time, d.plan, d.reference_plan, world.agent_pose(i), boxes, ego_size=size)

    def summary(self) -> Summary:
        out: Summary = {}
        for i in sorted(self._planned):
            m = self._rec[i].summary()
            units = {k: "m" for k in m if k.startswith("l2_")}
            out[self.names[i]] = row_metrics("plan_", m, units, ("frames", "col_masked_steps"))
        return out


def _others(record: FrameRecord, row: int) -> Boxes:
    """``Boxes.from_world(record.world, exclude_ids=(id of row,))``: the boxes of every object but ``row``'s.

    Ids are unique in a world, so leaving out the row is leaving out its id; the world is the
    backend's (valid), so :meth:`Boxes.trusted` skips the checks.
    """
    world = record.world
    idx = np.flatnonzero(world.ids != world.ids[row])
    return Boxes.trusted(world.ids.take(idx), world.pos[idx, :2], world.yaw.take(idx), world.size[idx, :2])


#: Recorder factories by name (``metrics.recorders`` picks from these).
RECORDERS: Mapping[str, Callable[[EpisodeSpec], Recorder]] = MappingProxyType(
    {
        "safety": SafetyMetrics,
        "tracking": TrackingMetrics,
        "detection": DetectionMetrics,
        "comm": CommMetrics,
        "fusion": FusionMetrics,
        "planning": PlanningMetrics,
        "ghosts": GhostMetrics,
    }
)


class RecorderSet:
    """The recorders a scenario asks for (``metrics.recorders``), fed and summarized together.

    Args:
        cfg: the scenario.
        extra: further recorders (any objects with the :class:`Recorder` methods), run after the
            scenario's own.
    """

    def __init__(self, cfg: EpisodeSpec, extra: tuple[Recorder, ...] = ()) -> None:
        self.recorders: tuple[Recorder, ...] = (*(RECORDERS[n](cfg) for n in cfg.metrics.recorders), *extra)
        self._egos = tuple(cfg.agents[i].name for i in cfg.ego_indices)

    def reset(self, seed: int) -> None:
        """New episode."""
        for r in self.recorders:
            r.reset(seed)

    def observe(self, record: FrameRecord) -> None:
        """Feed one record to every recorder."""
        for r in self.recorders:
            r.observe(record)

    def summary(self) -> Summary:
        """Every recorder's metrics merged per ego (later recorders win on a clash of keys)."""
        out: Summary = {name: {} for name in self._egos}
        for r in self.recorders:
            for name, m in r.summary().items():
                out.setdefault(name, {}).update(m)
        return out


__all__ = [
    "COMM_TOTALS",
    "RECORDERS",
    "CommMetrics",
    "DetectionMetrics",
    "EgoRecorder",
    "FusionMetrics",
    "GhostMetrics",
    "PlanningMetrics",
    "Recorder",
    "RecorderSet",
    "SafetyMetrics",
    "TrackingMetrics",
    "v2v_ground_truth",
]
