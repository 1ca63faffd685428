"""What the loaded channel and the sized payloads cost per frame, against the rest of the frame.

Run: ``python benchmarks/schemes.py [--frames 60] [--repeats 3]``. SUMO ``highway`` (4 agents, ~100
vehicles), idle actions. Per configuration: milliseconds per frame spent in the channel (every public
channel call the pipeline makes: ``set_scene``, ``send``, ``send_payload``, ``deliver``,
``payload_deliveries``, ``frame_report``, ``recent_delivery_ratio``), the rest of ``env.step``, and their
ratio (the target: channel under a tenth of the rest; each row says whether it is met). Best of
``--repeats`` per configuration; the ratio is the median of the runs' ratios.

Configurations: reference points (``refpts_vs``) on the default channel; the same with every background
vehicle a V2X station (penetration 1.0: ~100 stations sending CAMs) and the full radio (3GPP propagation,
Sepulcre contention); a 40,000 KB BEV map per sender (``bev_features``) on the default 6 Mbit/s channel, on
the loaded one and at unlimited capacity (every fragment delivered).
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from refpts_env.env import RefPtsParallelEnv

CHANNEL_CALLS = (
    "set_scene",
    "send",
    "send_payload",
    "deliver",
    "payload_deliveries",
    "frame_report",
    "recent_delivery_ratio",
)
RADIO = {
    "penetration": 1.0,
    "background": {"model": "cam"},
    "propagation": {"model": "3gpp"},
    "contention": {"model": "sepulcre"},
}
TARGET_RATIO = 0.1  # the channel's cost must stay under a tenth of the rest of the frame (issue 10)
CASES: dict[str, dict[str, Any]] = {
    "refpts_vs, default channel": {"fusion": "refpts_vs"},
    "refpts_vs, 100 stations + radio": {"fusion": "refpts_vs", "channel": RADIO},
    "bev 40,000 KB, 6 Mb/s": {"fusion": "bev_features"},
    "bev 40,000 KB, 6 Mb/s + radio": {"fusion": "bev_features", "channel": RADIO},
    "bev 40,000 KB, unlimited": {"fusion": "bev_features", "channel": {"capacity_bps": math.inf}},
}


def measure(kw: dict[str, Any], frames: int) -> tuple[float, float, int]:
    """(channel ms/frame, rest ms/frame, background stations) of one run."""
    env = RefPtsParallelEnv("highway", duration_s=3600.0, **kw)
    spent = [0.0]
    try:
        env.reset(seed=0)
        ch = env.pipeline.channel
        for name in CHANNEL_CALLS:
            fn = getattr(ch, name)

            def timed(*a: Any, _fn: Any = fn, **k: Any) -> Any:
                t0 = time.perf_counter()
                try:
                    return _fn(*a, **k)
                finally:
                    spent[0] += time.perf_counter() - t0

            setattr(ch, name, timed)
        for _ in range(3):  # warm up (queues fill, tables build)
            env.step(dict.fromkeys(env.agents, 0))
        spent[0] = 0.0
        t0 = time.perf_counter()
        for _ in range(frames):
            env.step(dict.fromkeys(env.agents, 0))
        total = time.perf_counter() - t0
        radio = ch._radio
        n_st = radio.flows.n_stations if radio is not None else 0
    finally:
        env.close()
    return 1e3 * spent[0] / frames, 1e3 * (total - spent[0]) / frames, n_st


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    print(f"SUMO highway, {a.frames} frames, best of {a.repeats}")
    print(f"{'':34s}{'channel ms':>11s}{'rest ms':>9s}{'ratio':>8s}{'stations':>10s}  target (< {TARGET_RATIO})")
    for name, kw in CASES.items():
        runs = [measure(kw, a.frames) for _ in range(a.repeats)]
        ch_ms = min(r[0] for r in runs)
        rest = min(r[1] for r in runs)
        ratio = float(np.median([r[0] / r[1] for r in runs]))
        verdict = "target met" if ratio < TARGET_RATIO else "target not met"
        print(f"{name:34s}{ch_ms:11.2f}{rest:9.2f}{ratio:8.3f}{runs[0][2]:10d}  {verdict}")


if __name__ == "__main__":
    main()
