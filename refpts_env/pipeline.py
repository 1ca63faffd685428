"""Per-frame perception -> communication -> fusion -> tracking pipeline for all agents.

The env owns one :class:`FramePipeline`; it holds each agent's stage objects
(detector, localizer, sharing policy, receiver, fusion, tracker) and the shared
codec and channel, and runs them once per frame. Ground truth enters only through
the detectors; after detection only the metrics recorders read ground-truth ids.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from refpts_env.comm.channel import Channel
from refpts_env.comm.codec import Codec, Receiver
from refpts_env.comm.message import LEVELS, RefPtsMessage
from refpts_env.comm.policy import PolicyConfig, SharingPolicy
from refpts_env.config import ConfigError
from refpts_env.fusion import ReceivedRefPts, RefPtsFusion, VisibleRegion
from refpts_env.geometry import local_to_world_xy, objects_to_world, world_to_local_xy
from refpts_env.metrics.detection import DetectionCounter
from refpts_env.metrics.safety import SafetyRecorder, collision_partners, lead_ttc_from_world
from refpts_env.metrics.tracking import FrameBoxes, TrackingRecorder, evaluate_tracking
from refpts_env.perception import Detector, DetectorConfig, Localizer, get_profile
from refpts_env.rng import SeedStreams
from refpts_env.scenario import ScenarioConfig
from refpts_env.tracking import Tracker, Tracks
from refpts_env.types import ObjectSet, Pose, WorldState


@dataclass
class FrameResult:
    """What the pipeline produced in one frame (read by the env, renderer and metrics).

    Attributes:
        time: simulation time of the frame.
        believed_poses: per agent, its pose as it believes it (None if absent).
        detections: per agent, own detections in its true sensor frame (None if absent).
        received: per agent, the reference points it accepted this frame.
        fused: per agent, the fusion output (None if absent).
        tracks: per agent, its tracks (None for the ground-truth pipeline).
        comm: per agent, a dict of communication counters for ``infos``.
        plans: per agent index, the last planned trajectory a policy reported (agent frame).
        comm_range_m: channel communication range (for drawing), None without V2V.
    """

    time: float
    believed_poses: list[Pose | None]
    detections: list[ObjectSet | None]
    received: list[list[ReceivedRefPts]]
    fused: list[Any]
    tracks: list[Tracks] | None
    comm: list[dict[str, Any]]
    plans: dict[int, np.ndarray] = field(default_factory=dict)
    comm_range_m: float | None = None

    def agent_info(self, i: int) -> dict[str, Any]:
        """The per-agent part of ``infos``."""
        info: dict[str, Any] = {"comm": self.comm[i]} if self.comm else {}
        f = self.fused[i] if self.fused else None
        if f is not None:
            info["fusion"] = dict(f.stats)
        if self.tracks is not None and self.tracks[i] is not None:
            info["n_tracks"] = len(self.tracks[i].objects)
        return info

    def panel_lines(self, i: int) -> list[str]:
        """Short text lines for the renderer's panel."""
        lines = []
        c = self.comm[i] if self.comm else {}
        if c:
            lines.append(f"rx {c.get('bytes_received', 0):6d} B/frame  tx {c.get('bytes_sent', 0):6d} B/frame (on air)")
            lines.append(
                f"packets lost {c.get('packets_lost', 0):3d}  rejected {c.get('rejected_total', 0):3d}"
                f"  age {c.get('aoi_mean_s', 0.0):.2f}s"
            )
        f = self.fused[i] if self.fused else None
        if f is not None:
            s = dict(f.stats)
            lines.append(
                f"own {s.get('n_own', 0)}  recv {s.get('n_received', 0)}  matched {s.get('n_matched', 0)}"
                f"  added {s.get('n_added', 0)}"
            )
        if self.tracks is not None:
            lines.append(f"tracks {len(self.tracks[i].objects)}")
        return lines


