"""RefPtsFusion on hand-built scenes: alignment, association, clustering, late fusion, plausibility, queries."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_identical

from refpts_env.comm.message import Fields
from refpts_env.config import ConfigError, build
from refpts_env.fusion import (
    CLASS_DEFAULT_SIZE,
    FusionConfig,
    PlausibilityConfig,
    ReceivedRefPts,
    RefPtsFusion,
    VisibleRegion,
    fuse_queries,
    nms_bev,
    plausibility,
    prepare,
    rotated_iou,
)
from refpts_env.fusion.plausibility import MotionCheckCache, SenderHistory, SenderReport, motion_violation, world_rows
from refpts_env.fusion.received import Message
from refpts_env.fusion.result import FusionStats
from refpts_env.geometry import box_corners, local_to_world_xy, rotate_xy, world_to_local_xy, wrap_angle
from refpts_env.kernels import association_kernels, prepare_kernels
from refpts_env.types import ObjectSet, Pose

CAR = (4.5, 1.9, 1.6)
ALL = Fields.VEL | Fields.SIZE
ORIGIN = Pose(0.0, 0.0, 0.0)
WIDE = VisibleRegion(range_m=100.0)


def objs(xy, score=0.8, size=CAR, vel=None, gt=None, yaw=None, query=None, cls=0) -> ObjectSet:
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    return ObjectSet(
        pos=np.column_stack([xy, np.zeros(n)]),
        vel=np.zeros((n, 2)) if vel is None else np.asarray(vel, float).reshape(n, 2),
        size=np.tile(np.asarray(size, float), (n, 1)) if np.ndim(size) == 1 else np.asarray(size, float),
        yaw=np.zeros(n) if yaw is None else yaw,
        score=np.broadcast_to(np.asarray(score, float), (n,)),
        cls=np.broadcast_to(np.asarray(cls), (n,)),
        gt_id=gt,
        query=query,
    )


def rx(sender, xy, pose=ORIGIN, t=0.0, fields=ALL, **kw) -> ReceivedRefPts:
    return ReceivedRefPts(sender, pose, t, fields, objs(xy, **kw))


def fuser(**kw) -> RefPtsFusion:
    return RefPtsFusion(build(FusionConfig, kw), ego_index=0)


def test_config_from_toml_and_errors():
    cfg = build(FusionConfig, {"method": "refpts_v", "tau_d": 1.5, "plausibility": {"v_max": 40.0}})
    assert cfg.method == "refpts_v" and cfg.tau_d == 1.5 and cfg.plausibility.v_max == 40.0
    with pytest.raises(ConfigError, match=r"unknown key FusionConfig\.tau"):
        build(FusionConfig, {"tau": 1.0})
    with pytest.raises(ConfigError, match=r"fusion\.tau_d"):
        FusionConfig(tau_d=0.0)
    with pytest.raises(ConfigError, match="method must be one of"):
        build(FusionConfig, {"method": "early"})
    with pytest.raises(ConfigError, match=r"plausibility\.v_max"):
        PlausibilityConfig(v_max=-1.0)


def test_merge_within_tau_keeps_ego_canonical():
    own = objs([[10.0, 0.0]], score=0.6, gt=[1])
    res = fuser().fuse(own, ORIGIN, [rx(1, [[11.0, 0.5]], score=0.5, gt=[1])], 0.0, WIDE)
    assert len(res.objects) == 1
    np.testing.assert_array_equal(res.objects.pos[0], [10.0, 0.0, 0.0])
    assert res.objects.source[0] == 0 and not res.from_v2v[0]
    assert res.objects.score[0] == pytest.approx(1 - 0.4 * 0.5)  # noisy-or
    assert res.support[0] == 2 and res.stats.n_matched == 1 and res.stats.n_added == 0
    d = dict(res.stats)
    assert d["n_own"] == 1 and d["n_received"] == 1 and d["n_rejected_plausibility"] == 0


def test_unmatched_added_only_inside_visible_region():
    own = objs([[10.0, 0.0]], gt=[1])
    region = VisibleRegion(range_m=50.0, fov_deg=180.0)
    sent = [[13.0, 0.0], [80.0, 0.0], [-20.0, 0.0], [0.0, 40.0]]  # beyond tau, too far, behind, at the fov edge
    res = fuser().fuse(own, ORIGIN, [rx(3, sent, gt=[2, 3, 4, 5])], 0.0, region)
    np.testing.assert_array_equal(res.objects.gt_id, [1, 2, 5])
    np.testing.assert_allclose(res.objects.pos[1:, :2], [[13.0, 0.0], [0.0, 40.0]])
    np.testing.assert_array_equal(res.objects.source, [0, 3, 3])
    np.testing.assert_array_equal(res.from_v2v, [False, True, True])
    assert res.stats.n_rejected_outside == 2 and res.stats.n_added == 2


def test_visible_region_contains():
    reg = VisibleRegion(range_m=10.0, fov_deg=90.0, mount_yaw_deg=90.0)  # looking left
    pts = np.array([[0.0, 5.0], [5.0, 0.0], [0.0, 10.0], [0.0, 10.1], [-3.0, 3.0], [-3.1, 3.0]])
    np.testing.assert_array_equal(reg.contains(pts), [True, False, True, False, True, False])


def test_transform_exact_with_rotated_sender():
    ego = Pose(1.0, 2.0, np.pi)
    sender = Pose(10.0, 5.0, np.pi / 2)  # facing north: its forward is +y, its left is -x
    r = ReceivedRefPts(1, sender, 0.0, ALL, objs([[2.0, 1.0]], vel=[[3.0, 0.0]], size=(4.0, 2.0, 1.5)))
    res = fuser(method="refpts_vs").fuse(ObjectSet.empty(), ego, [r], 0.0, WIDE)
    # World (10 - 1, 5 + 2) = (9, 7); in the ego frame (heading west, at (1, 2)): (-8, -5).
    np.testing.assert_allclose(res.objects.pos[0, :2], [-8.0, -5.0], atol=1e-12)
    np.testing.assert_allclose(res.objects.vel[0], [0.0, -3.0], atol=1e-12)  # world (0, 3) seen heading west
    assert res.objects.yaw[0] == pytest.approx(-np.pi / 2)
    np.testing.assert_array_equal(res.objects.size[0], [4.0, 2.0, 1.5])
    assert res.has_vel[0] and res.has_size[0]
    # Position-only fusion carries no sender velocity or size: zero velocity, class-default size.
    res = fuser(method="refpts").fuse(ObjectSet.empty(), ego, [r], 0.0, WIDE)
    np.testing.assert_allclose(res.objects.pos[0, :2], [-8.0, -5.0], atol=1e-12)
    np.testing.assert_array_equal(res.objects.vel[0], [0.0, 0.0])
    np.testing.assert_allclose(res.objects.size[0], [4.6, 1.9, 1.7])
    assert not res.has_vel[0] and not res.has_size[0]


@pytest.mark.parametrize("method", ["refpts", "refpts_v", "refpts_s", "refpts_vs"])
def test_many_senders_aligned_as_geometry_says(method):
    """Eqs. 1, 4, 5 for 6 senders at once (mixed fields, lags): each point as computed by hand via the world frame."""
    rng = np.random.default_rng(3)
    ego = Pose(12.0, -7.0, 2.4, 0.3)
    now = 1.0
    received, want = [], []
    for k in range(6):
        pose = Pose(*rng.uniform(-40, 40, 2), float(rng.uniform(-np.pi, np.pi)), float(rng.normal(0, 0.2)))
        fields = [Fields.NONE, Fields.VEL, Fields.SIZE, ALL][k % 4]
        t = now - 0.1 * (k % 3)  # message ages 0, 0.1, 0.2 s
        n = 5 + k
        o = objs(
            rng.uniform(-30, 30, (n, 2)),
            vel=rng.normal(0, 8, (n, 2)),
            size=rng.uniform([3, 1.5, 1.2], [12, 3, 4], (n, 3)),
            yaw=rng.uniform(-np.pi, np.pi, n),
            cls=rng.integers(0, 3, n),
        )
        o = o.updated(age=rng.uniform(0, 0.05, n), pos=np.column_stack([o.pos[:, :2], rng.normal(1, 0.2, n)]))
        received.append(ReceivedRefPts(k + 1, pose, t, fields, o))
        use_v = bool(fields & Fields.VEL) and method in ("refpts_v", "refpts_vs")
        use_s = bool(fields & Fields.SIZE) and method in ("refpts_s", "refpts_vs")
        # The oracle: sender frame -> world -> ego frame; vectors by the heading difference.
        xy = world_to_local_xy(local_to_world_xy(o.pos[:, :2], pose), ego)
        vel = rotate_xy(o.vel, pose.yaw - ego.yaw) if use_v else np.zeros((n, 2))
        age = (now - t) + o.age
        if use_v:
            xy, age = xy + vel * age[:, None], np.zeros(n)
        size = o.size if use_s else CLASS_DEFAULT_SIZE[o.cls]
        # Yaw: the sender's, turned, with sizes; else a candidate heads along its velocity (if moving).
        moving = use_v & (np.hypot(vel[:, 0], vel[:, 1]) > 0.5)
        yaw = (
            wrap_angle(o.yaw + pose.yaw - ego.yaw) if use_s else np.where(moving, np.arctan2(vel[:, 1], vel[:, 0]), 0.0)
        )
        z = o.pos[:, 2] + pose.z - ego.z
        want.append((xy, z, vel, size, yaw, age, np.full(n, k + 1), np.full(n, use_v), np.full(n, use_s)))
    # tau_d tiny: no two senders' points merge, so every point is a candidate of its own, in order.
    f = fuser(method=method, tau_d=1e-3, plausibility={"check_range": False, "check_motion": False})
    res = f.fuse(ObjectSet.empty(), ego, received, now, VisibleRegion(range_m=2000.0))
    xy, z, vel, size, yaw, age, src, hv, hs = (np.concatenate(c) for c in zip(*want, strict=True))
    assert len(res.objects) == len(xy) == res.stats.n_added
    np.testing.assert_allclose(res.objects.pos[:, :2], xy, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.objects.pos[:, 2], z, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.objects.vel, vel, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.objects.size, size, rtol=0, atol=0)
    np.testing.assert_allclose(wrap_angle(res.objects.yaw - yaw), 0.0, atol=1e-12)
    np.testing.assert_allclose(res.objects.age, age, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res.objects.source, src)
    np.testing.assert_array_equal(res.has_vel, hv)
    np.testing.assert_array_equal(res.has_size, hs)


def test_motion_check_in_the_world_frame_while_the_sender_turns():
    """Check (b) compares reports in the world frame: a sender's own turn and drive is no jump of the object."""
    obj0, v = np.array([30.0, 5.0]), np.array([12.0, 3.0])
    poses = [Pose(0.0, 0.0, 0.0), Pose(3.0, 1.0, 0.9), Pose(6.0, 3.0, 1.8)]  # the sender drives and turns

    def observe(k, offset=(0.0, 0.0)):
        xy = obj0 + v * 0.2 * k + np.asarray(offset)
        return ReceivedRefPts(
            1,
            poses[k],
            0.2 * k,
            Fields.VEL,
            objs(world_to_local_xy(xy[None], poses[k]), vel=rotate_xy(v[None], -poses[k].yaw)),
        )

    f = fuser(method="refpts_v")
    for k in range(3):
        res = f.fuse(ObjectSet.empty(), ORIGIN, [observe(k)], 0.2 * k, WIDE)
        assert res.stats.n_rejected_motion == 0 and len(res.objects) == 1
        np.testing.assert_allclose(res.objects.pos[0, :2], obj0 + v * 0.2 * k, atol=1e-9)
    f = fuser(method="refpts_v")
    f.fuse(ObjectSet.empty(), ORIGIN, [observe(0)], 0.0, WIDE)
    res = f.fuse(ObjectSet.empty(), ORIGIN, [observe(1, offset=(-2.0, 5.0))], 0.2, WIDE)  # 5 m across in 0.2 s
    assert res.stats.n_rejected_motion == 1 and len(res.objects) == 0
    # A repeat of an already checked message is only speed-tested; a newer one is compared again.
    assert f.fuse(ObjectSet.empty(), ORIGIN, [observe(1)], 0.2, WIDE).stats.n_rejected_motion == 0
    assert f.fuse(ObjectSet.empty(), ORIGIN, [observe(2, offset=(0.0, -6.0))], 0.4, WIDE).stats.n_rejected_motion == 1


