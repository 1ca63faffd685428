"""Tracking with every sharing scheme, on an unconstrained channel and on a loaded one.

The paper's Table 1 compares feature-level (M3CAD 0.812 AMOTA), query-level (UniV2X 0.697) and
reference-point fusion (0.671) with unlimited communication. This study runs every scheme on
``intersection`` (SUMO; the oracle drives every vehicle, so every scheme sees the same scenes) twice:

* **unconstrained**: infinite capacity, no loss, no background traffic: what each scheme's perception
  model can do when everything arrives;
* **unconstrained, shared model**: the same with ``fusion.joint.domain_gap = 0``: the feature-level
  schemes as if every agent ran the same network (M3CAD's setting); the other schemes do not change;
* **unconstrained, shared model, 61 m map**: the same with a BEV map of 240 x 240 cells (+-61.4 m,
  57,600 KB) instead of M3CAD's 200 x 200 (+-51.2 m): as large as the senders' sensor range
  (``lidar_short``, 60 m), so the map holds everything the senders' boxes can report;
* **loaded**: 6 Mbit/s shared with background V2X stations (penetration 0.3, CAMs by EN 302 637-2),
  3GPP TR 37.885 urban propagation (NLOS through the corner buildings, blocking vehicles, shadowing)
  and Sepulcre et al.'s contention: what arrives before the 50 ms fusion deadline.

It reports the ego's nuScenes AMOTA / Recall, the bytes it received per frame, the share of the other
agents' payload that reached it in time and the channel busy ratio.

Usage::

    python experiments/schemes_tracking.py --out experiments/results/schemes_tracking
    python experiments/schemes_tracking.py --episodes 2 --variants none late bev_features
    # rerun only the joint-detection schemes, keep the other groups' rows of an earlier run:
    python experiments/schemes_tracking.py --variants bev_features bev_sparse raw_points \
        --keep-rows experiments/results/schemes_tracking/rows.csv --out experiments/results/schemes_tracking
"""

from __future__ import annotations

import argparse
import csv
import math
import shlex
import sys
import time
from pathlib import Path

from common import TRACK_COLUMNS, Job, run_jobs, scenario_with_senders, table

from refpts_env.fusion.config import METHODS
from refpts_env.metrics.stats import paired_bootstrap
from refpts_env.scenario import ScenarioConfig

_LOADED = {
    "capacity_bps": 6e6,
    "penetration": 0.3,
    "background": {"model": "cam"},
    "propagation": {"model": "3gpp"},
    "contention": {"model": "sepulcre"},
}
#: A BEV map (0.512 m cells) covering the senders' 60 m sensor range: 240 x 240 cells, +-61.44 m.
WIDE_GRID = (240, 240)
#: Settings: (channel overrides, other overrides).
SETTINGS: dict[str, tuple[dict[str, object], dict[str, object]]] = {
    "unconstrained": ({"capacity_bps": math.inf}, {}),
    "unconstrained, shared model": ({"capacity_bps": math.inf}, {"fusion.joint.domain_gap": 0.0}),
    "unconstrained, shared model, 61 m map": (
        {"capacity_bps": math.inf},
        {"fusion.joint.domain_gap": 0.0, "fusion.bev.grid": WIDE_GRID},
    ),
    "loaded": (_LOADED, {}),
}
#: Paired AMOTA differences reported under the table: (better?, than), each per setting.
PAIRS = (("late", "none"), ("bev_features", "late"), ("bev_features", "none"), ("raw_points", "late"))
COLUMNS = (
    *TRACK_COLUMNS,
    ("det_recall", "Det R", ".3f"),
    ("det_precision", "Det P", ".3f"),
    ("comm_bytes_per_frame_rx", "rx B/frame", ",.0f"),
    ("comm_payload_delivered_frac", "in time", ".3f"),
    ("comm_channel_busy_ratio", "CBR", ".3f"),
)


def scenario(name: str, fusion: str, setting: str) -> ScenarioConfig:
    """The scenario with ``fusion`` under ``setting``'s channel (and, for joint schemes, its domain gap)."""
    channel, extra = SETTINGS[setting]
    return scenario_with_senders(name, fusion=fusion, channel=channel, **extra)


