"""Detectors, occlusion, FN/FP senders, adversarial senders and localization noise.

Statistical checks compare rates and stds measured over many frames with their
configured values, within a tolerance of Z standard errors (binomial, Poisson or
chi-square based), so each test fails when the implementation is off by more than
sampling noise.
"""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

from refpts_env.config import ConfigError, build, override
from refpts_env.perception import (
    PROFILES,
    Detector,
    DetectorConfig,
    LocalizationConfig,
    Localizer,
    get_profile,
    ground_truth_in_frame,
    localize,
    visible_fraction,
)
from refpts_env.types import AgentStates, ObjectClass, ObjectSet, Pose, WorldState

Z = 4.5  # standard errors allowed: a false failure about once in 150,000 checks

CAR = (4.6, 1.85, 1.6)
TRUCK = (12.0, 2.5, 3.6)


def agent_states(n_agents: int) -> AgentStates:
    """Agents on a straight 3-lane road: present, on the road, nothing collided."""
    return AgentStates(
        present=np.ones(n_agents, bool),
        lane_index=np.zeros(n_agents, np.int64),
        num_lanes=np.full(n_agents, 3),
        lane_width=np.full(n_agents, 3.5),
        lateral_offset=np.zeros(n_agents),
        heading_error=np.zeros(n_agents),
        on_road=np.ones(n_agents, bool),
        collided=np.zeros(n_agents, bool),
        odometer=np.zeros(n_agents),
        dist_to_junction=np.full(n_agents, np.inf),
        route_done=np.zeros(n_agents, bool),
        speed_limit=np.full(n_agents, 30.0),
    )


def make_world(
    objs: list[tuple[float, ...]],
    n_agents: int = 1,
    occluders: tuple[np.ndarray, ...] = (),
    cls: list[int] | None = None,
) -> WorldState:
    """A world from rows ``(x, y, yaw, l, w, h, vx, vy)``; the first ``n_agents`` rows are agents."""
    a = np.asarray(objs, dtype=np.float64).reshape(-1, 8)
    n = a.shape[0]
    size = a[:, 3:6]
    agents = agent_states(n_agents)
    if cls is None:
        cls = [ObjectClass.TRUCK if size[i, 0] > 8 else ObjectClass.CAR for i in range(n)]
    return WorldState(
        time=0.0,
        ids=np.arange(n, dtype=np.int64) + 1000,
        cls=np.asarray(cls, np.int16),
        pos=np.column_stack([a[:, 0:2], size[:, 2] / 2]),
        yaw=a[:, 2],
        vel=a[:, 6:8],
        size=size,
        is_agent=np.arange(n) < n_agents,
        agent_rows=np.arange(n_agents),
        agents=agents,
        occluders=occluders,
    )


def car(x: float, y: float, yaw: float = 0.0, vx: float = 0.0, vy: float = 0.0) -> tuple[float, ...]:
    return (x, y, yaw, *CAR, vx, vy)


def truck(x: float, y: float, yaw: float = 0.0) -> tuple[float, ...]:
    return (x, y, yaw, *TRUCK, 0.0, 0.0)


def run_frames(cfg: DetectorConfig, world: WorldState, frames: int, seed: int = 0, agent: int = 0) -> list[ObjectSet]:
    det = Detector(cfg)
    rng = np.random.default_rng(seed)
    return [det.detect(world, agent, rng) for _ in range(frames)]


def hits(outs: list[ObjectSet], gid: int) -> int:
    return sum(int(np.count_nonzero(o.gt_id == gid)) for o in outs)


def binom_ok(k: int, n: int, p: float) -> bool:
    return abs(k / n - p) <= Z * math.sqrt(max(p * (1 - p), 1e-12) / n) + 1e-12


def std_tol(sigma: float, n: int) -> float:
    return Z * sigma / math.sqrt(2 * (n - 1))


# --------------------------------------------------------------------- occlusion


def test_object_fully_behind_truck_is_never_detected() -> None:
    world = make_world([car(0, 0), truck(15, 0), car(40, 0), car(40, 7.0)])
    cfg = override(PROFILES["lidar_long"], {"occluded_visibility_threshold": 0.0})
    outs = run_frames(cfg, world, 2000)
    assert hits(outs, 1002) == 0  # hidden car: never, over 2000 frames
    # The truck itself and a car in clear view beside it are seen almost always.
    assert hits(outs, 1001) > 0.9 * 2000
    assert hits(outs, 1003) > 0.9 * 2000


