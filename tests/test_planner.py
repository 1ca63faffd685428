"""Rule-based planner on hand-built observations, the oracle, the discrete mapping and as_policy."""

from __future__ import annotations

import numpy as np
import pytest
from refpts_agents import PlannerConfig, RulePlanner

from refpts_env.config import ConfigError, build
from refpts_env.control import FASTER, KEEP, LEFT, RIGHT, SLOWER, ControlConfig
from refpts_env.observation import EGO, EGO_FEATURES, OBJ, OBJECT_FEATURES
from refpts_env.policies import PolicyOutput, as_policy, observes_ground_truth

CONTROL = ControlConfig(action="continuous")  # the planner's default interface
ACCEL_MIN, ACCEL_MAX = CONTROL.accel_min, CONTROL.accel_max
to_discrete = CONTROL.to_discrete

LW = 3.5
NO_DELAY = PlannerConfig(lc_start_delay_s=0.0)  # lane changes from the first call (hand-built single frames)


def make_obs(speed=20.0, lane=0, num_lanes=1, djx=1000.0, limit=33.0, he=0.0, objs=(), m=8):
    """Observation dict; objects given as dicts of OBJ columns (car-sized, score 1 by default)."""
    e = np.zeros(len(EGO_FEATURES), np.float32)
    vals = dict(
        speed=speed,
        lane_index=lane,
        num_lanes=num_lanes,
        lane_width=LW,
        dist_to_junction=djx,
        speed_limit=limit,
        heading_error=he,
        on_road=1.0,
        length=4.5,
        width=1.8,
    )
    for k, v in vals.items():
        e[EGO[k]] = v
    table = np.zeros((m, len(OBJECT_FEATURES)), np.float32)
    mask = np.zeros(m, np.int8)
    for i, o in enumerate(objs):
        row = {"length": 4.5, "width": 1.8, "score": 1.0, **o}
        for k, v in row.items():
            table[i, OBJ[k]] = v
        mask[i] = 1
    return {"ego": e, "objects": table, "mask": mask}


def accel(p: RulePlanner, obs) -> float:
    p.reset()
    return float(p(obs).action[0])


def test_free_road_accelerates_toward_desired_speed() -> None:
    p = RulePlanner(PlannerConfig(desired_speed=30.0, lc_start_delay_s=0.0))
    a10, a25, a30 = accel(p, make_obs(10.0)), accel(p, make_obs(25.0)), accel(p, make_obs(30.0))
    assert a30 + 1e-6 > 0.0 and a30 == pytest.approx(0.0, abs=1e-6)
    assert a10 == pytest.approx(1.0 * (1 - (10 / 30) ** 4), rel=1e-5)  # IDM free term, a = 1
    assert a10 > a25 > a30
    # the speed limit caps the desired speed
    assert accel(p, make_obs(25.0, limit=25.0)) == pytest.approx(0.0, abs=1e-6)
    assert accel(p, make_obs(30.0, limit=20.0)) < -1.0
    assert p.last_reason == "free"


def test_stopped_object_ahead_decelerates_harder_when_closer() -> None:
    p = RulePlanner(NO_DELAY)
    far, mid, near = (accel(p, make_obs(15.0, objs=[{"x": d}])) for d in (80.0, 40.0, 12.0))
    assert p.last_reason == "lead"
    assert 0.0 > far > mid > near
    assert near == ACCEL_MIN  # a stopped object appearing late: emergency braking
    # objects beside (adjacent lane) or behind do not brake the ego
    assert accel(p, make_obs(15.0, objs=[{"x": 20.0, "y": LW}, {"x": -10.0}])) > 0.0


def _closed_loop(p: RulePlanner, x_obj: float, v0: float, appear_at: float = np.inf, seconds: float = 12.0):
    """Point-mass ego under the planner (5 Hz decisions, 0.1 s integration) vs a stopped car."""
    p.reset()
    x, v, min_gap = 0.0, v0, np.inf
    for _ in range(int(seconds / 0.2)):
        gap = x_obj - x - 4.5  # bumper gap (both 4.5 m long)
        objs = [{"x": x_obj - x}] if gap < appear_at else []
        a = float(p(make_obs(v, objs=objs)).action[0])
        for _ in range(2):
            v_new = max(v + a * 0.1, 0.0)
            x += 0.5 * (v + v_new) * 0.1
            v = v_new
        min_gap = min(min_gap, x_obj - x - 4.5)
    return min_gap, v


