"""Heterogeneous senders: the paper's Table 2 in simulation.

The ego keeps its real sensor; every sender's detector is replaced by a ground-truth sender with
a controlled false-negative rate (each visible object dropped with probability 10-60 %) or
false-positive rate (10-50 % extra plausible boxes per visible object), as in the paper's
Section 4.3; rows "RefPtsFusion + GT" (perfect-recall ground-truth senders) and "RefPtsFusion"
with the scenario's real sender sensors, and "ego only", bound the table. Fusion is ``refpts``
(positions only, as in the paper's table) unless ``--fusion`` says otherwise.

Usage::

    python experiments/heterogeneous_senders.py                    # 10 episodes, occluded_stop + intersection
    python experiments/heterogeneous_senders.py --episodes 2 --scenarios intersection
"""

from __future__ import annotations

import argparse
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

#: (row label, sender detector profile or None for the scenario's own sensors, fusion or None for --fusion).
SENDERS: tuple[tuple[str, str | None, str | None], ...] = (
    ("ego only", None, "none"),
    ("RefPtsFusion + GT", "gt", None),
    ("FN 10%", "gt_fn10", None),
    ("FN 20%", "gt_fn20", None),
    ("FN 40%", "gt_fn40", None),
    ("FN 60%", "gt_fn60", None),
    ("FP 10%", "gt_fp10", None),
    ("FP 30%", "gt_fp30", None),
    ("FP 50%", "gt_fp50", None),
    ("RefPtsFusion (real sensors)", None, None),
)

COLUMNS = (
    *TRACK_COLUMNS,
    ("det_precision", "Det P", ".3f"),
    ("det_recall", "Det R", ".3f"),
    ("fusion_n_added_per_frame", "added/frame", ".2f"),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    add_list_argument(ap, "--scenarios", ["occluded_stop", "intersection"], help="scenarios")
    ap.add_argument("--fusion", default="refpts", choices=[m for m in METHODS if m != "none"])
    ap.add_argument("--duration", type=float, default=None, help="episode length override, seconds")
    add_driver_argument(ap)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("out"))
    args = parse_study_args(ap)

    extra = {} if args.duration is None else {"duration_s": args.duration}
    jobs = [
        Job(
            (sc, label),
            scenario_with_senders(sc, det, fusion=fus or args.fusion, **extra),
            args.seed + ep,
            driver=args.driver,
        )
        for sc in args.scenarios
        for label, det, fus in SENDERS
        for ep in range(args.episodes)
    ]
    t0 = time.perf_counter()
    print(f"heterogeneous senders: {len(jobs)} episodes on {min(args.workers, 2)} workers")
    rows = run_jobs(jobs, args.workers)
    print(f"done in {time.perf_counter() - t0:.0f} s\n")
    print(
        f"Ego tracking with ground-truth senders of controlled FN/FP rates, fusion {args.fusion} "
        f"(mean ± s.e. over {args.episodes} episodes)\n"
    )
    print(table(rows, ("scenario", "senders"), COLUMNS))
    png = bar_plot(
        rows,
        [("track_amota", "AMOTA"), ("track_recall", "Recall")],
        args.out / "heterogeneous_senders.png",
        "Sender quality (Table 2)",
    )
    print(f"\nplot: {png}" if png else "\n(matplotlib not installed: no plot)")


if __name__ == "__main__":
    main()
