"""Planning metrics on hand-built trajectories: L2 conventions, SAT overlap, oracle-masked plan collisions."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.metrics.planning import (
    Boxes,
    L2Accumulator,
    PlanningMetricsConfig,
    PlanningRecorder,
    future_in_agent_frame,
    l2_at_horizons,
    obb_overlap,
    plan_headings,
)
from refpts_env.types import Pose

T = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0])


def straight(v: float, y: float = 0.0) -> np.ndarray:
    return np.stack([v * T, np.full(6, y)], axis=1)


def test_constant_offset_is_one_everywhere() -> None:
    m = l2_at_horizons(straight(10.0, 1.0), straight(10.0))
    assert m == pytest.approx({f"l2{a}_{h}s": 1.0 for a in ("", "_avg") for h in (1, 2, 3)})


def test_linear_offset_uniad_vs_stp3() -> None:
    # error = t (m): UniAD takes t = h; ST-P3 averages the waypoints with t <= h
    plan = np.stack([10 * T, T], axis=1)
    m = l2_at_horizons(plan, straight(10.0))
    assert m["l2_1s"] == pytest.approx(1.0)
    assert m["l2_2s"] == pytest.approx(2.0)
    assert m["l2_3s"] == pytest.approx(3.0)
    assert m["l2_avg_1s"] == pytest.approx((0.5 + 1.0) / 2)
    assert m["l2_avg_2s"] == pytest.approx((0.5 + 1.0 + 1.5 + 2.0) / 4)
    assert m["l2_avg_3s"] == pytest.approx(1.75)


def test_l2_rejects_bad_shapes_and_horizons() -> None:
    with pytest.raises(ValueError, match="ref must have shape"):
        l2_at_horizons(straight(1.0), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="horizon 4 s"):
        l2_at_horizons(straight(1.0), straight(1.0), horizons=(4.0,))


def test_accumulator_skips_missing_reference_and_nan_tail() -> None:
    acc = L2Accumulator()
    acc.add(straight(10.0, 1.0), straight(10.0))
    acc.add(straight(10.0, 3.0), None)  # no reference: skipped
    ref = straight(10.0)
    ref[-1] = np.nan  # reference ends before 3 s: counts for 1 s and 2 s only
    acc.add(straight(10.0, 2.0), ref)
    s = acc.summary()
    assert acc.skipped == 1 and acc.frames == 2
    assert s["l2_1s"] == pytest.approx(1.5)
    assert s["l2_avg_2s"] == pytest.approx(1.5)
    assert s["l2_3s"] == pytest.approx(1.0)


def test_future_in_agent_frame_rotates_and_interpolates() -> None:
    # ego drives north (yaw pi/2) at 10 m/s from (5, 5); frames every 0.2 s
    t = np.arange(0.0, 2.01, 0.2)
    poses = np.stack([np.full_like(t, 5.0), 5.0 + 10.0 * t, np.full_like(t, np.pi / 2)], axis=1)
    f = future_in_agent_frame(t, poses, 0.0)
    np.testing.assert_allclose(f[:4], np.stack([10 * T[:4], np.zeros(4)], axis=1), atol=1e-9)
    assert np.all(np.isnan(f[4:]))  # t = 2.5, 3.0 are beyond the record


def test_obb_overlap_sat() -> None:
    a = np.array([0.0, 0.0])
    lw = np.array([4.0, 2.0])
    # axis-aligned: overlap at dx = 3.9, none at 4.1
    assert obb_overlap(a, 0.0, lw, np.array([3.9, 0.0]), 0.0, lw)
    assert not obb_overlap(a, 0.0, lw, np.array([4.1, 0.0]), 0.0, lw)
    # a box rotated 45 deg at (3.2, 0): its corner reaches 3.2 - (2 + 1)/sqrt(2) = 1.08 < 2 -> overlap
    assert obb_overlap(a, 0.0, lw, np.array([3.2, 0.0]), np.pi / 4, lw)
    # along the diagonal: at c = 3.0 both of A's axes overlap but B's own axis separates them
    assert obb_overlap(a, 0.0, lw, np.array([2.8, 2.8]), np.pi / 4, lw)
    assert not obb_overlap(a, 0.0, lw, np.array([3.0, 3.0]), np.pi / 4, lw)
    # vectorized broadcast
    res = obb_overlap(a, 0.0, lw, np.array([[3.9, 0.0], [4.1, 0.0], [0.0, 1.9], [0.0, 2.1]]), np.zeros(4), lw)
    assert res.tolist() == [True, False, True, False]


def test_plan_headings_follow_tangent() -> None:
    plan = np.stack([10 * T, 10 * T], axis=1)
    np.testing.assert_allclose(plan_headings(plan), np.full(6, np.pi / 4))
    np.testing.assert_allclose(plan_headings(np.zeros((6, 2)), start_yaw=0.3), np.full(6, 0.3))


EGO = (4.0, 2.0)  # the ego's footprint (length, width) in these tests


def _record(plan: np.ndarray, oracle: np.ndarray | None, obstacle_x: float = 20.0) -> dict[str, float]:
    """Ego at the origin heading east, a stopped 4x2 box at (obstacle_x, 0), frames every 0.5 s for 4 s."""
    rec = PlanningRecorder()
    obstacle = Boxes(np.array([7]), np.array([[obstacle_x, 0.0]]), np.zeros(1), np.array([[4.0, 2.0]]))
    for i, t in enumerate(np.arange(0.0, 4.01, 0.5)):
        pose = Pose(0.0, 0.0, 0.0) if i == 0 else Pose(-1000.0 + t, 0.0, 0.0)  # plan only at frame 0
        rec.add_frame(float(t), plan if i == 0 else None, oracle if i == 0 else None, pose, obstacle, ego_size=EGO)
    return rec.summary()


def test_plan_through_stopped_box_collides_at_right_times() -> None:
    # 10 m/s: ego centre at 5, 10, 15, 20, 25, 30 m; footprints overlap the box [18, 22] when |x - 20| < 4
    s = _record(straight(10.0), None)
    assert s["col_1s"] == 0.0
    assert s["col_2s"] == 1.0  # x = 20
    assert s["col_3s"] == 0.0  # x = 30: past it
    assert s["col_avg_2s"] == pytest.approx(0.25)  # 1 of t = 0.5, 1, 1.5, 2
    assert s["col_avg_3s"] == pytest.approx(1 / 6)
    # plan beside it (one lane left): never
    s = _record(straight(10.0, 3.5), None)
    assert s["col_1s"] == s["col_2s"] == s["col_3s"] == s["col_avg_3s"] == 0.0


def test_oracle_collision_masks_the_step() -> None:
    # the oracle's plan is the same, so it also hits the box at t = 2.0 -> that step is masked
    s = _record(straight(10.0), straight(10.0))
    assert s["col_masked_steps"] == 1.0
    assert np.isnan(s["col_2s"])  # the only frame's 2 s step is masked: no data
    assert s["col_1s"] == 0.0
    assert s["col_avg_1s"] == 0.0
    # an oracle that stops does not mask: the planner's collision counts
    s = _record(straight(10.0), np.tile([1.0, 0.0], (6, 1)))
    assert s["col_masked_steps"] == 0.0 and s["col_2s"] == 1.0
    assert s["l2_oracle_1s"] == pytest.approx(9.0)


def test_recorder_l2_against_realized_future() -> None:
    # the ego really drives at 10 m/s east; the plan says 8 m/s: error 2 t
    rec = PlanningRecorder()
    for t in np.arange(0.0, 3.01, 0.2):
        rec.add_frame(float(t), straight(8.0), None, (10.0 * t, 0.0, 0.0), ego_size=EGO)
    s = rec.summary()
    assert s["frames"] == 16
    assert s["l2_future_1s"] == pytest.approx(2.0)
    assert s["l2_future_3s"] == pytest.approx(6.0)  # only the t=0 frame has a 3 s future
    assert s["l2_future_avg_1s"] == pytest.approx(1.5)
    assert np.isnan(s["l2_oracle_1s"]) and np.isnan(s["col_1s"])


@pytest.mark.parametrize(("ego_x", "hit"), [(23.9, True), (24.1, False), (16.1, True), (15.9, False)])
def test_recorder_interpolates_moving_boxes(ego_x: float, hit: bool) -> None:
    # frames every 0.4 s; a 4 m box moving at -10 m/s is at 22 (t=0.8) and 18 (t=1.2), so at 20 at t=1.0.
    # A 4 m ego overlaps it iff |ego_x - 20| < 4: the nearest-frame box would give the opposite answers.
    rec = PlanningRecorder()
    plan = np.stack([np.full(6, ego_x), np.full(6, 50.0)], axis=1)
    plan[1, 1] = 0.0  # only the 1 s waypoint is on the road
    for t in np.arange(0.0, 3.21, 0.4):
        box = Boxes([3], [[30.0 - 10.0 * t, 0.0]], [np.pi], [[4.0, 2.0]])
        rec.add_frame(float(t), plan if t == 0 else None, None, (0.0, 0.0, 0.0), box, ego_size=EGO)
    s = rec.summary()
    assert s["col_1s"] == float(hit)
    assert s["col_3s"] == 0.0


def test_recorder_rejects_bad_input() -> None:
    rec = PlanningRecorder()
    rec.add_frame(0.0, straight(1.0), None, Pose(0, 0, 0), ego_size=EGO)
    with pytest.raises(ValueError, match="increasing"):
        rec.add_frame(0.0, straight(1.0), None, Pose(0, 0, 0), ego_size=EGO)
    with pytest.raises(ValueError, match=r"plan must have shape \(6, 2\)"):
        rec.add_frame(0.2, np.zeros((5, 2)), None, Pose(0, 0, 0), ego_size=EGO)
    with pytest.raises(ValueError, match="pose"):
        rec.add_frame(0.4, straight(1.0), None, (0.0, np.nan, 0.0), ego_size=EGO)
    with pytest.raises(ValueError, match="ego_size"):
        rec.add_frame(0.6, straight(1.0), None, Pose(0, 0, 0), ego_size=(4.0, 0.0))
    with pytest.raises(ValueError, match=r"planning\.times"):
        PlanningMetricsConfig(times=(0.5, 0.4))
