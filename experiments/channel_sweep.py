"""Channel sweep: where each sharing scheme breaks as bandwidth, loss, latency and the traffic's load change.

Every cell runs closed loop (the ego drives on its own tracks with the rule planner, the senders on
ground truth) on ``occluded_stop`` and ``intersection``, on the loaded channel: 30 % of the
background vehicles are V2X stations sending CAMs, 3GPP TR 37.885 propagation (NLOS through the
intersection's buildings), Sepulcre et al.'s 802.11p contention (``docs/channel.md``). Schemes:
``none``, ``late``, ``refpts``, ``refpts_vs``, ``adaptive`` (refpts_vs with the adaptive sharing
policy, which drops fields and objects to fit its budget), ``queries``, ``bev_sparse``,
``bev_features``. The grid, chosen to take about an hour on 2 cores:

* **A** capacity (10 kbit/s ... 1 Gbit/s) x i.i.d. loss (0, 20 %, 50 %): 2-D heatmaps;
* **B** capacity x latency (0, 100, 300 ms): 2-D heatmaps (the receivers fuse 50 ms after sending);
* **C** penetration 0 and 100 % at 6 Mbit/s (30 % is in A), one axis;
* **D** Gilbert-Elliott bursts at the same mean loss as A's i.i.d. 20 % and 50 % (mean burst 5
  packets) at 6 Mbit/s, one axis.

Each cell runs ``--episodes`` consecutive seeds from ``--seed`` (the same seeds in every cell:
paired). Rows are appended to ``<out>/rows.csv`` as jobs finish and an interrupted run resumes.
Outputs: heatmaps of AMOTA, recall, collision rate and L2 per scheme, a Pareto plot of AMOTA
against bytes per second, ``summary.csv`` (mean and a bootstrap interval per cell) and
``findings.md`` (where each scheme breaks).

Usage::

    python experiments/channel_sweep.py --out experiments/results/channel_sweep            # ~1 h, 2 cores
    python experiments/channel_sweep.py --quick --out out/channel_sweep_quick               # a 2-minute smoke run
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from refpts_env.comm.channel_config import ChannelConfig
from refpts_env.metrics.stats import paired_bootstrap
from refpts_env.progress import Progress
from refpts_env.sweep import Axis, SweepSpec, run_sweep

#: The loaded channel every cell starts from (``comm.channel`` overrides).
LOADED = {
    "penetration": 0.3,
    "background": {"model": "cam"},
    "propagation": {"model": "3gpp"},
    "contention": {"model": "sepulcre"},
}

#: Scheme name -> overrides.
SCHEMES: Mapping[str, Mapping[str, Any]] = {
    "none": {"fusion": "none"},
    "late": {"fusion": "late"},
    "refpts": {"fusion": "refpts"},
    "refpts_vs": {"fusion": "refpts_vs"},
    "adaptive": {"fusion": "refpts_vs", "comm.policy.kind": "adaptive"},
    "queries": {"fusion": "queries"},
    "bev_sparse": {"fusion": "bev_sparse"},
    "bev_features": {"fusion": "bev_features"},
}

CAPACITIES = (1e4, 1e5, 1e6, 6e6, 1e9)
LOSSES = (0.0, 0.2, 0.5)
LATENCIES = (0.1, 0.3)
PENETRATIONS = (0.0, 1.0)
BURST_LEN = 5.0  # packets, mean length of a Gilbert-Elliott bad run

METRICS = (
    ("track_amota", "AMOTA"),
    ("track_recall", "recall"),
    ("collisions", "collision rate"),
    ("plan_l2_oracle_3s_m", "L2 at 3 s (m)"),
)


def iid(p: float) -> dict[str, Any]:
    """The i.i.d. loss table for probability ``p`` (``none`` for 0)."""
    return {"model": "none"} if p == 0 else {"model": "bernoulli", "p_loss": p}


def bursts(mean: float, burst_len: float = BURST_LEN) -> dict[str, Any]:
    """Gilbert-Elliott with every packet lost in the bad state, none in the good one, at the given mean loss.

    Stationary P(bad) = p_gb / (p_gb + p_bg) = ``mean``; mean bad run 1 / p_bg = ``burst_len`` packets.
    """
    p_bg = 1.0 / burst_len
    return {
        "model": "gilbert_elliott",
        "p_gb": mean * p_bg / (1.0 - mean),
        "p_bg": p_bg,
        "loss_good": 0.0,
        "loss_bad": 1.0,
    }


def blocks(scenarios: Sequence[str], episodes: int, seed: int, duration: float, quick: bool) -> dict[str, SweepSpec]:
    """The study's sweep blocks (A-D), each its own grid."""
    caps = (1e5, 6e6) if quick else CAPACITIES
    fixed = {"duration_s": duration, "comm.channel": LOADED}
    common = dict(episodes=episodes, seed=seed, policy="planner", sender_policy="oracle", variants=SCHEMES)
    cap = Axis("comm.channel.capacity_bps", caps)
    out = {
        "A_capacity_x_loss": SweepSpec(
            tuple(scenarios),
            (cap, Axis("comm.channel.loss", tuple(iid(p) for p in ((0.0, 0.5) if quick else LOSSES)))),
            fixed,
            **common,
        ),
        "B_capacity_x_latency": SweepSpec(
            tuple(scenarios), (cap, Axis("comm.channel.latency_s", (0.3,) if quick else LATENCIES)), fixed, **common
        ),
        "C_penetration": SweepSpec(
            tuple(scenarios),
            (Axis("comm.channel.penetration", PENETRATIONS),),
            {**fixed, "comm.channel.capacity_bps": 6e6},
            **common,
        ),
        "D_bursts": SweepSpec(
            tuple(scenarios),
            (Axis("comm.channel.loss", tuple(bursts(m) for m in LOSSES if m > 0)),),
            {**fixed, "comm.channel.capacity_bps": 6e6},
            **common,
        ),
    }
    return {k: v for k, v in out.items() if not quick or k.startswith(("A", "B"))}


