"""Channel and sharing-policy benchmark: simulation speed and what the channel does to the traffic.

Run: ``python benchmarks/channel.py [--agents 8] [--frames 100] [--objects 60]``. Every agent detects
``--objects`` objects per 5 Hz frame, an adaptive (or fixed) policy picks what to share, the codec encodes it
and the channel carries it (pipeline's same-frame pattern). Prints, per configuration: wall time per frame of
the channel (send + deliver + report) and of policy selection, packets per second simulated, bytes offered/on
air per frame, delivery ratio, drops by cause and mean age of information. :func:`run` is importable (e.g. by
``benchmarks/comm.py``) and returns the figures as a dict.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from refpts_env.comm.channel import Channel, ChannelConfig
from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.loss import LossConfig
from refpts_env.comm.message import RefPtsMessage
from refpts_env.comm.policy import PolicyConfig, SharingPolicy
from refpts_env.rng import SeedStreams
from refpts_env.types import ObjectSet, Pose

#: How long after sending a frame the receivers fuse (the pipeline's default ``comm.fusion_deadline_s``).
FUSION_DEADLINE_S = 0.05


def _objects(rng: np.random.Generator, n: int) -> ObjectSet:
    return ObjectSet(
        pos=np.c_[rng.uniform(-80, 80, (n, 2)), np.zeros(n)],
        vel=rng.uniform(-30, 30, (n, 2)),
        size=np.tile([4.5, 1.8, 1.5], (n, 1)),
        yaw=rng.uniform(-3, 3, n),
        score=rng.uniform(0, 1, n),
        cls=np.zeros(n, np.int16),
    )


def run(
    channel: ChannelConfig, policy: PolicyConfig, agents: int = 8, frames: int = 100, objects: int = 60, seed: int = 0
) -> dict[str, float]:
    """Simulate ``frames`` frames; return timings (seconds per frame) and traffic figures."""
    streams = SeedStreams(seed)
    codec = Codec(CodecConfig())
    pol = SharingPolicy(policy, codec)
    ch = Channel(channel, agents, streams.generator("channel"))
    rng = streams.generator("bench")
    pos = rng.uniform(0, 150, (agents, 2))
    present = np.ones(agents, bool)
    dt = 0.2
    t_chan = t_pol = 0.0
    tot = {"bytes_offered": 0, "bytes_sent": 0, "packets_sent": 0, "packets_delivered": 0}
    drops = dict.fromkeys(("dropped_loss", "dropped_queue", "dropped_expired", "dropped_out_of_range"), 0)
    ratios, aois = [], []
    for k in range(frames):
        t = k * dt
        dets = [_objects(rng, objects) for _ in range(agents)]
        for s in range(agents):
            t0 = time.perf_counter()
            budget = pol.estimate_budget(channel, agents, dt, ch.recent_delivery_ratio(s))
            sel = pol.select(dets[s], budget)
            t1 = time.perf_counter()
            pk = [p for f, o in sel for p in codec.encode(RefPtsMessage(s, k, t, Pose(0, 0, 0), f, o))]
            t2 = time.perf_counter()
            ch.send(t, s, pk, measured_at=t)
            t_pol += t1 - t0
            t_chan += time.perf_counter() - t2
        t0 = time.perf_counter()
        ch.deliver(t + FUSION_DEADLINE_S, pos, present)
        rep = ch.frame_report()
        t_chan += time.perf_counter() - t0
        d = rep.as_dict()
        for key in tot:
            tot[key] += d[key]
        for key in drops:
            drops[key] += d[key]
        if not np.isnan(d["delivery_ratio"]):
            ratios.append(d["delivery_ratio"])
        aois.append(d["aoi_mean_s"])
        pos = pos + rng.normal(0, 1.0, pos.shape)
    sim_s = frames * dt
    return {
        "channel_ms_per_frame": 1e3 * t_chan / frames,
        "policy_ms_per_frame": 1e3 * t_pol / frames,
        "packets_per_s_simulated": tot["packets_sent"] / max(t_chan, 1e-12),
        "realtime_factor": sim_s / max(t_chan + t_pol, 1e-12),
        "bytes_offered_per_frame": tot["bytes_offered"] / frames,
        "bytes_on_air_per_frame": tot["bytes_sent"] / frames,
        "airtime_utilisation": tot["bytes_sent"] * 8 / (channel.capacity_bps * sim_s),
        "delivery_ratio": float(np.mean(ratios)) if ratios else float("nan"),
        "aoi_mean_s": float(np.mean(aois[1:])) if len(aois) > 1 else float("nan"),
        **{k: v / frames for k, v in drops.items()},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=8)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--objects", type=int, default=60)
    a = ap.parse_args()
    cases = {
        "ideal 6 Mb/s, fixed": (ChannelConfig(), PolicyConfig()),
        "GE bursts, fixed": (ChannelConfig(loss=LossConfig(model="gilbert_elliott")), PolicyConfig()),
        "urban distance+GE, fixed": (ChannelConfig(loss=LossConfig(model="distance", bursty=True)), PolicyConfig()),
        "0.3 Mb/s, fixed": (ChannelConfig(capacity_bps=3e5), PolicyConfig()),
        "0.3 Mb/s, adaptive": (ChannelConfig(capacity_bps=3e5), PolicyConfig(kind="adaptive")),
    }
    print(f"{a.agents} agents, {a.objects} objects each, {a.frames} frames at 5 Hz")
    rows = {name: run(c, p, a.agents, a.frames, a.objects) for name, (c, p) in cases.items()}
    keys = list(next(iter(rows.values())))
    print(f"{'':28s}" + "".join(f"{k[:14]:>15s}" for k in keys))
    for name, r in rows.items():
        print(f"{name:28s}" + "".join(f"{r[k]:15.4g}" for k in keys))
    base = rows["ideal 6 Mb/s, fixed"]["channel_ms_per_frame"]
    for name, r in rows.items():
        print(f"channel time vs ideal: {name:28s} x{r['channel_ms_per_frame'] / base:.2f}")


if __name__ == "__main__":
    main()
