"""Planner benchmark mode: any set of policies on identical seeded traffic, every metric side by side.

:func:`benchmark` runs each policy on the same scenario and the same seeds (``seed .. seed +
episodes - 1``), driving the evaluated egos (the other agents keep the policy ``others``, the rule
planner by default), through :func:`refpts_env.rollout`, so every policy is scored by the same
recorders. Traffic, detector noise and packet loss come from the seed, so each episode starts
identically for every policy; from there the closed loop reacts to what the ego does.

:func:`summarize` gives per policy and metric the mean and standard error over episodes and,
against a reference policy, the mean paired difference (episode by episode, same seed) with a 95 %
t-interval; :func:`markdown_table` prints the metrics side by side. A policy is anything the runner
accepts, or, by name (:func:`resolve_policy`), a registered policy (``"planner"``, ``"oracle"``) or
``"package.module:factory"`` with ``factory(cfg, agent) -> policy``, such as
``"refpts_env.benchmarking:keep_speed"``.

    python experiments/planner_benchmark.py --scenario occluded_stop \\
        --policies planner,oracle,refpts_env.benchmarking:keep_speed
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from refpts_env.env import parallel_env
from refpts_env.policies import PolicyOutput, registered_policies
from refpts_env.rollout import PolicySpec, rollout
from refpts_env.scenario import ScenarioConfig

#: Row keys that identify a run rather than measure it (not summarized).
ID_KEYS: frozenset[str] = frozenset({"episode", "seed", "wall_s", "frames_per_s"})


class KeepSpeed:
    """Baseline: never brakes, never changes lanes (acceleration 0); shows what the scenario costs a careless driver."""

    def __init__(self, cfg: ScenarioConfig) -> None:
        self._action = cfg.control.make_action(0.0, 0)

    def __call__(self, obs: Mapping[str, np.ndarray]) -> PolicyOutput:
        del obs
        return PolicyOutput(self._action)

    def reset(self) -> None:
        """Stateless."""


def keep_speed(cfg: ScenarioConfig, agent: str) -> KeepSpeed:
    """Factory of :class:`KeepSpeed` (``"refpts_env.benchmarking:keep_speed"``)."""
    del agent
    return KeepSpeed(cfg)


class _FromFactory:
    """A ``module:factory`` spec, built per agent when the env's config is known."""

    def __init__(self, spec: str) -> None:
        module, _, attr = spec.partition(":")
        self.spec = spec
        self.factory = getattr(importlib.import_module(module), attr)


def resolve_policy(spec: str) -> str | _FromFactory:
    """A policy given by name: a registered policy name, or ``"package.module:factory"``.

    Raises:
        ValueError: naming the registered policies, if ``spec`` is neither.
    """
    if ":" in spec:
        return _FromFactory(spec)
    if spec not in registered_policies():
        known = ", ".join(sorted(registered_policies()))
        raise ValueError(f"unknown policy {spec!r}; registered: {known}; or give package.module:factory")
    return spec


@dataclass(frozen=True)
class BenchmarkResult:
    """What :func:`benchmark` measured.

    Attributes:
        rows: one runner row per (policy, episode, ego); ``policy`` is the benchmark label.
        labels: the policies, in the order given.
    """

    rows: list[dict[str, Any]]
    labels: tuple[str, ...]


def benchmark(
    scenario: str | ScenarioConfig | Mapping[str, Any],
    policies: Mapping[str, PolicySpec],
    episodes: int = 10,
    seed: int = 0,
    *,
    others: PolicySpec = "planner",
    evaluate_planning: bool = True,
    **overrides: Any,
) -> BenchmarkResult:
    """Run every policy (driving the evaluated egos) on the same seeded episodes.

    Args:
        scenario: built-in name, TOML path, mapping or config.
        policies: label -> policy (anything :func:`refpts_env.rollout` accepts, or a name for
            :func:`resolve_policy`).
        episodes: episodes per policy (seeds ``seed`` .. ``seed + episodes - 1``).
        seed: the first seed.
        others: policy of the agents that are not evaluated egos (the senders).
        evaluate_planning: compute the planning metrics (each ego's reference plan every frame).
        **overrides: scenario overrides (``backend=``, ``fusion=``, ``duration_s=`` ...).
    """
    if not policies:
        raise ValueError("policies: give at least one")
    env = parallel_env(scenario, **overrides)
    rows: list[dict[str, Any]] = []
    try:
        egos = env.ego_agents
        for label, spec in policies.items():
            spec = resolve_policy(spec) if isinstance(spec, str) else spec
            per_agent = {}
            for a in env.possible_agents:
                s = spec if a in egos else others
                per_agent[a] = s.factory(env.cfg, a) if isinstance(s, _FromFactory) else s
            for r in rollout(env, per_agent, episodes, seed, evaluate_planning=evaluate_planning):
                r["policy_type"] = r["policy"]
                r["policy"] = label
                rows.append(r)
    finally:
        env.close()
    return BenchmarkResult(rows, tuple(policies))