class FramePipeline:
    """Runs every agent's perception/communication/fusion/tracking stages for one frame.

    Args:
        cfg: the scenario (stage configs and agents).
    """

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg = cfg
        n = len(cfg.agents)
        self.n = n
        self.ego_indices = [i for i, a in enumerate(cfg.agents) if a.role == "ego"]
        self.first_ego = self.ego_indices[0] if self.ego_indices else 0
        self.gt_only = cfg.perception.pipeline == "ground_truth"
        self.det_cfgs: list[DetectorConfig] = [self._profile(a.detector) for a in cfg.agents]
        self.detectors = [Detector(c) for c in self.det_cfgs]
        self.codec = Codec(cfg.comm.codec, keys=None)
        policy_cfg, self.comm_on = _policy_for_fusion(cfg)
        self.policies = [SharingPolicy(policy_cfg, self.codec) for _ in range(n)]
        self.regions = [VisibleRegion(c.range_m, c.fov_deg, c.mount_yaw_deg) for c in self.det_cfgs]
        self._plans: dict[int, np.ndarray] = {}
        # TID/LGD count frames times a period; ours is the frame period, not nuScenes' 0.5 s.
        self.eval_cfg = replace(cfg.metrics.tracking, period=cfg.frame_dt)

    def _profile(self, name: str) -> DetectorConfig:
        custom = self.cfg.perception.profiles
        if name in custom:
            return custom[name]
        try:
            return get_profile(name)
        except ConfigError as e:
            raise ConfigError(f"agents.detector: {e}") from e

    def reset(self, streams: SeedStreams, world: WorldState) -> None:
        """New episode: fresh random streams and empty stage state."""
        cfg = self.cfg
        names = [a.name for a in cfg.agents]
        self.det_rng = [streams.generator(f"detector/{n}") for n in names]
        self.localizers = [Localizer(cfg.perception.localization, streams.generator(f"pose/{n}")) for n in names]
        self.channel = Channel(cfg.comm.channel, self.n, streams.generator("channel"))
        self.receivers = [Receiver(self.codec) for _ in range(self.n)]
        self.fusions = [RefPtsFusion(cfg.fusion, i) for i in range(self.n)]
        self.trackers = [Tracker(cfg.tracker) for _ in range(self.n)]
        self.seq = np.zeros(self.n, np.int64)
        self.pending: list[list[ReceivedRefPts]] = [[] for _ in range(self.n)]
        self.recorders = {i: TrackingRecorder() for i in self.ego_indices}
        self.det_counters = {i: DetectionCounter() for i in self.ego_indices}
        self.safety = {i: SafetyRecorder() for i in self.ego_indices}
        self._last_speed = {i: _speed(world, i) for i in self.ego_indices}
        self.comm_totals = {i: dict.fromkeys((*_COMM_TOTALS, "frames"), 0) for i in range(self.n)}
        self.episode = streams.seed
        self._plans = {}

    def set_plan(self, agent: int, plan: np.ndarray | None) -> None:
        """Remember the trajectory a policy planned for ``agent`` (for rendering)."""
        if plan is None:
            self._plans.pop(agent, None)
        else:
            self._plans[agent] = np.asarray(plan, dtype=np.float64)

    # ------------------------------------------------------------------ frame
    def run(self, world: WorldState, alive: np.ndarray) -> FrameResult:
        """Run all stages for the agents flagged ``alive`` and return the frame's products."""
        n = self.n
        t = float(world.time)
        if self.gt_only:
            self._record_safety(world, alive, None, None, None)
            return FrameResult(
                t, [None] * n, [None] * n, [[] for _ in range(n)], [None] * n, None, [{}] * n, self._plans
            )
        true_poses: list[Pose | None] = [world.agent_pose(i) if alive[i] else None for i in range(n)]
        believed = [self.localizers[i].estimate(p) if p is not None else None for i, p in enumerate(true_poses)]
        dets = [self.detectors[i].detect(world, i, self.det_rng[i]) if alive[i] else None for i in range(n)]
        received, comm = self._exchange(world, alive, believed, dets, t)
        fused: list[Any] = [None] * n
        tracks: list[Any] = [None] * n
        for i in range(n):
            if not alive[i]:
                continue
            fr = self.fusions[i].fuse(dets[i], believed[i], received[i], now=t, visible=self.regions[i])
            fused[i] = fr
            objs_world = objects_to_world(fr.objects, believed[i])
            tracks[i] = self.trackers[i].update(objs_world, fr.has_vel, t, fr.has_size, fr.from_v2v)
        result = FrameResult(
            t,
            believed,
            dets,
            received,
            fused,
            tracks,
            comm,
            self._plans,
            self.cfg.comm.channel.comm_range_m if self.comm_on else None,
        )
        self._record(world, result, true_poses)
        self._record_safety(world, alive, dets, fused, believed)
        return result

    def _exchange(
        self, world: WorldState, alive: np.ndarray, believed: list[Pose | None], dets: list[ObjectSet | None], t: float
    ) -> tuple[list[list[ReceivedRefPts]], list[dict[str, Any]]]:
        n = self.n
        received: list[list[ReceivedRefPts]] = [[] for _ in range(n)]
        if not self.comm_on:
            return received, [{} for _ in range(n)]
        ch = self.channel
        frame_dt = self.cfg.frame_dt
        senders = int(alive.sum())
        for i in range(n):
            if not alive[i]:
                continue
            budget = self.policies[i].estimate_budget(
                self.cfg.comm.channel, max(senders, 1), frame_dt, ch.recent_delivery_ratio(i)
            )
            for fields, objs in self.policies[i].select(dets[i], budget):
                msg = RefPtsMessage(
                    i,
                    int(self.seq[i]) & 0xFFFFFFFF,
                    max(0.0, t - float(objs.age.max(initial=0.0))),
                    believed[i],
                    fields,
                    objs,
                )
                self.seq[i] += 1
                ch.send(t, i, self.codec.encode(msg), measured_at=msg.timestamp)
        positions = np.zeros((n, 2))
        rows = world.agent_rows
        present = alive & (rows >= 0)
        positions[present] = world.pos[rows[present], :2]
        deadline = t + self.cfg.comm.channel.fusion_deadline_s
        inbox: list[list[bytes]] = [[] for _ in range(n)]
        for d in ch.deliver(deadline, positions, present):
            inbox[d.dst].append(d.packet)
        for j in range(n):
            if not inbox[j]:
                continue
            # The receiver knows only what the packets say: the sender id comes from the header.
            for msg in self.receivers[j].accept_many(inbox[j]):
                received[j].append(
                    ReceivedRefPts(msg.sender_id, msg.sender_pose, msg.timestamp, msg.fields, msg.objects)
                )
        report = ch.frame_report()
        comm = []
        names = [a.name for a in self.cfg.agents]
        for i in range(n):
            c = dict(report.agent_summary(i))
            c["rejected_total"] = int(self.receivers[i].rejected)
            # Per link with this agent as the sender: what reached each receiver this frame.
            c["links"] = {
                names[j]: {
                    "packets_delivered": int(report.packets_delivered[i, j]),
                    "bytes_delivered": int(report.bytes_delivered[i, j]),
                    "lost": int(report.dropped_loss[i, j]),
                    "expired": int(report.dropped_expired[i, j]),
                    "out_of_range": int(report.dropped_out_of_range[i, j]),
                    "aoi_s": float(report.aoi[i, j]),
                }
                for j in range(n)
                if j != i
            }
            comm.append(c)
        for i in range(n):
            tot = self.comm_totals[i]
            for k in _COMM_TOTALS:
                tot[k] += int(comm[i].get(k, 0))
            tot["frames"] += 1
        return received, comm

    # ------------------------------------------------------------------ metrics
    def _record(self, world: WorldState, fr: FrameResult, true_poses: list[Pose | None]) -> None:
        rng = self.cfg.metrics.eval_range_m
        for i in self.ego_indices:
            pose = true_poses[i]
            if pose is None or fr.tracks is None:
                continue
            keep = np.ones(len(world), bool)
            keep[int(world.agent_rows[i])] = False
            off = world.pos[:, :2] - np.array([pose.x, pose.y])
            dist = np.hypot(off[:, 0], off[:, 1])
            keep &= dist <= rng
            gt = FrameBoxes(
                ids=world.ids[keep],
                cls=world.cls[keep],
                xyz=world.pos[keep],
                size=world.size[keep],
                yaw=world.yaw[keep],
                vel=world.vel[keep],
                score=np.ones(int(keep.sum())),
                ego_offset=off[keep],
            )
            tr = fr.tracks[i]
            o = tr.objects
            bp = fr.believed_poses[i]
            poff = o.pos[:, :2] - np.array([bp.x, bp.y])
            pred = FrameBoxes(
                ids=tr.ids,
                cls=o.cls,
                xyz=o.pos,
                size=o.size,
                yaw=o.yaw,
                vel=o.vel,
                score=o.score,
                ego_offset=poff,
            )
            self.recorders[i].add_frame(f"ep{self.episode}:{self.cfg.agents[i].name}", fr.time, gt, pred)
            # Per-frame detection quality of the fused set, before tracking (ego frame of the true pose).
            fused = fr.fused[i].objects
            near = np.hypot(fused.pos[:, 0], fused.pos[:, 1]) <= rng
            fxy = local_to_world_xy(fused.pos[near, :2], bp) if near.any() else np.zeros((0, 2))
            self.det_counters[i].add(fxy, fused.score[near], world.pos[keep, :2])

    def _record_safety(
        self,
        world: WorldState,
        alive: np.ndarray,
        dets: list[ObjectSet | None] | None,
        fused: list[Any] | None,
        believed: list[Pose | None] | None,
    ) -> None:
        """Closed-loop safety of each evaluated ego: collisions (with who could see the other), TTC, braking."""
        dt = self.cfg.frame_dt
        for i in self.ego_indices:
            row = int(world.agent_rows[i])
            if not alive[i] or row < 0:
                continue
            ego_id = int(world.ids[row])
            speed = _speed(world, i)
            accel = (speed - self._last_speed[i]) / dt if world.time > 0 else 0.0
            self._last_speed[i] = speed
            partners = collision_partners(world.collisions, ego_id)
            if dets is None:  # ground-truth pipeline: the ego sees everything in range
                own = world.ids[np.hypot(*(world.pos[:, :2] - world.pos[row, :2]).T) <= self.cfg.observation.range_m]
                v2v = np.zeros(0, np.int64)
            else:
                own = dets[i].gt_id[dets[i].gt_id >= 0]
                v2v = _v2v_ground_truth(world, fused[i], believed[i])
            self.safety[i].add_frame(
                float(world.time),
                float(world.agents.odometer[i]),
                float(accel),
                collided_with=partners,
                seen_own=own,
                seen_v2v=v2v,
                ttc=lead_ttc_from_world(world, i),
                route_done=bool(world.agents.route_done[i]),
            )

    def episode_metrics(self) -> dict[str, dict[str, float]]:
        """Tracking, fused-detection and communication metrics per evaluated ego."""
        out: dict[str, dict[str, float]] = {}
        for i in self.ego_indices:
            name = self.cfg.agents[i].name
            m: dict[str, float] = {k: v for k, v in self.safety[i].summary().items() if k != "frames"}
            if self.gt_only:
                out[name] = m
                continue
            if self.recorders[i].n_frames:
                res = evaluate_tracking(self.recorders[i], self.eval_cfg)
                m.update({f"track_{k}": v for k, v in res.summary().items()})
            m.update({f"det_{k}": v for k, v in self.det_counters[i].summary().items()})
            tot = self.comm_totals[i]
            frames = max(tot["frames"], 1)
            m["comm_bytes_per_frame_rx"] = tot["bytes_received"] / frames
            m["comm_bytes_per_frame_tx"] = tot["bytes_sent"] / frames
            m["comm_packets_per_frame_rx"] = tot["packets_received"] / frames
            m["comm_packets_lost_tx"] = float(tot["packets_lost"])
            tried = tot["packets_delivered"] + tot["packets_lost"]
            m["comm_delivery_ratio"] = tot["packets_delivered"] / tried if tried else float("nan")
            out[name] = m
        return out