def test_policy_and_method_intersection():
    """refpts_v cannot use a velocity the sender did not send."""
    r = rx(1, [[20.0, 0.0]], vel=[[5.0, 0.0]], fields=Fields.SIZE)  # velocity bytes present but not flagged
    res = fuser(method="refpts_v").fuse(ObjectSet.empty(), ORIGIN, [r], 0.0, WIDE)
    assert not res.has_vel[0] and np.all(res.objects.vel == 0.0) and not res.has_size[0]


def test_three_senders_one_object_give_one_point():
    obj_world = np.array([30.0, 10.0])
    poses = [Pose(0.0, 20.0, -0.5), Pose(50.0, 0.0, 2.0), Pose(20.0, -10.0, 1.0)]
    offsets = [np.array([0.3, 0.0]), np.array([-0.3, 0.2]), np.array([0.0, -0.2])]
    received = []
    for k, (p, off) in enumerate(zip(poses, offsets, strict=True)):
        c, s = np.cos(p.yaw), np.sin(p.yaw)
        d = obj_world + off - np.array([p.x, p.y])
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        received.append(ReceivedRefPts(k + 1, p, 0.0, ALL, objs([local], score=0.5, gt=[9], yaw=[-p.yaw])))
    res = fuser().fuse(ObjectSet.empty(), ORIGIN, received, 0.0, WIDE)
    assert len(res.objects) == 1
    np.testing.assert_allclose(res.objects.pos[0, :2], obj_world + np.mean(offsets, axis=0), atol=1e-9)
    assert res.objects.score[0] == pytest.approx(1 - 0.5**3)
    assert res.support[0] == 3 and res.stats.n_merged == 2 and res.stats.n_added == 1
    assert res.objects.gt_id[0] == 9 and res.objects.yaw[0] == pytest.approx(0.0, abs=1e-12)
    # With the ego seeing it too: still one point, the ego's, backed by four agents.
    res = fuser().fuse(objs([obj_world], gt=[9]), ORIGIN, received, 0.0, WIDE)
    assert len(res.objects) == 1 and res.support[0] == 4 and res.stats.n_matched == 3
    np.testing.assert_array_equal(res.objects.pos[0, :2], obj_world)


