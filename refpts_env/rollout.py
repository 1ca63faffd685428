"""The runner: drive every agent with its policy, collect every metric, return tidy rows.

``rollout(env, policies, episodes, seed)`` works with any policy that fits the common
interface (:func:`refpts_env.policies.as_policy`): a named policy (``"planner"``: the rule
planner on fused tracks; ``"oracle"``: the same planner on ground truth), an RL model with
``predict``, or a plain function. A model whose ``observation_space`` is the flat ``Box`` of
:func:`refpts_env.wrappers.flat_space` (SB3 trained on
:class:`~refpts_env.wrappers.FlatObservationEnv`) gets flattened observations; a model trained
on a Gymnasium env with its own wrappers plugs in through
:class:`refpts_env.single_agent.GymPolicy`. The metrics come from the env's recorders
(:mod:`refpts_env.metrics.recorders`); the runner adds identifiers, returns and, for the
planning metrics, the reference (oracle) plan of every ego on every frame.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from gymnasium import spaces

from refpts_env.env import RefPtsParallelEnv
from refpts_env.policies import Policy, PolicyOutput, as_policy, make_policy, observes_ground_truth
from refpts_env.wrappers import flat_space, flatten_obs

PolicySpec = str | Policy | Callable[..., Any] | Any


@dataclass
class _Driver:
    """One agent's policy, what it is called in the rows, and where its observation comes from."""

    policy: Policy
    label: str
    ground_truth: bool


@dataclass
class _Tally:
    """Per-agent counts of one episode that the rows report beside the recorders' metrics."""

    returns: dict[str, float]
    frames: dict[str, int]
    collided: dict[str, bool]
    sent: dict[str, int]
    last_info: dict[str, dict] = field(default_factory=dict)
    steps: int = 0

    @classmethod
    def start(cls, names: list[str], infos: Mapping[str, dict]) -> _Tally:
        last = {a: infos.get(a, {}) for a in names}
        return cls(
            dict.fromkeys(names, 0.0),
            dict.fromkeys(names, 0),
            dict.fromkeys(names, False),
            dict.fromkeys(names, 0),
            last,
        )

    def add(self, rewards: Mapping[str, float], infos: Mapping[str, dict]) -> None:
        self.steps += 1
        for a, r in rewards.items():
            if infos[a].get("active") is False:
                continue  # fixed_agents: a finished agent's zero frames are not its frames
            self.returns[a] += r
            self.last_info[a] = infos[a]
            self.frames[a] += 1
            self.collided[a] |= bool(infos[a].get("collision", False))
            self.sent[a] += int(infos[a].get("comm", {}).get("bytes_sent", 0))


class _FlatInput:
    """An SB3-style model trained on flat observations, fed the env's dict observations flattened."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self.observation_source = getattr(model, "observation_source", "own")

    def predict(self, obs: Mapping[str, np.ndarray], deterministic: bool = True) -> Any:
        return self.model.predict(flatten_obs(obs), deterministic=deterministic)


def _takes_flat(spec: Any, obs_space: spaces.Space) -> bool:
    """``spec`` is a model whose ``observation_space`` is the flat Box of the env's dict observations."""
    space = getattr(spec, "observation_space", None)
    if not (isinstance(space, spaces.Box) and isinstance(obs_space, spaces.Dict)) or not hasattr(spec, "predict"):
        return False
    return space.shape == flat_space(obs_space).shape


def _driver(spec: PolicySpec, env: RefPtsParallelEnv, agent: str) -> _Driver:
    if isinstance(spec, str):
        pol = make_policy(spec, env.cfg, agent)
        return _Driver(pol, spec, observes_ground_truth(pol))
    label = getattr(spec, "policy_label", None) or type(spec).__name__
    if _takes_flat(spec, env.observation_space(agent)):
        spec = _FlatInput(spec)
    pol = as_policy(spec)
    return _Driver(pol, label, observes_ground_truth(spec))


def make_drivers(env: RefPtsParallelEnv, policies: PolicySpec | Mapping[str, PolicySpec]) -> dict[str, _Driver]:
    """Every possible agent's driver: one policy for all, or a mapping agent -> policy (others: ``"planner"``).

    Raises:
        KeyError: naming them, for policies of agents the env does not have.
    """
    names = env.possible_agents
    specs = dict(policies) if isinstance(policies, Mapping) else dict.fromkeys(names, policies)
    unknown = set(specs) - set(names)
    if unknown:
        raise KeyError(f"policies for unknown agents {sorted(unknown)}; agents: {names}")
    return {a: _driver(specs.get(a, "planner"), env, a) for a in names}