# Per-frame communication counters summed over an episode.
_COMM_TOTALS = ("bytes_sent", "bytes_received", "packets_sent", "packets_received", "packets_lost", "packets_delivered")

# What each fusion method uses of a sender's message (CommConfig.match_fusion).
_FUSION_LEVEL = {
    "refpts": "pos",
    "refpts_v": "pos_vel",
    "refpts_s": "pos_size",
    "refpts_vs": "pos_vel_size",
    "late": "pos_vel_size",
}


def _policy_for_fusion(cfg: ScenarioConfig) -> tuple[PolicyConfig, bool]:
    """The sharing policy actually used, and whether V2V is on at all."""
    comm, method = cfg.comm, cfg.fusion.method
    if not comm.enabled:
        return comm.policy, False
    if not comm.match_fusion:
        return comm.policy, True
    if method == "none":
        return comm.policy, False
    allowed = LEVELS[_FUSION_LEVEL[method]]
    levels = tuple(lv for lv in comm.policy.adaptive_levels if LEVELS[lv] & ~allowed == 0) or ("pos",)
    return replace(comm.policy, level=_FUSION_LEVEL[method], adaptive_levels=levels), True


def _v2v_ground_truth(world: WorldState, fused: Any, pose: Pose, radius_m: float = 2.5) -> np.ndarray:
    """Ids of ground-truth objects that the ego's fused picture holds only through V2V (metrics only).

    Received points carry no ground-truth id (it is never transmitted), so a V2V-only point is
    attributed to the ground-truth object whose centre lies within ``radius_m`` of it.
    """
    if fused is None or not fused.from_v2v.any() or len(world) == 0:
        return np.zeros(0, np.int64)
    xy = local_to_world_xy(fused.objects.pos[fused.from_v2v, :2], pose)
    d = np.hypot(xy[:, None, 0] - world.pos[None, :, 0], xy[:, None, 1] - world.pos[None, :, 1])
    return world.ids[(d < radius_m).any(axis=0)]


def _speed(world: WorldState, i: int) -> float:
    row = int(world.agent_rows[i])
    return float(np.hypot(*world.vel[row])) if row >= 0 else 0.0


__all__ = ["FramePipeline", "FrameResult", "world_to_local_xy"]
