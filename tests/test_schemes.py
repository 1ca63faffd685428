"""The sharing schemes in the env: queries, BEV feature maps, sparse maps, raw points, on a loaded channel."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from conftest import assert_identical, keep_all

from refpts_env.comm.message import Fields
from refpts_env.config import ConfigError
from refpts_env.env import RefPtsParallelEnv
from refpts_env.perception.joint import SharedView, joint_detect
from refpts_env.scenario import load_scenario

MakeEnv = Callable[..., RefPtsParallelEnv]
LOADED = {
    "capacity_bps": 6e6,
    "penetration": 0.3,
    "background": {"model": "cam_cpm"},
    "propagation": {"model": "3gpp", "environment": "urban"},
    "contention": {"model": "sepulcre"},
}


def episode(env: RefPtsParallelEnv, seed: int, frames: int) -> list[dict[str, Any]]:
    """Per frame: the ego's fused objects and tracks (arrays) and every agent's infos."""
    env.reset(seed=seed)
    out = []
    for _ in range(frames):
        if not env.agents:
            break
        _, _, _, _, infos = env.step(keep_all(env))
        a = env.record.agents[0]
        out.append(
            {
                "infos": copy.deepcopy(infos),
                "fused": None if a.fused is None else (a.fused.objects.pos, a.fused.objects.gt_id),
                "tracks": None if a.tracks is None else (a.tracks.objects.pos, a.tracks.ids),
            }
        )
    env.close()  # libsumo runs one simulation per process
    return out


def test_bev_map_that_cannot_arrive_gives_the_ego_only_result(make_env: MakeEnv) -> None:
    """At 1 kbit/s no 1 KB tile reaches anyone before the deadline: the result is ``none``'s, bit for bit."""
    kw = {"duration_s": 4.0, "control.action": "continuous"}
    alone = episode(make_env("intersection", fusion="none", **kw), 3, 20)
    starved = episode(make_env("intersection", fusion="bev_features", channel={"capacity_bps": 1e3}, **kw), 3, 20)
    assert len(alone) == len(starved) == 20
    for a, b in zip(alone, starved, strict=True):
        assert_identical(a["fused"], b["fused"])
        assert_identical(a["tracks"], b["tracks"])
        comm = b["infos"]["ego"]["comm"]
        assert comm["payload_bytes_in_time"] == 0 and comm["payload_delivered_frac"] == 0.0
        assert comm["payload_bytes_due"] == 2 * 40_000 * 1028  # two senders' maps, tile headers included


def test_queries_that_cannot_arrive_give_the_ego_only_result(make_env: MakeEnv) -> None:
    """``queries`` gives every detector a query: its noise must not shift the detections (paired with none)."""
    kw = {"duration_s": 3.0, "control.action": "continuous"}
    alone = episode(make_env("occluded_stop", fusion="none", **kw), 2, 15)
    starved = episode(make_env("occluded_stop", fusion="queries", channel={"capacity_bps": 1e2}, **kw), 2, 15)
    assert len(alone) == len(starved) == 15
    for a, b in zip(alone, starved, strict=True):
        assert b["infos"]["ego"]["comm"]["bytes_received"] == 0
        assert_identical(a["fused"], b["fused"])
        assert_identical(a["tracks"], b["tracks"])