def test_closed_loop_stops_before_stopped_object() -> None:
    gap, v = _closed_loop(RulePlanner(NO_DELAY), 80.0, 15.0)
    assert v < 0.2 and 0.5 < gap < 4.0
    # seen only 25 m ahead at 15 m/s (needs 4.5 m/s^2): still no contact
    gap, v = _closed_loop(RulePlanner(NO_DELAY), 80.0, 15.0, appear_at=25.0)
    assert v < 0.2 and gap > 0.0
    # plain IDM (coolness 0) also stops
    gap, _ = _closed_loop(RulePlanner(PlannerConfig(cah_coolness=0.0, lc_start_delay_s=0.0)), 80.0, 15.0)
    assert gap > 0.5


def test_slow_lead_and_free_left_lane_changes_left() -> None:
    p = RulePlanner(NO_DELAY)
    out = p(make_obs(25.0, num_lanes=2, objs=[{"x": 40.0, "vx": 15.0}]))
    assert out.action[1] == 1.0
    assert to_discrete(out.action) == LEFT
    assert out.plan[-1, 1] > 0.8 * LW  # the plan moves one lane left within 3 s
    assert np.all(np.diff(out.plan[:, 1]) >= 0)
    # the next frame does not request another change (in progress + cool-down)
    assert p(make_obs(25.0, num_lanes=2, objs=[{"x": 38.0, "vx": 15.0}])).action[1] == 0.0
    # mirrored: in the left lane of two, the free lane is to the right
    p.reset()
    assert p(make_obs(25.0, lane=1, num_lanes=2, objs=[{"x": 40.0, "vx": 15.0}])).action[1] == -1.0


def test_unsafe_or_missing_left_lane_is_not_taken() -> None:
    p = RulePlanner(NO_DELAY)
    lead = {"x": 40.0, "vx": 15.0}
    fast_behind = {"x": -12.0, "y": LW, "vx": 33.0}
    p.reset()
    assert p(make_obs(25.0, num_lanes=2, objs=[lead, fast_behind])).action[1] == 0.0
    # even a selfish driver (politeness 0) refuses: the new follower would need > b_safe
    assert (
        RulePlanner(PlannerConfig(politeness=0.0, lc_start_delay_s=0.0))(
            make_obs(25.0, num_lanes=2, objs=[lead, fast_behind])
        ).action[1]
        == 0
    )
    alongside = {"x": 1.0, "y": LW, "vx": 25.0}
    p.reset()
    assert p(make_obs(25.0, num_lanes=2, objs=[lead, alongside])).action[1] == 0.0
    p.reset()
    assert p(make_obs(25.0, num_lanes=1, objs=[lead])).action[1] == 0.0  # no lane there
    p.reset()
    assert p(make_obs(25.0, num_lanes=2, djx=20.0, objs=[lead])).action[1] == 0.0  # too close to a junction
    # the same fast car far behind is fine
    p.reset()
    assert p(make_obs(25.0, num_lanes=2, objs=[lead, {"x": -80.0, "y": LW, "vx": 30.0}])).action[1] == 1.0


def test_yields_to_crossing_object_near_junction() -> None:
    p = RulePlanner(NO_DELAY)
    crossing = {"x": 28.0, "y": -30.0, "vy": 10.0, "yaw": np.pi / 2}  # from the right, reaches my lane in ~2.7 s
    p.reset()
    out = p(make_obs(10.0, djx=20.0, objs=[crossing]))
    assert p.last_reason == "junction"
    assert out.action[0] < -1.0
    # the plan stops before the stop line (front bumper at x + 2.25)
    assert out.plan[-1, 0] + 2.25 < 20.0
    # the same object driving away: go
    away = {**crossing, "vy": -10.0, "yaw": -np.pi / 2}
    assert accel(p, make_obs(10.0, djx=20.0, objs=[away])) > 0.0
    # waiting at the line with the crosser now far past: go
    gone = {"x": 9.0, "y": 30.0, "vy": 10.0, "yaw": np.pi / 2}
    assert accel(p, make_obs(0.0, djx=1.0, objs=[gone])) > 0.0
    # waiting at the line with the crosser arriving in 2 s: keep waiting (brake)
    assert accel(p, make_obs(0.0, djx=1.0, objs=[{**crossing, "x": 9.0, "y": -22.0}])) <= 0.0
    assert p.last_reason == "junction"


