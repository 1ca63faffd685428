"""A misbehaving sender, with the plausibility and misbehaviour checks off and on: what do they cost, what do they buy?

One sender (the scenario's first) is replaced by an attacker built on a ground-truth detector:
``adversarial_ghost`` injects 3 plausible ghost cars per frame in its view, ``adversarial_shift``
moves half of its real detections 3.5 m sideways, ``adversarial_ghost_ahead`` puts a phantom
stopped car 15 m ahead of the ego. Every other sender stays honest. For each attack (and
"honest" = no attacker) the ego fuses with ``refpts_v`` under four defence settings:

* ``off``: no checks at all;
* ``a+b``: range and motion checks only (the defaults before the misbehaviour checks);
* ``default``: the defaults: (a) range, (b) motion, (d) per-sender trust learned from what the ego sees
  itself (a sender not yet established loses the points the ego contradicts), (e) F2MD-style sender
  checks (``refpts_env/fusion/trust.py``);
* ``all``: the defaults plus (c), the per-point line-of-sight check (on the ego's occlusion-aware view),
  and the quarantine of distrusted senders (all their points dropped).

Cost = what the checks do to honest senders: honest points rejected per frame (in the "honest" rows,
where every rejected point is an honest one), AMOTA and progress there. Benefit = attacker rows:
phantom tracks per frame in the ego's path (confirmed tracks farther than 2 m from every real object,
ahead in its lane), ghost points accepted, hard brakes and progress of the ego (a phantom in its lane
makes it stop).

Usage::

    python experiments/adversarial.py                          # 10 episodes, highway + intersection
    python experiments/adversarial.py --episodes 2 --scenarios intersection --attacks honest adversarial_ghost
    python experiments/adversarial.py --episodes 5 --results experiments/results/adversarial  # the committed table
"""

from __future__ import annotations

import argparse
import csv
import math
import platform
import shlex
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from common import TRACK_COLUMNS, Job, bar_plot, run_jobs, table

from refpts_env.env import RefPtsParallelEnv
from refpts_env.rollout import rollout
from refpts_env.scenario import load_scenario

ATTACKS = ("honest", "adversarial_ghost", "adversarial_shift", "adversarial_ghost_ahead")
_NONE = {"check_range": False, "check_motion": False, "check_line_of_sight": False}
DEFENCES: dict[str, dict[str, bool]] = {
    "off": {**_NONE, "check_trust": False, "check_sender": False},
    "a+b": {"check_range": True, "check_motion": True, "check_line_of_sight": False, "check_trust": False,
            "check_sender": False},
    "default": {},
    "all": {"check_line_of_sight": True, "trust_quarantine": True},
}  # fmt: skip
COLUMNS = (
    ("phantom_tracks_per_frame", "phantom tracks/frame (ego lane)", ".2f"),
    ("phantom_tracks_any_per_frame", "phantom tracks/frame (any)", ".2f"),
    ("ghost_accepted_per_frame", "ghosts acc./frame", ".2f"),
    ("honest_rejected_per_frame", "honest rej./frame", ".2f"),
    ("fusion_n_rejected_plausibility_per_frame", "rejected/frame", ".2f"),
    ("progress_m", "progress m", ".0f"),
    ("hard_brakes", "hard brakes", ".1f"),
    *TRACK_COLUMNS[:2],
    ("track_fp", "track FP", ".0f"),
)


def run_adversarial(job: Job) -> list[dict[str, Any]]:
    """One episode; the rows carry the ``ghosts`` recorder's phantom, ghost and rejection counts per frame."""
    env = RefPtsParallelEnv(job.cfg)
    try:
        rows = rollout(env, "planner", 1, job.seed, evaluate_planning=False)
    finally:
        env.close()
    for r in rows:
        r["group"] = job.group
        # With no attacker every rejected point is an honest one.
        honest = job.group[1] == "honest"
        r["honest_rejected_per_frame"] = r["fusion_n_rejected_plausibility_per_frame"] if honest else float("nan")
    return rows