def test_hungarian_and_greedy_differ():
    own = objs([[0.0, 0.0], [1.5, 0.0]])
    r = rx(1, [[0.9, 0.0], [2.9, 0.0]])
    h = fuser(assignment="hungarian").fuse(own, ORIGIN, [r], 0.0, WIDE)
    g = fuser(assignment="greedy").fuse(own, ORIGIN, [r], 0.0, WIDE)
    assert len(h.objects) == 2 and h.stats.n_matched == 2
    # Greedy grabs the cheapest pair (e1, s0) = 0.6 first, leaving s1 2.9 m from e0: added.
    assert len(g.objects) == 3 and g.stats.n_matched == 1
    np.testing.assert_allclose(g.objects.pos[2, :2], [2.9, 0.0])


def test_rotated_iou_exact():
    c = box_corners(np.zeros((1, 2)), np.zeros(1), np.array([4.0]), np.array([2.0]))
    shifted = box_corners(np.array([[2.0, 0.0]]), np.zeros(1), np.array([4.0]), np.array([2.0]))
    turned = box_corners(np.zeros((1, 2)), np.array([np.pi / 2]), np.array([4.0]), np.array([2.0]))
    far = box_corners(np.array([[10.0, 0.0]]), np.zeros(1), np.array([4.0]), np.array([2.0]))
    iou = rotated_iou(np.concatenate([c, c, c, c]), np.concatenate([c, shifted, turned, far]))
    np.testing.assert_allclose(iou, [1.0, 1.0 / 3.0, 1.0 / 3.0, 0.0], atol=1e-12)
    diamond = box_corners(np.zeros((1, 2)), np.array([np.pi / 4]), np.array([2.0]), np.array([2.0]))
    square = box_corners(np.zeros((1, 2)), np.zeros(1), np.array([2.0]), np.array([2.0]))
    inter = 4.0 - 4 * (np.sqrt(2) - 1) ** 2  # octagon: the square minus four triangles of base 2h, height h
    assert rotated_iou(diamond, square)[0] == pytest.approx(inter / (8.0 - inter))


def test_nms_bev_matches_sequential():
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [10.0, 0.0]])
    score = np.array([0.9, 0.95, 0.5, 0.8, 0.1])
    keep, sup = nms_bev(xy, np.zeros(5), np.tile(CAR, (5, 1)), score, criterion="center", center_threshold_m=1.5)
    # Sequential: 1 (0.95) kills 0 and 2; then 3 (0.8) survives (2 m from 1); 4 survives.
    np.testing.assert_array_equal(keep, [1, 3, 4])
    np.testing.assert_array_equal(sup, [1, 1, 1, 3, 4])


def test_late_fusion_nms():
    own = objs([[10.0, 0.0], [30.0, 0.0]], score=0.6, gt=[1, 2])
    r1 = rx(1, [[10.3, 0.0], [150.0, 0.0]], score=0.9, gt=[1, 5])
    r2 = rx(2, [[60.0, 0.2]], score=0.7, gt=[6])
    r3 = rx(3, [[60.4, 0.0]], score=0.8, gt=[6])
    res = fuser(method="late").fuse(own, ORIGIN, [r1, r2, r3], 0.0, VisibleRegion(range_m=50.0))
    order = np.argsort(res.objects.pos[:, 0])
    np.testing.assert_allclose(res.objects.pos[order, 0], [10.3, 30.0, 60.4, 150.0])
    np.testing.assert_allclose(res.objects.score[order], [0.9, 0.6, 0.8, 0.9])
    np.testing.assert_array_equal(res.objects.source[order], [0, 0, 3, 1])  # 10.3 suppressed the ego's box
    np.testing.assert_array_equal(res.from_v2v[order], [False, False, True, True])
    assert res.stats.n_suppressed == 2
    # Position-based fusion restricts additions to the visible range: the 150 m box is dropped there.
    res = fuser(method="refpts").fuse(own, ORIGIN, [r1, r2, r3], 0.0, VisibleRegion(range_m=100.0))
    assert len(res.objects) == 3 and res.stats.n_rejected_outside == 1


def test_method_none_ignores_received():
    own = objs([[5.0, 0.0]], gt=[1])
    res = fuser(method="none").fuse(own, ORIGIN, [rx(1, [[40.0, 0.0]])], 0.0, WIDE)
    assert len(res.objects) == 1 and res.objects.source[0] == 0 and res.stats.n_received == 1


