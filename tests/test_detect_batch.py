"""DetectorBatch.detect_all against each agent's own Detector.detect: the same draws, bit for bit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import OBJECT_FIELDS, assert_identical, assert_same_objects
from test_perception import agent_states

from refpts_env.geometry import wrap_angle
from refpts_env.kernels import perception_kernels
from refpts_env.perception import PROFILES, Detector, DetectorConfig, batch, visibility, visible_fraction
from refpts_env.perception.batch import DetectorBatch, detect_all
from refpts_env.perception.detector import View
from refpts_env.perception.visibility import visible_fraction_grouped
from refpts_env.types import ObjectClass, ObjectSet, WorldState

_VIEW_FIELDS = ("rows", "dist", "vis", "range_factor", "p")


def _world(rng: np.random.Generator, n: int, n_agents: int, occluders: bool) -> WorldState:
    """A busy road patch: mixed headings, trucks, agents among the traffic, optional buildings."""
    x = rng.uniform(-150.0, 150.0, n)
    y = rng.choice([-7.0, -3.5, 0.0, 3.5, 7.0], n) + rng.normal(0.0, 0.3, n)
    yaw = np.where(rng.random(n) < 0.2, rng.uniform(-np.pi, np.pi, n), rng.normal(0.0, 0.05, n))
    truck = rng.random(n) < 0.2
    size = np.where(truck[:, None], [12.0, 2.5, 3.6], [4.6, 1.85, 1.6])
    speed = rng.uniform(0.0, 30.0, n)
    agents = agent_states(n_agents)
    occ = ()
    if occluders:
        occ = tuple(
            np.array([[cx, cy], [cx + 20.0, cy], [cx + 20.0, cy + 15.0], [cx, cy + 15.0]])
            for cx, cy in rng.uniform(-120.0, 120.0, (3, 2)) + np.array([0.0, 12.0])
        )
    # Agents are spread over the rows (not the first ones).
    agent_rows = rng.permutation(n)[:n_agents]
    is_agent = np.zeros(n, bool)
    is_agent[agent_rows] = True
    return WorldState(
        time=0.0,
        ids=rng.permutation(n).astype(np.int64) + 10,
        cls=np.where(truck, ObjectClass.TRUCK, ObjectClass.CAR).astype(np.int16),
        pos=np.stack([x, y, size[:, 2] / 2], axis=1),
        yaw=yaw,
        vel=np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], axis=1),
        size=size,
        is_agent=is_agent,
        agent_rows=agent_rows.astype(np.int64),
        agents=agents,
        occluders=occ,
    )


def _configs() -> list[DetectorConfig]:
    """The sensor profiles and variations that exercise every branch of the batch."""
    p = PROFILES
    return [
        p["lidar_short"],
        p["camera_mono"],
        p["lidar_long"],
        p["radar"],
        p["gt"],
        p["gt_fn20"],
        p["gt_fp30"],
        replace(p["camera_mono"], mount_yaw_deg=180.0, fov_deg=120.0, latency_s=0.0),
        replace(p["radar"], fp_placement="uniform", visibility_rays=5),
        replace(p["lidar_short"], occlusion=False, visibility_exponent=0.0, latency_s=0.0),
        replace(p["radar"], occlusion=False, fov_deg=60.0, mount_yaw_deg=-90.0),
        replace(p["lidar_long"], p_range50_m=float("inf"), visibility_exponent=2.0, range_bias_frac=0.02),
        replace(p["camera_mono"], query_dim=16, query_noise_std=0.1),
        DetectorConfig(kind="gt_fnfp", range_m=90.0, fov_deg=200.0, fp_rate=0.5, fn_rate=0.1, occlusion=True),
        DetectorConfig(kind="gt_fnfp", range_m=70.0, query_dim=8, cross_std_m=0.2),
    ]


def _assert_same_view(a: View, b: View) -> None:
    assert a.agent == b.agent
    for f in _VIEW_FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), f


def _compare(cfgs: list[DetectorConfig], world: WorldState, seed: int, frames: int, want_view: bool) -> int:
    """Run sequential detect and detect_all on ``frames`` frames; assert equality; return detections seen."""
    dets = [Detector(c) for c in cfgs]
    batch = DetectorBatch(dets)
    agents = list(range(len(cfgs)))
    seq_rng = [np.random.default_rng([seed, a]) for a in agents]
    bat_rng = [np.random.default_rng([seed, a]) for a in agents]
    n = 0
    for k in range(frames):
        w = replace(world, time=0.2 * k, pos=world.pos + np.pad(world.vel * 0.2 * k, ((0, 0), (0, 1))))
        if want_view:
            ref = [dets[a].detect_view(w, a, seq_rng[a]) for a in agents]
        else:
            ref = [(dets[a].detect(w, a, seq_rng[a]), None) for a in agents]
        out, views = batch.detect_all(w, agents, bat_rng, want_view)
        for (o, v), o2, v2 in zip(ref, out, views, strict=True):
            assert_same_objects(o, o2)
            n += len(o)
            if want_view:
                _assert_same_view(v, v2)
            else:
                assert v2 is None
    for a, b in zip(seq_rng, bat_rng, strict=True):
        assert a.bit_generator.state == b.bit_generator.state  # same number of draws
    return n


@pytest.mark.parametrize("occluders", [False, True])
@pytest.mark.parametrize("want_view", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_detect_all_equals_sequential_detect(seed: int, want_view: bool, occluders: bool) -> None:
    rng = np.random.default_rng(100 + seed)
    cfgs = _configs()
    world = _world(rng, 120, len(cfgs), occluders)
    assert _compare(cfgs, world, seed, 6, want_view) > 100


@pytest.mark.parametrize("seed", range(8))
def test_detect_all_random_subsets_of_profiles(seed: int) -> None:
    """Any mix of detectors and agent counts (1 agent, sparse and dense worlds)."""
    rng = np.random.default_rng(200 + seed)
    pool = _configs()
    k = int(rng.integers(1, 6))
    cfgs = [pool[i] for i in rng.integers(0, len(pool), k)]
    world = _world(rng, int(rng.integers(k, 80)), k, bool(rng.random() < 0.5))
    _compare(cfgs, world, seed, 4, bool(rng.random() < 0.5))


def test_agents_subset_order_and_absent_rows() -> None:
    rng = np.random.default_rng(7)
    cfgs = _configs()[:4]
    world = _world(rng, 60, 4, True)
    dets = [Detector(c) for c in cfgs]
    agents = [3, 1]
    ref = [dets[a].detect(world, a, np.random.default_rng(a)) for a in agents]
    out, views = DetectorBatch(dets).detect_all(world, agents, [np.random.default_rng(a) for a in agents])
    for o, o2 in zip(ref, out, strict=True):
        assert_same_objects(o, o2)
    assert views == [None, None]
    # The one-shot function is the same computation.
    out2, _ = detect_all(dets, world, agents, [np.random.default_rng(a) for a in agents])
    for o, o2 in zip(ref, out2, strict=True):
        assert_same_objects(o, o2)
    # No agents: nothing to do.
    assert DetectorBatch(dets).detect_all(world, [], []) == ([], [])


def test_unbatched_detectors_and_shared_streams_run_their_own_detect() -> None:
    """Perfect and adversarial detectors, and agents sharing a bit generator, take the per-agent path."""
    rng = np.random.default_rng(8)
    cfgs = [PROFILES["perfect"], PROFILES["adversarial_ghost"], PROFILES["adversarial_shift"], PROFILES["radar"]]
    world = _world(rng, 50, 4, False)
    _compare(cfgs, world, 3, 3, True)
    dets = [Detector(c) for c in _configs()[:3]]
    ref_rng = np.random.default_rng(5)
    ref = [d.detect(world, a, ref_rng) for a, d in enumerate(dets)]
    shared = np.random.default_rng(5)
    out, _ = DetectorBatch(dets).detect_all(world, [0, 1, 2], [shared] * 3)
    for o, o2 in zip(ref, out, strict=True):
        assert_same_objects(o, o2)


def test_detect_all_rejects_bad_input() -> None:
    rng = np.random.default_rng(9)
    world = _world(rng, 20, 2, False)
    batch = DetectorBatch([Detector(PROFILES["radar"]), Detector(PROFILES["gt"])])
    g = [np.random.default_rng(0), np.random.default_rng(1)]
    with pytest.raises(ValueError, match="2 agents and 1 random streams"):
        batch.detect_all(world, [0, 1], g[:1])
    with pytest.raises(ValueError, match="out of range"):
        batch.detect_all(world, [0, 5], g)
    with pytest.raises(TypeError, match="integer"):
        batch.detect_all(world, [0, 1.0], g)  # type: ignore[list-item]
    with pytest.raises(TypeError, match="Generators"):
        batch.detect_all(world, [0, 1], [g[0], 7])  # type: ignore[list-item]
    world3 = _world(rng, 20, 3, False)
    with pytest.raises(ValueError, match="no detector"):
        batch.detect_all(world3, [0, 2], g)


def test_detect_all_checks_every_agent_as_detect() -> None:
    """The agents are checked at once; where one fails, the first failing agent's error is the one detect raises."""
    rng = np.random.default_rng(14)
    world = _world(rng, 30, 3, False)
    batch = DetectorBatch([Detector(PROFILES["radar"]) for _ in range(3)])
    g = [np.random.default_rng(k) for k in range(3)]
    ref, _ = batch.detect_all(world, [0, 1, 2], [np.random.default_rng(k) for k in range(3)])
    got, _ = batch.detect_all(world, [np.int64(0), 1, np.int32(2)], g)  # numpy integers take the per-agent checks
    for o, o2 in zip(ref, got, strict=True):
        assert_same_objects(o, o2)
    pos = world.pos.copy()
    pos[world.agent_rows[1], 0] = np.nan
    with pytest.raises(ValueError, match="agent 1 has a non-finite pose"):
        batch.detect_all(replace(world, pos=pos), [0, 1, 2], g)
    yaw = world.yaw.copy()
    yaw[world.agent_rows[2]] = np.inf
    with pytest.raises(ValueError, match="agent 2 has a non-finite pose"):
        batch.detect_all(replace(world, yaw=yaw), [0, 1, 2], g)
    rows = world.agent_rows.copy()
    rows[0] = -1
    with pytest.raises(KeyError, match="agent 0 is not present"):
        batch.detect_all(replace(world, agent_rows=rows, pos=pos), [0, 1, 2], g)  # agent 0's error comes first
    with pytest.raises(TypeError, match="integer"):
        batch.detect_all(world, [0, True], g[:2])


