"""The oracle planner: the rule-based planner, configured identically, driven by ground truth.

It is *the same class*: what makes it an oracle is its input. Feed it
``env.oracle_observation(agent)`` (the observation the agent would have with perfect
perception, same layout as the tracked one) instead of the agent's fused-track observation::

    planner, oracle = RulePlanner(cfg), OraclePlanner(cfg)
    out = planner(obs[agent])                          # what the agent does
    ref = oracle(env.oracle_observation(agent))        # the reference plan for the metrics

Keep one oracle instance per agent (it tracks its own lane-change state) and reset it with
the agent's planner. Its plans are the reference of the L2 and the mask of the open-loop
collision metric in :mod:`refpts_env.metrics.planning`.
"""

from __future__ import annotations

from .rule_planner import PlannerConfig, RulePlanner


class OraclePlanner(RulePlanner):
    """:class:`RulePlanner` meant to be fed ``env.oracle_observation(agent)`` (ground truth).

    Args:
        cfg: the planner configuration; pass the same one as the evaluated planner so that the
            only difference between the two is perception.
    """

    def __init__(self, cfg: PlannerConfig | None = None) -> None:
        super().__init__(cfg)