def test_static_occluder_polygon_hides_objects() -> None:
    wall = np.array([[10.0, -5.0], [11.0, -5.0], [11.0, 5.0], [10.0, 5.0]])
    world = make_world([car(0, 0), car(30, 0), car(30, 20)], occluders=(wall,))
    outs = run_frames(PROFILES["lidar_long"], world, 500)
    assert hits(outs, 1001) == 0
    assert hits(outs, 1002) > 0.9 * 500


def test_partially_occluded_object_detected_less_often_at_the_model_rate() -> None:
    # Target car at 40 m; a car at 20 m offset so it covers part of the target's angular extent.
    world = make_world([car(0, 0), car(20, 0.9), car(40, 0), car(40, -12)])
    cfg = DetectorConfig(occlusion=True, p_max=0.95, visibility_exponent=1.0, range_m=100.0)
    xy = world.pos[1:, :2]
    vis = visible_fraction(
        xy, world.yaw[1:], world.size[1:, 0], world.size[1:, 1], np.array([1, 2]), cfg.visibility_rays
    )
    assert 0.0 < vis[0] < 1.0 and vis[1] == 1.0
    n = 3000
    outs = run_frames(cfg, world, n)
    k_part, k_free = hits(outs, 1002), hits(outs, 1003)
    assert k_part < k_free
    assert binom_ok(k_part, n, 0.95 * vis[0])
    assert binom_ok(k_free, n, 0.95)


def test_visible_fraction_geometry() -> None:
    # Boxes in the sensor frame: occluder at 10 m; targets fully behind, half behind, clear, in front.
    xy = np.array([[10.0, 0.0], [30.0, 0.0], [30.0, 7.0], [30.0, 30.0], [5.0, 20.0]])
    yaw = np.zeros(5)
    length = np.array([4.0, 4.0, 4.0, 4.0, 4.0])
    width = np.array([4.0, 2.0, 2.0, 2.0, 2.0])
    vis = visible_fraction(xy, yaw, length, width, np.arange(5), n_rays=9)
    assert vis[1] == 0.0  # angular extent inside the occluder's
    assert vis[3] == 1.0 and vis[4] == 1.0 and vis[0] == 1.0
    assert 0.0 < vis[2] < 1.0  # partly
    assert np.all(np.isclose(vis * 9, np.round(vis * 9)))  # multiples of 1/n_rays
    # Rays at bearings 10.6..15.9 deg reach the partly hidden box; the occluder's edge is at 14.04 deg.
    lo, hi = math.atan2(6, 32), math.atan2(8, 28)
    ang = lo + (hi - lo) * (np.arange(9) + 0.5) / 9
    assert vis[2] == pytest.approx(np.mean(ang > math.atan2(2, 8)), abs=1e-12)


def test_visible_fraction_pruning_matches_brute_force() -> None:
    """The angular/depth pair prefilter must not change any answer: compare with all-pairs ray casting."""
    from refpts_env.perception.visibility import angular_extent, ray_box_entry

    rng = np.random.default_rng(3)
    for _ in range(20):
        n = 30
        xy = np.column_stack([rng.uniform(-80, 80, n), rng.uniform(-12, 12, n)])
        xy = xy[np.hypot(xy[:, 0], xy[:, 1]) > 8.0]
        n = xy.shape[0]
        yaw = rng.normal(0, 0.3, n) + np.pi * (rng.random(n) < 0.3)
        length = np.where(rng.random(n) < 0.2, 12.0, 4.6)
        width = np.where(length > 8, 2.5, 1.85)
        k = 7
        vis = visible_fraction(xy, yaw, length, width, np.arange(n), n_rays=k)
        ext = angular_extent(xy, yaw, length, width)
        ang = (ext[:, :1] + (ext[:, 1:] - ext[:, :1]) * (np.arange(k) + 0.5) / k).reshape(-1, 1)
        ent = ray_box_entry(
            np.cos(ang), np.sin(ang), xy[:, 0], xy[:, 1], np.cos(yaw), np.sin(yaw), length / 2, width / 2
        )  # (n * k, n), every ray against every box
        own = ent[np.arange(n * k), np.repeat(np.arange(n), k)]
        ref = 1.0 - (ent.min(axis=1) < own).reshape(n, k).mean(axis=1)
        np.testing.assert_allclose(vis, ref, atol=1e-12)
        assert np.all(np.isfinite(own))  # every interior ray hits its own box


