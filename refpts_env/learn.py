"""Torch policies for the env (optional extra ``learn``: ``pip install '.[learn]'``).

:class:`GaussianMLPPolicy` maps a flattened observation (:func:`refpts_env.wrappers.flatten_obs`)
to a diagonal Gaussian over the continuous action ``[accel, lane_cmd]``; :class:`TorchPolicy`
gives it the SB3-style ``predict`` interface, so it plugs into
:func:`refpts_env.rollout` like any other policy. :func:`reinforce_update` is a minimal
policy-gradient step (REINFORCE with a mean baseline), a building block only: it is not a
trainer. For training, see ``experiments/ppo_occluded_stop.py`` (CleanRL-style PPO that learns a
stated task) or SB3 / RLlib on the Gymnasium ids and the ``fixed_agents`` parallel env.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from refpts_env.wrappers import flat_size, flatten_obs


class GaussianMLPPolicy(nn.Module):
    """MLP -> mean of a diagonal Gaussian over ``[accel, lane_cmd]``, learned log-std.

    Args:
        max_objects: rows of the observation table (fixes the input size).
        hidden: hidden layer widths.
        accel_range: (min, max) acceleration the mean is squashed into, m/s^2.
    """

    def __init__(
        self, max_objects: int, hidden: Sequence[int] = (128, 128), accel_range: tuple[float, float] = (-8.0, 3.0)
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        n_in = flat_size(max_objects)
        for h in hidden:
            layers += [nn.Linear(n_in, h), nn.Tanh()]
            n_in = h
        layers.append(nn.Linear(n_in, 2))
        self.net = nn.Sequential(*layers)
        self.log_std = nn.Parameter(torch.full((2,), -0.5))
        lo, hi = accel_range
        self.register_buffer("scale", torch.tensor([(hi - lo) / 2, 1.0]))
        self.register_buffer("offset", torch.tensor([(hi + lo) / 2, 0.0]))

    def distribution(self, x: torch.Tensor) -> torch.distributions.Normal:
        """Action distribution for a batch of flat observations."""
        mean = torch.tanh(self.net(x)) * self.scale + self.offset
        return torch.distributions.Normal(mean, self.log_std.exp() * self.scale)


class TorchPolicy:
    """SB3-style wrapper: ``predict(obs) -> (action, None)`` for one agent's dict observation.

    Args:
        module: the network.
        deterministic: act with the mean instead of sampling.
        generator: torch generator for sampling (seed it for reproducible stochastic runs).
    """

    def __init__(
        self, module: GaussianMLPPolicy, deterministic: bool = True, generator: torch.Generator | None = None
    ) -> None:
        self.module = module
        self.deterministic = deterministic
        self.generator = generator

    def predict(self, obs: Mapping[str, np.ndarray], deterministic: bool | None = None) -> tuple[np.ndarray, None]:
        """The action for one observation (float32 (2,))."""
        det = self.deterministic if deterministic is None else deterministic
        with torch.no_grad():
            d = self.module.distribution(torch.from_numpy(flatten_obs(obs))[None])
            a = d.mean if det else d.mean + d.stddev * torch.randn(d.mean.shape, generator=self.generator)
        return a[0].numpy().astype(np.float32), None


def reinforce_update(
    module: GaussianMLPPolicy,
    optimizer: torch.optim.Optimizer,
    episodes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    gamma: float = 0.99,
) -> float:
    """One REINFORCE step over collected episodes.

    Args:
        module: the policy network.
        optimizer: its optimizer.
        episodes: per agent-episode, (flat observations (T, D), actions (T, 2), rewards (T,)).
        gamma: discount factor.

    Returns:
        The loss value.
    """
    obs, acts, rets = [], [], []
    for o, a, r in episodes:
        g = np.zeros(len(r))
        acc = 0.0
        for t in range(len(r) - 1, -1, -1):
            acc = r[t] + gamma * acc
            g[t] = acc
        obs.append(o)
        acts.append(a)
        rets.append(g)
    ret = torch.as_tensor(np.concatenate(rets), dtype=torch.float32)
    adv = (ret - ret.mean()) / (ret.std() + 1e-8) if ret.numel() > 1 else ret - ret.mean()
    d = module.distribution(torch.as_tensor(np.concatenate(obs), dtype=torch.float32))
    logp = d.log_prob(torch.as_tensor(np.concatenate(acts), dtype=torch.float32)).sum(-1)
    loss = -(logp * adv).mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return float(loss.detach())
