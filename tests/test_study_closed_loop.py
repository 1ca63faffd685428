"""Closed-loop study: regression checks on fixed seeds (the occluded_stop cut-out, the blind intersection).

These are labelled regression checks, not evidence: the seeds are examples picked because the
ego-only stack collides on them, and the checks say the mechanism still works there. The claims
themselves (collisions at least halved, plans closer to the oracle) are asserted over 20
consecutive seeds in ``tests/test_claims.py``. The mechanism (see ``experiments/closed_loop_study.py``):
the truck does not brake for the stopped car and swerves late, so the ego (1 s behind it, boxed
in, with a 60 m short-range lidar) sees the stopped car with its own sensor only ~30-35 m ahead at
24 m/s. Without V2V the ego then cannot stop and hits it (the collision is attributed to its own
sensor: seen, too late); with RefPtsFusion the long-range lidar sender's reference point enters
the ego's fused picture as soon as it is inside the ego's visible range, ~1 s earlier, the ego
slows in time, and its plans stay closer to the oracle's.

At the ``intersection`` the corner buildings (9 m from the centre lines) hide the priority road
from the ego on the minor road until ~20 m before the centre; a fast car on it (``scr.cross``) is
timed to arrive with the ego. Without V2V the ego sees it too late to stop at the line (it would
need more than its commit deceleration) and goes; the lidar sender on the priority road sees the
car all along, so with RefPtsFusion the ego yields.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from refpts_agents import PlannerConfig, RulePlanner

from refpts_env.env import parallel_env
from refpts_env.geometry import local_to_world_xy
from refpts_env.observation import EGO, EGO_FEATURES, OBJ, OBJECT_FEATURES
from refpts_env.rollout import rollout

# Regression-check seeds (chosen by outcome, so never evidence): the ego without V2V hits the stopped car / the
# crossing car on them, and with refpts it does not.
SEEDS = (7, 8)
CROSS_SEEDS = (6, 15)
V2V_MATCH_M = 4.0


def _first_seen(e, hidden: str, seen: dict) -> None:
    """Record in ``seen`` the first time ``hidden`` is in the ego's own detections / its fused V2V points."""
    w, a = e.world, e.record.agents[0]
    if int(w.agent_rows[0]) < 0:
        return
    gid = e.backend.object_id(hidden)
    if a.detections is not None and gid in a.detections.gt_id:
        seen["t_own"] = min(seen["t_own"], w.time)
    f = a.fused
    row = np.flatnonzero(w.ids == gid)
    if f is not None and row.size and np.any(f.from_v2v):
        # decoded points carry no ground-truth id: match the V2V-only points by position
        xy = local_to_world_xy(f.objects.pos[f.from_v2v, :2], a.believed_pose)
        if np.min(np.hypot(*(xy - w.pos[row[0], :2]).T)) < V2V_MATCH_M:
            seen["t_v2v"] = min(seen["t_v2v"], w.time)


def _drive(fusion: str, seed: int) -> dict:
    """One planner-driven occluded_stop episode (senders on ground truth, as in the study).

    Returns the rollout row plus the first time the stopped car is in the ego's own detections /
    in its fused set via V2V, and the ego's lanes while the truck is still in the ego's lane.
    """
    env = parallel_env("occluded_stop", fusion=fusion)
    seen = {"t_own": np.inf, "t_v2v": np.inf, "lanes": []}

    def on_frame(e) -> None:
        w = e.world
        if int(w.agent_rows[0]) < 0:
            return
        _first_seen(e, "scr.stopped", seen)
        r_truck = np.flatnonzero(w.ids == e.backend.object_id("scr.truck"))
        if r_truck.size and abs(w.pos[r_truck[0], 1] - (-5.25)) < 0.2:
            seen["lanes"].append(int(w.agents.lane_index[0]))

    try:
        assert env.cfg.control.action == "continuous"
        policies = {a: ("planner" if a == "ego" else "oracle") for a in env.possible_agents}
        (row,) = rollout(env, policies, episodes=1, seed=seed, on_frame=on_frame)
        return {**row, **seen}
    finally:
        env.close()