def test_visible_fraction_grouped_equals_one_call_per_scene() -> None:
    rng = np.random.default_rng(10)
    scenes, segs = [], []
    for g in range(4):
        m = int(rng.integers(0, 25))
        xy = rng.uniform(-40.0, 40.0, (m, 2))
        xy = xy[np.hypot(xy[:, 0], xy[:, 1]) > 5.0]
        m = xy.shape[0]
        yaw = rng.uniform(-np.pi, np.pi, m)
        length, width = rng.uniform(3.0, 12.0, m), rng.uniform(1.5, 2.6, m)
        tg = np.sort(rng.choice(m, int(rng.integers(0, m + 1)), replace=False)) if m else np.zeros(0, np.intp)
        seg = rng.uniform(-30.0, 30.0, (int(rng.integers(0, 4)), 4)) if g % 2 else None
        scenes.append((xy, yaw, length, width, tg))
        segs.append(seg)
    ref = np.concatenate([visible_fraction(*s, 7, seg) for s, seg in zip(scenes, segs, strict=True)])
    counts = [s[0].shape[0] for s in scenes]
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.intp)
    got = visible_fraction_grouped(
        np.concatenate([s[0] for s in scenes]),
        np.concatenate([s[1] for s in scenes]),
        np.concatenate([s[2] for s in scenes]),
        np.concatenate([s[3] for s in scenes]),
        starts,
        np.concatenate([s[4] + starts[g] for g, s in enumerate(scenes)]).astype(np.intp),
        np.concatenate([np.full(s[4].shape[0], g) for g, s in enumerate(scenes)]).astype(np.intp),
        7,
        segs,
    )
    assert got.tobytes() == ref.tobytes()


