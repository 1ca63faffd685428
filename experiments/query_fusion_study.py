"""Selective top-K query fusion: the paper's Table 3 in simulation, with homogeneous and heterogeneous senders.

Every sensor agent runs query perception, enabled through the scenario (``perception__queries={}``,
TOML ``[perception.queries]``: a simulated backbone per detector model and its trained scoring head, a
pool of 100 queries per frame: :mod:`refpts_env.perception.query_detector`). Senders
share their detections scoring >= 0.5 as reference points (the scenarios' ``comm.policy.min_score``)
and attach the queries of the K most confident rows of their whole pool (``top_k_queries = K``,
``top_k_min_score = 0``: as the paper's senders rank all their queries); the ego adds the semantic
half of a matched sender query to its own (Eq. 7, ``fusion.query_lambda`` = 0.5) and its head rescores
the fused and the received queries. For ``highway`` and ``intersection``, K in {0, 5, 10, 50, 100} on
top of ``refpts`` and ``refpts_v``, with

* **homogeneous** senders: every sender's detector is the ego's profile (one model, one query space);
* **heterogeneous** senders: the scenario's own senders (other models: their queries mean nothing
  to the ego's head, and are fused anyway, to measure it);

on the scenario's channel (6 Mb/s shared 802.11p, 50 ms fusion deadline) and, for ``refpts`` with
homogeneous senders, on an ideal channel (no airtime: every byte arrives in time), which separates
what query fusion does from what the bytes cost. The oracle drives every vehicle (identical scenes
for every variant); "ego only" (``none``) bounds the table. Reports the ego's AMOTA and recall, the fused detections'
precision/recall, bytes per frame received by the ego, queries fused per frame, sender points that
arrived too late for their frame (stale) and points screened out by the misbehaviour checks, mean ±
s.e. over the episodes; writes ``rows.csv``, ``table.md``, ``query_fusion.png`` and ``command.txt`` (the
command, its wall time and git commit) to ``--out``. ``--ideal-methods`` with no names leaves the ideal
channel out.

Usage::

    python experiments/query_fusion_study.py --out experiments/results/query_fusion        # 10 episodes
    python experiments/query_fusion_study.py --episodes 2 --scenarios intersection --ks 0 10 --out /tmp/q
"""

from __future__ import annotations

import argparse
import csv
import math
import shlex
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from common import TRACK_COLUMNS, Job, aggregate, run_episode, run_jobs, scenario_with_senders, table

COLUMNS = (
    *TRACK_COLUMNS[:3],
    ("det_precision", "Det P", ".3f"),
    ("det_recall", "Det R", ".3f"),
    ("comm_bytes_per_frame_rx", "rx B/frame", ".0f"),
    ("fusion_n_queries_fused_per_frame", "fused q/frame", ".2f"),
    ("fusion_n_rejected_stale_per_frame", "stale pts/frame", ".2f"),
    ("fusion_n_rejected_los_per_frame", "screened pts/frame", ".2f"),
)
GROUP = ("scenario", "channel", "senders", "method", "K")
#: Query perception on every sensor agent (``[perception.queries]`` with its defaults).
QUERIES: dict[str, Any] = {"perception__queries": {}}
#: Channel variants: name -> scenario overrides.
CHANNELS: dict[str, dict[str, Any]] = {"6 Mb/s": {}, "ideal": {"channel__capacity_bps": math.inf}}


def run_query_episode(job: Job) -> list[dict[str, Any]]:
    """One episode of ``job.cfg`` (its ``[perception.queries]`` builds the query detectors), torch on one thread."""
    import torch

    torch.set_num_threads(1)  # two worker processes share two cores
    return run_episode(job)


def _with_k(cfg: Any, k: int) -> Any:
    policy = replace(cfg.comm.policy, top_k_queries=k, top_k_min_score=0.0)
    return replace(cfg, comm=replace(cfg.comm, policy=policy))