@pytest.fixture(scope="module")
def episodes() -> dict[tuple[str, int], dict]:
    return {(f, s): _drive(f, s) for f in ("none", "refpts") for s in SEEDS}


@pytest.mark.parametrize("seed", SEEDS)
def test_v2v_reveals_the_hidden_stopped_car_before_the_own_sensor(episodes, seed) -> None:
    none, coop = episodes[("none", seed)], episodes[("refpts", seed)]
    assert np.isinf(none["t_v2v"])  # fusion none never uses V2V
    assert np.isfinite(none["t_own"]) and np.isfinite(coop["t_v2v"])
    # the sender's lidar has it before the ego's own lidar sees past the truck; the visible-range rule
    # adds it once it is inside the ego's 60 m lidar range, while the truck still hides it
    assert coop["t_v2v"] + 0.6 < coop["t_own"]  # measured: 0.8-1.0 s earlier (24 m/s: ~20 m more to brake)
    assert coop["t_v2v"] + 0.6 < none["t_own"]


@pytest.mark.parametrize("seed", SEEDS)
def test_ego_is_boxed_in_behind_the_truck_until_the_cut_out(episodes, seed) -> None:
    lanes = episodes[("none", seed)]["lanes"]
    assert len(lanes) >= 18  # the truck keeps the ego's lane for > 3.5 s
    assert lanes == [1] * len(lanes)  # and the ego follows it in that lane, not overtaking


@pytest.mark.parametrize("seed", SEEDS)
def test_without_v2v_the_late_cut_out_is_a_collision_with_v2v_it_is_not(episodes, seed) -> None:
    none, coop = episodes[("none", seed)], episodes[("refpts", seed)]
    assert none["collisions"] == 1 and none["collisions_own_sensor"] == 1  # seen, but too late
    assert none["collisions_unseen"] == 0 and none["collisions_v2v_only"] == 0
    assert none["first_collision_time_s"] > none["t_own"]  # it was hit after the reveal, not at spawn
    assert coop["collisions"] == 0 and coop["min_ttc_s"] > 1.5  # slowed in time, with a margin


@pytest.mark.parametrize("seed", SEEDS)
def test_cooperation_brings_the_plan_closer_to_the_oracle(episodes, seed) -> None:
    none, coop = episodes[("none", seed)], episodes[("refpts", seed)]
    for h in (1, 2, 3):
        assert coop[f"plan_l2_oracle_{h}s_m"] < none[f"plan_l2_oracle_{h}s_m"]
    assert coop["plan_l2_oracle_3s_m"] < 0.5 * none["plan_l2_oracle_3s_m"]


def _drive_intersection(fusion: str, seed: int) -> dict:
    """One intersection episode as in the study: the ego on its tracks, the senders on ground truth."""
    env = parallel_env("intersection", fusion=fusion)
    seen = {"t_own": np.inf, "t_v2v": np.inf}
    try:
        policies = {a: ("planner" if a == "ego" else "oracle") for a in env.possible_agents}
        (row,) = rollout(env, policies, episodes=1, seed=seed, on_frame=lambda e: _first_seen(e, "scr.cross", seen))
        return {**row, **seen, "cross_id": int(env.backend.object_id("scr.cross"))}
    finally:
        env.close()


@pytest.fixture(scope="module")
def crossings() -> dict[tuple[str, int], dict]:
    return {(f, s): _drive_intersection(f, s) for f in ("none", "refpts") for s in CROSS_SEEDS}


@pytest.mark.parametrize("seed", CROSS_SEEDS)
def test_intersection_without_v2v_the_hidden_crossing_car_is_hit_with_v2v_the_ego_yields(crossings, seed) -> None:
    none, coop = crossings[("none", seed)], crossings[("refpts", seed)]
    assert none["collisions"] == 1 and none["first_collision_other"] == none["cross_id"]
    assert none["collisions_own_sensor"] == 1  # it was seen, but only once out from behind the building
    assert none["first_collision_time_s"] > none["t_own"]
    assert coop["collisions"] == 0
    # the sender on the priority road has the car in the ego's picture well before the ego's own lidar
    assert coop["t_v2v"] + 1.0 < coop["t_own"]
    assert coop["plan_l2_oracle_3s_m"] < 0.5 * none["plan_l2_oracle_3s_m"]