def test_size_penalty_and_gate():
    own = objs([[0.0, 0.0], [1.6, 0.0]], size=np.array([CAR, (11.0, 2.9, 3.4)]), gt=[1, 2])
    bus = rx(1, [[0.7, 0.0]], size=(11.0, 2.9, 3.4))
    with_size = fuser(method="refpts_s", score_merge="max").fuse(own, ORIGIN, [bus], 0.0, WIDE)
    no_size = fuser(method="refpts", score_merge="max").fuse(own, ORIGIN, [bus], 0.0, WIDE)
    np.testing.assert_array_equal(with_size.support, [1, 2])  # 0.9 m away but the same size
    np.testing.assert_array_equal(no_size.support, [2, 1])  # nearest
    # Ratio 12 / 4.5 > 2.5: never the same object under size fusion.
    own = objs([[10.0, 0.0]])
    truck = rx(1, [[10.5, 0.0]], size=(12.0, 2.9, 3.9))
    assert len(fuser(method="refpts_vs").fuse(own, ORIGIN, [truck], 0.0, WIDE).objects) == 2
    assert len(fuser(method="refpts").fuse(own, ORIGIN, [truck], 0.0, WIDE).objects) == 1


def test_velocity_propagation_by_age():
    r = rx(1, [[20.0, 0.0]], vel=[[10.0, 0.0]], t=0.0)
    e = ObjectSet.empty()
    assert fuser(method="refpts_v").fuse(e, ORIGIN, [r], 0.3, WIDE).objects.pos[0, 0] == pytest.approx(23.0)
    assert fuser(method="refpts").fuse(e, ORIGIN, [r], 0.3, WIDE).objects.pos[0, 0] == 20.0
    f = fuser(method="refpts_v", compensate_delay=False)
    res = f.fuse(e, ORIGIN, [r], 0.3, WIDE)
    assert res.objects.pos[0, 0] == 20.0 and res.objects.age[0] == pytest.approx(0.3)
    stale = fuser(method="refpts_v", max_age_s=1.0).fuse(e, ORIGIN, [r], 1.5, WIDE)
    assert len(stale.objects) == 0 and stale.stats.n_rejected_stale == 1


def test_plausibility_range():
    region = VisibleRegion(range_m=400.0)
    r = rx(1, [[50.0, 0.0], [250.0, 0.0]])
    res = fuser().fuse(ObjectSet.empty(), ORIGIN, [r], 0.0, region)
    assert len(res.objects) == 1 and res.stats.n_rejected_range == 1 and res.stats.n_rejected_plausibility == 1
    off = fuser(plausibility={"check_range": False}).fuse(ObjectSet.empty(), ORIGIN, [r], 0.0, region)
    assert len(off.objects) == 2 and off.stats.n_rejected_range == 0


def test_plausibility_motion():
    def run(second_xy, vel2=(10.0, 0.0), **kw):
        f = fuser(method="refpts_v", **kw)
        f.fuse(ObjectSet.empty(), ORIGIN, [rx(1, [[20.0, 0.0]], vel=[[10.0, 0.0]], t=0.0)], 0.0, WIDE)
        return f.fuse(ObjectSet.empty(), ORIGIN, [rx(1, [second_xy], vel=[vel2], t=0.2)], 0.2, WIDE)

    honest = run([22.0, 0.0])
    assert len(honest.objects) == 1 and honest.stats.n_rejected_motion == 0
    jump = run([22.0, 5.0])  # 5 m sideways in 0.2 s while claiming straight 10 m/s
    assert len(jump.objects) == 0 and jump.stats.n_rejected_motion == 1
    brake = run([22.0, 0.0], vel2=(-10.0, 0.0))  # 20 m/s velocity change in 0.2 s = 100 m/s^2
    assert brake.stats.n_rejected_motion == 1
    assert len(run([22.0, 5.0], plausibility={"check_motion": False}).objects) == 1
    f = fuser(method="refpts_v")
    res = f.fuse(ObjectSet.empty(), ORIGIN, [rx(1, [[20.0, 0.0]], vel=[[100.0, 0.0]])], 0.0, WIDE)
    assert res.stats.n_rejected_motion == 1  # faster than v_max
    # History is per sender and cleared by reset().
    f = fuser(method="refpts_v")
    f.fuse(ObjectSet.empty(), ORIGIN, [rx(1, [[20.0, 0.0]], vel=[[10.0, 0.0]])], 0.0, WIDE)
    f.reset()
    res = f.fuse(ObjectSet.empty(), ORIGIN, [rx(1, [[22.0, 5.0]], vel=[[10.0, 0.0]], t=0.2)], 0.2, WIDE)
    assert res.stats.n_rejected_motion == 0


def test_plausibility_line_of_sight():
    on = {"check_line_of_sight": True, "certain_range_m": 30.0}
    e = ObjectSet.empty()
    near = rx(1, [[10.0, 0.0]])
    res = fuser(plausibility=on).fuse(e, ORIGIN, [near], 0.0, WIDE)
    assert len(res.objects) == 0 and res.stats.n_rejected_los == 1
    assert len(fuser(plausibility=on).fuse(e, ORIGIN, [rx(1, [[50.0, 0.0]])], 0.0, WIDE).objects) == 1
    occluded = fuser(plausibility=on).fuse(e, ORIGIN, [near], 0.0, WIDE, clear_view=lambda xy: np.zeros(len(xy), bool))
    assert len(occluded.objects) == 1
    two = fuser(plausibility=on).fuse(e, ORIGIN, [near, rx(2, [[10.2, 0.0]])], 0.0, WIDE)
    assert len(two.objects) == 1 and two.support[0] == 2  # corroborated by two senders
    assert len(fuser().fuse(e, ORIGIN, [near], 0.0, WIDE).objects) == 1  # off by default
    # A matched point never contradicts the ego.
    assert fuser(plausibility=on).fuse(objs([[10.5, 0.0]]), ORIGIN, [near], 0.0, WIDE).stats.n_rejected_los == 0


def test_topk_query_fusion_exact():
    own = objs([[10.0, 0.0], [20.0, 0.0]], score=0.5, query=np.array([[1, 2, 3, 4], [1, 1, 1, 1]], np.float32))
    sq = np.array([[9, 9, 1, 0], [0, 0, 0, 0]], np.float32)  # second row: not in the sender's top-K
    r = ReceivedRefPts(1, ORIGIN, 0.0, ALL | Fields.QUERY, objs([[10.2, 0.0], [20.2, 0.0]], query=sq))
    res = fuser(score_merge="ego", query_lambda=0.5, query_score_gain=0.2).fuse(own, ORIGIN, [r], 0.0, WIDE)
    np.testing.assert_array_equal(res.objects.query, [[1, 2, 3.5, 4], [1, 1, 1, 1]])  # Eqs. 7-8
    # cos((3, 4), (1, 0)) = 0.6: s = 0.5 + 0.2 * 0.6 * (1 - 0.5)
    np.testing.assert_allclose(res.objects.score, [0.56, 0.5])
    assert res.stats.n_queries_fused == 1
    fused, cos = fuse_queries(own.query, np.array([0, 0]), np.array([[0, 0, 1, 0], [0, 0, 0, 2]], np.float32), 1.0)
    np.testing.assert_array_equal(fused[0], [1, 2, 4, 6])  # two senders add up
    np.testing.assert_allclose(cos, [0.6, 0.8])
    # Without the QUERY flag the queries are ignored.
    r2 = ReceivedRefPts(1, ORIGIN, 0.0, ALL, r.objects)
    res2 = fuser(score_merge="ego").fuse(own, ORIGIN, [r2], 0.0, WIDE)
    np.testing.assert_array_equal(res2.objects.query, own.query)


