"""Table 4 in simulation: each sharing scheme's payload per frame and bandwidth at 5 Hz, on a real channel.

The paper's Table 4 (M3CAD 40,000 KB, UniV2X 939 KB, RefPtsFusion 10.5 / 17.6 / 21.1 / 28.2 KB per frame)
is float32 arithmetic for 900 objects or a whole feature map. For every fusion method this study gives

* the **maximum payload per frame** from the same arithmetic (the codec's ``paper`` layout for the
  reference-point and query rows: 900 objects; the whole map; the sensor's whole sweep),
* the **measured mean payload per frame** each sender offered to the channel in seeded SUMO episodes
  (its real detections: codec packets with their 36 B headers; fragments with their 4 B tile headers;
  the channel's 44 B per-packet overhead is in the on-air column), and KB/s at 5 Hz,
* on a **loaded channel** (6 Mbit/s, penetration 0.3 of background V2X stations sending CAMs, 3GPP TR
  37.885 propagation, Sepulcre et al.'s contention), the share of the payload that reached the other
  agents before the fusion deadline and the channel busy ratio they measured.

Every vehicle is driven by the oracle (the planner on ground truth), as in the tracking study.

Usage::

    python experiments/table4_bandwidth.py --out experiments/results/table4
    python experiments/table4_bandwidth.py --episodes 1 --seconds 4 --scenarios highway --methods refpts bev_features
"""

from __future__ import annotations

import argparse
import csv
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.schemes import max_payload_bytes
from refpts_env.env import RefPtsParallelEnv
from refpts_env.fusion.config import METHODS
from refpts_env.rollout import act, make_drivers
from refpts_env.scenario import load_scenario

KB = 1024
#: The paper's Table 4 (KB per frame), where it has a row for the scheme.
PAPER_KB = {
    "bev_features": 40_000.0,
    "queries": 939.0,
    "refpts": 10.5,
    "refpts_v": 17.6,
    "refpts_s": 21.1,
    "refpts_vs": 28.2,
}
#: The loaded channel of the study (the scenario's own propagation environment is kept).
LOADED = {
    "capacity_bps": 6e6,
    "penetration": 0.3,
    "background": {"model": "cam"},
    "propagation": {"model": "3gpp"},
    "contention": {"model": "sepulcre"},
}


def run_one(job: tuple[str, str, str, int, float]) -> dict[str, Any]:
    """One episode; per-frame means over the live agents of what they offered and received."""
    scenario, method, channel, seed, seconds = job
    ch = {"capacity_bps": math.inf} if channel == "unconstrained" else LOADED
    env = RefPtsParallelEnv(scenario, fusion=method, duration_s=seconds, codec={"layout": "paper"}, channel=ch)
    offered, on_air, frac, cbr = [], [], [], []
    try:
        obs, _ = env.reset(seed=seed)
        drivers = make_drivers(env, "oracle")
        while env.agents:
            obs, _, _, _, infos = env.step(act(env, obs, drivers, {}))
            for c in (i.get("comm", {}) for i in infos.values()):
                if not c:
                    continue
                offered.append(c["bytes_offered"])
                on_air.append(c["bytes_sent"])
                cbr.append(c["channel_busy_ratio"])
                if "payload_delivered_frac" in c:
                    frac.append(c["payload_delivered_frac"])
    finally:
        env.close()
    return {
        "scenario": scenario,
        "fusion": method,
        "channel": channel,
        "seed": seed,
        "offered_B_per_frame": float(np.mean(offered)) if offered else 0.0,
        "on_air_B_per_frame": float(np.mean(on_air)) if on_air else 0.0,
        "delivered_frac": float(np.mean(frac)) if frac else math.nan,
        "channel_busy_ratio": float(np.mean(cbr)) if cbr else 0.0,
    }


def arithmetic(scenario: str, method: str) -> float:
    """The largest payload per frame among the scenario's agents, bytes (the Table 4 arithmetic)."""
    cfg = load_scenario(scenario, fusion=method)
    codec = Codec(CodecConfig(layout="paper"))
    return float(max(max_payload_bytes(cfg.fusion, codec, a.detector) for a in cfg.agents))