def _obs(objs: list[dict], speed: float = 20.0) -> dict[str, np.ndarray]:
    e = np.zeros(len(EGO_FEATURES), np.float32)
    for k, v in dict(
        speed=speed, num_lanes=1, lane_width=3.5, dist_to_junction=1000.0, speed_limit=30.0, on_road=1.0, length=4.6
    ).items():
        e[EGO[k]] = v
    table = np.zeros((4, len(OBJECT_FEATURES)), np.float32)
    mask = np.zeros(4, np.int8)
    for i, o in enumerate(objs):
        for k, v in {"length": 4.5, "width": 1.8, **o}.items():
            table[i, OBJ[k]] = v
        mask[i] = 1
    return {"ego": e, "objects": table, "mask": mask}


def test_planner_ignores_one_frame_clutter_but_brakes_for_a_confident_track() -> None:
    p = RulePlanner()
    assert p.cfg.min_score == pytest.approx(0.25)
    clutter = _obs([{"x": 8.0, "score": 0.03}])  # a clutter track 8 m ahead (as seen in occluded_stop)
    real = _obs([{"x": 8.0, "score": 0.43}])  # a tentative track of a real car (half a 0.86 lidar score)
    a_clutter = float(p(clutter).action[0])
    p.reset()
    a_real = float(p(real).action[0])
    assert a_clutter > 0.0  # free-road acceleration: the phantom is ignored
    assert a_real <= -7.9  # emergency stop for the real car
    assert float(RulePlanner(PlannerConfig(min_score=0.0))(clutter).action[0]) <= -7.9


def _load_study():
    path = Path(__file__).resolve().parents[1] / "experiments" / "closed_loop_study.py"
    if str(path.parent) not in sys.path:
        sys.path.insert(0, str(path.parent))  # the study imports its sibling ``common`` as a script does
    spec = importlib.util.spec_from_file_location("closed_loop_study", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["closed_loop_study"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_summarize_counts_and_rates() -> None:
    study = _load_study()
    base = {
        "collisions_own_sensor": 0.0,
        "collisions_v2v_only": 0.0,
        "collisions_unseen": 0.0,
        "first_collision_time_s": float("nan"),
        "min_ttc_s": 5.0,
        "hard_brakes": 1.0,
        "route_done": 0,
    }
    rows = [
        {
            **base,
            "collisions": 1.0,
            "collisions_unseen": 1.0,
            "first_collision_time_s": 4.0,
            "progress_m": 500.0,
            "min_ttc_s": 0.0,
            "plan_l2_oracle_3s_m": 2.0,
        },
        {**base, "collisions": 0.0, "progress_m": 1500.0, "plan_l2_oracle_3s_m": 4.0},
    ]
    s = study.summarize("x", rows)
    assert s["collisions"] == 1 and s["coll_per_ep"] == 0.5 and s["unseen"] == 1 and s["own_sensor"] == 0
    assert s["coll_per_100km"] == pytest.approx(1 / 0.02)  # 1 collision in 2 km
    assert s["first_coll_s"] == 4.0 and s["min_ttc_med"] == 2.5 and s["L2o_3s"] == 3.0
    assert np.isnan(s["L2o_1s"])  # not reported -> NaN, not 0


@pytest.mark.slow
def test_study_runs_end_to_end(tmp_path) -> None:
    study = _load_study()
    rows = study.run_config("occluded_stop", "refpts", "planner", episodes=2, seed=0)
    assert len(rows) == 2 and all(r["frames"] > 0 for r in rows)
    table = [study.summarize("refpts", rows)]
    study.plot({"occluded_stop": table + table}, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 1000
