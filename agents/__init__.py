"""Driving policies: the policy interface, the rule-based planner on fused tracks and the oracle."""

from .base import (
    ACCEL_MAX,
    ACCEL_MIN,
    DISCRETE_ACTION_NAMES,
    FASTER,
    KEEP,
    LANE_CMD_THRESHOLD,
    LEFT,
    PLAN_TIMES,
    RIGHT,
    SLOWER,
    Policy,
    PolicyOutput,
    as_policy,
    continuous_action,
    to_discrete,
)
from .oracle import OraclePlanner
from .rule_planner import PlannerConfig, RulePlanner, acc_accel, idm_accel

__all__ = [
    "ACCEL_MAX",
    "ACCEL_MIN",
    "DISCRETE_ACTION_NAMES",
    "FASTER",
    "KEEP",
    "LANE_CMD_THRESHOLD",
    "LEFT",
    "PLAN_TIMES",
    "RIGHT",
    "SLOWER",
    "OraclePlanner",
    "PlannerConfig",
    "Policy",
    "PolicyOutput",
    "RulePlanner",
    "acc_accel",
    "as_policy",
    "continuous_action",
    "idm_accel",
    "to_discrete",
]
