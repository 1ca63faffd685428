"""The README's claims, asserted over 20 consecutive seeds from 0 (not seeds chosen by their outcome).

Each claim compares configurations on the same seeds (the same traffic), as a rate or a paired
bootstrap interval (``refpts_env.metrics.stats.paired_bootstrap``). These are the evidence behind
the README's results; the fixed-seed checks in ``test_study_*.py`` are regression checks only.
Slow (several minutes on 2 cores): ``pytest -m slow``.
"""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.metrics.stats import paired_bootstrap
from refpts_env.sweep import Axis, SweepSpec, run_sweep

pytestmark = pytest.mark.slow

SEEDS = 20  # consecutive, from 0


def _by_fusion(rows: list[dict], key: str) -> dict[str, np.ndarray]:
    """``{fusion: values in seed order}``."""
    out: dict[str, list[tuple[int, float]]] = {}
    for r in rows:
        out.setdefault(r["fusion"], []).append((r["seed"], float(r[key])))
    return {f: np.array([v for _, v in sorted(vals)]) for f, vals in out.items()}


@pytest.fixture(scope="module")
def closed_loop() -> dict[str, list[dict]]:
    """The closed-loop study's setting: the ego drives on its own tracks, the senders on ground truth."""
    out = {}
    for scenario in ("occluded_stop", "intersection"):
        spec = SweepSpec(
            (scenario,),
            (Axis("fusion", ("none", "refpts")),),
            {"control.action": "continuous"},
            episodes=SEEDS,
            policy="planner",
            sender_policy="oracle",
        )
        out[scenario] = run_sweep(spec, workers=2)
    return out


@pytest.mark.parametrize("scenario", ["occluded_stop", "intersection"])
def test_reference_points_at_least_halve_collisions(closed_loop, scenario: str) -> None:
    coll = _by_fusion(closed_loop[scenario], "collisions")
    assert coll["none"].sum() >= 3, f"the scenario must make the ego-only stack collide ({coll['none']})"
    assert coll["refpts"].sum() <= 0.5 * coll["none"].sum(), coll


@pytest.mark.parametrize("scenario", ["occluded_stop", "intersection"])
def test_reference_points_bring_the_plan_closer_to_the_oracle(closed_loop, scenario: str) -> None:
    l2 = _by_fusion(closed_loop[scenario], "plan_l2_oracle_3s_m")
    ci = paired_bootstrap(l2["none"], l2["refpts"])
    assert ci.hi < 0.0, f"L2 at 3 s, refpts - none: {ci}"


@pytest.fixture(scope="module")
def tracking() -> list[dict]:
    """The tracking study's setting: the oracle drives every vehicle, so the variants see the same scenes."""
    spec = SweepSpec(("intersection",), (Axis("fusion", ("none", "refpts")),), {}, episodes=SEEDS, policy="oracle")
    return run_sweep(spec, workers=2)


def test_reference_points_lift_amota_at_the_occluded_intersection(tracking) -> None:
    amota = _by_fusion(tracking, "track_amota")
    ci = paired_bootstrap(amota["none"], amota["refpts"])
    assert ci.lo > 0.0, f"AMOTA, refpts - none: {ci}"
    recall = _by_fusion(tracking, "track_recall")
    assert paired_bootstrap(recall["none"], recall["refpts"]).lo > 0.0
