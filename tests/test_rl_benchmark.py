"""The planner benchmark mode: policies on identical seeded traffic, metrics side by side, paired differences."""

from __future__ import annotations

import math

import pytest

from refpts_env.benchmarking import benchmark, keep_speed, markdown_table, resolve_policy, summarize


def test_benchmark_runs_every_policy_on_the_same_seeds_and_pairs_the_differences() -> None:
    result = benchmark(
        "occluded_stop",
        {"planner": "planner", "keep_speed": resolve_policy("refpts_env.benchmarking:keep_speed")},
        episodes=2,
        seed=3,
        evaluate_planning=False,
        duration_s=8.0,
        **{"metrics.recorders": ("safety",)},
    )
    assert result.labels == ("planner", "keep_speed")
    assert [(r["policy"], r["seed"]) for r in result.rows] == [
        ("planner", 3),
        ("planner", 4),
        ("keep_speed", 3),
        ("keep_speed", 4),
    ]
    assert {r["policy_type"] for r in result.rows} == {"planner", "KeepSpeed"}
    summary = summarize(result)
    cell = {(s["policy"], s["metric"]): s for s in summary}
    # Keeping 24 m/s into the stopped car is a crash every time; the planner stops.
    assert cell[("keep_speed", "collisions")]["mean"] == 1.0 and cell[("planner", "collisions")]["mean"] == 0.0
    assert cell[("keep_speed", "collisions")]["diff"] == 1.0 and cell[("planner", "collisions")]["diff"] == 0.0
    by_seed = {(r["policy"], r["seed"]): r["return"] for r in result.rows}
    paired = [by_seed[("keep_speed", s)] - by_seed[("planner", s)] for s in (3, 4)]
    assert cell[("keep_speed", "return")]["diff"] == pytest.approx(sum(paired) / 2)
    assert math.isfinite(cell[("keep_speed", "return")]["diff_ci95"]) and cell[("keep_speed", "return")]["n"] == 2
    table = markdown_table(summary, ["return", "collisions"])
    assert table.splitlines()[0] == "| metric | planner | keep_speed |" and "| collisions | 0 ± 0 | 1 ± 0 [+1" in table


def test_named_policies_resolve_or_fail_naming_the_installed_ones() -> None:
    assert resolve_policy("oracle") == "oracle"
    assert resolve_policy("refpts_env.benchmarking:keep_speed").factory is keep_speed
    with pytest.raises(ValueError, match="planner"):
        resolve_policy("no_such_policy")