def jobs_for(
    scenarios: list[str],
    ks: list[int],
    methods: list[str],
    ideal: tuple[list[str], list[str]],
    episodes: int,
    seed: int,
    k0_methods: tuple[str, ...] = (),
) -> list[Job]:
    """Every (scenario, channel, senders, method, K, episode), plus ego only per scenario.

    ``ideal``: (methods, sender sets) also run on the ideal channel. ``k0_methods``: methods run at
    K = 0 only (a baseline row: reference points without queries), on the scenario's channel.
    """
    jobs = []
    seeds = range(seed, seed + episodes)
    for sc in scenarios:
        ego = next(a for a in scenario_with_senders(sc).agents if a.role == "ego")
        jobs += [
            Job((sc, "-", "-", "none", "-"), scenario_with_senders(sc, fusion="none", **QUERIES), s, driver="oracle")
            for s in seeds
        ]
        for channel, over in CHANNELS.items():
            for senders, det in (("homogeneous", ego.detector), ("heterogeneous", None)):
                if channel != "6 Mb/s" and senders not in ideal[1]:
                    continue
                if channel == "6 Mb/s":
                    grid = [(m, k) for m in methods for k in ks] + [(m, 0) for m in k0_methods if m not in methods]
                else:
                    grid = [(m, k) for m in ideal[0] for k in ks]
                for method, k in grid:
                    cfg = _with_k(scenario_with_senders(sc, det, fusion=method, **QUERIES, **over), k)
                    jobs += [Job((sc, channel, senders, method, str(k)), cfg, s, driver="oracle") for s in seeds]
    return jobs


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    """One line per episode: the group labels, the seed and every column's value."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*GROUP, "seed", *(c[0] for c in COLUMNS)])
        for r in rows:
            vals = [r.get(c[0], math.nan) for c in COLUMNS]
            w.writerow([*r["group"], r.get("seed", ""), *(f"{v:.6g}" for v in vals)])


def line_plot(rows: list[dict[str, Any]], path: Path) -> Path | None:
    """AMOTA and recall against K, one line per (scenario, channel, senders, method); None without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    agg = aggregate([r for r in rows if r["group"][3] != "none"], ["track_amota", "track_recall"])
    scen = list(dict.fromkeys(g[0] for g in agg))
    fig, axes = plt.subplots(2, len(scen), figsize=(5.2 * len(scen), 7.0), squeeze=False)
    for col, sc in enumerate(scen):
        lines = list(dict.fromkeys(g[1:4] for g in agg if g[0] == sc))
        all_ks = sorted({int(g[4]) for g in agg if g[0] == sc})
        for row, (key, title) in enumerate((("track_amota", "AMOTA"), ("track_recall", "Recall"))):
            ax = axes[row][col]
            for ch, senders, method in lines:
                pts = sorted((int(g[4]), v[key]) for g, v in agg.items() if g[:4] == (sc, ch, senders, method))
                ks = [k for k, _ in pts]
                xs = [k + 1 for k in ks]  # log axis: K + 1
                ax.errorbar(
                    xs,
                    [m for _, (m, _, _) in pts],
                    yerr=[0.0 if math.isnan(e) else e for _, (_, e, _) in pts],
                    marker="o" if senders == "homogeneous" else "s",
                    markersize=8 if len(pts) == 1 else 5,
                    linestyle="-" if ch == "6 Mb/s" else "--",
                    capsize=2,
                    label=f"{method}, {senders}, {ch}",
                )
            ax.set_xscale("log")
            ax.set_xticks([k + 1 for k in all_ks], [str(k) for k in all_ks])
            ax.set_xlabel("K (queries per sender)")
            ax.set_title(f"{sc}: {title}")
            ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=6, loc="lower left")
    fig.suptitle("Selective top-K query fusion (Table 3 in simulation)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_command(path: Path, wall_s: float) -> None:
    """``command.txt``: the command line, its wall time, the git commit it ran on and the files that differed."""
    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return "unknown"

    dirty = git("diff", "--name-only", "HEAD")
    lines = [
        f"python {shlex.join(sys.argv)}",
        f"wall time: {wall_s:.0f} s ({wall_s / 60:.1f} min)",
        f"git commit: {git('rev-parse', 'HEAD')}",
        "uncommitted changes to tracked files: " + (", ".join(dirty.split()) if dirty else "none"),
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenarios", nargs="+", default=["highway", "intersection"])
    ap.add_argument("--ks", type=int, nargs="+", default=[0, 5, 10, 50, 100])
    ap.add_argument("--methods", nargs="+", default=["refpts"], help="methods run at every K")
    ap.add_argument(
        "--k0-methods", nargs="*", default=["refpts_v"], help="methods run at K = 0 only (baseline rows; none: omit)"
    )
    ap.add_argument(
        "--ideal-methods", nargs="*", default=[], help="methods also run on the ideal channel (default: none)"
    )
    ap.add_argument("--ideal-senders", nargs="*", default=["homogeneous"], help="sender sets also run on it")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("out/query_fusion"))
    args = ap.parse_args()

    ideal = (args.ideal_methods, args.ideal_senders)
    jobs = jobs_for(args.scenarios, args.ks, args.methods, ideal, args.episodes, args.seed, tuple(args.k0_methods))
    t0 = time.perf_counter()
    print(f"query fusion study: {len(jobs)} episodes on {min(args.workers, 2)} workers")
    rows = run_jobs(jobs, args.workers, fn=run_query_episode)
    wall = time.perf_counter() - t0
    print(f"done in {wall:.0f} s\n")
    write_csv(rows, args.out / "rows.csv")
    head = (
        f"Selective top-K query fusion (Table 3 in simulation): ego tracking, oracle-driven, "
        f"mean ± s.e. over {args.episodes} episodes (seeds {args.seed}-{args.seed + args.episodes - 1})\n"
    )
    md = table(rows, GROUP, COLUMNS)
    print(head)
    print(md)
    (args.out / "table.md").write_text(head + "\n" + md + "\n")
    png = line_plot(rows, args.out / "query_fusion.png")
    print(f"\nplot: {png}" if png else "\n(matplotlib not installed: no plot)")
    write_command(args.out / "command.txt", wall)


if __name__ == "__main__":
    main()