def test_occlusion_off_sees_through() -> None:
    world = make_world([car(0, 0), truck(15, 0), car(40, 0)])
    outs = run_frames(DetectorConfig(kind="gt_fnfp", range_m=100.0), world, 20)
    assert hits(outs, 1002) == 20


# ----------------------------------------------------------- rates and noise


def test_detection_rate_and_range_falloff_match_config() -> None:
    # Unoccluded objects spread laterally: at 20 m (factor ~1) and at the 50 % distance.
    world = make_world([car(0, 0), car(20, 0), car(0, 20), car(60, 30), car(-60, -30)])
    d50 = float(np.hypot(60, 30))
    cfg = DetectorConfig(p_max=0.8, p_range50_m=d50, p_range_scale_m=5.0, range_m=150.0)
    n = 2000
    outs = run_frames(cfg, world, n)
    f20 = 1 / (1 + math.exp((20 - d50) / 5.0))
    assert binom_ok(hits(outs, 1001), n, 0.8 * f20)
    assert binom_ok(hits(outs, 1002), n, 0.8 * f20)
    assert binom_ok(hits(outs, 1003), n, 0.4)
    assert binom_ok(hits(outs, 1004), n, 0.4)


def test_false_alarm_rate_poisson_and_inside_fov() -> None:
    world = make_world([car(0, 0), car(30, 0), car(50, -3.5), car(-20, 0)])
    lam = 1.5
    cfg = DetectorConfig(clutter_rate=lam, fov_deg=90.0, range_m=80.0, min_range_m=2.0)
    n = 2000
    outs = run_frames(cfg, world, n)
    counts = np.array([int(np.count_nonzero(o.gt_id < 0)) for o in outs])
    assert abs(counts.mean() - lam) <= Z * math.sqrt(lam / n)
    # Poisson dispersion: var/mean ~ 1 (chi-square with n-1 dof has std sqrt(2/(n-1))).
    assert abs(counts.var(ddof=1) / counts.mean() - 1.0) <= Z * math.sqrt(2.0 / (n - 1)) + 0.05
    fp = ObjectSet.concat([o.select(o.gt_id < 0) for o in outs])
    d = np.hypot(fp.pos[:, 0], fp.pos[:, 1])
    bearing = np.degrees(np.arctan2(fp.pos[:, 1], fp.pos[:, 0]))
    assert np.all(d <= 80.0 + 1e-9) and np.all(d >= 2.0 - 1e-9)
    assert np.all(np.abs(bearing) <= 45.0 + 1e-9)
    assert set(np.unique(fp.cls)) <= {ObjectClass.CAR, ObjectClass.TRUCK}
    assert np.all((fp.size[:, 0] > 3.0) & (fp.size[:, 0] < 19.0))  # car/truck-like sizes
    # Sensor scores: false alarms drawn from Beta(2, 5) (mean 2/7), true detections Beta(8, 2) (mean 0.8).
    tp = ObjectSet.concat([o.select(o.gt_id >= 0) for o in outs])
    assert abs(fp.score.mean() - 2 / 7) <= Z * math.sqrt(2 * 5 / (49 * 8) / len(fp))
    assert abs(tp.score.mean() - 0.8) <= Z * math.sqrt(8 * 2 / (100 * 11) / len(tp))


def test_position_noise_std_and_range_bias_match_config() -> None:
    # One object at a bearing of 30 deg, 50 m away; range error along the line of sight.
    d = 50.0
    bx, by = d * math.cos(math.radians(30)), d * math.sin(math.radians(30))
    world = make_world([car(0, 0), car(bx, by)])
    cfg = DetectorConfig(
        range_std_m=0.1,
        range_std_per_m=0.01,
        range_std_per_m2=0.0004,
        cross_std_m=0.05,
        cross_std_per_m=0.002,
        range_bias_frac=-0.04,
        vel_std_mps=0.3,
        range_m=100.0,
    )
    n = 2000
    outs = run_frames(cfg, world, n)
    det = ObjectSet.concat(outs)
    assert len(det) == n  # p = 1, no clutter
    u = np.array([bx, by]) / d
    t = np.array([-u[1], u[0]])
    e = det.pos[:, :2] - np.array([bx, by]) * (1 - 0.04)
    er, ec = e @ u, e @ t
    sr = 0.1 + 0.01 * d + 0.0004 * d * d
    sc = 0.05 + 0.002 * d
    assert abs(er.std(ddof=1) - sr) <= std_tol(sr, n)
    assert abs(ec.std(ddof=1) - sc) <= std_tol(sc, n)
    assert abs(er.mean()) <= Z * sr / math.sqrt(n)  # the bias is exactly -4 % of range
    assert abs(det.vel[:, 0].std(ddof=1) - 0.3) <= std_tol(0.3, n)