def test_crossing_object_away_from_junction_is_a_lead_at_the_conflict_point() -> None:
    p = RulePlanner(NO_DELAY)
    ped = {"x": 30.0, "y": -4.5, "vy": 1.5, "length": 0.5, "width": 0.5, "cls": 6}
    a = accel(p, make_obs(12.0, objs=[ped]))
    assert p.last_reason == "crossing" and a < 0.0


def test_heading_error_rotates_tracks_into_the_road_frame() -> None:
    # the ego is yawed 0.1 rad left of its lane; a stopped car 30 m down the lane centre appears at y = -3.0
    he = 0.1
    obj = {"x": 30.0 * np.cos(he), "y": -30.0 * np.sin(he), "yaw": -he}
    p = RulePlanner(NO_DELAY)
    assert accel(p, make_obs(15.0, he=he, objs=[obj])) < -1.0
    assert accel(p, make_obs(15.0, he=0.0, objs=[obj])) > 0.0  # read without rotation it is in the next lane


def test_plan_consistent_with_action() -> None:
    p = RulePlanner(NO_DELAY)
    cruise = p(make_obs(20.0))
    p.reset()
    brake = p(make_obs(20.0, objs=[{"x": 35.0}]))
    assert brake.action[0] < -2.0
    assert brake.plan[-1, 0] < cruise.plan[-1, 0] - 10.0
    assert np.all(np.diff(brake.plan[:, 0]) >= -1e-9)  # no reversing
    # first waypoint ~ v t + a t^2 / 2 with the commanded accel
    a = float(cruise.action[0])
    assert cruise.plan[0, 0] == pytest.approx(20.0 * 0.5 + 0.5 * a * 0.25, abs=0.05)
    assert cruise.plan.shape == (6, 2) and np.all(cruise.plan[:, 1] == 0.0)
    # offset from the lane centre: the plan returns to it
    obs = make_obs(20.0)
    obs["ego"][EGO["lateral_offset"]] = 0.8
    p.reset()
    plan = p(obs).plan
    assert plan[-1, 1] == pytest.approx(-0.8) and plan[0, 1] < 0.0


def test_oracle_equals_planner_on_identical_input() -> None:
    cfg = PlannerConfig(desired_speed=25.0)
    a, b = RulePlanner(cfg), RulePlanner(cfg, observation_source="ground_truth")
    assert not observes_ground_truth(a) and observes_ground_truth(b)  # what makes it the oracle: its input
    seq = [
        make_obs(22.0, num_lanes=3, lane=1, objs=[{"x": 40.0 - 2 * k, "vx": 15.0}, {"x": -30, "y": -LW, "vx": 24}])
        for k in range(5)
    ]
    for obs in seq:
        oa, ob = a(obs), b(obs)
        np.testing.assert_array_equal(oa.action, ob.action)
        np.testing.assert_array_equal(oa.plan, ob.plan)


def test_discrete_mode_and_mapping() -> None:
    assert to_discrete([2.0, 0.0]) == FASTER
    assert to_discrete([-2.9, 0.2]) == SLOWER
    assert to_discrete([0.3, 0.0]) == KEEP
    assert to_discrete([0.0, 0.9]) == LEFT and to_discrete([-5.0, -0.51]) == RIGHT
    with pytest.raises(ValueError, match="2 finite floats"):
        to_discrete([np.nan, 0.0])
    p = RulePlanner(control=ControlConfig(action="discrete"))
    out = p(make_obs(10.0))
    assert isinstance(out.action, int) and out.action == FASTER  # a = 0.99 is nearer 1.5 than 0
    p.reset()
    assert p(make_obs(28.0)).action == KEEP  # a = 0.24
    p.reset()
    assert p(make_obs(15.0, objs=[{"x": 20.0}])).action == SLOWER