def test_bad_input_counted_or_raised():
    bad = rx(1, [[np.nan, 0.0], [12.0, 0.0]])
    res = fuser().fuse(ObjectSet.empty(), ORIGIN, [bad], 0.0, WIDE)
    assert len(res.objects) == 1 and res.stats.n_rejected_invalid == 1
    future = fuser().fuse(ObjectSet.empty(), ORIGIN, [rx(1, [[12.0, 0.0]], t=1.0)], 0.0, WIDE)
    assert len(future.objects) == 0 and future.stats.n_rejected_invalid == 1
    with pytest.raises(ValueError, match="own detections"):
        fuser().fuse(objs([[np.inf, 0.0]]), ORIGIN, [], 0.0, WIDE)
    with pytest.raises(ValueError, match="ego itself"):
        fuser().fuse(ObjectSet.empty(), ORIGIN, [rx(0, [[1.0, 0.0]])], 0.0, WIDE)


def test_packets_joined_and_older_message_stale():
    f = fuser()
    p1, p2 = rx(1, [[10.0, 0.0]], t=0.2), rx(1, [[20.0, 0.0]], t=0.2)
    old = rx(1, [[10.1, 0.0]], t=0.0)
    res = f.fuse(ObjectSet.empty(), ORIGIN, [old, p1, p2], 0.2, WIDE)
    assert len(res.objects) == 2 and res.stats.n_rejected_stale == 1


def test_deterministic():
    rng = np.random.default_rng(5)
    own = objs(rng.uniform(-50, 50, (60, 2)), score=rng.random(60))
    rec = [
        rx(k, rng.uniform(-50, 50, (60, 2)), pose=Pose(*rng.normal(size=3)), score=rng.random(60)) for k in (1, 2, 3)
    ]
    a = fuser().fuse(own, Pose(1, 2, 0.3), rec, 0.0, WIDE)
    b = fuser().fuse(own, Pose(1, 2, 0.3), rec, 0.0, WIDE)
    for name in ("pos", "vel", "size", "score", "source", "gt_id"):
        np.testing.assert_array_equal(getattr(a.objects, name), getattr(b.objects, name))
    assert a.stats == b.stats


def test_self_filter_drops_the_senders_echo_of_the_ego_where_it_was():
    """A sender reporting the ego itself: dropped with the self filter, even measured 0.3 s ago while driving."""
    ego0, ego1 = Pose(10.0, 5.0, np.pi / 2), Pose(10.0, 7.0, np.pi / 2)  # 10 m/s north, over 0.2 s
    sender = Pose(30.0, 0.0, np.pi)
    echo_at = np.array([10.0, 7.0 - 10.0 * 0.3])  # where the ego was when the sender measured (t = 0.2 - 0.3)
    echo = ReceivedRefPts(1, sender, -0.1, ALL, objs(world_to_local_xy(echo_at[None], sender)))
    other = ReceivedRefPts(2, sender, -0.1, ALL, objs(world_to_local_xy(np.array([[10.0, 20.0]]), sender)))
    for on in (True, False):
        f = fuser(method="refpts", self_filter=on)
        f.fuse(ObjectSet.empty(), ego0, [], 0.0, WIDE)  # the ego's previous pose: its velocity
        res = f.fuse(ObjectSet.empty(), ego1, [echo, other], 0.2, WIDE)
        assert res.stats.n_rejected_self == int(on) and len(res.objects) == 2 - int(on)
        # The echo lags 3 m behind the ego (its local -x); the other point is 13 m ahead.
        np.testing.assert_allclose(res.objects.pos[-1, :2], [13.0, 0.0], atol=1e-9)
        if not on:
            np.testing.assert_allclose(res.objects.pos[0, :2], [-3.0, 0.0], atol=1e-9)


def test_lagging_sender_point_meets_the_ego_point_moved_back():
    """Without sender velocity a point keeps its lag; association moves the ego's point back by its velocity."""
    own = objs([[20.0, 0.0]], vel=[[10.0, 0.0]])  # now at 20 m, 10 m/s
    late = rx(1, [[17.0, 0.0]], vel=[[10.0, 0.0]], t=-0.3)  # seen 0.3 s ago, at 17 m
    # refpts: the sender's velocity is unused, the ego's point is moved back 3 m; refpts_v: the
    # sender's point is propagated 3 m forward. Either way they meet.
    for method in ("refpts", "refpts_v"):
        res = fuser(method=method).fuse(own, ORIGIN, [late], 0.0, WIDE)
        assert res.stats.n_matched == 1 and len(res.objects) == 1
        np.testing.assert_array_equal(res.objects.pos[0, :2], [20.0, 0.0])
    still = objs([[20.0, 0.0]])  # the same ego point claiming no velocity: 3 m apart, no match
    res = fuser(method="refpts").fuse(still, ORIGIN, [late], 0.0, WIDE, own_has_vel=False)
    assert res.stats.n_matched == 0 and len(res.objects) == 2
    assert res.objects.age[1] == pytest.approx(0.3)  # the added point keeps its lag for the tracker


def test_matched_ego_point_without_velocity_takes_the_senders():
    own = objs([[10.0, 0.0], [30.0, 0.0]])
    sender = Pose(10.0, 10.0, -np.pi / 2)  # facing south: its forward is the ego's -y
    r = ReceivedRefPts(1, sender, 0.0, Fields.VEL, objs([[10.0, 0.3]], vel=[[4.0, 1.0]]))
    for fill in (True, False):
        res = fuser(method="refpts_v", fill_missing_velocity=fill).fuse(own, ORIGIN, [r], 0.0, WIDE, own_has_vel=False)
        assert res.stats.n_matched == 1
        np.testing.assert_array_equal(res.has_vel, [fill, False])
        want = rotate_xy(np.array([[4.0, 1.0]]), -np.pi / 2)[0] if fill else [0.0, 0.0]
        np.testing.assert_allclose(res.objects.vel[0], want, atol=1e-12)
        np.testing.assert_array_equal(res.objects.vel[1], [0.0, 0.0])