def test_gt_fnfp_sender_hits_fn_and_fp_rates() -> None:
    objs = [car(0, 0)] + [car(10 + 8 * i, 3.5 * (i % 3 - 1)) for i in range(7)]
    world = make_world(objs)
    n = 1500
    outs = run_frames(override(PROFILES["gt_fn20"], {"range_m": 100.0}), world, n)
    k = sum(int(np.count_nonzero(o.gt_id >= 0)) for o in outs)
    assert binom_ok(k, 7 * n, 0.8)
    assert all(np.all(o.gt_id >= 0) and np.all(o.score == 1.0) for o in outs)
    # FP 30 % of 7 objects in view = 2.1 per frame: 2 or 3 each frame, mean 2.1.
    outs = run_frames(override(PROFILES["gt_fp30"], {"range_m": 100.0}), world, n)
    fps = np.array([int(np.count_nonzero(o.gt_id < 0)) for o in outs])
    assert set(np.unique(fps)) <= {2, 3}
    assert binom_ok(int((fps == 3).sum()), n, 0.1)
    assert all(int(np.count_nonzero(o.gt_id >= 0)) == 7 for o in outs)  # FN 0
    # The ground-truth sender: exactly the truth, nothing else.
    outs = run_frames(override(PROFILES["gt"], {"range_m": 100.0}), world, 5)
    assert all(sorted(o.gt_id.tolist()) == list(range(1001, 1008)) for o in outs)


# ------------------------------------------------------------ FOV, range, frame


def test_fov_and_range_limits() -> None:
    world = make_world(
        [
            car(0, 0),
            car(-20, 0),  # behind: outside a front camera
            car(40 * math.cos(math.radians(34)), 40 * math.sin(math.radians(34))),  # inside 70 deg
            car(40 * math.cos(math.radians(36)), -40 * math.sin(math.radians(36))),  # just outside
            car(79.0, 0),  # inside 80 m
            car(81.0, 3.0),  # beyond 80 m
        ]
    )
    cfg = DetectorConfig(kind="gt_fnfp", fov_deg=70.0, range_m=80.0)
    outs = run_frames(cfg, world, 50)
    assert hits(outs, 1001) == 0 and hits(outs, 1003) == 0 and hits(outs, 1005) == 0
    assert hits(outs, 1002) == 50 and hits(outs, 1004) == 50
    # The camera profile never sees behind either (and never reports the agent itself).
    outs = run_frames(PROFILES["camera_mono"], world, 300)
    assert hits(outs, 1001) == 0 and hits(outs, 1000) == 0
    # A rear-mounted FOV sees exactly the one behind.
    rear = DetectorConfig(kind="gt_fnfp", fov_deg=70.0, mount_yaw_deg=180.0, range_m=80.0)
    out = run_frames(rear, world, 1)[0]
    assert out.gt_id.tolist() == [1001]