def test_bev_map_at_unlimited_capacity_gives_the_joint_detection(make_env: MakeEnv) -> None:
    """Every tile arrives; what the ego fuses is the joint detection over its view and the senders' whole views."""
    env = make_env("intersection", fusion="bev_features", channel={"capacity_bps": math.inf}, duration_s=8.0)
    env.reset(seed=5)
    pipe = env.pipeline
    added = 0
    for _ in range(40):
        det_states = [copy.deepcopy(g.bit_generator.state) for g in pipe.det_rng]
        joint_state = copy.deepcopy(pipe.joint_rng[0].bit_generator.state)
        _, _, _, _, infos = env.step(keep_all(env))
        if "ego" not in infos:
            break
        rec = env.record
        assert infos["ego"]["comm"]["payload_delivered_frac"] == 1.0
        added += infos["ego"]["comm"]["joint_added"]
        # Recompute the frame's views and the joint detection from the same streams.
        views, dets = [], []
        for i, g in enumerate(pipe.det_rng):
            r = np.random.Generator(type(g.bit_generator)())
            r.bit_generator.state = det_states[i]
            d, v = pipe.detectors[i].detect_view(rec.world, i, r) if rec.agents[i].alive else (None, None)
            dets.append(d)
            views.append(v)
        scheme = pipe.scheme
        assert scheme is not None
        shared = [
            SharedView(
                s,
                pipe.detectors[s],
                views[s],
                scheme.covered(s, views[s], rec.world, np.ones(scheme.grid.n_tiles, bool)),
                scheme.weight(s, 0),
                rec.agents[s].believed_pose,
            )
            for s in (1, 2)
            if rec.agents[s].alive
        ]
        rj = np.random.Generator(type(pipe.joint_rng[0].bit_generator)())
        rj.bit_generator.state = joint_state
        want = joint_detect(
            pipe.detectors[0], dets[0], views[0], rec.world, rec.agents[0].believed_pose, shared, rj, scheme.extent(0)
        ).objects
        fused = rec.agents[0].fused.objects
        assert np.array_equal(fused.gt_id, want.gt_id)
        # Fusion brings the detections to the present by their velocity (compensate_delay).
        np.testing.assert_array_equal(fused.pos[:, :2], want.pos[:, :2] + want.vel * want.age[:, None])
    assert added > 0


def test_same_seed_same_run_with_the_loaded_channel(make_env: MakeEnv) -> None:
    kw = {"duration_s": 3.0, "channel": {**LOADED, "propagation": {"model": "3gpp"}}, "comm.channel.dcc.enabled": True}
    a = episode(make_env("highway", fusion="bev_sparse", **kw), 2, 15)
    b = episode(make_env("highway", fusion="bev_sparse", **kw), 2, 15)
    assert len(a) == 15
    assert_identical(a, b)
    c = episode(make_env("highway", fusion="bev_sparse", **kw), 4, 15)
    assert [x["infos"]["ego"]["comm"]["bytes_offered"] for x in a] != [
        x["infos"]["ego"]["comm"]["bytes_offered"] for x in c
    ]
    # The loaded channel is on: the medium is busy and the counters are finite numbers.
    comm = a[-1]["infos"]["ego"]["comm"]
    assert 0.0 < comm["channel_busy_ratio"] <= 1.0
    for k in ("channel_busy_ratio", "airtime_s", "payload_delivered_frac"):
        assert math.isfinite(comm[k])
    assert all(math.isfinite(v) for v in comm["pdr_by_distance"].values())


def test_queries_scheme_sends_every_query(make_env: MakeEnv) -> None:
    env = make_env("intersection", fusion="queries", duration_s=2.0, codec={"layout": "paper"})
    env.reset(seed=1)
    assert all(d.cfg.query_dim == 262 for d in env.pipeline.detectors)
    env.step(keep_all(env))
    codec = env.pipeline.codec
    n_shared = 0
    for a in env.record.agents:
        for msg in a.sent:
            if len(msg.objects):
                assert msg.fields & Fields.QUERY and msg.objects.query.shape[1] == 262
                n_shared += len(msg.objects)
    assert n_shared > 0
    assert codec.bytes_per_object(Fields.VEL | Fields.QUERY, 262) == 267 * 4


def test_scheme_config_errors_name_the_field() -> None:
    with pytest.raises(ConfigError, match=r"fusion\.method"):
        load_scenario("intersection", fusion="bev_magic")
    with pytest.raises(ConfigError, match="penetration"):
        load_scenario("intersection", channel={"penetration": 1.2})
    with pytest.raises(ConfigError, match="propagation"):
        load_scenario("highway", channel={"propagation": {"model": "free_space"}})
    with pytest.raises(ConfigError, match="tile_cells"):
        load_scenario("highway", fusion={"method": "bev_features", "bev": {"tile_cells": [4, 4]}})