def summarize(rows: list[dict[str, Any]], scenarios: list[str], methods: list[str], hz: float) -> list[dict[str, Any]]:
    out = []
    for sc in scenarios:
        for m in methods:
            free = [r for r in rows if r["scenario"] == sc and r["fusion"] == m and r["channel"] == "unconstrained"]
            busy = [r for r in rows if r["scenario"] == sc and r["fusion"] == m and r["channel"] == "loaded"]
            mx = arithmetic(sc, m)
            mean = float(np.mean([r["offered_B_per_frame"] for r in free])) if free else math.nan
            air = float(np.mean([r["on_air_B_per_frame"] for r in free])) if free else math.nan
            fr = [r["delivered_frac"] for r in busy if math.isfinite(r["delivered_frac"])]
            out.append(
                {
                    "scenario": sc,
                    "fusion": m,
                    "paper_KB_per_frame": PAPER_KB.get(m, math.nan),
                    "max_KB_per_frame": mx / KB,
                    "max_KB_per_s": mx / KB * hz,
                    "mean_KB_per_frame": mean / KB,
                    "mean_KB_per_s": mean / KB * hz,
                    "on_air_KB_per_frame": air / KB,
                    "loaded_delivered_frac": float(np.mean(fr)) if fr else math.nan,
                    "loaded_cbr": float(np.mean([r["channel_busy_ratio"] for r in busy])) if busy else math.nan,
                }
            )
    return out


def markdown(summary: list[dict[str, Any]]) -> str:
    head = (
        "| scenario | fusion | paper KB/frame | max KB/frame | max KB/s | mean KB/frame | mean KB/s | "
        "on air KB/frame | in time @6 Mb/s, pen. 0.3 | CBR |"
    )
    lines = [head, "|" + "---|" * 10]

    def f(v: float, fmt: str) -> str:
        return "–" if not math.isfinite(v) else f"{v:{fmt}}"

    for s in summary:
        lines.append(
            f"| {s['scenario']} | {s['fusion']} | {f(s['paper_KB_per_frame'], ',.1f')} | "
            f"{f(s['max_KB_per_frame'], ',.3f')} | {f(s['max_KB_per_s'], ',.1f')} | "
            f"{f(s['mean_KB_per_frame'], ',.3f')} | "
            f"{f(s['mean_KB_per_s'], ',.2f')} | {f(s['on_air_KB_per_frame'], ',.3f')} | "
            f"{f(s['loaded_delivered_frac'], '.4f')} | {f(s['loaded_cbr'], '.3f')} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=["highway", "intersection"])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=10.0, help="episode length")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("out/table4"))
    args = ap.parse_args()
    jobs = [
        (sc, m, ch, args.seed + e, args.seconds)
        for sc in args.scenarios
        for m in args.methods
        for ch in ("unconstrained", "loaded")
        for e in range(args.episodes)
    ]
    t0 = time.perf_counter()
    workers = max(1, min(args.workers, 2))
    if workers == 1:
        rows = [run_one(j) for j in jobs]
    else:
        with mp.get_context("spawn").Pool(workers, maxtasksperchild=10) as pool:
            rows = pool.map(run_one, jobs, chunksize=1)
    wall = time.perf_counter() - t0
    hz = load_scenario(args.scenarios[0]).frame_hz
    summary = summarize(rows, args.scenarios, args.methods, hz)
    md = markdown(summary)
    print(md)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, data in (("episodes.csv", rows), ("table4.csv", summary)):
        with open(args.out / name, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(data[0]))
            w.writeheader()
            w.writerows(data)
    (args.out / "table4.md").write_text(
        "# Table 4 in simulation\n\n"
        f"{args.episodes} episodes of {args.seconds:g} s per scenario, scheme and channel (seeds {args.seed}.."
        f"{args.seed + args.episodes - 1}; the oracle drives every vehicle; codec layout `paper`). KB = 1,024 B.\n"
        "`max`: the paper's arithmetic (900 objects / the whole map / the whole sweep); `mean`: what each sender "
        "offered the channel per frame (codec packets with their 36 B headers, fragments with their 4 B tile "
        "headers), unconstrained channel; `on air`: with the 44 B GeoNetworking/BTP overhead per packet. "
        "`in time`: share of the other agents' payload that reached an agent by the fusion deadline on the loaded "
        "channel (6 Mbit/s, penetration 0.3, CAMs, 3GPP TR 37.885, Sepulcre et al. contention); `CBR`: the "
        "channel busy ratio the agents measured there.\n\n" + md + "\n"
    )
    (args.out / "command.txt").write_text(
        " ".join(["python", "experiments/table4_bandwidth.py", *sys.argv[1:]]) + f"\n# wall time {wall:.0f} s\n"
    )
    print(f"\nwrote {args.out}/table4.md, table4.csv, episodes.csv ({wall:.0f} s)")


if __name__ == "__main__":
    main()