def test_own_detections_brought_to_the_present_by_their_velocity():
    own = objs([[10.0, 0.0], [20.0, 5.0]], vel=[[10.0, 0.0], [0.0, -5.0]]).updated(age=np.array([0.1, 0.0]))
    res = fuser(method="none").fuse(own, ORIGIN, [], 0.0, WIDE)
    np.testing.assert_allclose(res.objects.pos[:, :2], [[11.0, 0.0], [20.0, 5.0]])
    np.testing.assert_array_equal(res.objects.age, [0.0, 0.0])
    res = fuser(method="none").fuse(own, ORIGIN, [], 0.0, WIDE, own_has_vel=np.array([False, True]))
    np.testing.assert_array_equal(res.objects.pos[:, :2], [[10.0, 0.0], [20.0, 5.0]])  # no velocity: no shift
    np.testing.assert_array_equal(res.has_vel, [False, True])


def test_row_wise_world_transform_is_bit_identical_to_geometry():
    """plausibility.world_rows (one pass for all senders) equals geometry's transforms per sender, bit for bit."""
    rng = np.random.default_rng(11)
    poses = [Pose(*rng.uniform(-500, 500, 2), float(rng.uniform(-7, 7))) for _ in range(9)]
    counts = rng.integers(0, 40, len(poses))
    sid = np.arange(len(poses)).repeat(counts)
    xy = rng.uniform(-150, 150, (sid.size, 2))
    vel = rng.normal(0, 20, (sid.size, 2))
    msgs = [Message(k, 0.0, Fields.VEL, p, ObjectSet.empty()) for k, p in enumerate(poses)]
    wxy, wv = world_rows(xy, vel, msgs, sid)
    for k, p in enumerate(poses):
        rows = sid == k
        np.testing.assert_array_equal(wxy[rows], local_to_world_xy(xy[rows], p))
        np.testing.assert_array_equal(wv[rows], rotate_xy(vel[rows], p.yaw))


# ------------------------------------------------- compiled steps 1-2 (fusion._prepare_kernels)
_EDGY = np.array([np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0, -0.0, 1e-300])


class _CountingKernels:
    """The compiled kernels, counting calls and the answers that send a frame to the numpy path."""

    def __init__(self, kernels) -> None:
        self.k = kernels
        self.screens = self.aligns = self.near = self.wrap = self.pairs = self.lone = self.matched = self.finish = 0
        self.unsettled = 0

    def screen(self, *args):
        out = self.k.screen(*args)
        self.screens += 1
        self.near += bool(out[-1])
        return out

    def align(self, *args):
        out = self.k.align(*args)
        self.aligns += 1
        self.wrap += bool(out[-1])
        return out

    def motion_pairs(self, *args):
        out = self.k.motion_pairs(*args)
        self.pairs += 1
        self.near += bool(out[1])
        if out[-1] and out[2].size:  # done here: every pair lone, or the Hungarian matching in the kernel
            lone = np.unique(out[2]).size == out[2].size and np.unique(out[3]).size == out[3].size
            self.lone += lone
            self.matched += not lone
        self.unsettled += not out[-1] and args[5][12] != 0.0  # Hungarian, left to association._hungarian
        return out

    def motion_finish(self, *args):
        self.finish += 1
        return self.k.motion_finish(*args)

    def __getattr__(self, name: str):  # the other kernels, uncounted
        return getattr(self.k, name)