def test_joint_detection_adds_exactly_the_delivered_objects() -> None:
    """A front-only ego and a 360 degree sender: objects behind the ego are detected exactly where the sender's
    tiles arrived, never beyond the sender's range, and with its noise; nothing arriving changes nothing."""
    from test_payloads import make_world

    from refpts_env.comm.schemes import SizedScheme
    from refpts_env.fusion.config import FusionConfig
    from refpts_env.perception import Detector, DetectorConfig
    from refpts_env.types import Pose

    ego_cfg = DetectorConfig(kind="perfect", range_m=120.0, fov_deg=40.0)
    snd_cfg = DetectorConfig(kind="gt_fnfp", range_m=50.0, range_std_m=0.3, cross_std_m=0.3)
    rng = np.random.default_rng(1)
    xy = np.vstack([[0.0, 0.0], [-30.0, 0.0], np.column_stack([rng.uniform(-100, -5, 60), rng.uniform(-40, 40, 60)])])
    world = make_world(xy)
    ego, snd = Detector(ego_cfg), Detector(snd_cfg)
    own, own_view = ego.detect_view(world, 0, np.random.default_rng(2))
    _, snd_view = snd.detect_view(world, 1, np.random.default_rng(3))
    scheme = SizedScheme(FusionConfig(method="bev_features"), ["a", "b"], [ego_cfg, snd_cfg], 1398)
    pose_e, pose_s = Pose(0.0, 0.0, 0.0), Pose(-30.0, 0.0, 0.0)
    assert len(own) == 0  # everything is behind the ego
    for trial in range(5):
        delivered = np.random.default_rng(trial).random(scheme.grid.n_tiles) < 0.5
        covered = scheme.covered(1, snd_view, world, delivered)
        sv = SharedView(1, snd, snd_view, covered, scheme.weight(1, 0), pose_s)
        res = joint_detect(ego, own, own_view, world, pose_e, [sv], np.random.default_rng(4), scheme.extent(0))
        want = set(world.ids[snd_view.rows[covered & (snd_view.rows != 0)]].tolist())  # the ego is not an object
        assert set(res.objects.gt_id.tolist()) == want and res.stats.n_added == len(want)
        # Placed with the sender's noise (0.3 m), not at ground truth.
        at = {int(g): i for i, g in enumerate(world.ids)}
        err = np.array([np.hypot(*(res.objects.pos[k, :2] - xy[at[int(g)]])) for k, g in enumerate(res.objects.gt_id)])
        assert 0.0 < np.median(err) < 1.5
    # Objects farther than 50 m from the sender are never seen through it.
    far = np.flatnonzero(np.hypot(*(xy - xy[1]).T) > 50.0)
    assert far.size > 10 and not np.isin(far, snd_view.rows).any()
    none = SharedView(1, snd, snd_view, np.zeros(snd_view.rows.size, bool), 1.0, pose_s)
    res = joint_detect(ego, own, own_view, world, pose_e, [none], np.random.default_rng(4), scheme.extent(0))
    assert res.objects is own


@pytest.mark.parametrize("weight", [1.0, 0.5])
def test_joint_detection_keeps_every_views_evidence(weight: float) -> None:
    """Two views that each detect an object with p = 0.6: the joint head detects it with
    1 - (1 - 0.6)(1 - w 0.6) (what late fusion of the two detectors reaches when w = 1), not with the
    single-draw 0.6 of the combined visibility; the ego's own detections stay as they were."""
    from test_payloads import make_world

    from refpts_env.perception import Detector, DetectorConfig
    from refpts_env.types import Pose

    cfg = DetectorConfig(kind="gt_fnfp", range_m=200.0, fn_rate=0.4)
    rng = np.random.default_rng(11)
    n = 2000
    xy = np.vstack([[0.0, 0.0], [-30.0, 0.0], np.column_stack([rng.uniform(-80, 80, n), rng.uniform(-80, 80, n)])])
    world = make_world(xy)
    ego, snd = Detector(cfg), Detector(cfg)
    own, own_view = ego.detect_view(world, 0, np.random.default_rng(2))
    _, snd_view = snd.detect_view(world, 1, np.random.default_rng(3))
    assert np.allclose(own_view.p[own_view.rows >= 2], 0.6) and np.allclose(snd_view.p[snd_view.rows >= 2], 0.6)
    sv = SharedView(1, snd, snd_view, np.ones(snd_view.rows.size, bool), weight, Pose(-30.0, 0.0, 0.0))
    res = joint_detect(ego, own, own_view, world, Pose(0.0, 0.0, 0.0), [sv], np.random.default_rng(4))
    objects = set(world.ids[2:].tolist())
    hit = set(res.objects.gt_id.tolist()) & objects
    assert set(own.gt_id.tolist()) & objects <= hit  # the ego's own detections are kept
    p = 1.0 - 0.4 * (1.0 - weight * 0.6)
    sd = np.sqrt(p * (1.0 - p) / n)
    assert abs(len(hit) / n - p) < 4.0 * sd  # 0.84 (w = 1) or 0.72 (w = 0.5), not 0.6