def test_batched_sets_are_canonical() -> None:
    """detect_all builds its sets unvalidated (from_canonical): they equal validated sets."""
    rng = np.random.default_rng(11)
    cfgs = _configs()
    world = _world(rng, 90, len(cfgs), True)
    out, _ = DetectorBatch([Detector(c) for c in cfgs]).detect_all(
        world, list(range(len(cfgs))), [np.random.default_rng(a) for a in range(len(cfgs))]
    )
    assert sum(len(o) for o in out) > 50
    for o in out:
        assert_identical(vars(o), vars(ObjectSet(**{k: getattr(o, k) for k in vars(o)})))
        # Each agent's arrays are contiguous, non-overlapping slices of the frame's arrays.
        assert all(getattr(o, f).flags.c_contiguous for f in OBJECT_FIELDS if getattr(o, f) is not None)


class _PerAgent:
    """The pipeline's detection loop before DetectorBatch: each live agent's detect / detect_view in turn."""

    def __init__(self, detectors: list) -> None:
        self.detectors = detectors

    def detect_all(self, world: WorldState, agents: list[int], rngs: list, want_view: bool = False) -> tuple:
        if want_view:
            pairs = [self.detectors[a].detect_view(world, a, r) for a, r in zip(agents, rngs, strict=True)]
            return [p[0] for p in pairs], [p[1] for p in pairs]
        return [self.detectors[a].detect(world, a, r) for a, r in zip(agents, rngs, strict=True)], [None] * len(agents)


