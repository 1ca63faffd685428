"""Per-frame perception -> communication -> fusion -> tracking stages of every agent.

The env owns one :class:`FramePipeline`; it holds each agent's stage objects (detector,
localizer, sharing policy, receiver, fusion, tracker) and the shared codec and channel, runs
them once per frame and returns what they produced as a :class:`~refpts_env.frame.FrameRecord`.
It records no metric and formats nothing: recorders, observation, reward and rendering read
the record. Ground truth enters only through the detectors (the joint detection of the
feature- and raw-level schemes is a detector too).

Scheme dispatch (``fusion.method``, :data:`~refpts_env.fusion.config.FUSION_METHODS`): reference
points, boxes and queries are encoded by the codec and travel as real bytes; feature maps and point
clouds travel as sized payloads (:mod:`refpts_env.comm.schemes`) through the same channel, and the
receiver turns the delivered tiles into a joint detection (:mod:`refpts_env.perception.joint`) that
replaces its own detections at the fusion input.

Send-only agents (``role = "send_only"``, :attr:`~refpts_env.agent_spec.AgentSpec.receives` false)
localize, detect and broadcast like every sender, and the channel treats them like every agent (the
same draws, so the others receive the same bytes); they get no receiver, fusion or tracker, so the
packets their radio got are counted but never decoded, and their record has no fused objects or tracks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from refpts_env.comm.bursts import PayloadDelivery
from refpts_env.comm.channel import Channel, ChannelReport, Delivery
from refpts_env.comm.codec import Codec
from refpts_env.comm.contention import ContentionModel
from refpts_env.comm.message import LEVELS, RefPtsMessage
from refpts_env.comm.policy import PolicyConfig, SharingPolicy
from refpts_env.comm.receiver import DecodeCache, Receiver
from refpts_env.comm.schemes import SizedScheme
from refpts_env.comm.security import build_credentials
from refpts_env.frame import AgentFrame, Decision, FrameRecord
from refpts_env.frozen import frozen_record
from refpts_env.fusion import ReceivedRefPts, RefPtsFusion, VisibleRegion
from refpts_env.fusion.config import FUSION_METHODS, FusionConfig
from refpts_env.fusion.plausibility import MotionCheckCache
from refpts_env.fusion.trust import EgoView
from refpts_env.geometry import objects_to_world
from refpts_env.perception import Detector, Localizer
from refpts_env.perception.batch import DetectorBatch
from refpts_env.perception.config import DetectorConfig
from refpts_env.perception.detector import View
from refpts_env.perception.joint import JointStats, SharedView, joint_detect
from refpts_env.rng import SeedStreams
from refpts_env.scenario import ScenarioConfig
from refpts_env.tracking import Tracker
from refpts_env.types import ObjectSet, Pose, WorldState

#: ``top_k_queries`` of the ``queries`` scheme: every shared object carries its query.
_ALL_QUERIES = 65535


def sharing_policy(cfg: ScenarioConfig) -> tuple[PolicyConfig, bool]:
    """The sharing policy the senders actually use, and whether V2V is on at all.

    With ``comm.match_fusion`` the senders share what the fusion method uses (its table entry's
    ``shares`` level; the adaptive levels are capped to it), and nothing for ``none``. The ``queries``
    scheme attaches every shared object's query; the sized schemes (feature maps, point clouds)
    always send their payload and use no policy.
    """
    comm, method = cfg.comm, FUSION_METHODS[cfg.fusion.method]
    if not comm.enabled:
        return comm.policy, False
    if method.sized:
        return comm.policy, True
    if not comm.match_fusion:
        return comm.policy, True
    if method.shares is None:
        return comm.policy, False
    allowed = LEVELS[method.shares]
    levels = tuple(lv for lv in comm.policy.adaptive_levels if LEVELS[lv] & ~allowed == 0) or ("pos",)
    pol = replace(comm.policy, level=method.shares, adaptive_levels=levels)
    if method.sends == "queries":
        pol = replace(pol, top_k_queries=_ALL_QUERIES)
    return pol, True


class FramePipeline:
    """Runs every agent's perception/communication/fusion/tracking stages for one frame.

    Args:
        cfg: the scenario (stage configs and agents).
    """

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.cfg = cfg
        self.n = len(cfg.agents)
        self._names = [a.name for a in cfg.agents]
        #: (A,) which agents receive, decode, fuse and track (all but the send-only ones).
        self.receives = np.array([a.receives for a in cfg.agents], bool)
        self.gt_only = cfg.perception.pipeline == "ground_truth"
        self.method = FUSION_METHODS[cfg.fusion.method]
        det_cfgs = [cfg.detector_config(a.detector) for a in cfg.agents]
        # Query fusion needs queries from every detector (identity queries unless query perception makes them).
        if self.method.sends == "queries" and cfg.perception.queries is None:
            q = cfg.fusion.queries.query_dim
            det_cfgs = [c if c.query_dim else replace(c, query_dim=q) for c in det_cfgs]
        self.detectors, self.scorers, self.fusion_cfg = self._detectors(cfg, det_cfgs)
        self.detector_batch = DetectorBatch(self.detectors)
        self.regions = [VisibleRegion(c.range_m, c.fov_deg, c.mount_yaw_deg) for c in det_cfgs]
        self.codec = Codec(cfg.comm.codec, keys=None)
        policy_cfg, self.comm_on = sharing_policy(cfg)
        self.policies = [SharingPolicy(policy_cfg, self.codec) for _ in range(self.n)]
        ch = cfg.comm.channel
        self.scheme = (
            SizedScheme(cfg.fusion, [a.detector for a in cfg.agents], det_cfgs, ch.max_payload_bytes)
            if self.method.sized and self.comm_on
            else None
        )
        # The contention tables cost ~0.1 s: built once, shared by every episode's channel.
        self.contention = (
            ContentionModel(ch.propagation, ch.capacity_bps, ch.contention) if ch.contention.model != "none" else None
        )
        self.seed = 0

    @staticmethod
    def _detectors(cfg: ScenarioConfig, det_cfgs: list[DetectorConfig]) -> tuple[list[Any], list[Any], FusionConfig]:
        """Each agent's detector, its fusion's rescoring head (or None), and the fusion settings.

        With ``perception.queries`` every sensor agent gets a query detector (one shared model bank:
        agents of one model share its backbone and head) and its fusion rescores fused queries with
        that head; pool rows below the detection threshold are no detections (``fusion.min_score``).
        """
        q = cfg.perception.queries
        if q is None:
            return [Detector(c) for c in det_cfgs], [None] * len(det_cfgs), cfg.fusion
        from refpts_env.perception.query_detector import query_detectors  # torch: ImportError names the extra

        qds = query_detectors(det_cfgs, q)
        dets = [qd if qd is not None else Detector(c) for qd, c in zip(qds, det_cfgs, strict=True)]
        scorers = [None if qd is None else qd.score for qd in qds]
        return dets, scorers, replace(cfg.fusion, min_score=max(cfg.fusion.min_score, q.det_threshold))

    def reset(self, streams: SeedStreams) -> None:
        """New episode: fresh random streams and empty stage state."""
        cfg = self.cfg
        names = [a.name for a in cfg.agents]
        self.det_rng = [streams.generator(f"detector/{n}") for n in names]
        self.joint_rng = [streams.generator(f"joint/{n}") for n in names] if self.scheme is not None else []
        self.localizers = [Localizer(cfg.perception.localization, streams.generator(f"pose/{n}")) for n in names]
        self.channel = Channel(cfg.comm.channel, self.n, streams.generator("channel"), contention=self.contention)
        # Each agent signs with its own credentials and verifies with its own; a receiver knows its own id
        # and which sender ids exist.
        self.credentials = build_credentials(cfg.comm.codec, self.n, seed=streams.seed)
        # One decode per broadcast message, shared by the receivers (each still checks and counts every packet).
        cache = DecodeCache()
        # Send-only agents get no receiving stages (None): the lists stay indexed by agent.
        rx = self.receives
        self.receivers: list[Receiver | None] = [
            Receiver(self.codec, c.verifier, own_id=i, senders=range(self.n), decode_cache=cache) if rx[i] else None
            for i, c in enumerate(self.credentials)
        ]
        # Check (b) once per pair of a sender's reports, shared by the receivers that hold the same pair.
        motion = MotionCheckCache()
        self.fusions: list[RefPtsFusion | None] = [
            RefPtsFusion(self.fusion_cfg, i, scorer=self.scorers[i], motion_cache=motion) if rx[i] else None
            for i in range(self.n)
        ]
        self.trackers: list[Tracker | None] = [Tracker(cfg.tracker) if rx[i] else None for i in range(self.n)]
        self.seq = np.zeros(self.n, np.int64)
        self.seed = streams.seed
        # This frame's offers, for the receivers' delivered fractions.
        self._offered = np.zeros(self.n, np.int64)
        self._frame_ts: list[set[float]] = [set() for _ in range(self.n)]
        self._pid = np.full(self.n, -1)
        self._views: list[View | None] = [None] * self.n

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
        on = alive.tolist()  # (Python bools: no numpy scalar per agent and test)
        true_poses: list[Pose | None] = [world.agent_pose(i) if on[i] else None for i in range(n)]
        believed = [self.localizers[i].estimate(p) if p is not None else None for i, p in enumerate(true_poses)]
        views: list[View | None] = [None] * n
        dets: list[ObjectSet | None] = [None] * n
        # All live agents in one pass (the same draws and detections as each detector's own detect).
        live = np.flatnonzero(alive).tolist()
        batch = self.detector_batch
        if any(a is not b for a, b in zip(batch.detectors, self.detectors, strict=True)):
            # A detector was replaced after construction (e.g. wrapped to collect its evidence): batch the new ones.
            batch = self.detector_batch = DetectorBatch(self.detectors)
        out, vws = batch.detect_all(world, live, [self.det_rng[i] for i in live], self.scheme is not None)
        for i, d, v in zip(live, out, vws, strict=True):
            dets[i], views[i] = d, v
        self._views = views
        sent, received, comm, report, shared = self._exchange(world, alive, believed, dets, t)
        frames = []
        for i in range(n):
            if not on[i]:
                frames.append(AgentFrame.new(False, None, None, sent[i], (), None, None, comm[i], decisions[i]))
                continue
            own = dets[i]
            fusion, tracker = self.fusions[i], self.trackers[i]
            if fusion is None or tracker is None:  # send-only: it perceived and sent, and that is all
                seen = self._seen(i, own)
                frames.append(AgentFrame.new(True, believed[i], seen, sent[i], (), None, None, comm[i], decisions[i]))
                continue
            if self.scheme is not None:
                own = self._joint(i, world, dets, views, believed, shared[i], comm[i])
            seen = self._seen(i, own)
            # The ego's clear view, with the map's buildings, for the misbehaviour checks (fusion/trust.py).
            view = EgoView(self.regions[i], seen, believed[i], world.occluders, self.cfg.fusion.plausibility)
            fr = fusion.fuse(own, believed[i], received[i], now=t, visible=self.regions[i], clear_view=view)
            objs_world = objects_to_world(fr.objects, believed[i])
            tracks = tracker.update(objs_world, fr.has_vel, t, fr.has_size, fr.from_v2v)
            frames.append(
                AgentFrame.new(True, believed[i], seen, sent[i], tuple(received[i]), fr, tracks, comm[i], decisions[i])
            )
        comm_range = self.cfg.comm.channel.comm_range_m if self.comm_on else None
        return FrameRecord.new(index, t, world, tuple(frames), "full", report, comm_range, self.seed)

    def _seen(self, i: int, own: ObjectSet | None) -> ObjectSet:
        """What agent ``i`` saw of its fusion input ``own``.

        A query detector reports its whole pool (the fusion rescores it); its detections are the rows at
        or above the threshold.
        """
        assert own is not None
        return own if self.scorers[i] is None else own.take(np.flatnonzero(own.score >= self.fusion_cfg.min_score))

    def _joint(
        self,
        i: int,
        world: WorldState,
        dets: list[ObjectSet | None],
        views: list[View | None],
        believed: list[Pose | None],
        shared: list[SharedView],
        comm: dict[str, Any],
    ) -> ObjectSet:
        """Agent ``i``'s joint detection over its view and the delivered senders' views."""
        assert self.scheme is not None
        own, view, pose = dets[i], views[i], believed[i]
        assert own is not None and view is not None and pose is not None
        res = joint_detect(self.detectors[i], own, view, world, pose, shared, self.joint_rng[i], self.scheme.extent(i))
        st: JointStats = res.stats
        comm.update(joint_added=st.n_added, joint_remeasured=st.n_remeasured, joint_shared_objects=st.n_shared_objects)
        return res.objects

    def _broadcast(
        self, alive: np.ndarray, believed: list[Pose | None], dets: list[ObjectSet | None], t: float
    ) -> list[tuple[RefPtsMessage, ...]]:
        """Every alive agent selects what to share and puts its packets on the channel."""
        ch = self.channel
        live = alive.tolist()
        senders = max(sum(live), 1)
        sent: list[tuple[RefPtsMessage, ...]] = []
        offered = [0] * self.n  # (Python ints, one array at the end: no numpy scalar updates per message)
        self._frame_ts: list[set[float]] = [set() for _ in range(self.n)]
        ch_cfg, frame_dt = self.cfg.comm.channel, self.cfg.frame_dt
        for i in range(self.n):
            if not live[i]:
                sent.append(())
                continue
            budget = self.policies[i].estimate_budget(ch_cfg, senders, frame_dt, ch.recent_delivery_ratio(i))
            msgs = []
            seq = int(self.seq[i])
            for fields, objs in self.policies[i].select(dets[i], budget):
                # (ndarray.max is this reduction behind a Python wrapper: the same value, NaN included)
                age = float(_max_reduce(objs.age, initial=0.0))
                msg = RefPtsMessage(i, seq & 0xFFFFFFFF, max(0.0, t - age), believed[i], fields, objs)
                seq += 1
                self.seq[i] = seq
                packets = self.codec.encode(msg, self.credentials[i].signer, now=t)
                ch.send(t, i, packets, measured_at=msg.timestamp)
                offered[i] += sum(map(len, packets))
                self._frame_ts[i].add(msg.timestamp)
                msgs.append(msg)
            sent.append(tuple(msgs))
        self._offered = np.array(offered, np.int64)
        return sent

    def _send_payloads(self, alive: np.ndarray, dets: list[ObjectSet | None], t: float) -> None:
        """Every alive agent sends its sized payload (feature map, point cloud) of this frame."""
        assert self.scheme is not None
        self._offered = np.zeros(self.n, np.int64)
        self._pid = np.full(self.n, -1)
        for i in np.flatnonzero(alive):
            det = dets[i]
            assert det is not None
            payload = self.scheme.payload(int(i), det)
            measured = max(0.0, t - self.detectors[i].cfg.latency_s)
            self._pid[i] = self.channel.send_payload(t, int(i), payload, measured_at=measured)
            self._offered[i] = payload.total_bytes

    def _exchange(
        self, world: WorldState, alive: np.ndarray, believed: list[Pose | None], dets: list[ObjectSet | None], t: float
    ) -> tuple[
        list[tuple[RefPtsMessage, ...]],
        list[list[ReceivedRefPts]],
        list[dict[str, Any]],
        ChannelReport | None,
        list[list[SharedView]],
    ]:
        """Broadcast, deliver until the fusion deadline, accept: what each agent sent and received."""
        n = self.n
        received: list[list[ReceivedRefPts]] = [[] for _ in range(n)]
        shared: list[list[SharedView]] = [[] for _ in range(n)]
        if not self.comm_on:
            return [() for _ in range(n)], received, [{} for _ in range(n)], None, shared
        if self.cfg.comm.channel.radio_on:
            self.channel.set_scene(world)
        if self.scheme is not None:
            self._send_payloads(alive, dets, t)
            sent: list[tuple[RefPtsMessage, ...]] = [() for _ in range(n)]
        else:
            sent = self._broadcast(alive, believed, dets, t)
        positions = np.zeros((n, 2))
        rows = world.agent_rows
        present = alive & (rows >= 0)
        positions[present] = world.pos[rows[present], :2]
        deliveries = self.channel.deliver(t + self.cfg.comm.fusion_deadline_s, positions, present)
        in_time = self._accept(deliveries, received, t + self.cfg.comm.fusion_deadline_s)
        if self.scheme is not None:
            in_time = self._shared_views(world, believed, self.channel.payload_deliveries(), shared)
        report = self.channel.frame_report()
        rows = self._report_rows(report, alive)
        comm = [self._comm_counters(report, i, alive, in_time, rows) for i in range(n)]
        return sent, received, comm, report, shared

    def _accept(self, deliveries: list[Delivery], received: list[list[ReceivedRefPts]], now: float) -> np.ndarray:
        """Receivers accept their packets at time ``now``; (A,) bytes of this frame's messages each got in time."""
        n = self.n
        inbox: list[list[bytes]] = [[] for _ in range(n)]
        got = [0] * n  # (Python ints, one array at the end)
        frame_ts = self._frame_ts
        for d in deliveries:
            inbox[d.dst].append(d.packet)
            if d.measured_at in frame_ts[d.src]:
                got[d.dst] += len(d.packet)
        in_time = np.array(got, np.int64)
        for j in range(n):
            rx = self.receivers[j]
            if not inbox[j] or rx is None:  # a send-only agent's radio got them; nobody decodes them
                continue
            # The receiver knows only what the packets say: the sender id comes from the header.
            received[j].extend(_received(msg) for msg in rx.accept_many(inbox[j], now=now))
        return in_time

    def _shared_views(
        self,
        world: WorldState,
        believed: list[Pose | None],
        deliveries: list[PayloadDelivery],
        shared: list[list[SharedView]],
    ) -> np.ndarray:
        """This frame's delivered payloads as each receiver's shared views; (A,) bytes each got in time."""
        assert self.scheme is not None
        in_time = np.zeros(self.n, np.int64)
        views = self._views
        for d in sorted(deliveries, key=lambda d: (d.dst, d.src)):
            s, j = d.src, d.dst
            if d.pid != self._pid[s] or views[s] is None or believed[s] is None:
                continue  # a late tile of an earlier frame: worth nothing now
            in_time[j] += d.delivered_bytes()
            if not self.receives[j]:
                continue  # a send-only agent runs no joint detection
            covered = self.scheme.covered(s, views[s], world, d.delivered_tiles())
            w = self.scheme.weight(s, j)
            shared[j].append(SharedView(s, self.detectors[s], views[s], covered, w, believed[s]))
        return in_time

    def _report_rows(self, report: ChannelReport, alive: np.ndarray) -> tuple[Any, ...]:
        """What :meth:`_comm_counters` reads of the frame, once per frame: the report's per-link matrices and
        per-agent vectors as (nested) lists (the link counts as ints, the AoI as floats), the payload bytes the
        live agents offered, and every agent's channel summary and delivery ratios by distance."""
        offered = self._offered
        return (
            *(
                _int_rows(m)
                for m in (
                    report.packets_delivered,
                    report.bytes_delivered,
                    report.dropped_loss,
                    report.dropped_expired,
                    report.dropped_out_of_range,
                )
            ),
            report.aoi.tolist() if report.aoi.dtype == np.float64 else [[float(v) for v in r] for r in report.aoi],
            report.channel_busy_ratio.tolist(),
            report.airtime_s.tolist(),
            offered.tolist(),
            int(offered[alive].sum()),
            report.agent_summaries(),
            report.pdrs_by_distance(),
        )

    def _comm_counters(
        self,
        report: ChannelReport,
        i: int,
        alive: np.ndarray,
        in_time: np.ndarray,
        rows: tuple[Any, ...] | None = None,
    ) -> dict[str, Any]:
        """Agent ``i``'s ``infos["comm"]``: its channel summary, rejections, and per link as the sender.

        Besides the channel summary: ``channel_busy_ratio`` (share of the frame it sensed the medium
        busy), ``airtime_s`` (its own transmissions), ``pdr_by_distance`` (its packets' delivery ratio
        per distance bin; bins without attempts omitted), and as a receiver ``payload_bytes_due`` (what
        the other live agents offered this frame), ``payload_bytes_in_time`` (what of it reached it by
        the fusion deadline) and ``payload_delivered_frac`` (their ratio; omitted when nothing was due).
        A send-only agent has every one of them (its radio's counts; ``rejected_total`` 0: it checks
        nothing); the receiver-side ``joint_*`` counts of the sized schemes are added by :meth:`_joint`
        only for the agents that run a joint detection.
        """
        names = self._names
        pd, bd, lo, ex, oor, aoi, busy, airtime, offered, offered_alive, summaries, pdrs = rows or self._report_rows(
            report, alive
        )
        c = summaries[i]  # (a fresh dict per agent and frame: agent_summary(i)'s entries)
        rx = self.receivers[i]
        c["rejected_total"] = 0 if rx is None else int(rx.rejected)  # send-only: it checks nothing
        pd, bd, lo, ex, oor, aoi = pd[i], bd[i], lo[i], ex[i], oor[i], aoi[i]
        # (the rows hold the ints and floats int() and float() of the array items were: see _report_rows)
        c["links"] = {
            name: {
                "packets_delivered": p,
                "bytes_delivered": b,
                "lost": lost,
                "expired": exp,
                "out_of_range": out,
                "aoi_s": age,
            }
            for j, (name, p, b, lost, exp, out, age) in enumerate(zip(names, pd, bd, lo, ex, oor, aoi, strict=True))
            if j != i
        }
        c["channel_busy_ratio"] = float(busy[i])
        c["airtime_s"] = float(airtime[i])
        c["pdr_by_distance"] = pdrs[i]
        due = int(offered_alive - (offered[i] if alive[i] else 0))
        c["payload_bytes_due"] = due
        c["payload_bytes_in_time"] = int(in_time[i])
        if due > 0:
            c["payload_delivered_frac"] = int(in_time[i]) / due
        return c


#: ``ndarray.max``'s reduction, without its Python-level wrapper (a ufunc method: no state).
_max_reduce = np.maximum.reduce


def _received(msg: RefPtsMessage) -> ReceivedRefPts:
    """``ReceivedRefPts(msg.sender_id, msg.sender_pose, msg.timestamp, msg.fields, msg.objects)``, built as
    :func:`~refpts_env.frozen.frozen_record` (a frozen dataclass without ``__post_init__``: the same instance)."""
    return frozen_record(
        ReceivedRefPts,
        sender=msg.sender_id,
        sender_pose=msg.sender_pose,
        measured_at=msg.timestamp,
        fields=msg.fields,
        objects=msg.objects,
    )


def _int_rows(m: np.ndarray) -> list[list[int]]:
    """``[[int(v) for v in row] for row in m]``: for an integer matrix its ``tolist`` (the same ints, cheaper)."""
    return m.tolist() if m.dtype.kind in "iu" else [[int(v) for v in r] for r in m]


__all__ = ["FramePipeline", "sharing_policy"]