def test_continuous_action_limits_and_dtype() -> None:
    out = RulePlanner(NO_DELAY)(make_obs(15.0, objs=[{"x": 8.0}]))
    assert out.action.dtype == np.float32 and out.action.shape == (2,)
    assert ACCEL_MIN <= out.action[0] <= ACCEL_MAX


def test_bad_observations() -> None:
    p = RulePlanner(NO_DELAY)
    obs = make_obs(10.0)
    with pytest.raises(ValueError, match="obs\\['ego'\\] must have shape"):
        p({**obs, "ego": obs["ego"][:5]})
    with pytest.raises(ValueError, match="mask"):
        p({**obs, "mask": obs["mask"][:3]})
    with pytest.raises(ValueError, match="keys"):
        p({"ego": obs["ego"]})
    bad = make_obs(10.0)
    bad["ego"][EGO["speed"]] = np.nan
    with pytest.raises(ValueError, match="speed"):
        p(bad)
    # a NaN track row is dropped and counted, the rest still works
    nan_row = make_obs(15.0, objs=[{"x": 12.0}, {"x": 50.0}])
    nan_row["objects"][0, OBJ["vx"]] = np.nan
    a = float(p(nan_row).action[0])
    assert p.rejected_rows == 1 and -8.0 < a < 0.0


def test_config_from_toml_and_validation() -> None:
    cfg = build(PlannerConfig, {"desired_speed": 20, "politeness": 0.2})
    assert cfg.desired_speed == 20.0 and cfg.politeness == 0.2
    with pytest.raises(ConfigError, match="unknown key"):
        build(PlannerConfig, {"desired_sped": 20})
    with pytest.raises(ConfigError, match=r"unknown key planner\.action"):  # the action interface is the scenario's
        build(PlannerConfig, {"action": "discrete"}, "planner")
    with pytest.raises(ConfigError, match=r"planner\.idm_a must be in"):
        PlannerConfig(idm_a=0.0)
    with pytest.raises(ConfigError, match=r"control\.action"):
        ControlConfig(action="fast")  # type: ignore[arg-type]
    # Cross-checked against the vehicle's limits when the planner is built.
    with pytest.raises(ConfigError, match=r"planner\.b_safe \(4\) exceeds -control\.accel_min \(3\)"):
        RulePlanner(PlannerConfig(), ControlConfig(action="continuous", accel_min=-3.0, slower_accel=-3.0))


def test_as_policy_wraps_callables_and_models() -> None:
    obs = make_obs(10.0)
    f = as_policy(lambda o: np.array([1.0, 0.0]))
    out = f(obs)
    assert isinstance(out, PolicyOutput) and out.action.dtype == np.float32 and out.plan is None
    assert as_policy(lambda o: 3)(obs).action == 3
    assert as_policy(lambda o: PolicyOutput(2, np.zeros((6, 2))))(obs).plan.shape == (6, 2)

    class SB3Like:
        def __init__(self) -> None:
            self.calls: list[bool] = []

        def predict(self, o, state=None, episode_start=None, deterministic=False):
            self.calls.append(deterministic)
            return np.array(4), None

    m = SB3Like()
    pol = as_policy(m)
    assert pol(obs).action == 4 and m.calls == [True]

    class PlainPredict:
        def predict(self, o):
            return np.array([-1.0, 0.0], np.float32)

    np.testing.assert_array_equal(as_policy(PlainPredict())(obs).action, [-1.0, 0.0])

    planner = RulePlanner(NO_DELAY)
    planner(make_obs(25.0, num_lanes=2, objs=[{"x": 40.0, "vx": 15.0}]))  # starts a lane change
    wrapped = as_policy(planner)
    wrapped.reset()  # forwarded: the change is forgotten, so a new one can start at once
    assert wrapped(make_obs(25.0, num_lanes=2, objs=[{"x": 40.0, "vx": 15.0}])).action[1] == 1.0
    with pytest.raises(TypeError, match="not callable"):
        as_policy(42)
    with pytest.raises(TypeError, match="expected an int"):
        as_policy(lambda o: "left")(obs)


