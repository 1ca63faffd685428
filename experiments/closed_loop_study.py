"""Closed-loop study: does cooperative perception keep the planner out of crashes?

The same rule planner (IDM/ACC + MOBIL + yielding, :mod:`refpts_agents`) drives the ego
on its fused tracks with fusion ``none`` (own sensor only), ``refpts``, ``refpts_v`` and
``refpts_vs``, and, as the reference, on ground truth (the oracle: ``rollout(env, "oracle")``).
Senders are driven by the oracle in every configuration (they are not what is evaluated, and a
front-camera sender driving on its own tracks changes lanes blind into the ego).

Per configuration, over seeded episodes: collision COUNT, rate per episode and per 100 km,
visibility of the other party at first contact (own_sensor / v2v_only / unseen), time of first
collision, min TTC, hard brakes, progress, route done, planning L2 to the oracle's plan
at 1/2/3 s (``l2_{h}s`` = value at h, UniAD; ``l2_avg_{h}s`` = mean up to h, ST-P3) and to the
realized future, and the planned trajectory's collision rate with ground-truth futures.

Continuous control (``[accel, lane_cmd]``, accel in [-8, 3] m/s^2) is used: with the discrete
meta-actions the planner can brake at most at ``slower_accel`` = -3 m/s^2, so no emergency
stop exists at all.

Scenario design (``scenarios/*.toml``): in occluded_stop the truck does not brake for the
stopped car and swerves ~14 m before it; the ego (ACC, 1 s time gap, 24 m/s, boxed in) sees it
through its own lidar only then, ~30-35 m ahead, while a lidar sender in the left lane sees it
all along. Per seed the truck's position and trigger gap are jittered.

Run::

    python experiments/closed_loop_study.py                    # 20 episodes per config
    python experiments/closed_loop_study.py --episodes 5 --scenarios occluded_stop
    python experiments/closed_loop_study.py --scenarios occluded_stop --accel-min -8   # dry road

Prints one table per scenario and writes ``out/closed_loop_study.png`` (+ CSV of all rows).
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path
from typing import Any

import numpy as np
from common import add_list_argument, parse_study_args

from refpts_env.env import parallel_env
from refpts_env.rollout import rollout

#: (label, fusion method, ego policy) per configuration.
SUMO_CONFIGS: tuple[tuple[str, str, str], ...] = (
    ("none", "none", "planner"),
    ("refpts", "refpts", "planner"),
    ("refpts_v", "refpts_v", "planner"),
    ("refpts_vs", "refpts_vs", "planner"),
    ("oracle", "none", "oracle"),
)
HIGHWAY_CONFIGS: tuple[tuple[str, str, str], ...] = (
    ("none", "none", "planner"),
    ("refpts", "refpts", "planner"),
    ("oracle", "none", "oracle"),
)
HORIZONS = (1, 2, 3)


def run_config(scenario: str, fusion: str, policy: str, episodes: int, seed: int, **overrides: Any) -> list[dict]:
    """Episodes of one configuration; returns rollout rows of the evaluated egos."""
    env = parallel_env(scenario, fusion=fusion, control__action="continuous", **overrides)
    try:
        egos = {a.name for a in env.cfg.agents if a.role == "ego"}
        policies = {a: (policy if a in egos else "oracle") for a in env.possible_agents}
        return rollout(env, policies, episodes=episodes, seed=seed)
    finally:
        env.close()


def _mean(rows: list[dict], key: str) -> float:
    v = np.array([r.get(key, np.nan) for r in rows], dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def summarize(label: str, rows: list[dict]) -> dict[str, float | str]:
    """One table row from the episode rows of a configuration."""
    n = len(rows)
    coll = np.array([r["collisions"] for r in rows])
    km = sum(r["progress_m"] for r in rows) / 1000.0
    ttc = np.array([r["min_ttc_s"] for r in rows])
    out: dict[str, float | str] = {
        "config": label,
        "episodes": n,
        "collisions": int(coll.sum()),
        "coll_per_ep": float(coll.sum() / n),
        "coll_per_100km": float(coll.sum() / (km / 100.0)) if km > 0 else float("nan"),
        "own_sensor": int(sum(r["collisions_own_sensor"] for r in rows)),
        "v2v_only": int(sum(r["collisions_v2v_only"] for r in rows)),
        "unseen": int(sum(r["collisions_unseen"] for r in rows)),
        "first_coll_s": _mean(rows, "first_collision_time_s"),
        "min_ttc_med": float(np.median(ttc)),
        "hard_brakes_ep": _mean(rows, "hard_brakes"),
        "progress_m": _mean(rows, "progress_m"),
        "route_done": _mean(rows, "route_done"),
    }
    for h in HORIZONS:
        out[f"L2o_{h}s"] = _mean(rows, f"plan_l2_oracle_{h}s_m")
    for h in HORIZONS:
        out[f"L2o_avg_{h}s"] = _mean(rows, f"plan_l2_oracle_avg_{h}s_m")
    for h in HORIZONS:
        out[f"L2f_{h}s"] = _mean(rows, f"plan_l2_future_{h}s_m")
    out["plan_col_3s"] = _mean(rows, "plan_col_3s")
    return out


def print_table(title: str, table: list[dict]) -> None:
    """Markdown table (pasteable into the README / issue)."""
    cols = list(table[0])
    print(f"\n### {title}\n")
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join("---" for _ in cols) + "|")
    for row in table:
        cells = []
        for c in cols:
            v = row[c]
            cells.append(f"{v:.2f}" if isinstance(v, float) else str(v))
        print("| " + " | ".join(cells) + " |")


def plot(tables: dict[str, list[dict]], path: Path) -> None:
    """Bar charts: collisions, hard brakes per episode, L2 to the oracle at 3 s, per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = (
        ("collisions", "collisions (count)"),
        ("hard_brakes_ep", "hard brakes / episode"),
        ("min_ttc_med", "median min TTC (s)"),
        ("L2o_3s", "L2 to oracle @3 s (m)"),
    )
    fig, axes = plt.subplots(len(tables), len(metrics), figsize=(4 * len(metrics), 3 * len(tables)), squeeze=False)
    for r, (scen, table) in enumerate(tables.items()):
        labels = [str(t["config"]) for t in table]
        for c, (key, name) in enumerate(metrics):
            ax = axes[r, c]
            vals = [float(t[key]) for t in table]
            ax.bar(labels, np.nan_to_num(vals, posinf=0.0), color=["#888"] + ["#2a7"] * (len(labels) - 2) + ["#36c"])
            ax.set_title(f"{scen}: {name}", fontsize=9)
            ax.tick_params(axis="x", labelsize=8, rotation=30)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    """Run the study; print the tables; write the plot and the rows."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=20, help="seeded episodes per configuration")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    add_list_argument(
        ap, "--scenarios", ["occluded_stop", "intersection", "highway"], help="highway runs on highway-env"
    )
    ap.add_argument("--out", default="out", help="folder for the plot and the CSV")
    ap.add_argument(
        "--accel-min",
        type=float,
        default=None,
        help="override control.accel_min (m/s^2, e.g. -8 for a dry-road instantaneous full stop)",
    )
    args = parse_study_args(ap)

    tables: dict[str, list[dict]] = {}
    all_rows: list[dict] = []
    for scen in args.scenarios:
        hwy = scen == "highway"
        configs = HIGHWAY_CONFIGS if hwy else SUMO_CONFIGS
        extra: dict[str, Any] = {"backend": "highway_env"} if hwy else {}
        if args.accel_min is not None:
            extra["control__accel_min"] = args.accel_min
        table = []
        for label, fusion, policy in configs:
            t0 = time.perf_counter()
            rows = run_config(scen, fusion, policy, args.episodes, args.seed, **extra)
            print(f"{scen:14s} {label:10s} {len(rows)} episodes in {time.perf_counter() - t0:6.1f} s", flush=True)
            for r in rows:
                r["config"] = label
            all_rows += rows
            table.append(summarize(label, rows))
        key = f"{scen} (highway-env)" if hwy else f"{scen} (SUMO)"
        tables[key] = table
    for title, table in tables.items():
        print_table(f"{title}, {args.episodes} episodes per config, seeds {args.seed}..", table)
    out = Path(args.out)
    plot(tables, out / "closed_loop_study.png")
    keys: list[str] = []
    for r in all_rows:
        keys += [k for k in r if k not in keys]
    with open(out / "closed_loop_study.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(all_rows)
    print(f"\nwrote {out / 'closed_loop_study.png'} and {out / 'closed_loop_study.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
