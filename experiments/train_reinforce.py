"""Train a small torch policy with REINFORCE on fused-track observations (needs the ``learn`` extra).

A minimal, readable loop showing the env serves RL: every connected agent shares one
Gaussian MLP policy over the flattened observation (parameter sharing), episodes are
collected with the full perception -> V2V -> fusion -> tracking pipeline, and the
policy is then evaluated with :func:`refpts_env.rollout` beside the rule planner.

    python experiments/train_reinforce.py --scenario highway --backend highway_env --iterations 5
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from refpts_env import parallel_env, rollout
from refpts_env.learn import GaussianMLPPolicy, TorchPolicy, reinforce_update
from refpts_env.wrappers import flatten_obs


def collect(env, module: GaussianMLPPolicy, seed: int, gen: torch.Generator) -> list[tuple]:
    """One episode; returns (obs, actions, rewards) per agent."""
    obs, _ = env.reset(seed=seed)
    traj = {a: ([], [], []) for a in env.agents}
    policy = TorchPolicy(module, deterministic=False, generator=gen)
    while env.agents:
        actions = {a: policy.predict(obs[a])[0] for a in env.agents}
        for a, act in actions.items():
            traj[a][0].append(flatten_obs(obs[a]))
            traj[a][1].append(act)
        obs, rew, _, _, _ = env.step(actions)
        for a, r in rew.items():
            traj[a][2].append(r)
    return [(np.array(o), np.array(ac), np.array(r)) for o, ac, r in traj.values() if r]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scenario", default="highway")
    p.add_argument("--backend", default="highway_env")
    p.add_argument("--fusion", default="refpts_v")
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--episodes-per-iter", type=int, default=2)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.manual_seed(args.seed)
    env = parallel_env(
        args.scenario,
        backend=args.backend,
        fusion=args.fusion,
        duration_s=args.seconds,
        **{"control.action": "continuous"},
    )
    module = GaussianMLPPolicy(env.cfg.observation.max_objects)
    opt = torch.optim.Adam(module.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(args.seed)
    try:
        for it in range(args.iterations):
            eps = []
            for k in range(args.episodes_per_iter):
                eps += collect(env, module, args.seed + 1000 * it + k, gen)
            loss = reinforce_update(module, opt, eps)
            mean_ret = np.mean([r.sum() for _, _, r in eps])
            print(f"iter {it}: mean return {mean_ret:8.2f}  loss {loss:8.3f}")
        for name, pol in (("torch policy", TorchPolicy(module)), ("rule planner", "planner")):
            rows = rollout(env, pol, episodes=2, seed=10_000)
            print(
                f"{name:13s} return {np.mean([r['return'] for r in rows]):8.2f}  "
                f"collisions {sum(r['collisions'] for r in rows):.0f}  "
                f"progress {np.mean([r['progress_m'] for r in rows]):6.1f} m"
            )
    finally:
        env.close()


if __name__ == "__main__":
    main()