# ---------------------------------------------------------------------- analysis


def _loss_label(v: Any) -> str:
    if isinstance(v, str):
        import json

        v = json.loads(v)
    if v.get("model") == "none":
        return "0"
    if v.get("model") == "bernoulli":
        return f"iid {v['p_loss']:g}"
    pb = v["p_gb"] / (v["p_gb"] + v["p_bg"])
    return f"GE {pb:.2g}"


def cells(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> dict[tuple, list[Mapping[str, Any]]]:
    """Rows grouped by ``keys`` (every seed of a cell together, in seed order)."""
    out: dict[tuple, list[Mapping[str, Any]]] = {}
    for r in sorted(rows, key=lambda r: r["seed"]):
        out.setdefault(tuple(r[k] for k in keys), []).append(r)
    return out


def summary(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> list[dict[str, Any]]:
    """Per cell: mean of each metric and bytes, and the bootstrap interval of AMOTA against ``none`` in that cell."""
    by = cells(rows, keys)
    out = []
    for key, rs in by.items():
        d = dict(zip(keys, key, strict=True))
        row: dict[str, Any] = {**d, "episodes": len(rs)}
        for m, _ in METRICS:
            vals = np.array([float(r.get(m, math.nan)) for r in rs])
            row[m] = float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan
        row["rx_bytes_per_s"] = float(np.mean([r["comm_bytes_per_frame_rx"] for r in rs])) * 5.0
        base_key = tuple("none" if k == "variant" else v for k, v in zip(keys, key, strict=True))
        base = by.get(base_key)
        if base is not None and d["variant"] != "none" and len(base) == len(rs) and len(rs) > 1:
            a = np.array([float(r["track_amota"]) for r in base])
            b = np.array([float(r["track_amota"]) for r in rs])
            if np.all(np.isfinite(a)) and np.all(np.isfinite(b)):
                ci = paired_bootstrap(a, b)
                row["amota_gain"], row["amota_gain_lo"], row["amota_gain_hi"] = ci.mean, ci.lo, ci.hi
        out.append(row)
    return out


def heatmaps(table: Sequence[Mapping[str, Any]], x: str, y: str, label: dict[str, Any], path: Path, title: str) -> None:
    """One figure per metric: a grid of heatmaps (scheme columns x scenario rows) of ``x`` by ``y``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({r["scenario"] for r in table})
    xs = sorted({r[x] for r in table}, key=label.get("x_key", lambda v: v))
    ys = sorted({r[y] for r in table}, key=label.get("y_key", lambda v: v))
    for metric, mtitle in METRICS:
        fig, axes = plt.subplots(
            len(scenarios), len(SCHEMES), figsize=(2.3 * len(SCHEMES), 2.2 * len(scenarios) + 0.6), squeeze=False
        )
        vals = [r[metric] for r in table if np.isfinite(r[metric])]
        vmin, vmax = (min(vals), max(vals)) if vals else (0, 1)
        for i, sc in enumerate(scenarios):
            for j, scheme in enumerate(SCHEMES):
                grid = np.full((len(ys), len(xs)), np.nan)
                for r in table:
                    if r["scenario"] == sc and r["variant"] == scheme:
                        grid[ys.index(r[y]), xs.index(r[x])] = r[metric]
                ax = axes[i][j]
                im = ax.imshow(grid, origin="lower", aspect="auto", vmin=vmin, vmax=vmax, cmap="viridis")
                for (yi, xi), v in np.ndenumerate(grid):
                    if np.isfinite(v):
                        dark = v < vmin + 0.5 * (vmax - vmin)
                        ax.text(xi, yi, f"{v:.2f}", ha="center", va="center", fontsize=5, color="w" if dark else "k")
                ax.set_xticks(range(len(xs)), [label["x_fmt"](v) for v in xs], fontsize=6, rotation=45)
                ax.set_yticks(range(len(ys)), [label["y_fmt"](v) for v in ys], fontsize=6)
                if i == 0:
                    ax.set_title(scheme, fontsize=8)
                if j == 0:
                    ax.set_ylabel(f"{sc}\n{label['y_name']}", fontsize=7)
                if i == len(scenarios) - 1:
                    ax.set_xlabel(label["x_name"], fontsize=7)
        fig.colorbar(im, ax=axes, shrink=0.7, label=mtitle)
        fig.suptitle(f"{title}: {mtitle}", fontsize=10)
        out = path.with_name(f"{path.stem}_{metric}.png")
        fig.savefig(out, dpi=100, bbox_inches="tight")
        plt.close(fig)


def pareto(table: Sequence[Mapping[str, Any]], path: Path) -> None:
    """AMOTA against received bytes per second, one marker per (scheme, capacity) at no loss, per scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({r["scenario"] for r in table})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(6 * len(scenarios), 4.2), squeeze=False)
    for ax, sc in zip(axes[0], scenarios, strict=True):
        for scheme in SCHEMES:
            pts = sorted(
                (r["rx_bytes_per_s"], r["track_amota"], r["comm.channel.capacity_bps"])
                for r in table
                if r["scenario"] == sc and r["variant"] == scheme and _loss_label(r["comm.channel.loss"]) == "0"
            )
            if pts:
                xb = [max(p[0], 1.0) for p in pts]
                ax.plot(xb, [p[1] for p in pts], "o-", label=scheme, ms=4)
        ax.set_xscale("log")
        ax.set_xlabel("bytes received per second (log)")
        ax.set_ylabel("AMOTA")
        ax.set_title(f"{sc}: accuracy against bytes (each point one capacity, no loss)")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def breakpoints(table: Sequence[Mapping[str, Any]]) -> list[str]:
    """Where each scheme breaks: the lowest capacity (no loss) at which it keeps half its best AMOTA gain over none."""
    lines = []
    for sc in sorted({r["scenario"] for r in table}):
        lossless = [r for r in table if r["scenario"] == sc and _loss_label(r["comm.channel.loss"]) == "0"]
        none = {r["comm.channel.capacity_bps"]: r["track_amota"] for r in lossless if r["variant"] == "none"}
        for scheme in SCHEMES:
            if scheme == "none":
                continue
            gains = {
                r["comm.channel.capacity_bps"]: r["track_amota"] - none.get(r["comm.channel.capacity_bps"], math.nan)
                for r in lossless
                if r["variant"] == scheme
            }
            if not gains:
                continue
            best = max(gains.values())
            keep = sorted(c for c, g in gains.items() if best > 0 and g >= 0.5 * best)
            where = f"{keep[0]:.0e} bit/s" if keep else "never"
            lines.append(f"| {sc} | {scheme} | {best:+.3f} | {where} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=4, help="seeds per cell (consecutive from --seed)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenarios", nargs="+", default=["occluded_stop", "intersection"])
    ap.add_argument("--duration", type=float, default=12.0, help="episode length, s (the hazards come at 7-10 s)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="a tiny grid for a smoke run")
    ap.add_argument("--out", type=Path, default=Path("out/channel_sweep"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    specs = blocks(args.scenarios, args.episodes, args.seed, args.duration, args.quick)
    total = sum(len(s.jobs()) for s in specs.values())
    print(f"channel sweep: {total} jobs in {len(specs)} blocks on {args.workers} workers -> {args.out}", flush=True)
    for s in specs.values():
        s.validate()
    t0 = time.perf_counter()
    bar = Progress(total, "jobs")
    rows: dict[str, list[dict[str, Any]]] = {}
    for name, spec in specs.items():
        before = bar.done

        def tick(done: int, _total: int, before: int = before) -> None:
            bar.done = before + done - 1
            bar.update()

        rows[name] = run_sweep(spec, out=args.out / f"rows_{name}.csv", workers=args.workers, on_job=tick)
        bar.done = before + len(spec.jobs())
    bar.close()
    print(f"done in {time.perf_counter() - t0:.0f} s", flush=True)

    cap_fmt = {"x_fmt": lambda v: f"{v:.0e}", "x_name": "capacity (bit/s)"}
    a = summary(rows["A_capacity_x_loss"], ["scenario", "variant", "comm.channel.capacity_bps", "comm.channel.loss"])
    for r in a:
        r["loss"] = _loss_label(r["comm.channel.loss"])
    heatmaps(
        a,
        "comm.channel.capacity_bps",
        "loss",
        {**cap_fmt, "y_fmt": str, "y_name": "loss"},
        args.out / "A_capacity_x_loss.png",
        "capacity x i.i.d. loss",
    )
    # Block A's lossless cells are B's lowest latency: the channel's default base latency.
    base_latency = ChannelConfig().latency_s
    lossless = [
        {**r, "comm.channel.latency_s": base_latency}
        for r in rows["A_capacity_x_loss"]
        if _loss_label(r["comm.channel.loss"]) == "0"
    ]
    b = summary(
        rows["B_capacity_x_latency"] + lossless,
        ["scenario", "variant", "comm.channel.capacity_bps", "comm.channel.latency_s"],
    )
    heatmaps(
        b,
        "comm.channel.capacity_bps",
        "comm.channel.latency_s",
        {**cap_fmt, "y_fmt": lambda v: f"{v * 1e3:.0f} ms", "y_name": "latency"},
        args.out / "B_capacity_x_latency.png",
        "capacity x latency",
    )
    pareto(a, args.out / "pareto.png")
    tables = {"A": a, "B": b}
    for name in ("C_penetration", "D_bursts"):
        if name in rows:
            key = "comm.channel.penetration" if name.startswith("C") else "comm.channel.loss"
            tables[name[0]] = summary(rows[name], ["scenario", "variant", key])
    with open(args.out / "summary.csv", "w", newline="") as f:
        keys: list[str] = []
        for t in tables.values():
            for r in t:
                keys += [k for k in r if k not in keys]
        w = csv.DictWriter(f, fieldnames=["block", *keys], restval="")
        w.writeheader()
        for block, t in tables.items():
            for r in t:
                w.writerow({"block": block, **r})
    lines = ["| scenario | scheme | best AMOTA gain over none | keeps half of it from |", "|---|---|---|---|"]
    lines += breakpoints(a)
    (args.out / "findings.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
