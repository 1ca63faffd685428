"""The tracking study's headline, pinned: cooperation (refpts) beats the ego alone (none) on AMOTA and Recall.

Paired, as the study's table: the oracle (the rule planner on ground truth) drives every vehicle,
so ``none`` and ``refpts`` see identical scenes and differ only in perception; SUMO, a small fixed
seed set (seeds 0-2), episodes shorter than the study's. The margins asserted are below the ones measured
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


def _mean_metrics(scenario: str, fusion: str, duration_s: float, episodes: int) -> dict[str, float]:
    env = parallel_env(scenario, fusion=fusion, duration_s=duration_s)
    try:
        rows = rollout(env, "oracle", episodes, 0, evaluate_planning=False)
    finally:
        env.close()
    return {k: float(np.mean([r[k] for r in rows])) for k in ("track_amota", "track_recall", "det_recall")}


@pytest.fixture(scope="module")
def results() -> dict[tuple[str, str], dict[str, float]]:
    out = {}
    for scenario, (duration, episodes) in RUNS.items():
        for fusion in ("none", "refpts"):
            out[scenario, fusion] = _mean_metrics(scenario, fusion, duration, episodes)
    return out


# (episode length s, episodes from seed 0). occluded_stop episodes are cheap but hold few objects
# (~27 ground-truth boxes an episode within 50 m), so it takes the study's 10 full episodes.
RUNS = {"intersection": (20.0, 3), "highway": (20.0, 3), "occluded_stop": (30.0, 10)}
# Measured (scenarios and tracker as of this test's writing): intersection AMOTA 0.725 -> 0.887,
# Recall 0.756 -> 0.908; highway AMOTA 0.910 -> 0.932, Recall 0.935 -> 0.949; occluded_stop AMOTA
# 0.951 -> 0.958, Recall 0.963 -> 0.967 (the study's figures). Asserted: about half.
MARGINS = {
    "intersection": (0.08, 0.07),
    "highway": (0.01, 0.007),
    "occluded_stop": (0.003, 0.002),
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
