"""Driving policies for refpts-env: the rule-based planner on fused tracks, and the oracle.

Import name ``refpts_agents`` (the folder ``agents/`` of the repository). It depends on the
env's interfaces (:mod:`refpts_env.policies`, :mod:`refpts_env.control`,
:mod:`refpts_env.observation`); the env never imports it. The runner finds the two named
policies through the ``refpts_env.policies`` entry points:

* ``"planner"`` (:func:`planner`): :class:`RulePlanner` on the agent's own observation;
* ``"oracle"`` (:func:`oracle`): the same planner, configured identically, fed ground truth.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .car_following import acc_accel, idm_accel
from .rule_planner import PlannerConfig, RulePlanner

if TYPE_CHECKING:
    from refpts_env.scenario import ScenarioConfig


def planner(cfg: ScenarioConfig, agent: str) -> RulePlanner:
    """The rule planner the scenario configures, for ``agent`` (entry point ``planner``)."""
    del agent  # one configuration for every agent
    return RulePlanner.for_scenario(cfg)


def oracle(cfg: ScenarioConfig, agent: str) -> RulePlanner:
    """The oracle: the same planner, fed ground truth by the runner (entry point ``oracle``)."""
    del agent
    return RulePlanner.for_scenario(cfg, ground_truth=True)


__all__ = ["PlannerConfig", "RulePlanner", "acc_accel", "idm_accel", "oracle", "planner"]