def _kept_rows(path: Path, settings: set[str], variants: set[str]) -> list[dict[str, object]]:
    """The rows of ``path`` (an earlier ``rows.csv``) whose group this run does not run, values parsed."""

    def parse(v: str) -> object:
        if v == "":
            return None  # a metric the row has no value for (e.g. ``in time`` without senders)
        for kind in (int, float):
            try:
                return kind(v)
            except ValueError:
                pass
        return v

    out = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            st, v = r["group"].split("/")
            if st in settings and v in variants:
                continue  # rerun now
            out.append({**{k: parse(x) for k, x in r.items()}, "group": (st, v)})
    return out


def paired_table(rows: list[dict[str, object]], settings: list[str]) -> str:
    """Markdown: AMOTA of ``a`` minus ``b`` per setting, paired by seed, with a 95 % bootstrap interval."""
    amota: dict[tuple[str, str], dict[int, float]] = {}
    for r in rows:
        st, v = r["group"] if isinstance(r["group"], tuple) else str(r["group"]).split("/")
        amota.setdefault((str(st), str(v)), {})[int(str(r["seed"]))] = float(str(r["track_amota"]))
    out = ["| setting | difference | AMOTA, mean [95 % interval] | pairs |", "|---|---|---|---|"]
    for st in settings:
        for a, b in PAIRS:
            xa, xb = amota.get((st, a)), amota.get((st, b))
            if not xa or not xb:
                continue
            seeds = sorted(set(xa) & set(xb))
            if len(seeds) < 2:
                continue
            iv = paired_bootstrap([xb[k] for k in seeds], [xa[k] for k in seeds])
            out.append(f"| {st} | `{a}` − `{b}` | {iv.mean:+.3f} [{iv.lo:+.3f}, {iv.hi:+.3f}] | {iv.n} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="intersection")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--variants", nargs="+", default=[m for m in METHODS if m not in ("refpts_v", "refpts_s")], choices=METHODS
    )
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("out/schemes_tracking"))
    ap.add_argument(
        "--keep-rows",
        type=Path,
        default=None,
        help="rows.csv of an earlier run: its (setting, scheme) groups this run does not run are kept in the tables",
    )
    args = ap.parse_args()
    kept = _kept_rows(args.keep_rows, set(args.settings), set(args.variants)) if args.keep_rows else []
    jobs = [
        Job((st, v), scenario(args.scenario, v, st), args.seed + e, driver="oracle")
        for st in args.settings
        for v in args.variants
        for e in range(args.episodes)
    ]
    t0 = time.perf_counter()
    print(f"schemes tracking: {len(jobs)} episodes on {min(args.workers, 2)} workers")
    rows = run_jobs(jobs, args.workers)
    wall = time.perf_counter() - t0
    if kept:
        order = {(st, v): k for k, (st, v) in enumerate((st, v) for st in SETTINGS for v in METHODS)}
        rows = sorted(kept + rows, key=lambda r: order[tuple(r["group"])])  # stable: seeds stay in order
        print(f"kept {len(kept)} rows of other groups from {args.keep_rows}")
    # The rows first: an hour of episodes must survive a failing table.
    args.out.mkdir(parents=True, exist_ok=True)
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(args.out / "rows.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows({**r, "group": "/".join(r["group"])} for r in rows)
    md = table(rows, ("setting", "fusion"), COLUMNS)
    print(md)
    (args.out / "table.md").write_text(
        f"# Tracking per sharing scheme on `{args.scenario}`\n\n"
        f"Mean ± s.e. over {args.episodes} episodes (seeds {args.seed}..{args.seed + args.episodes - 1}); the oracle "
        "drives every vehicle. `unconstrained`: infinite capacity, no loss, no background stations; `shared model`: "
        "the same with `fusion.joint.domain_gap = 0` (default 0.5 between unlike detector models); `61 m map`: the "
        "same with a 240 x 240 map (+-61.4 m, covering the senders' 60 m sensor range) instead of M3CAD's "
        "200 x 200 (+-51.2 m). `loaded`: 6 "
        "Mbit/s, penetration 0.3 (CAMs), 3GPP TR 37.885 propagation with the scenario's buildings, Sepulcre et al. "
        "contention. `in time`: share of the other agents' payload that reached the ego by the fusion deadline.\n\n"
        + md
        + "\n\nPaired by seed (episode k of every scheme has the same traffic), percentile bootstrap:\n\n"
        + paired_table(rows, list(SETTINGS))
        + "\n"
    )
    (args.out / "command.txt").write_text(
        shlex.join(["python", "experiments/schemes_tracking.py", *sys.argv[1:]]) + f"\n# wall time {wall:.0f} s\n"
    )
    print(f"\nwrote {args.out}/table.md, rows.csv ({wall:.0f} s)")


if __name__ == "__main__":
    main()
