"""The runner: drive every agent with its policy, collect every metric, return tidy rows.

``rollout(env, policies, episodes, seed)`` works with any policy that fits the common
interface (:func:`refpts_env.agents.as_policy`): the rule planner on fused tracks, the
oracle on ground truth, an RL model with ``predict``, or a plain function.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from refpts_env.agents import OraclePlanner, Policy, PolicyOutput, RulePlanner, as_policy, to_discrete
from refpts_env.env import RefPtsParallelEnv
from refpts_env.metrics.planning import Boxes, PlanningMetricsConfig, PlanningRecorder

PolicySpec = str | Policy | Callable[..., Any] | Any


def _make_policy(spec: PolicySpec, env: RefPtsParallelEnv) -> tuple[Policy, bool]:
    """A policy and whether it is fed ground truth (the oracle)."""
    if isinstance(spec, str):
        if spec == "planner":
            return RulePlanner(env.cfg.planner), False
        if spec == "oracle":
            return OraclePlanner(env.cfg.planner), True
        raise ValueError(f"unknown policy name {spec!r}; use 'planner', 'oracle', or pass a policy object")
    if isinstance(spec, OraclePlanner):
        return spec, True
    return as_policy(spec), False


def rollout(
    env: RefPtsParallelEnv,
    policies: PolicySpec | Mapping[str, PolicySpec] = "planner",
    episodes: int = 1,
    seed: int = 0,
    *,
    evaluate_planning: bool = True,
    on_frame: Callable[[RefPtsParallelEnv], None] | None = None,
    all_agents: bool = False,
) -> list[dict[str, Any]]:
    """Run episodes and return one row of metrics per (episode, evaluated ego).

    Args:
        env: the environment (reset here with ``seed + episode``).
        policies: one policy for every agent, or a mapping agent name -> policy. A policy
            is ``"planner"`` (rule planner on the agent's own observation), ``"oracle"`` (the
            same planner on ground truth), or any object :func:`as_policy` accepts.
        episodes: number of episodes.
        seed: seed of the first episode.
        evaluate_planning: compare each ego's plan with the oracle's plan from the same state
            (L2 at 1/2/3 s, both conventions) and test it against ground-truth futures.
        on_frame: called after every reset and step (e.g. to grab ``env.render()``).
        all_agents: also return a row per sender (identifiers, frames alive, return, distance,
            whether it collided, bytes it sent); the ego rows carry the full metrics.

    Returns:
        Rows (dicts of scalars) with identifiers, return, steps, wall time, and every
        tracking / detection / communication / safety / planning metric of the ego.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    names = env.possible_agents
    specs = dict(policies) if isinstance(policies, Mapping) else dict.fromkeys(names, policies)
    unknown = set(specs) - set(names)
    if unknown:
        raise KeyError(f"policies for unknown agents {sorted(unknown)}; agents: {names}")
    built = {a: _make_policy(specs.get(a, "planner"), env) for a in names}
    egos = [a.name for a in env.cfg.agents if a.role == "ego"]
    discrete = env.cfg.control.action == "discrete"
    c = env.cfg.control
    rows: list[dict[str, Any]] = []
    for ep in range(episodes):
        for pol, _ in built.values():
            pol.reset()
        oracles = {a: OraclePlanner(env.cfg.planner) for a in egos} if evaluate_planning else {}
        precs = {a: PlanningRecorder(PlanningMetricsConfig()) for a in egos} if evaluate_planning else {}
        t0 = time.perf_counter()
        obs, infos = env.reset(seed=seed + ep)
        if on_frame:
            on_frame(env)
        returns = dict.fromkeys(names, 0.0)
        steps = 0
        alive_frames = dict.fromkeys(names, 0)
        collided = dict.fromkeys(names, False)
        sent = dict.fromkeys(names, 0)
        last_info: dict[str, dict] = {a: infos.get(a, {}) for a in names}
        while env.agents:
            actions = {}
            for a in env.agents:
                pol, uses_gt = built[a]
                out: PolicyOutput = pol(env.oracle_observation(a) if uses_gt else obs[a])
                act = out.action
                if discrete and not isinstance(act, (int, np.integer)):
                    act = to_discrete(act, c.faster_accel, c.slower_accel)
                elif not discrete and isinstance(act, (int, np.integer)):
                    raise TypeError(f"policy of {a!r} returned a discrete action for a continuous env")
                actions[a] = act
                env.record_plan(a, out.plan)
                if a in precs:
                    world = env.world
                    i = env.possible_agents.index(a)
                    oracle_plan = oracles[a](env.oracle_observation(a)).plan
                    ego_id = int(world.ids[world.agent_rows[i]])
                    precs[a].add_frame(
                        world.time,
                        out.plan,
                        oracle_plan,
                        world.agent_pose(i),
                        Boxes.from_world(world, exclude_ids=(ego_id,)),
                    )
            obs, rew, _term, _trunc, infos = env.step(actions)
            steps += 1
            for a, r in rew.items():
                returns[a] += r
                last_info[a] = infos[a]
                alive_frames[a] += 1
                collided[a] |= bool(infos[a].get("collision", False))
                sent[a] += int(infos[a].get("comm", {}).get("bytes_sent", 0))
            if on_frame:
                on_frame(env)
        wall = time.perf_counter() - t0
        metrics = env.episode_metrics()
        for a in names if all_agents else egos:
            row: dict[str, Any] = {
                "scenario": env.cfg.name,
                "backend": env.cfg.backend.kind,
                "fusion": env.cfg.fusion.method,
                "policy": type(built[a][0]).__name__,
                "episode": ep,
                "seed": seed + ep,
                "agent": a,
                "role": "ego" if a in egos else "sender",
                "frames": alive_frames[a],
                "return": returns[a],
                "wall_s": wall,
                "frames_per_s": steps / wall if wall > 0 else float("nan"),
            }
            if a not in egos:
                row["progress_m"] = float(last_info[a].get("odometer", float("nan")))
                row["collisions"] = float(collided[a])
                row["comm_bytes_per_frame_tx"] = sent[a] / max(alive_frames[a], 1)
            row.update(metrics.get(a, {}))
            if a in precs:
                row.update({f"plan_{k}": v for k, v in precs[a].summary().items()})
            rows.append(row)
    return rows