@pytest.mark.parametrize(
    ("scenario", "overrides"),
    [
        ("highway", {}),
        ("intersection", {"fusion": "bev_features"}),  # buildings, and views for the joint detection
        ("occluded_stop", {"fusion": "queries"}),  # detectors with queries
    ],
)
def test_env_with_batched_detection_equals_per_agent_detection(make_env, scenario: str, overrides: dict) -> None:
    """Two envs, one seed: the batched pipeline and the per-agent loop return the same steps bit for bit."""
    # traci: both simulations live in this process (libsumo runs one per process).
    a = make_env(scenario, duration_s=6.0, **{"backend.sumo.connection": "traci"}, **overrides)
    b = make_env(scenario, duration_s=6.0, **{"backend.sumo.connection": "traci"}, **overrides)
    b.pipeline.detector_batch = _PerAgent(b.pipeline.detectors)
    out_a, out_b = [a.reset(seed=3)], [b.reset(seed=3)]
    for _ in range(12):
        if not (a.agents and b.agents):
            break
        out_a.append(a.step({n: np.zeros_like(a.action_space(n).sample()) for n in a.agents}))
        out_b.append(b.step({n: np.zeros_like(b.action_space(n).sample()) for n in b.agents}))
    out_a.append(a.episode_metrics())
    out_b.append(b.episode_metrics())
    assert len(out_a) > 5
    assert_identical(out_a, out_b)


def test_a_detector_replaced_after_construction_is_the_one_that_detects() -> None:
    """Studies wrap ``pipeline.detectors[i]`` after the env is built (query-head training collects evidence
    that way): the batched frame must call the wrapper, not the detector it replaced."""
    from refpts_env.env import RefPtsParallelEnv

    class Counting:
        def __init__(self, inner: object) -> None:
            self.inner, self.calls = inner, 0

        def __getattr__(self, name: str) -> object:
            return getattr(self.inner, name)

        def detect_view(self, *a: object, **k: object) -> object:
            self.calls += 1
            return self.inner.detect_view(*a, **k)  # type: ignore[attr-defined]

        def detect(self, *a: object, **k: object) -> object:
            self.calls += 1
            return self.inner.detect(*a, **k)  # type: ignore[attr-defined]

    env = RefPtsParallelEnv("highway", duration_s=2.0, fusion="refpts")
    try:
        env.reset(seed=0)
        wrapped = Counting(env.pipeline.detectors[1])
        env.pipeline.detectors[1] = wrapped
        for _ in range(3):
            env.step(dict.fromkeys(env.agents, 0))
        assert wrapped.calls == 3
    finally:
        env.close()


# ----------------------------------------------------------------------------- compiled kernels against numpy

_needs_numba = pytest.mark.skipif(perception_kernels() is None, reason="numba not installed: only the numpy path runs")