def test_outputs_are_exact_in_local_frame() -> None:
    ay = math.radians(30.0)
    world = make_world(
        [(100.0, 50.0, ay, *CAR, 10 * math.cos(ay), 10 * math.sin(ay)), (120.0, 70.0, 0.5, *TRUCK, 5.0, -2.0)]
    )
    c, s = math.cos(ay), math.sin(ay)
    rel = np.array([c * 20 + s * 20, -s * 20 + c * 20])
    for cfg in (PROFILES["perfect"], PROFILES["gt"]):
        out = run_frames(cfg, world, 1)[0]
        assert len(out) == 1
        np.testing.assert_allclose(out.pos[0], [rel[0], rel[1], TRUCK[2] / 2], atol=1e-12)
        np.testing.assert_allclose(out.vel[0], [c * 5 - s * 2, -s * 5 - c * 2], atol=1e-12)
        np.testing.assert_allclose(out.yaw[0], 0.5 - ay, atol=1e-12)
        np.testing.assert_allclose(out.size[0], TRUCK)
        assert out.gt_id[0] == 1001 and out.source[0] == 0 and out.age[0] == 0.0 and out.score[0] == 1.0
        assert out.cls[0] == ObjectClass.TRUCK
    # Latency: the truck as it was 0.1 s ago (back-propagated by its velocity), age 0.1.
    out = run_frames(DetectorConfig(kind="gt_fnfp", latency_s=0.1), world, 1)[0]
    back = np.array([20 - 0.5, 20 + 0.2])
    np.testing.assert_allclose(out.pos[0, :2], [c * back[0] + s * back[1], -s * back[0] + c * back[1]], atol=1e-12)
    assert out.age[0] == 0.1
    # The oracle's helper agrees, nearest first and range-limited.
    world3 = make_world([car(0, 0), car(50, 0), car(10, 1), car(200, 0)])
    gt = ground_truth_in_frame(world3, 0, 100.0)
    assert gt.gt_id.tolist() == [1002, 1001]
    np.testing.assert_allclose(gt.pos[:, :2], [[10, 1], [50, 0]])


def test_same_seed_same_output_bit_for_bit() -> None:
    world = make_world([car(0, 0), truck(15, 0), car(40, 2), car(30, -3.5, vx=25), car(-30, 3.5, vx=30)])
    cfg = override(PROFILES["camera_mono"], {"fov_deg": 360.0, "query_dim": 16, "query_noise_std": 0.2})
    a = run_frames(cfg, world, 30, seed=7)
    b = run_frames(cfg, world, 30, seed=7)
    c = run_frames(cfg, world, 30, seed=8)
    fields = ("pos", "vel", "size", "yaw", "score", "cls", "query", "gt_id", "source", "age")
    for x, y in zip(a, b, strict=True):
        for f in fields:
            assert np.array_equal(getattr(x, f), getattr(y, f))
    assert not all(np.array_equal(x.pos, y.pos) for x, y in zip(a, c, strict=True))


def test_queries_do_not_change_the_detections() -> None:
    """Query noise comes from a side stream: with and without queries, frame after frame, the same detections.

    (It used to come from the detector's stream, so a query scheme's ego saw other detections than
    ``none``'s from the second frame on, even with nothing received.)
    """
    world = make_world([car(0, 0), truck(15, 0), car(40, 2), car(30, -3.5, vx=25), car(-30, 3.5, vx=30)])
    base = override(PROFILES["camera_mono"], {"fov_deg": 360.0, "clutter_rate": 2.0})
    plain = run_frames(base, world, 40, seed=5)
    with_q = run_frames(override(base, {"query_dim": 16, "query_noise_std": 0.2}), world, 40, seed=5)
    for x, y in zip(plain, with_q, strict=True):
        for f in ("pos", "vel", "size", "yaw", "score", "cls", "gt_id"):
            assert np.array_equal(getattr(x, f), getattr(y, f)), f
        assert x.query is None and y.query is not None and y.query.shape == (len(y), 16)
    # ... and the queries still differ from frame to frame (fresh noise each frame).
    g = [o.query[o.gt_id == 1002][0] for o in with_q[:2] if (o.gt_id == 1002).any()]
    assert len(g) < 2 or not np.array_equal(g[0], g[1])


def test_queries_shared_by_homogeneous_detectors() -> None:
    world = make_world([car(0, 0), car(20, 0), car(40, 4), car(25, -4)], n_agents=2)
    cfg = DetectorConfig(kind="gt_fnfp", query_dim=32, model_id="m1")
    q0 = run_frames(cfg, world, 1, seed=1, agent=0)[0]
    q1 = run_frames(cfg, world, 1, seed=2, agent=1)[0]
    other = run_frames(override(cfg, {"model_id": "m2"}), world, 1, seed=1, agent=0)[0]
    for gid in (1002, 1003):
        e0, e1 = q0.query[q0.gt_id == gid][0], q1.query[q1.gt_id == gid][0]
        assert np.array_equal(e0, e1)
        assert abs(float(np.linalg.norm(e0)) - 1.0) < 1e-5
        assert abs(float(e0 @ other.query[other.gt_id == gid][0])) < 0.8  # another model: another embedding
    assert abs(float(q0.query[q0.gt_id == 1002][0] @ q0.query[q0.gt_id == 1003][0])) < 0.8
    # Noise: expected relative norm 0.3 -> cosine to the clean embedding about 1/sqrt(1.09) ~ 0.958.
    noisy = run_frames(override(cfg, {"query_noise_std": 0.3}), world, 200, seed=3)
    clean = q0.query[q0.gt_id == 1002][0]
    cos = np.array([float(o.query[o.gt_id == 1002][0] @ clean) for o in noisy])
    assert abs(cos.mean() - 1 / math.sqrt(1.09)) < 0.02


