"""Safety metrics: TTC on a known near miss, collision attribution, per-100-km arithmetic, hard braking."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.metrics.safety import (
    SafetyConfig,
    SafetyRecorder,
    collision_partners,
    collisions_per_100km,
    lead_ttc_from_world,
    time_to_collision,
)
from refpts_env.types import AgentStates, WorldState


def _ttc(others_xy, others_vel, ego_vel=(20.0, 0.0), yaw=0.0, **kw):
    n = len(others_xy)
    return time_to_collision(
        np.zeros(2),
        np.asarray(ego_vel),
        4.0,
        2.0,
        yaw,
        np.asarray(others_xy, float),
        np.asarray(others_vel, float),
        np.full(n, 4.0),
        np.full(n, 2.0),
        **kw,
    )


def test_near_miss_known_ttc() -> None:
    # bumper gap 24 - 4 = 20 m, closing 20 - 10 = 10 m/s -> 2 s
    ttc, i = _ttc([[24.0, 0.0]], [[10.0, 0.0]])
    assert ttc == pytest.approx(2.0) and i == 0


def test_ttc_picks_the_lead_in_the_corridor_and_handles_rotation() -> None:
    # the nearer object is one lane left (outside the corridor); a far one is not the lead
    ttc, i = _ttc([[10.0, 3.5], [24.0, 0.5], [60.0, 0.0]], [[0.0, 0.0], [10.0, 0.0], [0.0, 0.0]])
    assert (ttc, i) == (pytest.approx(2.0), 1)
    # same scene rotated: ego heading north
    r = np.array([[0.0, -1.0], [1.0, 0.0]])
    xy = np.array([[10.0, 3.5], [24.0, 0.5]]) @ r.T
    vel = np.array([[0.0, 0.0], [10.0, 0.0]]) @ r.T
    ttc, i = _ttc(xy, vel, ego_vel=(0.0, 20.0), yaw=np.pi / 2)
    assert (ttc, i) == (pytest.approx(2.0), 1)


def test_ttc_not_closing_overlap_and_empty() -> None:
    assert _ttc([[24.0, 0.0]], [[25.0, 0.0]])[0] == np.inf  # lead pulls away
    assert _ttc([[3.0, 0.0]], [[0.0, 0.0]])[0] == 0.0  # overlapping boxes
    assert _ttc([[-10.0, 0.0]], [[0.0, 0.0]]) == (np.inf, -1)  # behind
    assert time_to_collision(
        np.zeros(2), np.array([1.0, 0]), 4, 2, 0.0, np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    ) == (np.inf, -1)


def _world(ego_x: float, lead_x: float, ego_v: float, lead_v: float) -> WorldState:
    z = np.zeros(1)
    ag = AgentStates(
        np.ones(1, bool),
        z,
        z + 1,
        z + 3.5,
        z,
        z,
        np.ones(1, bool),
        np.zeros(1, bool),
        z,
        z + 1e9,
        np.zeros(1, bool),
        z + 30,
    )
    return WorldState(
        time=0.0,
        ids=np.array([10, 11]),
        cls=np.zeros(2, np.int16),
        pos=np.array([[ego_x, 0, 0], [lead_x, 0, 0.0]]),
        yaw=np.zeros(2),
        vel=np.array([[ego_v, 0], [lead_v, 0.0]]),
        size=np.array([[4.0, 2, 1.5], [4.0, 2, 1.5]]),
        is_agent=np.array([True, False]),
        agent_rows=np.array([0]),
        agents=ag,
    )


def test_lead_ttc_from_world() -> None:
    assert lead_ttc_from_world(_world(100.0, 124.0, 20.0, 10.0), 0) == pytest.approx(2.0)


def test_collision_partners_from_pairs() -> None:
    pairs = np.array([[5, 9], [2, 5], [7, 8], [5, 9]])
    assert collision_partners(pairs, 5).tolist() == [2, 9]
    assert collision_partners(np.zeros((0, 2)), 5).size == 0


def test_per_100km_arithmetic() -> None:
    assert collisions_per_100km(3, 50_000.0) == pytest.approx(6.0)
    assert collisions_per_100km(1, 250.0) == pytest.approx(400.0)
    assert np.isnan(collisions_per_100km(0, 0.0))
    with pytest.raises(ValueError, match="non-negative"):
        collisions_per_100km(1, -5.0)


def test_collision_attribution_and_summary() -> None:
    rec = SafetyRecorder()
    # frame 0: clean; 1: hits 7 seen by own sensor; 2: still touching 7 (same event) + hits 8 known via V2V;
    # 3: nothing; 4: hits 9 nobody saw; 5: hits 7 again (a new event)
    frames = [
        (0.0, 0.0, (), (7,), ()),
        (0.2, 4.0, (7,), (7, 3), (8,)),
        (0.4, 8.0, (7, 8), (3,), (8,)),
        (0.6, 12.0, (), (), ()),
        (0.8, 16.0, (9,), (1,), (2,)),
        (1.0, 20.0, (7,), (), (7,)),
    ]
    for t, odo, hit, own, v2v in frames:
        rec.add_frame(t, odo, 0.0, collided_with=hit, seen_own=own, seen_v2v=v2v, ttc=5.0 - t)
    s = rec.summary()
    assert [(e.other_id, e.visibility) for e in rec.events] == [
        (7, "own_sensor"),
        (8, "v2v_only"),
        (9, "unseen"),
        (7, "v2v_only"),
    ]
    assert s["collisions"] == 4
    assert (s["collisions_own_sensor"], s["collisions_v2v_only"], s["collisions_unseen"]) == (1, 2, 1)
    assert s["first_collision_time"] == pytest.approx(0.2)
    assert s["first_collision_other"] == 7 and s["first_collision_visibility"] == 0
    assert s["progress_m"] == 20.0
    assert s["collisions_per_100km"] == pytest.approx(4 / 20.0 * 100_000)
    assert s["min_ttc"] == pytest.approx(4.0)
    assert s["route_done"] == 0.0


def test_no_collision_summary() -> None:
    rec = SafetyRecorder()
    rec.add_frame(0.0, 100.0, 0.0)
    rec.add_frame(0.2, 1000.0, 0.0)
    s = rec.summary()
    assert s["collisions"] == 0 and s["collisions_per_100km"] == 0.0
    assert np.isnan(s["first_collision_time"]) and s["first_collision_other"] == -1
    assert s["min_ttc"] == np.inf and s["route_done"] == 0.0
    rec.add_frame(0.4, 1010.0, 0.0, route_done=True)
    assert rec.summary()["route_done"] == 1.0


def test_hard_braking_events() -> None:
    rec = SafetyRecorder(SafetyConfig(odometer_start=0.0))
    accel = [0.0, -5.0, -5.0, 0.0, -4.5, 0.0, -3.9, -4.0, -8.0]
    for k, a in enumerate(accel):
        rec.add_frame(0.2 * k, 250.0 * k, a)
    s = rec.summary()
    # runs below -4: [-5, -5], [-4.5], [-8]; -4.0 itself is not below the threshold
    assert s["hard_brakes"] == 3
    assert s["hard_brakes_per_km"] == pytest.approx(3 / 2.0)
    rec2 = SafetyRecorder(SafetyConfig(hard_brake_accel=-3.0))
    for k, a in enumerate(accel):
        rec2.add_frame(0.2 * k, 250.0 * k, a)
    assert rec2.summary()["hard_brakes"] == 3  # [-5,-5], [-4.5], [-3.9,-4,-8]


def test_recorder_rejects_bad_input() -> None:
    rec = SafetyRecorder()
    rec.add_frame(0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="increasing"):
        rec.add_frame(0.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        rec.add_frame(0.2, np.nan, 0.0)
    with pytest.raises(ValueError, match="ttc"):
        rec.add_frame(0.4, 1.0, 0.0, ttc=-1.0)
    with pytest.raises(ValueError, match=r"safety\.hard_brake_accel"):
        SafetyConfig(hard_brake_accel=1.0)