def _prep_frame(rng: np.random.Generator, t: float, world: np.ndarray, wvel: np.ndarray, ego: Pose) -> list:
    """One frame of up to 5 senders seeing ``world`` (moving), with invalid, boundary and odd rows mixed in."""
    out = []
    r_max, v_max = 200.0, 60.0  # PlausibilityConfig's defaults
    for s in range(1, 6):
        if rng.random() < 0.2:
            continue
        pose = Pose(
            float(10.0 * s + rng.normal()), float(-5.0 * s), float(0.7 * s - 2.0), float(rng.choice([0.0, 1.5]))
        )
        if rng.random() < 0.03:  # not floats: the numpy path decides
            pose = Pose(10 * s, np.float32(-5.0 * s), pose.yaw, 0)
        n = int(rng.integers(0, 14))
        idx = rng.choice(len(world), n, replace=n > len(world))
        xy = world[idx] + rng.normal(0.0, 0.05, (n, 2))
        vel = wvel[idx].copy()
        jump = rng.random(n) < 0.15
        xy[jump] += rng.normal(0.0, 8.0, (int(jump.sum()), 2))
        local, v_local = world_to_local_xy(xy, pose), rotate_xy(vel, -pose.yaw)
        pos = np.column_stack([local, rng.normal(0.0, 0.5, n)])
        size = np.tile(np.asarray(CAR), (n, 1))
        yaw = rng.uniform(-np.pi, np.pi, n)
        score = rng.uniform(0.0, 1.0, n)
        cls = rng.integers(0, 7, n).astype(np.int16)
        age = rng.choice([0.0, -0.0, 0.05, -0.1, 0.3], n)
        for row in range(n):
            u = rng.random()
            if u < 0.04:  # a non-finite or huge value anywhere
                arr = [pos, v_local, size][rng.integers(0, 3)]
                arr[row, rng.integers(0, arr.shape[1])] = rng.choice(_EDGY)
            elif u < 0.06:
                [yaw, score][rng.integers(0, 2)][row] = rng.choice(_EDGY)
            elif u < 0.08:
                score[row] = rng.choice([-0.0, 1.0, 0.0, 1.0 + 1e-16, -1e-300, 1.5])
            elif u < 0.10:
                cls[row] = rng.choice([-1, 6, 7, 100])
            elif u < 0.105:  # at the sensing range (hypot decides), just inside or just outside
                a = rng.uniform(-np.pi, np.pi)
                rr = r_max * rng.choice([1.0, 1.0 + 2e-9, 1.0 - 2e-9, 1.0 + 5e-10])
                pos[row, :2] = rr * np.cos(a), rr * np.sin(a)
            elif u < 0.11:  # at the speed limit
                a = rng.uniform(-np.pi, np.pi)
                vv = v_max * rng.choice([1.0, 1.0 + 2e-9, 1.0 - 2e-9])
                v_local[row] = vv * np.cos(a), vv * np.sin(a)
            elif u < 0.115:  # a heading beyond wrap_angle's direct formula, or at its edges
                yaw[row] = rng.choice([50.0, -50.0, np.pi, -np.pi, 3 * np.pi, -3 * np.pi])
            elif u < 0.14:
                age[row] = rng.choice([np.nan, 1e-300, -1e-300])
            elif u < 0.18:  # on the ego (the self filter), or near the edges of its box
                exy = np.array([ego.x, ego.y]) + rng.uniform(-6.0, 6.0, 2)
                pos[row, :2] = world_to_local_xy(exy[None], pose)[0]
        fields = [Fields.NONE, Fields.VEL, Fields.SIZE, ALL, ALL | Fields.QUERY][
            int(rng.choice(5, p=[0.1, 0.1, 0.1, 0.6, 0.1]))
        ]
        query = rng.normal(0.0, 1.0, (n, 4)).astype(np.float32) if fields & Fields.QUERY else None
        o = ObjectSet(pos=pos, vel=v_local, size=size, yaw=yaw, score=score, cls=cls, age=age, query=query)
        when = t if rng.random() < 0.85 else float(rng.choice([t - 0.1, t + 1.0, t - 5.0]))
        if rng.random() < 0.15 and n > 1:  # in two packets
            out += [
                ReceivedRefPts(s, pose, when, fields, o.take(np.arange(n // 2))),
                ReceivedRefPts(s, pose, when, fields, o.take(np.arange(n // 2, n))),
            ]
        else:
            out.append(ReceivedRefPts(s, pose, when, fields, o))
    return out


def _self_box_edges(t: float, box: tuple[float, float]) -> ReceivedRefPts:
    """Points on and just inside the edges of the self box, from a sender at the origin (aligned exactly)."""
    hl, hw = float(box[0]), float(box[1])
    xs = [hl, -hl, np.nextafter(hl, 0.0), np.nextafter(-hl, 0.0), 0.0, 1.0]
    ys = [hw, -hw, np.nextafter(hw, 0.0), np.nextafter(-hw, 0.0), 0.0, -1.0]
    xy = np.array([(x, y) for x in xs for y in ys])
    o = objs(xy, vel=np.zeros_like(xy)).updated(age=np.zeros(len(xy)))
    return ReceivedRefPts(9, Pose(0.0, 0.0, 0.0, 0.0), t, ALL, o)


def _senders_state(senders, st, history) -> tuple:
    if senders is None:
        return (None, st.as_dict())
    reports = {k: (r.measured_at, r.origin, r.xy, r.vel) for k, r in history._last.items()}
    return (
        vars(senders.obj),
        senders.group,
        senders.sizes,
        senders.has_vel,
        senders.has_size,
        senders.queries,
        st.as_dict(),
        reports,
        dict(history._keys),
    )


_PREP_CONFIGS = [
    dict(method="refpts_vs", self_filter=True),
    dict(method="refpts_vs", compensate_delay=False),
    dict(method="refpts_v", self_filter=True, self_box_m=(3, 2)),
    dict(method="refpts_s"),
    dict(method="refpts", assignment="greedy"),
    dict(method="refpts_vs", plausibility=PlausibilityConfig(check_range=False)),
    dict(method="refpts_vs", plausibility=PlausibilityConfig(check_motion=False), self_filter=True),
]


@pytest.mark.parametrize("shared", [False, True])
def test_compiled_prepare_equals_the_numpy_path(monkeypatch: pytest.MonkeyPatch, shared: bool) -> None:
    """prepare_senders with the kernels of fusion._prepare_kernels returns the points, counts and sender
    histories of the numpy path, bit for bit: invalid rows, boundaries of checks (a) and (b), headings for
    np.mod, odd ages, the self filter, several packets, stale and future messages, queries."""
    kernels = prepare_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    counting = _CountingKernels(kernels)
    motion_kernels = association_kernels()
    rng = np.random.default_rng(5 + shared)
    n_some = 0
    for kw in _PREP_CONFIGS:
        cfg = FusionConfig(**kw)
        caches = (MotionCheckCache(), MotionCheckCache()) if shared else (None, None)
        hist_c, hist_n = SenderHistory(caches[0]), SenderHistory(caches[1])
        world = rng.uniform(-60.0, 60.0, (25, 2))
        wvel = rng.normal(0.0, 10.0, (25, 2))
        for k in range(25):
            t = 0.1 * k
            ego = Pose(float(rng.normal(30.0, 3.0)), float(rng.normal(-10.0, 3.0)), float(rng.uniform(-4, 4)), 0.5)
            ego_vel = rng.normal(0.0, 10.0, 2)
            frame = _prep_frame(rng, t, world + wvel * t, wvel, ego)
            if k % 5 == 0:  # a sender at the ego's pose (exact alignment): points on the self box's edges
                ego = Pose(0.0, 0.0, 0.0, 0.0)
                frame.append(_self_box_edges(t, cfg.self_box_m))
            got = []
            for kern, hist in ((counting, hist_c), (None, hist_n)):
                monkeypatch.setattr(prepare, "prepare_kernels", lambda kern=kern: kern)
                monkeypatch.setattr(plausibility, "prepare_kernels", lambda kern=kern: kern)
                # (check (b)'s kernels: with the association's, compiled or not with the others)
                monkeypatch.setattr(plausibility, "association_kernels", lambda kern=kern: kern and motion_kernels)
                st = FusionStats()
                with np.errstate(all="ignore"):  # (the extreme values overflow on the numpy path)
                    s = prepare.prepare_senders(frame, ego, t, cfg, 0, hist, ego_vel, st)
                got.append(_senders_state(s, st, hist))
            assert_identical(got[0], got[1])
            n_some += got[0][0] is not None
    assert counting.screens > 150 and counting.aligns > 100 and n_some > 150
    assert counting.near >= 3 and counting.wrap >= 3  # both ways to the numpy path were taken
    assert counting.screens - counting.near > 120 and counting.aligns - counting.wrap > 120  # the kernels' answers


def test_compiled_prepare_raises_what_the_numpy_path_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    """A sender id beyond int16 fails on both paths with numpy's conversion error."""
    frame = [ReceivedRefPts(40000, Pose(1.0, 2.0, 0.3), 0.0, ALL, objs([[5.0, 1.0]], vel=[[1.0, 0.0]]))]
    errors = []
    for kern in (prepare_kernels(), None):
        monkeypatch.setattr(prepare, "prepare_kernels", lambda kern=kern: kern)
        with pytest.raises(OverflowError) as e:
            prepare.prepare_senders(frame, ORIGIN, 0.0, FusionConfig(), 0, SenderHistory(), np.zeros(2), FusionStats())
        errors.append(str(e.value))
    assert errors[0] == errors[1]


def _report(rng: np.random.Generator, t: float, xy: np.ndarray, vel: np.ndarray | None) -> SenderReport:
    return SenderReport(t, xy, vel, (float(rng.normal(0.0, 30.0)), float(rng.normal(0.0, 30.0))))


def test_compiled_motion_check_equals_the_numpy_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """motion_violation with fusion._association_kernels' motion_pairs / motion_finish equals its numpy path bit for
    bit: crowded and sparse reports (lone pairs, stars, hard components: matched in the kernel or by
    association._hungarian), pairs at the gate, speeds at the limit, non-finite values, missing velocities,
    intervals at their bounds, both assignments."""
    kernels = association_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    counting = _CountingKernels(kernels)
    norm_kernels = prepare_kernels()  # (the speed test's norm, on the numpy path too)
    cfg = PlausibilityConfig()
    rng = np.random.default_rng(17)
    n_bad = 0
    for trial in range(1500):
        m = int(rng.integers(0, 25)) if trial % 50 else 100
        n = int(rng.integers(0, 25)) if trial % 50 else 100
        spread = float(rng.choice([3.0, 15.0, 60.0, 300.0, 1000.0]))  # crowded: hard components; wide: lone pairs
        pxy = rng.uniform(-spread, spread, (m, 2))
        pv = rng.normal(0.0, 12.0, (m, 2))
        dt = float(rng.choice([0.1, 0.2, 0.0, -0.1, cfg.history_max_age_s, cfg.history_max_age_s + 1e-12, 0.5]))
        src = (rng.permutation(m)[:n] if n <= m else rng.integers(0, m, n)) if m else np.zeros(n, np.int64)
        cxy = (pxy[src] + pv[src] * dt if m else np.zeros((n, 2))) + rng.normal(0.0, 0.4, (n, 2))
        cv = (pv[src] if m else np.zeros((n, 2))) + rng.normal(0.0, 1.0, (n, 2))
        radius = cfg.v_max * dt + cfg.pos_tol_m
        for a in range(n):
            u = rng.random()
            if u < 0.05:
                cxy[a] += rng.normal(0.0, 10.0, 2)  # a jump
            elif u < 0.08 and m:  # at the gate of a predicted point
                b = src[a]
                q = pxy[b] + pv[b] * dt
                cxy[a] = q[0] + radius * rng.choice([1.0, 1.0 - 1e-16, 1.0 + 1e-15]), q[1]
            elif u < 0.085:  # at the speed limit
                ang = rng.uniform(-np.pi, np.pi)
                cv[a] = cfg.v_max * np.cos(ang), cfg.v_max * np.sin(ang)
            elif u < 0.095 and n < 100:  # (the KD-tree of larger searches refuses them)
                [cxy, cv][rng.integers(0, 2)][a, rng.integers(0, 2)] = rng.choice(_EDGY)
            elif u < 0.12:
                cv[a] = pv[src[a]] + rng.normal(0.0, 20.0, 2) if m else cv[a]  # an impossible acceleration
        prev = None if rng.random() < 0.05 else _report(rng, 1.0, pxy, None if rng.random() < 0.05 else pv)
        cur = _report(rng, 1.0 + dt, cxy, None if rng.random() < 0.05 else cv)
        assignment = "greedy" if trial % 3 == 0 else "hungarian"
        got = []
        for kern in (counting, None):
            monkeypatch.setattr(plausibility, "association_kernels", lambda kern=kern: kern)
            monkeypatch.setattr(plausibility, "prepare_kernels", lambda kern=kern: kern and norm_kernels)
            with np.errstate(all="ignore"):
                got.append(motion_violation(cur, prev, cfg, assignment))
        assert_identical(got[0], got[1])
        n_bad += int(got[0].sum())
    assert counting.pairs > 1000 and counting.lone > 100 and counting.finish > 300 and counting.near > 20
    # the Hungarian matching both settled in the kernel and left to association._hungarian
    assert counting.matched > 100 and counting.unsettled > 100
    assert n_bad > 500


def test_compiled_valid_rows_and_norm_test_equal_the_numpy_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """prepare.valid_rows and plausibility.norm_exceeds with their kernels answer what numpy answers (None or
    the mask; the norm test also at its limit and on strided columns), on random sets with non-finite,
    huge (overflowing sums) and out-of-range values."""
    kernels = prepare_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(23)
    answers = {"none": 0, "mask": 0}
    for trial in range(600):
        n = int(rng.integers(0, 12))
        xy = rng.normal(0.0, 50.0, (n, 2))
        o = objs(xy, vel=rng.normal(0.0, 10.0, (n, 2)), yaw=rng.uniform(-3, 3, n), score=rng.uniform(0, 1, n))
        arrays = {k: getattr(o, k).copy() for k in ("pos", "vel", "size", "yaw", "score", "cls")}
        for _ in range(int(rng.integers(0, 3))) if n else ():
            name = str(rng.choice(list(arrays)))
            a = arrays[name]
            row = int(rng.integers(0, n))
            value = rng.choice([*_EDGY, 1e300, -1e300, 1e291, 1.0, 1.5, -0.5, 7.0, -1.0])
            if name == "cls":
                a[row] = int(rng.choice([-1, 0, 6, 7, 1000]))
            elif a.ndim == 2:
                a[row, rng.integers(0, a.shape[1])] = value
            else:
                a[row] = value
        o = ObjectSet.from_canonical({**vars(o), **arrays})
        limit = float(rng.choice([10.0, 50.0, 120.0]))
        if n and trial % 4 == 0:  # at the limit
            a = rng.uniform(-np.pi, np.pi)
            xy[0] = limit * np.cos(a), limit * np.sin(a)
        pairs = (o.vel[:, 0], o.vel[:, 1]), (xy[:, 0], xy[:, 1]), (xy[:, 0].copy(), xy[:, 1].copy())
        got = []
        for kern in (kernels, None):
            monkeypatch.setattr(prepare, "prepare_kernels", lambda kern=kern: kern)
            monkeypatch.setattr(plausibility, "prepare_kernels", lambda kern=kern: kern)
            with np.errstate(all="ignore"):
                got.append((prepare.valid_rows(o), [plausibility.norm_exceeds(x, y, limit) for x, y in pairs]))
        assert_identical(got[0], got[1])
        answers["none" if got[0][0] is None else "mask"] += 1
    assert answers["none"] > 100 and answers["mask"] > 100
