"""Planner benchmark: any set of policies on identical seeded traffic, every metric side by side.

Each policy drives the scenario's evaluated ego(s) on the same seeds; the senders keep the rule
planner. Prints a Markdown table (mean ± s.e. per metric; [paired difference ± 95 % CI] against
the first policy) and writes every episode's row and the summary as CSV.

    python experiments/planner_benchmark.py --scenario occluded_stop --fusion refpts_v \\
        --policies planner,oracle,refpts_env.benchmarking:keep_speed --episodes 10 --out out/benchmark

A policy is a registered name (``planner``, ``oracle``) or ``package.module:factory`` with
``factory(cfg, agent) -> policy`` (see :mod:`refpts_env.benchmarking`).
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

from refpts_env.benchmarking import benchmark, markdown_table, resolve_policy, summarize

#: The metrics the printed table shows by default (the CSV has them all); a name with no column of
#: its own matches the columns it begins (``min_ttc`` -> ``min_ttc_s``: the recorders add units).
DEFAULT_METRICS = (
    "return",
    "collisions",
    "min_ttc",
    "hard_brakes",
    "progress_m",
    "route_done",
    "plan_l2_oracle_3s",
    "track_amota",
    "comm_bytes_per_frame_tx",
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="occluded_stop")
    p.add_argument("--backend", default=None, help="sumo or highway_env (default: the scenario's)")
    p.add_argument("--fusion", default=None, help="fusion method (default: the scenario's)")
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--policies", default="planner,oracle,refpts_env.benchmarking:keep_speed")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-planning", action="store_true", help="skip the planning metrics (faster)")
    p.add_argument("--metrics", default=",".join(DEFAULT_METRICS), help="rows of the printed table ('all': every one)")
    p.add_argument("--out", type=Path, default=None, help="folder for rows.csv, summary.csv and table.md")
    args = p.parse_args()
    overrides = {
        k: v for k, v in (("backend", args.backend), ("fusion", args.fusion), ("duration_s", args.duration_s)) if v
    }
    specs = [s.strip() for s in args.policies.split(",") if s.strip()]
    policies = {s.rpartition(":")[2] if ":" in s else s: resolve_policy(s) for s in specs}
    t0 = time.perf_counter()
    result = benchmark(
        args.scenario, policies, args.episodes, args.seed, evaluate_planning=not args.no_planning, **overrides
    )
    summary = summarize(result)
    present = list(dict.fromkeys(s["metric"] for s in summary))
    wanted = args.metrics.split(",")
    metrics = None
    if args.metrics != "all":
        metrics = [m for w in wanted for m in ([w] if w in present else [p for p in present if p.startswith(w + "_")])]
    table = markdown_table(summary, metrics)
    print(
        f"{args.scenario}, {args.episodes} episodes from seed {args.seed}, "
        f"{', '.join(f'{k}={v}' for k, v in overrides.items()) or 'scenario defaults'} "
        f"({time.perf_counter() - t0:.0f} s)\n"
    )
    print(table)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        keys = list(dict.fromkeys(k for r in result.rows for k in r))
        with (args.out / "rows.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, keys)
            w.writeheader()
            w.writerows(result.rows)
        with (args.out / "summary.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, list(summary[0]))
            w.writeheader()
            w.writerows(summary)
        (args.out / "table.md").write_text(table)
        print(f"rows, summary and table in {args.out}")


if __name__ == "__main__":
    main()