# ------------------------------------------------------------------- adversarial


def test_adversarial_ghosts_appear_where_configured() -> None:
    ty = math.radians(10.0)
    world = make_world([car(0, 0), (30.0, 5.0, ty, *CAR, 20.0, 3.0), car(60, -4)], n_agents=2)
    cfg = DetectorConfig(
        kind="adversarial", n_ghosts=2, ghost_region="agent", ghost_target_agent=1, ghost_ahead_m=15.0, range_m=100.0
    )
    outs = run_frames(cfg, world, 20)
    expect = np.array([30 + 15 * math.cos(ty), 5 + 15 * math.sin(ty)])
    for o in outs:
        g = o.select(o.gt_id < 0)
        assert len(g) == 2
        np.testing.assert_allclose(g.pos[:, :2], np.tile(expect, (2, 1)), atol=1e-9)
        np.testing.assert_allclose(g.vel, 0.0)  # a phantom stopped car
        np.testing.assert_allclose(g.yaw, ty, atol=1e-12)
        assert sorted(o.gt_id[o.gt_id >= 0].tolist()) == [1001, 1002]  # real ones untouched
    # In-FOV ghosts with a spread: inside a 90 deg front FOV and range.
    cfg = DetectorConfig(kind="adversarial", n_ghosts=3, fov_deg=90.0, range_m=50.0)
    outs = run_frames(cfg, world, 200)
    g = ObjectSet.concat([o.select(o.gt_id < 0) for o in outs])
    assert len(g) == 600
    assert np.all(np.hypot(g.pos[:, 0], g.pos[:, 1]) <= 50.0 + 1e-9)
    assert np.all(np.abs(np.arctan2(g.pos[:, 1], g.pos[:, 0])) <= math.radians(45) + 1e-9)


def test_adversarial_shift_moves_real_objects() -> None:
    world = make_world([car(0, 0), car(30, 0), car(50, -3.5)])
    cfg = DetectorConfig(kind="adversarial", shift_offset_m=(2.0, 3.5), shift_fraction=1.0, range_m=100.0)
    out = run_frames(cfg, world, 1)[0]
    order = np.argsort(out.gt_id)
    np.testing.assert_allclose(out.pos[order, :2], [[32.0, 3.5], [52.0, 0.0]], atol=1e-12)
    n = 2000
    half = run_frames(override(cfg, {"shift_fraction": 0.5}), world, n)
    shifted = sum(int(np.count_nonzero(np.abs(o.pos[np.argsort(o.gt_id), 1] - [0.0, -3.5]) > 1.0)) for o in half)
    assert binom_ok(shifted, 2 * n, 0.5)


# ------------------------------------------------------------------ localization


def test_localization_noise_std_matches() -> None:
    cfg = LocalizationConfig(pos_std_m=0.2, yaw_std_deg=0.5)
    rng = np.random.default_rng(0)
    true = Pose(10.0, -5.0, 3.1)
    n = 4000
    p = np.array([[q.x, q.y, q.yaw] for q in (localize(true, cfg, rng) for _ in range(n))])
    assert abs(p[:, 0].std(ddof=1) - 0.2) <= std_tol(0.2, n)
    assert abs(p[:, 1].std(ddof=1) - 0.2) <= std_tol(0.2, n)
    dyaw = np.angle(np.exp(1j * (p[:, 2] - 3.1)))  # wrap-aware (3.1 is near pi)
    ys = math.radians(0.5)
    assert abs(dyaw.std(ddof=1) - ys) <= std_tol(ys, n)
    assert np.all(np.abs(p[:, 2]) <= math.pi)


