"""A misbehaving sender, with the plausibility checks off and on: what do they cost, what do they buy?

One sender (the scenario's first) is replaced by an attacker built on a ground-truth detector:
``adversarial_ghost`` injects 3 plausible ghost cars per frame in its view, ``adversarial_shift``
moves half of its real detections 3.5 m sideways, ``adversarial_ghost_ahead`` puts a phantom
stopped car 15 m ahead of the ego. Every other sender stays honest. For each attack (and
"honest" = no attacker) the ego fuses with ``refpts_v`` under three defence settings: ``off``
(no checks), ``a+b`` (range and motion checks, the default) and ``a+b+c`` (plus the
line-of-sight check).

Cost = what the checks do to honest senders: honest points rejected per frame, and AMOTA in the
"honest" rows. Benefit = attacker rows: ghost points accepted (V2V-only fused points farther than
2 m from every real object), tracking false positives, AMOTA, and hard brakes / progress of the
ego (a phantom in its lane makes it stop).

Usage::

    python experiments/adversarial.py                          # 10 episodes, highway + intersection
    python experiments/adversarial.py --episodes 2 --scenarios intersection --attacks honest adversarial_ghost
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from common import TRACK_COLUMNS, Job, bar_plot, run_jobs, table

from refpts_env.env import RefPtsParallelEnv
from refpts_env.rollout import rollout
from refpts_env.scenario import load_scenario

ATTACKS = ("honest", "adversarial_ghost", "adversarial_shift", "adversarial_ghost_ahead")
DEFENCES: dict[str, dict[str, bool]] = {
    "off": {"check_range": False, "check_motion": False, "check_line_of_sight": False},
    "a+b": {"check_range": True, "check_motion": True, "check_line_of_sight": False},
    "a+b+c": {"check_range": True, "check_motion": True, "check_line_of_sight": True},
}
COLUMNS = (
    *TRACK_COLUMNS,
    ("track_fp", "track FP", ".0f"),
    ("det_precision", "Det P", ".3f"),
    ("ghost_accepted_per_frame", "ghosts acc./frame", ".2f"),
    ("fusion_n_rejected_plausibility_per_frame", "rejected/frame", ".2f"),
    ("honest_rejected_per_frame", "honest rej./frame", ".2f"),
    ("hard_brakes", "hard brakes", ".1f"),
    ("progress_m", "progress m", ".0f"),
)


def run_adversarial(job: Job) -> list[dict[str, Any]]:
    """One episode; the rows carry the ``ghosts`` recorder's ghost and rejection counts per frame."""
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
    print(f"done in {time.perf_counter() - t0:.0f} s\n")
    print(
        f"Misbehaving first sender vs plausibility checks, fusion {args.fusion} "
        f"(mean ± s.e. over {args.episodes} episodes)\n"
    )
    print(table(rows, ("scenario", "attacker", "checks"), COLUMNS))
    for r in rows:  # plot: one bar series per defence, x = scenario/attack
        r["group"] = (f"{r['group'][0]}\n{r['group'][1].replace('adversarial_', '')}", r["group"][2])
    png = bar_plot(
        rows,
        [("track_amota", "AMOTA"), ("ghost_accepted_per_frame", "ghost points / frame")],
        args.out / "adversarial.png",
        "Plausibility checks vs attacks",
    )
    print(f"\nplot: {png}" if png else "\n(matplotlib not installed: no plot)")


if __name__ == "__main__":
    main()
