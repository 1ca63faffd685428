"""Per-frame perception -> communication -> fusion -> tracking stages of every agent.

The env owns one :class:`FramePipeline`; it holds each agent's stage objects (detector,
localizer, sharing policy, receiver, fusion, tracker) and the shared codec and channel, runs
them once per frame and returns what they produced as a :class:`~refpts_env.frame.FrameRecord`.
It records no metric and formats nothing: recorders, observation, reward and rendering read
the record. Ground truth enters only through the detectors.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from refpts_env.comm.channel import Channel, ChannelReport
from refpts_env.comm.codec import Codec
from refpts_env.comm.message import LEVELS, RefPtsMessage
from refpts_env.comm.policy import PolicyConfig, SharingPolicy
from refpts_env.comm.receiver import Receiver
from refpts_env.frame import AgentFrame, Decision, FrameRecord
from refpts_env.fusion import ReceivedRefPts, RefPtsFusion, VisibleRegion
from refpts_env.fusion.config import FUSION_METHODS
from refpts_env.geometry import objects_to_world
from refpts_env.perception import Detector, Localizer
from refpts_env.rng import SeedStreams
from refpts_env.scenario import ScenarioConfig
from refpts_env.tracking import Tracker
from refpts_env.types import ObjectSet, Pose, WorldState


def sharing_policy(cfg: ScenarioConfig) -> tuple[PolicyConfig, bool]:
    """The sharing policy the senders actually use, and whether V2V is on at all.

    With ``comm.match_fusion`` the senders share what the fusion method uses (its table entry's
    ``shares`` level; the adaptive levels are capped to it), and nothing for ``none``.
    """
    comm, method = cfg.comm, FUSION_METHODS[cfg.fusion.method]
    if not comm.enabled:
        return comm.policy, False
    if not comm.match_fusion:
        return comm.policy, True
    if method.shares is None:
        return comm.policy, False
    allowed = LEVELS[method.shares]
    levels = tuple(lv for lv in comm.policy.adaptive_levels if LEVELS[lv] & ~allowed == 0) or ("pos",)
    return replace(comm.policy, level=method.shares, adaptive_levels=levels), True


class FramePipeline:
    """Runs every agent's perception/communication/fusion/tracking stages for one frame.

    Args:
        cfg: the scenario (stage configs and agents).
    """

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg = cfg
        self.n = len(cfg.agents)
        self.gt_only = cfg.perception.pipeline == "ground_truth"
        det_cfgs = [cfg.detector_config(a.detector) for a in cfg.agents]
        self.detectors = [Detector(c) for c in det_cfgs]
        self.regions = [VisibleRegion(c.range_m, c.fov_deg, c.mount_yaw_deg) for c in det_cfgs]
        self.codec = Codec(cfg.comm.codec, keys=None)
        policy_cfg, self.comm_on = sharing_policy(cfg)
        self.policies = [SharingPolicy(policy_cfg, self.codec) for _ in range(self.n)]
        self.seed = 0

    def reset(self, streams: SeedStreams) -> None:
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
        self.seed = streams.seed

    # ------------------------------------------------------------------ frame
    def run(
        self, index: int, world: WorldState, alive: np.ndarray, decisions: Sequence[Decision | None]
    ) -> FrameRecord:
        """Run all stages for the agents flagged ``alive``; the frame's record.

        Args:
            index: frame number since reset.
            world: ground truth after the step.
            alive: (A,) which agents take part in this frame.
            decisions: per agent, the decision the step carried out (None at reset / if none).
        """
        n = self.n
        if self.gt_only:
            agents = tuple(AgentFrame(bool(alive[i]), decision=decisions[i]) for i in range(n))
            return FrameRecord(index, float(world.time), world, agents, "ground_truth", episode_seed=self.seed)
        t = float(world.time)
        true_poses: list[Pose | None] = [world.agent_pose(i) if alive[i] else None for i in range(n)]
        believed = [self.localizers[i].estimate(p) if p is not None else None for i, p in enumerate(true_poses)]
        dets = [self.detectors[i].detect(world, i, self.det_rng[i]) if alive[i] else None for i in range(n)]
        sent, received, comm, report = self._exchange(world, alive, believed, dets, t)
        frames = []
        for i in range(n):
            if not alive[i]:
                frames.append(AgentFrame(False, sent=sent[i], comm=comm[i], decision=decisions[i]))
                continue
            fr = self.fusions[i].fuse(dets[i], believed[i], received[i], now=t, visible=self.regions[i])
            objs_world = objects_to_world(fr.objects, believed[i])
            tracks = self.trackers[i].update(objs_world, fr.has_vel, t, fr.has_size, fr.from_v2v)
            frames.append(
                AgentFrame(True, believed[i], dets[i], sent[i], tuple(received[i]), fr, tracks, comm[i], decisions[i])
            )
        comm_range = self.cfg.comm.channel.comm_range_m if self.comm_on else None
        return FrameRecord(index, t, world, tuple(frames), "full", report, comm_range, self.seed)

    def _broadcast(
        self, alive: np.ndarray, believed: list[Pose | None], dets: list[ObjectSet | None], t: float
    ) -> list[tuple[RefPtsMessage, ...]]:
        """Every alive agent selects what to share and puts its packets on the channel."""
        ch = self.channel
        senders = int(alive.sum())
        sent: list[tuple[RefPtsMessage, ...]] = []
        for i in range(self.n):
            if not alive[i]:
                sent.append(())
                continue
            budget = self.policies[i].estimate_budget(
                self.cfg.comm.channel, max(senders, 1), self.cfg.frame_dt, ch.recent_delivery_ratio(i)
            )
            msgs = []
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
                msgs.append(msg)
            sent.append(tuple(msgs))
        return sent

    def _exchange(
        self, world: WorldState, alive: np.ndarray, believed: list[Pose | None], dets: list[ObjectSet | None], t: float
    ) -> tuple[list[tuple[RefPtsMessage, ...]], list[list[ReceivedRefPts]], list[dict[str, Any]], ChannelReport | None]:
        """Broadcast, deliver until the fusion deadline, accept: what each agent sent and received."""
        n = self.n
        received: list[list[ReceivedRefPts]] = [[] for _ in range(n)]
        if not self.comm_on:
            return [() for _ in range(n)], received, [{} for _ in range(n)], None
        sent = self._broadcast(alive, believed, dets, t)
        positions = np.zeros((n, 2))
        rows = world.agent_rows
        present = alive & (rows >= 0)
        positions[present] = world.pos[rows[present], :2]
        inbox: list[list[bytes]] = [[] for _ in range(n)]
        for d in self.channel.deliver(t + self.cfg.comm.fusion_deadline_s, positions, present):
            inbox[d.dst].append(d.packet)
        for j in range(n):
            if not inbox[j]:
                continue
            # The receiver knows only what the packets say: the sender id comes from the header.
            for msg in self.receivers[j].accept_many(inbox[j]):
                received[j].append(
                    ReceivedRefPts(msg.sender_id, msg.sender_pose, msg.timestamp, msg.fields, msg.objects)
                )
        report = self.channel.frame_report()
        return sent, received, [self._comm_counters(report, i) for i in range(n)], report

    def _comm_counters(self, report: ChannelReport, i: int) -> dict[str, Any]:
        """Agent ``i``'s ``infos["comm"]``: its channel summary, rejections, and per link as the sender."""
        names = [a.name for a in self.cfg.agents]
        c = dict(report.agent_summary(i))
        c["rejected_total"] = int(self.receivers[i].rejected)
        c["links"] = {
            names[j]: {
                "packets_delivered": int(report.packets_delivered[i, j]),
                "bytes_delivered": int(report.bytes_delivered[i, j]),
                "lost": int(report.dropped_loss[i, j]),
                "expired": int(report.dropped_expired[i, j]),
                "out_of_range": int(report.dropped_out_of_range[i, j]),
                "aoi_s": float(report.aoi[i, j]),
            }
            for j in range(self.n)
            if j != i
        }
        return c


__all__ = ["FramePipeline", "sharing_policy"]
