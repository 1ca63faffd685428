"""The tracking study's headline, pinned: cooperation (refpts) beats the ego alone (none) on AMOTA and Recall.

Closed loop on SUMO (the rule planner drives every vehicle on its own tracks), a small fixed seed
set (seeds 0-2), episodes shorter than the study's. The margins asserted are below the ones measured
on these seeds (see the comments) so that noise-free code changes pass and a regression in
fusion, tracking, the transforms or the metrics shows. One libsumo simulation per process:
every env is closed before the next starts.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("libsumo")

from refpts_env.env import parallel_env
from refpts_env.rollout import rollout

SEEDS = (0, 1, 2)


def _mean_metrics(scenario: str, fusion: str, duration_s: float) -> dict[str, float]:
    env = parallel_env(scenario, fusion=fusion, duration_s=duration_s)
    try:
        rows = rollout(env, "planner", len(SEEDS), SEEDS[0], evaluate_planning=False)
    finally:
        env.close()
    return {k: float(np.mean([r[k] for r in rows])) for k in ("track_amota", "track_recall", "det_recall")}


@pytest.fixture(scope="module")
def results() -> dict[tuple[str, str], dict[str, float]]:
    out = {}
    for scenario, duration in DURATIONS.items():
        for fusion in ("none", "refpts"):
            out[scenario, fusion] = _mean_metrics(scenario, fusion, duration)
    return out


DURATIONS = {"intersection": 20.0, "highway": 20.0, "occluded_stop": 26.0}
# Measured on seeds 0-2 (scenarios as of this test's writing): intersection AMOTA 0.921 -> 0.982,
# Recall 0.941 -> 0.993; highway AMOTA 0.929 -> 0.951, Recall 0.940 -> 0.973; occluded_stop (60 m
# lidar ego, long-range lidar sender) AMOTA 0.935 -> 0.963, Recall 0.978 -> 0.998. Asserted: about half.
MARGINS = {
    "intersection": (0.03, 0.025),
    "highway": (0.01, 0.015),
    "occluded_stop": (0.012, 0.01),
}


@pytest.mark.parametrize("scenario", sorted(MARGINS))
def test_refpts_beats_none(results, scenario):
    none, coop = results[scenario, "none"], results[scenario, "refpts"]
    d_amota, d_recall = MARGINS[scenario]
    assert coop["track_amota"] >= none["track_amota"] + d_amota, (none, coop)
    assert coop["track_recall"] >= none["track_recall"] + d_recall, (none, coop)
    # Cooperation adds objects the ego cannot see: the fused detections' recall rises too.
    assert coop["det_recall"] > none["det_recall"], (none, coop)


def test_metrics_are_sane(results):
    for (scenario, fusion), m in results.items():
        assert 0.3 < m["track_amota"] <= 1.0, (scenario, fusion, m)
        assert 0.3 < m["track_recall"] <= 1.0, (scenario, fusion, m)