def make_cfg(scenario: str, attack: str, defence: str, fusion: str, extra: dict[str, Any]):
    """The scenario with its first sender turned attacker (unless ``honest``) and the defence set."""
    recorders = (*load_scenario(scenario).metrics.recorders, "ghosts")
    cfg = load_scenario(
        scenario, fusion=fusion, fusion__plausibility=DEFENCES[defence], metrics__recorders=recorders, **extra
    )
    if attack != "honest":
        first = next(k for k, a in enumerate(cfg.agents) if a.role == "sender")
        agents = list(cfg.agents)
        agents[first] = replace(agents[first], detector=attack)
        cfg = replace(cfg, agents=tuple(agents))
    return cfg


def write_results(folder: Path, rows: list[dict[str, Any]], text: str, elapsed: float) -> None:
    """The table with the exact command that made it (``README.md``) and every row (``rows.csv``)."""
    import refpts_env.pipeline

    folder.mkdir(parents=True, exist_ok=True)
    cmd = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    buildings = "yes" if hasattr(refpts_env.pipeline, "EgoView") else "no (the ego's own detections only)"
    head = (
        "# Adversarial study: misbehaving sender vs plausibility and misbehaviour checks\n\n"
        f"Command (from the repository root): `{cmd}`\n\n"
        f"Python {platform.python_version()}, {len(rows)} episodes, {elapsed:.0f} s wall time on "
        f"{platform.machine()}. The ego's clear view includes the map's buildings: {buildings}.\n\n"
    )
    (folder / "README.md").write_text(head + text + "\n")
    keys = sorted({k for r in rows for k in r if isinstance(r[k], (int, float, str)) or k == "group"})
    with open(folder / "rows.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("/".join(r[k]) if k == "group" else r.get(k, math.nan)) for k in keys})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenarios", nargs="+", default=["highway", "intersection"])
    ap.add_argument("--attacks", nargs="+", default=list(ATTACKS), choices=ATTACKS)
    ap.add_argument("--defences", nargs="+", default=list(DEFENCES), choices=list(DEFENCES))
    ap.add_argument("--fusion", default="refpts_v")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("out"))
    ap.add_argument(
        "--results", type=Path, default=None, help="also write README.md (table + command) and rows.csv here"
    )
    args = ap.parse_args()

    extra = {} if args.duration is None else {"duration_s": args.duration}
    jobs = [
        Job((sc, atk, d), make_cfg(sc, atk, d, args.fusion, extra), args.seed + ep)
        for sc in args.scenarios
        for atk in args.attacks
        for d in args.defences
        for ep in range(args.episodes)
    ]
    t0 = time.perf_counter()
    print(f"adversarial study: {len(jobs)} episodes on {min(args.workers, 2)} workers")
    rows = run_jobs(jobs, args.workers, fn=run_adversarial)
    elapsed = time.perf_counter() - t0
    print(f"done in {elapsed:.0f} s\n")
    text = (
        f"Misbehaving first sender vs plausibility checks, fusion {args.fusion} "
        f"(mean ± s.e. over {args.episodes} episodes, seeds {args.seed}..{args.seed + args.episodes - 1})\n\n"
        + table(rows, ("scenario", "attacker", "checks"), COLUMNS)
    )
    print(text)
    if args.results is not None:
        write_results(args.results, rows, text, elapsed)
        print(f"\nresults: {args.results}")
    for r in rows:  # plot: one bar series per defence, x = scenario/attack
        r["group"] = (f"{r['group'][0]}\n{r['group'][1].replace('adversarial_', '')}", r["group"][2])
    png = bar_plot(
        rows,
        [
            ("phantom_tracks_per_frame", "phantom tracks / frame (ego lane)"),
            ("honest_rejected_per_frame", "honest rej. / frame"),
        ],
        args.out / "adversarial.png",
        "Plausibility and misbehaviour checks vs attacks",
    )
    print(f"\nplot: {png}" if png else "\n(matplotlib not installed: no plot)")


if __name__ == "__main__":
    main()