def _junction_run(p: RulePlanner | None) -> bool:
    """Ego at 10 m/s toward a stop line at 40 m; a car from the right crosses at x = 48 and would hit a
    constant-speed ego at t = 4.8 s. Returns whether the two boxes ever overlap (0.1 s steps, 12 s)."""
    from refpts_env.metrics.planning import obb_overlap

    x, v, a = 0.0, 10.0, 0.0
    for k in range(120):
        t = 0.1 * k
        oy = -48.0 + 10.0 * t
        if p is not None and k % 2 == 0:
            obs = make_obs(v, djx=40.0 - x - 2.25, objs=[{"x": 48.0 - x, "y": oy, "vy": 10.0, "yaw": np.pi / 2}])
            a = float(p(obs).action[0])
        if obb_overlap(
            np.array([x, 0.0]), 0.0, np.array([4.5, 1.8]), np.array([48.0, oy]), np.pi / 2, np.array([4.5, 1.8])
        ):
            return True
        v_new = max(v + a * 0.1, 0.0)
        x += 0.5 * (v + v_new) * 0.1
        v = v_new
    return False


def test_closed_loop_junction_yield_avoids_the_crossing_car() -> None:
    assert _junction_run(None)  # the scene is a collision for an ego that does not yield
    assert not _junction_run(RulePlanner(NO_DELAY))


def test_traffic_drifting_sideways_on_a_curve_is_not_crossing_traffic() -> None:
    # A car in the next lane, 40 m ahead, at the ego's speed, its velocity turned 6 degrees toward the
    # ego lane (the road curves): following traffic, not a crossing conflict.
    ang = np.radians(6.0)
    curve = {"x": 40.0, "y": 3.5, "vx": 24.0 * np.cos(ang), "vy": -24.0 * np.sin(ang)}
    p = RulePlanner(NO_DELAY)
    a_curve = accel(p, make_obs(speed=24.0, limit=30.0, num_lanes=2, objs=[curve]))
    assert p.last_reason != "crossing" and a_curve > 0.0
    # The same car moving at 60 degrees across the road is a crossing conflict and makes the ego brake.
    ang = np.radians(60.0)
    cross = {"x": 40.0, "y": 3.5, "vx": 24.0 * np.cos(ang), "vy": -24.0 * np.sin(ang)}
    p.reset()
    a_cross = accel(p, make_obs(speed=24.0, limit=30.0, num_lanes=2, objs=[cross]))
    assert p.last_reason == "crossing" and a_cross < 0.0


def test_lane_change_clears_low_confidence_tracks_beside_the_ego() -> None:
    """A track below min_score is no lead, but a lane change must clear it (the spawn-frame side collision).

    At the first frame every track is tentative (half its detection score); a car alongside in the right
    lane reported at 0.24 was ignored and the ego changed lanes into it.
    """
    p = RulePlanner(NO_DELAY)
    slow_lead = {"x": 25.0, "vx": 10.0}  # a reason to leave the lane
    free = make_obs(25.0, lane=1, num_lanes=2, objs=[slow_lead])
    beside = make_obs(25.0, lane=1, num_lanes=2, objs=[slow_lead, {"x": -1.0, "y": -LW, "vx": 25.0, "score": 0.2}])
    far = make_obs(25.0, lane=1, num_lanes=2, objs=[slow_lead, {"x": -40.0, "y": -LW, "vx": 25.0, "score": 0.2}])
    assert p(free).action[1] < -0.5  # it wants the right lane
    for obs, wants in ((beside, False), (far, True)):
        p.reset()
        assert (p(obs).action[1] < -0.5) == wants
    p.reset()
    low_lead = make_obs(25.0, objs=[{"x": 12.0, "vx": 0.0, "score": 0.2}])
    assert p(low_lead).action[0] > 0.0  # still no lead: a low-confidence track does not make it brake


def test_no_lane_change_before_the_start_delay() -> None:
    """The cold-start rule: the first lane change waits lc_start_delay_s (1 s) after reset."""
    p = RulePlanner()  # default delay 1.0 s at the 0.2 s frame period
    obs = make_obs(25.0, lane=1, num_lanes=2, objs=[{"x": 25.0, "vx": 10.0}])
    cmds = [float(p(obs).action[1]) for _ in range(6)]
    assert cmds[:4] == [0.0] * 4 and cmds[4] < -0.5  # frames at 0.2 ... 0.8 s keep the lane; 1.0 s changes