def act(
    env: RefPtsParallelEnv,
    obs: Mapping[str, Any],
    drivers: Mapping[str, _Driver],
    references: Mapping[str, Policy],
    agents: list[str] | None = None,
) -> dict[str, Any]:
    """Actions of ``agents`` (default: every live agent) on the current frame, each from its driver.

    Args:
        env: the env (its control interface; ground truth for drivers that ask for it).
        obs: the agents' observations of the current frame.
        drivers: from :func:`make_drivers`.
        references: per ego, the reference (oracle) policy; when given, every plan (and the
            ego's reference plan) is reported to the env for the planning metrics.
        agents: the agents to act for (default: ``env.live_agents``, the agents still driving).
    """
    control = env.cfg.control
    discrete = control.action == "discrete"
    actions = {}
    for a in env.live_agents if agents is None else agents:
        d = drivers[a]
        out: PolicyOutput = d.policy(env.oracle_observation(a) if d.ground_truth else obs[a])
        action = out.action
        if discrete and not isinstance(action, (int, np.integer)):
            action = control.to_discrete(action)
        elif not discrete and isinstance(action, (int, np.integer)):
            raise TypeError(f"policy of {a!r} returned a discrete action for a continuous env")
        actions[a] = action
        if references:
            ref = references[a](env.oracle_observation(a)).plan if a in references else None
            env.record_plan(a, out.plan, ref)
    return actions


def _rows(
    env: RefPtsParallelEnv,
    drivers: Mapping[str, _Driver],
    tally: _Tally,
    episode: int,
    seed: int,
    wall: float,
    all_agents: bool,
) -> list[dict[str, Any]]:
    metrics = env.episode_metrics()
    egos = env.ego_agents
    roles = {spec.name: spec.role for spec in env.cfg.agents}
    rows = []
    for a in env.possible_agents if all_agents else egos:
        row: dict[str, Any] = {
            "scenario": env.cfg.name,
            "backend": env.cfg.backend.kind,
            "fusion": env.cfg.fusion.method,
            "policy": drivers[a].label,
            "episode": episode,
            "seed": seed,
            "agent": a,
            "role": "ego" if a in egos else roles[a],
            "frames": tally.frames[a],
            "return": tally.returns[a],
            "wall_s": wall,
            "frames_per_s": tally.steps / wall if wall > 0 else float("nan"),
        }
        if a not in egos:
            row["progress_m"] = float(tally.last_info[a].get("odometer", float("nan")))
            row["collisions"] = float(tally.collided[a])
            row["comm_bytes_per_frame_tx"] = tally.sent[a] / max(tally.frames[a], 1)
        row.update(metrics.get(a, {}))
        rows.append(row)
    return rows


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
        policies: one policy for every agent, or a mapping agent name -> policy (agents not
            named get ``"planner"``). A policy is a registered name (``"planner"``: the rule
            planner on the agent's own observation; ``"oracle"``: the same planner on ground
            truth) or any object :func:`~refpts_env.policies.as_policy` accepts (an SB3 model
            trained on flat observations gets them flattened; a ``policy_label`` attribute names
            the policy in the rows, else its type name does).
        episodes: number of episodes.
        seed: seed of the first episode.
        evaluate_planning: report every agent's plan to the env and compute each ego's reference
            plan (the oracle's, from the same state) every frame, so the rows carry the planning
            metrics (L2 at 1/2/3 s in both conventions, open-loop plan collisions). Costs one
            oracle call per ego and frame.
        on_frame: called after every reset and step (e.g. to grab ``env.render()``).
        all_agents: also return a row per sender (identifiers, frames alive, return, distance,
            whether it collided, bytes it sent); the ego rows carry the full metrics.

    Returns:
        Rows (dicts of scalars) with identifiers, return, steps, wall time, and every metric the
        scenario's recorders produce for the ego.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    names = env.possible_agents
    drivers = make_drivers(env, policies)
    rows: list[dict[str, Any]] = []
    for ep in range(episodes):
        for d in drivers.values():
            d.policy.reset()
        references = {a: make_policy("oracle", env.cfg, a) for a in env.ego_agents} if evaluate_planning else {}
        t0 = time.perf_counter()
        obs, infos = env.reset(seed=seed + ep)
        if on_frame:
            on_frame(env)
        tally = _Tally.start(names, infos)
        while env.agents:
            actions = act(env, obs, drivers, references)
            obs, rew, _term, _trunc, infos = env.step(actions)
            tally.add(rew, infos)
            if on_frame:
                on_frame(env)
        rows += _rows(env, drivers, tally, ep, seed + ep, time.perf_counter() - t0, all_agents)
    return rows