def _numeric(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    keys: dict[str, None] = {}
    for r in rows:
        for k, v in r.items():
            if k not in ID_KEYS and isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
                keys[k] = None
    return list(keys)


def summarize(result: BenchmarkResult, reference: str | None = None) -> list[dict[str, Any]]:
    """Per (policy, metric): n, mean, s.e.; and the paired difference to ``reference`` (default: the first policy).

    Episodes pair by (seed, agent); a metric that is not finite in an episode (e.g. a time to
    collision without any closing vehicle) leaves that episode out of its mean and of its pairs.
    """
    ref = reference or result.labels[0]
    if ref not in result.labels:
        raise ValueError(f"reference {ref!r} is not one of {list(result.labels)}")
    by = {lab: {(r["seed"], r["agent"]): r for r in result.rows if r["policy"] == lab} for lab in result.labels}
    out = []
    for metric in _numeric(result.rows):
        for lab in result.labels:
            vals = {k: float(r.get(metric, math.nan)) for k, r in by[lab].items()}
            v = np.array([x for x in vals.values() if math.isfinite(x)])
            pairs = [
                (vals[k], float(by[ref][k].get(metric, math.nan)))
                for k in vals
                if k in by[ref] and math.isfinite(vals[k]) and math.isfinite(float(by[ref][k].get(metric, math.nan)))
            ]
            d = np.array([a - b for a, b in pairs])
            half = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else math.nan
            out.append(
                {
                    "policy": lab,
                    "metric": metric,
                    "n": int(v.size),
                    "mean": float(v.mean()) if v.size else math.nan,
                    "se": float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else math.nan,
                    "reference": ref,
                    "diff": float(d.mean()) if d.size else math.nan,
                    "diff_ci95": half,
                }
            )
    return out


def markdown_table(summary: Sequence[Mapping[str, Any]], metrics: Sequence[str] | None = None) -> str:
    """Metrics as rows, policies as columns: ``mean ± s.e.``, then ``[diff ± ci]`` against the reference."""
    labels = list(dict.fromkeys(s["policy"] for s in summary))
    names = list(dict.fromkeys(s["metric"] for s in summary)) if metrics is None else list(metrics)
    cell = {(s["policy"], s["metric"]): s for s in summary}
    ref = summary[0]["reference"] if summary else ""
    lines = [
        "| metric | " + " | ".join(labels) + " |",
        "|---|" + "---|" * len(labels),
    ]
    for m in names:
        parts = []
        for lab in labels:
            s = cell.get((lab, m))
            if s is None or s["n"] == 0:
                parts.append("–")
                continue
            txt = f"{s['mean']:.3g}" + (f" ± {s['se']:.2g}" if math.isfinite(s["se"]) else "")
            if lab != ref and math.isfinite(s["diff"]):
                txt += f" [{s['diff']:+.3g}" + (f" ± {s['diff_ci95']:.2g}]" if math.isfinite(s["diff_ci95"]) else "]")
            parts.append(txt)
        lines.append(f"| {m} | " + " | ".join(parts) + " |")
    return "\n".join(lines) + "\n"


__all__ = [
    "ID_KEYS",
    "BenchmarkResult",
    "KeepSpeed",
    "benchmark",
    "keep_speed",
    "markdown_table",
    "resolve_policy",
    "summarize",
]
