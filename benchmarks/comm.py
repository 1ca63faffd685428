"""Communication-path speed (issue 3): codec, channel, detectors on a real SUMO world, env with them on.

Prints (nothing is asserted; every ratio's baseline is measured in the same run):

1. Encode and decode of a 900-object message per layout and sharing level (target < 100 us each
   way), whole message (all its packets) and through :class:`~refpts_env.comm.receiver.Receiver`.
2. Channel cost per link and frame (send + deliver + report over ``A * (A - 1)`` links).
3. Detector time per agent-frame on WorldStates read from the SUMO backend on ``highway``
   (~100 vehicles; target < 0.2 ms), beside the synthetic world of ``benchmarks/perception.py``.
4. Env frames/s re-measured with detectors and channel on: ``pipeline="full"`` with fusion
   ``none`` and the default fusion, against ``pipeline="ground_truth"`` and the bare backend.

Run: ``python benchmarks/comm.py [--quick]``
"""

from __future__ import annotations

import argparse
import time

import channel as channel_bench  # benchmarks/channel.py
import numpy as np
from codec import decode_message, make_objects, median_time  # benchmarks/codec.py (same folder)
from env_step import HEADER, _row, compare, scenario  # benchmarks/env_step.py
from perception import synthetic_highway  # benchmarks/perception.py

from refpts_env.backends.base import AgentControl
from refpts_env.backends.sumo import SumoBackend
from refpts_env.comm.channel import ChannelConfig
from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.loss import LossConfig
from refpts_env.comm.message import LEVELS, RefPtsMessage
from refpts_env.comm.policy import PolicyConfig
from refpts_env.comm.receiver import Receiver
from refpts_env.perception import PROFILES, Detector
from refpts_env.rng import SeedStreams
from refpts_env.types import Pose, WorldState


# ---------------------------------------------------------------------- 1. codec
def codec_table(n: int, repeat: int) -> None:
    """Encode / decode microseconds of one ``n``-object message per layout and level."""
    objs = make_objects(np.random.default_rng(0), n, 0)
    print(f"1. codec: one {n}-object message, median us of {repeat} runs (target < 100 us each way)")
    print(f"{'layout':8} {'level':14} {'bytes':>7} {'pkts':>4} {'encode':>8} {'decode':>8} {'rx.accept_many':>14}")
    for layout in ("paper", "compact"):
        codec = Codec(CodecConfig(layout=layout))
        for level in ("pos", "pos_vel", "pos_size", "pos_vel_size"):
            msg = RefPtsMessage(1, 0, 10.0, Pose(100.0, -50.0, 0.3), LEVELS[level], objs)
            packets = codec.encode(msg)
            t_enc = median_time(lambda c=codec, m=msg: c.encode(m), repeat)
            t_dec = median_time(lambda c=codec, p=packets: decode_message(c, p), repeat)
            t_rx = median_time(lambda c=codec, p=packets: Receiver(c).accept_many(p), repeat)
            print(
                f"{layout:8} {level:14} {sum(map(len, packets)):7d} {len(packets):4d} {1e6 * t_enc:8.1f} "
                f"{1e6 * t_dec:8.1f} {1e6 * t_rx:14.1f}"
            )


# ---------------------------------------------------------------------- 2. channel
def channel_table(frames: int) -> None:
    """Channel time per link per frame for a few agent counts and loss models."""
    print(f"\n2. channel: send + deliver + frame_report, {frames} frames, 60 objects per agent (compact pos_vel_size)")
    print(f"{'case':28} {'agents':>6} {'links':>5} {'ms/frame':>9} {'us/link':>8} {'pkts/s sim':>11} {'deliv':>6}")
    cases = {
        "ideal 6 Mb/s": ChannelConfig(),
        "Gilbert-Elliott bursts": ChannelConfig(loss=LossConfig(model="gilbert_elliott")),
        "distance + GE, 0.3 Mb/s": ChannelConfig(capacity_bps=3e5, loss=LossConfig(model="distance", bursty=True)),
    }
    for name, ch in cases.items():
        for a in (4, 8, 16):
            r = channel_bench.run(ch, PolicyConfig(), agents=a, frames=frames, objects=60)
            links = a * (a - 1)
            ms = r["channel_ms_per_frame"]
            print(
                f"{name:28} {a:6d} {links:5d} {ms:9.3f} {1e3 * ms / links:8.2f} "
                f"{r['packets_per_s_simulated']:11.0f} {r['delivery_ratio']:6.3f}"
            )


