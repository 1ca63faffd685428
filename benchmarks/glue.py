"""Per-frame glue of ``env.step``: metrics, observation, infos, reward (prints figures; nothing is asserted).

The SUMO ``highway`` scenario, full pipeline, 4 agents (``env_step.scenario("sumo", "full")``) is
stepped with idle actions for ``--frames`` frames and every frame record is kept. The records are
then replayed, so the simulation and the perception/V2V/fusion/tracking stages cost nothing and
what is timed is only what ``env.step`` does on top of them:

* ``metrics``: ``env.recorders.observe(record)`` for every record (after one ``reset``);
* ``observation``: :func:`refpts_env.observation.observe` of every live agent of every record;
* ``infos``: :func:`refpts_env.infos.agent_info` of every live agent of every record;
* ``reward``: :func:`refpts_env.reward.outcome` and :func:`refpts_env.reward.reward` of every live agent;
* ``env.step (replay)``: the whole ``env.step`` with the backend and the pipeline replaced by
  the recorded worlds and records (everything above plus action decoding, the decisions and the
  result dicts).

Every figure is microseconds of CPU time (``time.process_time``: a shared, loaded machine
deschedules the process, which wall time would count) per frame, best of ``--repeats`` passes
over the records.

A/B: ``--compare PYTHON`` runs this script again under another interpreter (e.g. the main
checkout's venv, which imports the unchanged code) alternately with this one, ``--rounds`` times,
and prints both columns and their ratio (best over the rounds of each side). Run it from outside
the repository so that each interpreter imports its own installed ``refpts_env``::

    cd /tmp && python /path/to/benchmarks/glue.py --compare ../other-venv/bin/python

Run: ``python benchmarks/glue.py [--frames 150] [--repeats 5] [--compare PYTHON] [--rounds 3] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

from env_step import scenario

from refpts_env.env import RefPtsParallelEnv, parallel_env
from refpts_env.infos import agent_info
from refpts_env.observation import observe
from refpts_env.reward import outcome, reward

FIGURES = ("metrics", "observation", "infos", "reward", "env.step (replay)")


def record_run(env: RefPtsParallelEnv, frames: int, seed: int) -> list[tuple[Any, Any]]:
    """Step ``env`` with idle actions; ``(actions, record)`` per frame, the reset frame first (actions None)."""
    env.reset(seed=seed)
    out: list[tuple[Any, Any]] = [(None, env.record)]
    while len(out) <= frames and env.agents:
        act = dict.fromkeys(env.agents, 0)
        env.step(act)
        out.append((act, env.record))
    return out


class _ReplayBackend:
    """Stands in for the backend: ``step`` hands out the recorded worlds in order."""

    def __init__(self, worlds: list[Any]) -> None:
        self.worlds, self.k = worlds, 0

    def step(self, control: Any, n_steps: int = 1) -> Any:
        self.k += 1
        return self.worlds[self.k]

    def remove_agent(self, index: int) -> None:
        pass


class _ReplayPipeline:
    """Stands in for the pipeline: ``run`` hands out the recorded records in order."""

    def __init__(self, records: list[Any]) -> None:
        self.records, self.k = records, 0

    def run(self, index: int, world: Any, alive: Any, decisions: Any) -> Any:
        self.k += 1
        return self.records[self.k]


def _best(fn: Callable[[], None], repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def measure(frames: int, repeats: int, seed: int) -> dict[str, float]:
    """Microseconds per frame of each figure (see the module docstring)."""
    cfg = scenario("sumo", "full")
    env = parallel_env(cfg)
    try:
        run = record_run(env, frames, seed)
        records = [r for _, r in run]
        n = len(records) - 1  # stepped frames
        recs = env.recorders
        ocfg = cfg.observation
        live = [[i for i in range(len(cfg.agents)) if r.agents[i].alive] for r in records]

        def forget() -> None:
            # Records memoize what the recorders derive from them (FrameRecord.derived, where it exists):
            # every timed pass starts from fresh records, as the env's frames do.
            for r in records:
                getattr(r, "_derived", {}).clear()

        def metrics() -> None:
            forget()
            recs.reset(seed)
            for r in records:
                recs.observe(r)

        def observation() -> None:
            for r, idx in zip(records[1:], live[1:], strict=True):
                for i in idx:
                    observe(ocfg, r, i)

        def infos() -> None:
            for prev, r, idx in zip(records[:-1], records[1:], live[1:], strict=True):
                for i in idx:
                    agent_info(r, i, float(prev.world.agents.odometer[i]))

        def rewards() -> None:
            rc, dt = cfg.reward, cfg.frame_dt
            for prev, r, idx in zip(records[:-1], records[1:], live[1:], strict=True):
                for i in idx:
                    reward(rc, dt, prev, r, i, outcome(prev, r, i))

        out = {
            "metrics": _best(metrics, repeats),
            "observation": _best(observation, repeats),
            "infos": _best(infos, repeats),
            "reward": _best(rewards, repeats),
        }
        real_backend, real_pipeline = env._backend, env._pipeline
        worlds = [r.world for r in records]
        actions = [a for a, _ in run[1:]]

        def replay() -> float:
            # The state reset() leaves (without restarting SUMO); the replayed records follow.
            env._backend, env._pipeline = _ReplayBackend(worlds), _ReplayPipeline(records)
            env._alive = records[0].world.agents.present.astype(bool).copy()
            env._plans = {}
            env._record = records[0]
            env.agents = [a for k, a in enumerate(env.possible_agents) if env._alive[k]]
            forget()
            env._recorders.reset(seed)
            env._recorders.observe(records[0])
            total = 0.0
            for act in actions:
                t0 = time.process_time()
                env.step(act)
                total += time.process_time() - t0
            return total

        out["env.step (replay)"] = min(replay() for _ in range(repeats))
        env._backend, env._pipeline = real_backend, real_pipeline
    finally:
        env.close()
    return {k: 1e6 * v / n for k, v in out.items()} | {"frames": float(n)}


def _table(cols: dict[str, dict[str, float]]) -> None:
    names = list(cols)
    print(f"{'figure (us/frame)':<20} " + " ".join(f"{c:>12}" for c in names) + ("  ratio" if len(names) == 2 else ""))
    for k in FIGURES:
        vals = [cols[c][k] for c in names]
        line = f"{k:<20} " + " ".join(f"{v:12.1f}" for v in vals)
        if len(vals) == 2:
            line += f"  {vals[1] / vals[0]:5.2f}x"
        print(line)


def main() -> None:
    """Print the glue figures, optionally against another interpreter's ``refpts_env``."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compare", metavar="PYTHON", help="also run under this interpreter (the baseline column)")
    ap.add_argument("--rounds", type=int, default=3, help="alternate baseline/this runs, best of each")
    ap.add_argument("--json", action="store_true", help="print one JSON object (used by --compare)")
    args = ap.parse_args()
    if args.json:
        print(json.dumps(measure(args.frames, args.repeats, args.seed)))
        return
    if not args.compare:
        res = measure(args.frames, args.repeats, args.seed)
        n = res["frames"]
        print(f"glue benchmark: sumo highway, full pipeline, 4 agents, {n:.0f} frames, best of {args.repeats}")
        _table({"this": res})
        return
    argv = [__file__, "--json", "--frames", str(args.frames), "--repeats", str(args.repeats), "--seed", str(args.seed)]
    best: dict[str, dict[str, float]] = {"baseline": {}, "this": {}}
    # The baseline interpreter imports its own installed refpts_env: no PYTHONPATH pointing at this checkout.
    base_env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    for _ in range(args.rounds):
        for side, py, env in (("baseline", args.compare, base_env), ("this", sys.executable, None)):
            out = subprocess.run([py, *argv], check=True, capture_output=True, text=True, env=env).stdout
            res = json.loads(out)
            for k, v in res.items():
                best[side][k] = min(best[side].get(k, float("inf")), v)
    print(
        f"glue benchmark: sumo highway, full pipeline, 4 agents, {best['this']['frames']:.0f} frames; "
        f"best of {args.repeats} passes x {args.rounds} alternating rounds\n"
        f"baseline: {args.compare}; this: {sys.executable}"
    )
    _table(best)


if __name__ == "__main__":
    main()
