"""Tracking study: does cooperation help, and what does each reference-point field buy?

The paper's Table 1 in closed-loop simulation. For each scenario (SUMO) and each fusion variant
(``none``: ego only; ``late``: box-level late fusion with NMS; ``refpts``: positions;
``refpts_v``: + velocity; ``refpts_s``: + size; ``refpts_vs``: + both) run seeded episodes with
every vehicle driven by the oracle (the rule planner on ground truth: identical trajectories for
every variant, so perception is compared on the same scenes; ``--driver planner`` closes the loop
on each agent's own tracks instead), and report the ego's nuScenes
tracking metrics (AMOTA, AMOTP, Recall, IDS), the fused detections' precision/recall (before
tracking), the bytes per frame received at the ego and sent by it, and the honest senders' points
rejected by the plausibility checks.

Usage::

    python experiments/tracking_study.py                       # 10 episodes x 3 scenarios x 6 variants
    python experiments/tracking_study.py --episodes 2 --scenarios occluded_stop --variants none refpts
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

from common import (
    TRACK_COLUMNS,
    Job,
    add_driver_argument,
    add_list_argument,
    bar_plot,
    parse_study_args,
    run_jobs,
    scenario_with_senders,
    table,
)

from refpts_env.fusion.config import METHODS

#: The reference-point study's variants (the other schemes: experiments/schemes_tracking.py).
VARIANTS = ("none", "late", "refpts", "refpts_v", "refpts_s", "refpts_vs")

COLUMNS = (
    *TRACK_COLUMNS,
    ("det_precision", "Det P", ".3f"),
    ("det_recall", "Det R", ".3f"),
    ("comm_bytes_per_frame_rx", "rx B/frame", ".0f"),
    ("comm_bytes_per_frame_tx", "tx B/frame", ".0f"),
    ("fusion_n_added_per_frame", "added/frame", ".2f"),
    ("fusion_n_rejected_motion_per_frame", "rej. motion/frame", ".2f"),
    ("progress_m", "progress m", ".0f"),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10, help="seeded episodes per scenario and variant")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    add_list_argument(ap, "--scenarios", ["occluded_stop", "intersection", "highway"], help="scenarios")
    add_list_argument(ap, "--variants", list(VARIANTS), choices=METHODS, help="fusion methods")
    ap.add_argument("--duration", type=float, default=None, help="episode length override, seconds")
    add_driver_argument(ap)
    ap.add_argument("--workers", type=int, default=2, help="worker processes (at most 2)")
    ap.add_argument("--out", type=Path, default=Path("out"), help="output directory for the plot")
    args = parse_study_args(ap)

    extra = {} if args.duration is None else {"duration_s": args.duration}
    jobs = [
        Job((sc, v), scenario_with_senders(sc, fusion=v, **extra), args.seed + ep, driver=args.driver)
        for sc in args.scenarios
        for v in args.variants
        for ep in range(args.episodes)
    ]
    t0 = time.perf_counter()
    print(f"tracking study: {len(jobs)} episodes on {min(args.workers, 2)} workers")
    rows = run_jobs(jobs, args.workers)
    print(f"done in {time.perf_counter() - t0:.0f} s\n")
    print(
        f"Ego tracking per scenario and fusion variant (mean ± s.e. over {args.episodes} episodes, seeds "
        f"{args.seed}..{args.seed + args.episodes - 1}; {args.driver} drives every vehicle)\n"
    )
    print(table(rows, ("scenario", "fusion"), COLUMNS))
    png = bar_plot(
        rows,
        [("track_amota", "AMOTA"), ("track_recall", "Recall"), ("comm_bytes_per_frame_rx", "rx bytes / frame")],
        args.out / "tracking_study.png",
        "Tracking vs fusion variant",
    )
    print(f"\nplot: {png}" if png else "\n(matplotlib not installed: no plot)")
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "tracking_study.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows({**r, "group": "/".join(r["group"])} for r in rows)
    print(f"rows: {args.out / 'tracking_study.csv'}")


if __name__ == "__main__":
    main()