# ---------------------------------------------------------------------- 3. detectors
def sumo_worlds(frames: int, seed: int = 0) -> list[WorldState]:
    """WorldStates of the SUMO ``highway`` scenario, one per 5 Hz frame, agents idle."""
    cfg = scenario("sumo", "full")
    agents = tuple(a.for_backend("sumo") for a in cfg.agents)
    backend = SumoBackend(cfg.backend.sumo, agents, cfg.sim_dt)
    try:
        worlds = [backend.reset(SeedStreams(seed).int_seed("traffic"))]
        idle = AgentControl.idle(len(agents))
        while len(worlds) < frames:
            worlds.append(backend.step(idle, cfg.steps_per_frame))
        return worlds
    finally:
        backend.close()


def detector_ms(profile: str, worlds: list[WorldState], repeats: int = 5) -> tuple[float, float]:
    """(best-of-``repeats`` mean ms per agent-frame, mean detections) of ``profile`` over ``worlds``."""
    det = Detector(PROFILES[profile])
    calls = [(w, a) for w in worlds for a in range(w.agent_rows.shape[0]) if w.agent_rows[a] >= 0]
    best = np.inf
    n_out = 0
    for _ in range(repeats):
        rng = np.random.default_rng(0)
        t0 = time.perf_counter()
        for w, a in calls:
            det.detect(w, a, rng)
        best = min(best, (time.perf_counter() - t0) / len(calls))
    rng = np.random.default_rng(0)
    n_out = int(np.mean([len(det.detect(w, a, rng)) for w, a in calls]))
    return 1e3 * best, n_out


def detector_table(frames: int) -> None:
    """Detector ms per agent-frame on real SUMO worlds and on the synthetic highway."""
    worlds = sumo_worlds(frames)
    synth = [synthetic_highway()] * frames
    nveh = np.mean([len(w) for w in worlds])
    print(f"\n3. detectors: ms per agent-frame (best of 5), target < 0.2 ms; SUMO highway {nveh:.0f} vehicles, ")
    print(f"   {frames} frames x 4 agents; synthetic = benchmarks/perception.py's 100-vehicle world")
    print(f"{'profile':14} {'sumo ms':>8} {'dets':>5} {'synth ms':>9} {'dets':>5}")
    for name in ("lidar_long", "lidar_short", "camera_mono", "radar", "perfect", "gt"):
        t, n = detector_ms(name, worlds)
        ts, ns = detector_ms(name, synth)
        print(f"{name:14} {t:8.3f} {n:5d} {ts:9.3f} {ns:5d}")


# ---------------------------------------------------------------------- 4. env with comm on
def env_table(frames: int, repeats: int, seed: int) -> None:
    """Env frames/s with detectors and channel on (fusion none / default) against GT and the bare backend."""
    print(f"\n4. env frames/s with detectors + channel on, SUMO highway, 4 agents, best of {repeats}")
    print(HEADER + "  vs GT")
    gt_fps = None
    for label, pipe, extra in (
        ("ground_truth", "ground_truth", {}),
        ("full, fusion none", "full", {"fusion": "none"}),
        ("full, fusion refpts_vs (default)", "full", {}),
        ("full, fusion none, comm off", "full", {"fusion": "none", "comm__enabled": False}),
    ):
        run, bare, ratio = compare(scenario("sumo", pipe, **extra), frames, seed, repeats, "idle")
        gt_fps = gt_fps or run.fps
        print(_row(label, run, bare, ratio) + f"  {gt_fps / run.fps:5.2f}x")


def main() -> None:
    """Print the four tables."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    q = args.quick
    codec_table(900, 50 if q else 300)
    channel_table(30 if q else 100)
    detector_table(20 if q else 60)
    env_table(60 if q else 150, 1 if q else 3, args.seed)


if __name__ == "__main__":
    main()
