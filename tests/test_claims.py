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


def _by(rows: list[dict], column: str, key: str) -> dict[str, np.ndarray]:
    """``{value of column: values of key in seed order}``."""
    out: dict[str, list[tuple[int, float]]] = {}
    for r in rows:
        out.setdefault(str(r[column]), []).append((r["seed"], float(r[key])))
    return {v: np.array([x for _, x in sorted(vals)]) for v, vals in out.items()}


@pytest.fixture(scope="module")
def sender_quality() -> list[dict]:
    """The heterogeneous-sender study (the paper's Table 2): ground-truth senders that miss 0 % or 60 %."""
    spec = SweepSpec(
        ("intersection",),
        (Axis("senders.detector", ("gt", "gt_fn60")),),
        {"fusion": "refpts"},
        episodes=SEEDS,
        policy="oracle",
    )
    ego_only = SweepSpec(("intersection",), (), {"fusion": "none"}, episodes=SEEDS, policy="oracle")
    return [*run_sweep(spec, workers=2), *({**r, "senders.detector": "ego only"} for r in run_sweep(ego_only))]


def test_sender_misses_cost_amota_but_even_poor_senders_beat_ego_only(sender_quality) -> None:
    """Table 2's trend: AMOTA falls as the senders' false-negative rate grows, and stays above ego only."""
    amota = _by(sender_quality, "senders.detector", "track_amota")
    assert paired_bootstrap(amota["ego only"], amota["gt"]).lo > 0.0
    assert paired_bootstrap(amota["gt"], amota["gt_fn60"]).hi < 0.0, "60 % misses must cost AMOTA"
    assert paired_bootstrap(amota["ego only"], amota["gt_fn60"]).lo > 0.0, "FN 60 % senders still help"


@pytest.fixture(scope="module")
def phantom_attack() -> list[dict]:
    """The adversarial study: sender1 places a phantom stopped car ahead of the ego; checks off vs defaults."""
    off = {"check_range": False, "check_motion": False, "check_line_of_sight": False}
    off |= {"check_trust": False, "check_sender": False}
    recorders = ("safety", "tracking", "detection", "comm", "fusion", "planning", "ghosts")
    rows = []
    for attack in ("lidar_short", "adversarial_ghost_ahead"):  # sender1's own profile = honest
        spec = SweepSpec(
            ("intersection",),
            (),
            {"fusion": "refpts_v", "agents.sender1.detector": attack, "metrics.recorders": recorders},
            episodes=SEEDS,
            policy="planner",
            variants={"off": {"fusion.plausibility": off}, "default": {}},
        )
        rows += [{**r, "attack": attack} for r in run_sweep(spec, workers=2)]
    return rows


def test_default_checks_remove_the_phantom_and_cost_honest_senders_little(phantom_attack) -> None:
    attacked = [r for r in phantom_attack if r["attack"] == "adversarial_ghost_ahead"]
    phantoms = _by(attacked, "variant", "phantom_tracks_per_frame")
    assert phantoms["off"].mean() > 0.5, f"the attack must work without checks ({phantoms['off']})"
    assert paired_bootstrap(phantoms["off"], phantoms["default"]).hi < 0.0
    assert phantoms["default"].mean() <= 0.1 * phantoms["off"].mean(), phantoms
    honest = _by([r for r in phantom_attack if r["attack"] == "lidar_short"], "variant", "track_amota")
    assert paired_bootstrap(honest["off"], honest["default"]).lo > -0.02, "checks may cost honest AMOTA <= 0.02"


@pytest.fixture(scope="module")
def schemes() -> dict[str, dict[str, np.ndarray]]:
    """The sharing-schemes study's unconstrained settings (oracle drivers): AMOTA per scheme, in seed order.

    ``one model``: every agent on one detector model (no domain gap) and a BEV map as large as the senders'
    60 m sensor range (240 x 240 cells of 0.512 m); ``unlike models``: the scenario's default gap.
    """
    inf = {"comm.channel.capacity_bps": float("inf")}
    one = {**inf, "fusion.joint.domain_gap": 0.0, "fusion.bev.grid": (240, 240)}
    out = {}
    for name, base, fusions in (
        ("one model", one, ("none", "late", "bev_features")),
        ("unlike models", inf, ("bev_features",)),
    ):
        spec = SweepSpec(("intersection",), (Axis("fusion", fusions),), base, episodes=SEEDS, policy="oracle")
        out[name] = _by_fusion(run_sweep(spec, workers=2), "track_amota")
    return out


def test_feature_maps_of_one_model_rank_first_and_unlike_models_below_boxes(schemes) -> None:
    """bev_features >= late >= none with one model and a map covering the senders' range; < late across a domain gap."""
    one = schemes["one model"]
    late_gain = paired_bootstrap(one["none"], one["late"])
    assert late_gain.lo > 0.0, f"AMOTA, late - none: {late_gain}"
    bev_gain = paired_bootstrap(one["late"], one["bev_features"])
    assert bev_gain.mean >= 0.0 and bev_gain.lo > -0.005, f"AMOTA, bev_features - late (one model): {bev_gain}"
    gap = paired_bootstrap(one["late"], schemes["unlike models"]["bev_features"])
    print(f"late - none {late_gain}; bev - late, one model {bev_gain}; bev unlike models - late {gap}")
    assert gap.hi < 0.0, f"AMOTA, bev_features (unlike models) - late: {gap}"