def test_localizer_ar1_bias() -> None:
    cfg = LocalizationConfig(pos_std_m=0.0, yaw_std_deg=0.0, bias_pos_std_m=0.5, bias_tau_s=2.0)
    rng = np.random.default_rng(1)
    loc = Localizer(cfg, rng, dt_s=0.2)
    true = Pose(0.0, 0.0, 0.0)
    n = 20000
    x = np.array([loc.estimate(true).x for _ in range(n)])
    phi = math.exp(-0.2 / 2.0)
    # Effective sample size of an AR(1) sequence: n (1 - phi) / (1 + phi).
    n_eff = n * (1 - phi) / (1 + phi)
    assert abs(x.std() - 0.5) <= std_tol(0.5, int(n_eff))
    r1 = float(np.corrcoef(x[:-1], x[1:])[0, 1])
    assert abs(r1 - phi) <= Z * (1 - phi**2) / math.sqrt(n)
    with pytest.raises(ValueError, match="dt_s"):
        Localizer(cfg, rng, dt_s=0.0)


# ------------------------------------------------------------------ config, API


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"range_m": -1.0}, "detector.range_m"),
        ({"fov_deg": 400.0}, "detector.fov_deg"),
        ({"kind": "lidar"}, "detector.kind"),
        ({"min_range_m": 200.0}, "detector.min_range_m"),
        ({"p_max": 1.5}, "detector.p_max"),
        ({"score_tp": (0.0, 1.0)}, "detector.score_tp[0]"),
        ({"fn_rate": -0.1}, "detector.fn_rate"),
        ({"visibility_rays": 0}, "detector.visibility_rays"),
        ({"kind": "perfect", "range_std_m": 0.1}, "detector.range_std_m"),
        ({"kind": "sensor", "n_ghosts": 2}, "detector.n_ghosts"),
        ({"kind": "gt_fnfp", "score_fp": (1.0, 1.0)}, "detector.score_fp"),
        ({"latency_s": float("nan")}, "detector.latency_s"),
    ],
)
def test_bad_detector_config_names_field(changes: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
        DetectorConfig(**changes)


def test_configs_build_from_toml_mappings() -> None:
    cfg = build(DetectorConfig, {"kind": "gt_fnfp", "fn_rate": 0.2, "range_m": 80, "shift_offset_m": [0, 0]})
    assert cfg.fn_rate == 0.2 and cfg.range_m == 80.0
    with pytest.raises(ConfigError, match="fn_rte"):
        build(DetectorConfig, {"fn_rte": 0.2})
    with pytest.raises(ConfigError, match=r"localization\.pos_std_m"):
        LocalizationConfig(pos_std_m=-1.0)
    assert build(LocalizationConfig, {"pos_std_m": 0.5}).pos_std_m == 0.5
    for cfg in PROFILES.values():  # every profile round-trips through a TOML-like dict
        from refpts_env.config import to_dict

        assert build(DetectorConfig, to_dict(cfg)) == cfg


def test_profiles_registry() -> None:
    assert isinstance(PROFILES, types.MappingProxyType)
    with pytest.raises(TypeError):
        PROFILES["x"] = DetectorConfig()  # type: ignore[index]
    for name in ("lidar_long", "lidar_short", "camera_mono", "radar", "perfect", "gt", "gt_fn20", "adversarial_ghost"):
        assert get_profile(name) is PROFILES[name]
    with pytest.raises(ConfigError, match="lidar_long"):
        get_profile("lidar_mega")
    assert PROFILES["camera_mono"].fov_deg < 120 and PROFILES["lidar_long"].fov_deg == 360
    assert PROFILES["gt"].kind == "gt_fnfp" and PROFILES["gt"].fn_rate == 0 and PROFILES["gt"].fp_rate == 0


def test_bad_agent_raises_clear_errors() -> None:
    world = make_world([car(0, 0), car(20, 0)])
    det = Detector(PROFILES["gt"])
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="agent 3 out of range"):
        det.detect(world, 3, rng)
    absent = WorldState(**{**world.__dict__, "agent_rows": np.array([-1])})
    with pytest.raises(KeyError, match="not present"):
        det.detect(absent, 0, rng)
    with pytest.raises(TypeError):
        Detector({"kind": "gt_fnfp"})  # type: ignore[arg-type]