def _numpy_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Run the batch and the occlusion test on their numpy code (the compiled kernels' reference)."""
    monkeypatch.setattr(batch, "perception_kernels", lambda: None)
    monkeypatch.setattr(visibility, "perception_kernels", lambda: None)


def _run_both(
    cfgs: list[DetectorConfig], world: WorldState, seed: int, frames: int, want_view: bool, monkeypatch
) -> int:
    """detect_all on the compiled kernels and on numpy, ``frames`` frames: the same sets, views and draws."""
    agents = list(range(len(cfgs)))
    runs = []
    for compiled in (True, False):
        if not compiled:
            _numpy_path(monkeypatch)
        b = DetectorBatch([Detector(c) for c in cfgs])
        rngs = [np.random.default_rng([seed, a]) for a in agents]
        frames_out = []
        for k in range(frames):
            w = replace(world, time=0.2 * k, pos=world.pos + np.pad(world.vel * 0.2 * k, ((0, 0), (0, 1))))
            frames_out.append(b.detect_all(w, agents, rngs, want_view))
        runs.append((frames_out, [r.bit_generator.state for r in rngs]))
        monkeypatch.undo()
    (got, got_states), (ref, ref_states) = runs
    n = 0
    for (out, views), (out2, views2) in zip(got, ref, strict=True):
        for o, o2 in zip(out, out2, strict=True):
            assert_same_objects(o, o2)
            n += len(o)
        for v, v2 in zip(views, views2, strict=True):
            assert (v is None) == (v2 is None)
            if v is not None:
                _assert_same_view(v, v2)
    assert got_states == ref_states
    return n


@_needs_numba
@pytest.mark.parametrize("occluders", [False, True])
@pytest.mark.parametrize("want_view", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_compiled_detect_all_equals_numpy(seed: int, want_view: bool, occluders: bool, monkeypatch) -> None:
    rng = np.random.default_rng(300 + seed)
    cfgs = _configs()
    world = _world(rng, 150, len(cfgs), occluders)
    assert _run_both(cfgs, world, seed, 5, want_view, monkeypatch) > 200


@_needs_numba
@pytest.mark.parametrize("seed", range(10))
def test_compiled_detect_all_equals_numpy_on_random_mixes(seed: int, monkeypatch) -> None:
    """Any mix of detectors (all round only, FOVs without occlusion, one agent, empty and crowded worlds)."""
    rng = np.random.default_rng(400 + seed)
    pool = _configs()
    k = int(rng.integers(1, 6))
    cfgs = [pool[i] for i in rng.integers(0, len(pool), k)]
    world = _world(rng, int(rng.integers(k, 200)), k, bool(rng.random() < 0.5))
    _run_both(cfgs, world, seed, 3, bool(rng.random() < 0.5), monkeypatch)


@_needs_numba
def test_float32_worlds_and_boxes_take_the_numpy_path(monkeypatch) -> None:
    """The kernels are compiled for float64: other dtypes get numpy's promotions, on either path."""
    rng = np.random.default_rng(15)
    cfgs = _configs()[:4]
    world = _world(rng, 80, 4, True)
    world = replace(world, **{f: getattr(world, f).astype(np.float32) for f in ("pos", "vel", "size", "yaw")})
    assert _run_both(cfgs, world, 1, 2, True, monkeypatch) > 20
    xy = rng.uniform(-30.0, 30.0, (20, 2)).astype(np.float32)
    args = (xy, np.zeros(20, np.float32), np.full(20, 4.6), np.full(20, 1.8), np.arange(20))
    got = visible_fraction(*args)
    _numpy_path(monkeypatch)
    assert got.tobytes() == visible_fraction(*args).tobytes()


@_needs_numba
def test_compiled_detect_all_equals_numpy_at_the_thresholds(monkeypatch) -> None:
    """Objects exactly at the range and the minimum range, and long occluders centred exactly on the gather radius
    in front of a target at the range (standing objects straight ahead: positions and distances exact); each
    agent far from the others, each test in its own direction."""
    from test_perception import make_world

    lidar = replace(PROFILES["lidar_short"], latency_s=0.0)
    cam = replace(PROFILES["camera_mono"], latency_s=0.0, class_confusion=0.5)
    car_, small, long_x, long_y = (4.6, 1.85, 1.6), (0.4, 0.4, 1.0), (30.0, 2.5, 3.6), (2.5, 30.0, 3.6)
    cfgs = [lidar, cam, cam, lidar, cam]
    objs = [(0.0, 1000.0 * a, 0.0, *car_, 0.0, 0.0) for a in range(len(cfgs))]
    for a, cfg in enumerate(cfgs):
        y0, r, g = 1000.0 * a, cfg.range_m, cfg.range_m + 10.0
        if a in (0, 1):
            objs += [(r, y0, 0.0, *car_, 0.0, 0.0), (g, y0, 0.0, *long_x, 0.0, 0.0)]  # hidden at the gather radius
        elif a in (2, 3):
            objs += [(r, y0, 0.0, *car_, 0.0, 0.0)]  # visible, exactly at the range
        else:
            objs += [(cfg.min_range_m, y0, 0.0, *small, 0.0, 0.0)]
        if a == 0:
            objs += [(0.0, y0 + cfg.min_range_m, 0.0, *small, 0.0, 0.0), (0.0, y0 - r, 0.0, *car_, 0.0, 0.0)]
            objs += [(-g, y0, 0.0, *long_y, 0.0, 0.0), (-r, y0, 0.0, *car_, 0.0, 0.0)]
    world = make_world(objs, n_agents=len(cfgs))
    for k in range(len(cfgs)):
        one = replace(world, agent_rows=world.agent_rows[[k]], agents=agent_states(1))
        _run_both([cfgs[k]], one, 5 + k, 6, True, monkeypatch)
    assert _run_both(cfgs, world, 9, 6, True, monkeypatch) > 10


@_needs_numba
def test_compiled_detect_all_equals_numpy_on_degenerate_boxes(monkeypatch) -> None:
    """A ray along a box edge, coincident boxes, a box around the sensor."""
    from test_perception import make_world

    lidar = replace(PROFILES["lidar_short"], latency_s=0.0, clutter_rate=3.0)
    cam = replace(PROFILES["camera_mono"], latency_s=0.0)
    objs = [(0.0, 0.0, 0.0, 4.6, 1.85, 1.6, 0.0, 0.0), (0.0, 500.0, 0.0, 4.6, 1.85, 1.6, 0.0, 0.0)]
    objs += [(20.0, 0.0, 0.0, 4.6, 2.0, 1.6, 0.0, 0.0), (10.0, 1.0, 0.0, 4.6, 2.0, 1.6, 0.0, 0.0)]  # a ray on an edge
    objs += [(30.0, 3.0, 0.3, 12.0, 2.5, 3.6, 1.0, 0.0)] * 2 + [(0.0, 20.0, 0.0, 4.6, 1.85, 1.6, 0.0, 0.0)]
    objs += [(0.5, 500.0, 0.0, 4.6, 1.85, 1.6, 0.0, 0.0), (20.0, 500.0, 0.0, 4.6, 1.85, 1.6, 0.0, 0.0)]
    world = make_world(objs, n_agents=2)
    assert _run_both([lidar, cam], world, 5, 6, True, monkeypatch) > 5


@_needs_numba
@pytest.mark.parametrize("seed", range(6))
def test_compiled_visible_fraction_equals_numpy(seed: int, monkeypatch) -> None:
    """Random crowded scenes, rays exactly along box edges (NaN slabs), coincident boxes, a box around the
    sensor, non-finite boxes; one scene and grouped scenes, with and without segments."""
    rng = np.random.default_rng(500 + seed)
    scenes = []
    for g in range(5):
        m = int(rng.integers(0, 40))
        xy = rng.uniform(-50.0, 50.0, (m, 2))
        yaw = np.where(rng.random(m) < 0.5, 0.0, rng.uniform(-np.pi, np.pi, m))
        length, width = rng.uniform(3.0, 12.0, m), rng.choice([2.0, 1.8, 2.5], m)
        if g == 1:  # symmetric target straight ahead (middle ray at angle 0) behind a box whose edge is y = 0
            xy = np.concatenate([xy, [[20.0, 0.0], [10.0, 1.0], [10.0, -1.0], [30.0, 0.0], [30.0, 0.0], [0.3, 0.1]]])
            yaw = np.concatenate([yaw, [0.0, 0.0, 0.0, 0.0, 0.0, 0.2]])
            length = np.concatenate([length, [4.0, 4.0, 4.0, 5.0, 5.0, 4.6]])
            width = np.concatenate([width, [2.0, 2.0, 2.0, 2.0, 2.0, 1.8]])
        if g == 2 and xy.shape[0] > 3:
            xy[0] = np.nan
            yaw[1] = np.inf
        m = xy.shape[0]
        tg = np.sort(rng.choice(m, int(rng.integers(0, m + 1)), replace=False)) if m else np.zeros(0, np.intp)
        seg = rng.uniform(-30.0, 30.0, (int(rng.integers(0, 4)), 4)) if g % 2 else None
        scenes.append((xy, yaw, length, width, tg.astype(np.intp), seg))

    def grouped() -> np.ndarray:
        starts = np.concatenate([[0], np.cumsum([s[0].shape[0] for s in scenes])]).astype(np.intp)
        return visible_fraction_grouped(
            np.concatenate([s[0] for s in scenes]),
            np.concatenate([s[1] for s in scenes]),
            np.concatenate([s[2] for s in scenes]),
            np.concatenate([s[3] for s in scenes]),
            starts,
            np.concatenate([s[4] + starts[g] for g, s in enumerate(scenes)]).astype(np.intp),
            np.concatenate([np.full(s[4].shape[0], g) for g, s in enumerate(scenes)]).astype(np.intp),
            7,
            [s[5] for s in scenes],
        )

    with np.errstate(invalid="ignore"):
        got = [visible_fraction(*s[:5], k, s[5]) for s in scenes for k in (1, 7)] + [grouped()]
        _numpy_path(monkeypatch)
        ref = [visible_fraction(*s[:5], k, s[5]) for s in scenes for k in (1, 7)] + [grouped()]
    assert sum(r.shape[0] for r in ref) > 20 and any((r < 1.0).any() for r in ref)
    for a, b in zip(got, ref, strict=True):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()


@_needs_numba
def test_compiled_yaw_wrap_equals_wrap_angle() -> None:
    """The in-place fast path where every angle allows it, else untouched (the caller takes wrap_angle)."""
    k = perception_kernels()
    two_pi = 2.0 * np.pi
    edges = np.array([np.pi + two_pi, np.pi - 2.0 * two_pi, -np.pi, np.pi, 0.0, -0.0, 3.0 * np.pi, -3.0 * np.pi])
    edges = np.concatenate([edges, np.nextafter(edges, np.inf), np.nextafter(edges, -np.inf)])
    rng = np.random.default_rng(6)
    for a in [edges, rng.uniform(-9.0, 9.0, 200), np.zeros(0), np.array([1.0, np.nan]), np.array([40.0, 0.1])]:
        ok_fast = a.size > 0 and bool(((np.pi - a) >= -two_pi).all() and ((np.pi - a) < 2.0 * two_pi).all())
        b = a.copy()
        assert k.wrap_in_place(b) == (ok_fast or a.size == 0)
        if ok_fast:
            assert b.tobytes() == wrap_angle(a).tobytes()
        elif a.size:
            assert b.tobytes() == a.tobytes()


@_needs_numba
def test_compiled_ray_box_entry_equals_numpy() -> None:
    """Every special ray against every box of a grid (all pairs forced to be candidates): the entries and the
    blocking equal ray_box_entry's, for rays along the axes (signed zeros) and along box edges (0 * inf = NaN
    slabs), degenerate and non-finite boxes."""
    grid = np.array(
        np.meshgrid(
            [10.0, -10.0, 0.0, 3.0],  # x
            [0.0, 1.0, -1.0, 0.5, -0.5],  # y
            [0, 1, 2, 3, 4],  # heading: the four axis directions (exact cosines and sines), and 0.3
            [2.0, 0.0],  # half length
            [1.0, 0.5],  # half width
            indexing="ij",
        )
    ).reshape(5, -1)
    x, y, h, hl, hw = grid[0], grid[1], grid[2].astype(int), grid[3], grid[4]
    yc = np.array([1.0, 0.0, -1.0, 0.0, np.cos(0.3)])[h]
    ys = np.array([0.0, 1.0, 0.0, -1.0, np.sin(0.3)])[h]
    x, y, yc, ys = (
        np.concatenate([v, e])
        for v, e in zip(
            (x, y, yc, ys),
            ([np.nan, np.inf, 1.0], [0.0, 0.0, np.nan], [1.0, 1.0, np.inf], [0.0, 0.0, 0.0]),
            strict=True,
        )
    )
    hl, hw = np.concatenate([hl, [1.0, 1.0, 1.0]]), np.concatenate([hw, [1.0, 1.0, 1.0]])
    n_b = x.shape[0]
    rc = np.tile([1.0, 1.0, 0.0, -0.0, -1.0, 0.0, np.cos(0.1), np.cos(2.0)], (n_b, 1))
    rs = np.tile([0.0, -0.0, 1.0, 1.0, 0.0, -1.0, np.sin(0.1), np.sin(2.0)], (n_b, 1))
    n_k = rc.shape[1]
    targets = np.arange(n_b, dtype=np.intp)
    blocked, own, vis = np.zeros((n_b, n_k), bool), np.empty((n_b, n_k)), np.empty(n_b)
    z, one = np.zeros(n_b), np.ones(n_b)
    perception_kernels().rays_blocked(
        x, y, yc, ys, hl, hw, z, one, z, one, np.array([0, n_b], np.intp), targets, np.zeros(n_b, np.intp), rc, rs,
        blocked, own, vis,
    )  # fmt: skip
    with np.errstate(invalid="ignore"):  # the non-finite boxes
        ent = visibility.ray_box_entry(rc[:, :, None], rs[:, :, None], x, y, yc, ys, hl, hw)  # (T, K, B)
    ref_own = ent[targets, :, targets]
    ent[targets, :, targets] = np.inf  # a box never occludes itself
    ref_blocked = (ent < ref_own[:, :, None]).any(axis=2)
    assert np.isnan(ref_own).any() and ref_blocked.any() and not ref_blocked.all()
    # The entries only meet comparisons: the same values as numbers (the signs of NaNs and zeros may differ, as
    # between numpy's own SIMD and scalar fmin / fmax loops).
    nan = np.isnan(ref_own)
    assert (np.isnan(own) == nan).all() and (own[~nan] == ref_own[~nan]).all()
    assert (blocked == ref_blocked).all()
    assert vis.tobytes() == (1.0 - np.add.reduce(ref_blocked, axis=1) * (1.0 / n_k)).tobytes()


@_needs_numba
@pytest.mark.parametrize("n_rays", [1, 5, 7])
def test_compiled_extents_equal_numpy(n_rays: int) -> None:
    """The corners, angular extents and ray angles (kernels corners, extents) equal _extent's and _boxes' numpy
    values bit for bit: random boxes, boxes across the -x axis, on the axes, at the origin, non-finite."""
    k = perception_kernels()
    rng = np.random.default_rng(13)
    n = 400
    xy = rng.uniform(-60.0, 60.0, (n, 2))
    xy[:40, 1] = rng.choice([0.0, -0.0, 1e-12], 40)
    xy[:20, 0] = -np.abs(xy[:20, 0])
    xy[40:44] = [[0.0, 0.0], [np.nan, 1.0], [np.inf, 0.0], [1.0, 0.0]]
    yaw = rng.uniform(-4.0, 4.0, n)
    yaw[44:60] = rng.choice([0.0, np.pi, -np.pi / 2], 16)
    length, width = rng.uniform(0.0, 20.0, n), rng.uniform(0.0, 3.0, n)
    with np.errstate(invalid="ignore"):
        x, y, hl, hw, lo, hi, dist, cen, half, _rad = visibility._boxes(xy, yaw, length, width)
        targets = np.sort(rng.choice(n, 150, replace=False)).astype(np.intp)
        lt = lo[targets]
        ang_ref = lt[:, None] + (hi[targets] - lt)[:, None] * ((np.arange(n_rays) + 0.5) / n_rays)
        theta = np.arctan2(y, x)
        alpha = yaw - theta
        along, across = np.empty((n, 4)), np.empty((n, 4))
        k.corners(dist, hl, hw, np.cos(alpha), np.sin(alpha), along, across)
        rel = np.arctan2(across, along)
    got = [np.empty(n) for _ in range(4)] + [np.empty((150, n_rays))]
    k.extents(theta, rel, targets, *got)
    for a, b in zip(got, [lo, hi, cen, half, ang_ref], strict=True):
        assert a.tobytes() == b.tobytes()
