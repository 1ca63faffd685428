"""Misbehaviour detection (fusion/trust.py): the ego's clear view, per-sender trust, F2MD-style sender checks,
and the phantom stopped car ahead in a running env (issue 15, item 9)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from refpts_env.comm.message import Fields
from refpts_env.config import build
from refpts_env.env import RefPtsParallelEnv
from refpts_env.fusion import ReceivedRefPts, RefPtsFusion, VisibleRegion
from refpts_env.fusion.config import FusionConfig, PlausibilityConfig
from refpts_env.fusion.prepare import Senders
from refpts_env.fusion.trust import EgoView, MisbehaviourScreen, ray_hits, take_senders
from refpts_env.rollout import rollout
from refpts_env.scenario import load_scenario
from refpts_env.types import ObjectSet, Pose

CAR = (4.5, 1.9, 1.6)
WIDE = VisibleRegion(range_m=100.0)
ORIGIN = Pose(0.0, 0.0, 0.0)
PC = PlausibilityConfig()


def objs(xy, vel=None, size=CAR) -> ObjectSet:
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    return ObjectSet(
        pos=np.column_stack([xy, np.zeros(n)]),
        vel=np.zeros((n, 2)) if vel is None else np.asarray(vel, float).reshape(n, 2),
        size=np.tile(np.asarray(size, float), (n, 1)),
        yaw=np.zeros(n),
        score=np.full(n, 0.9),
        cls=np.zeros(n, np.int16),
    )


def rx(sender: int, xy, pose: Pose, t: float) -> ReceivedRefPts:
    """Points given in the ego frame (ego at the origin facing +x), sent by a sender at ``pose``."""
    p = np.asarray(xy, float).reshape(-1, 2)
    c, s = np.cos(-pose.yaw), np.sin(-pose.yaw)
    d = p - [pose.x, pose.y]
    local = np.column_stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]])
    return ReceivedRefPts(sender, pose, t, Fields.VEL, objs(local))


def fuser(**plaus) -> RefPtsFusion:
    return RefPtsFusion(build(FusionConfig, {"method": "refpts_v", "plausibility": plaus}), ego_index=0)


# ------------------------------------------------------------------- the ego's view


def test_ray_hits_segments() -> None:
    a = np.array([[5.0, -1.0], [5.0, 2.0], [20.0, -1.0], [0.0, 0.0]])
    b = np.array([[5.0, 1.0], [5.0, 3.0], [20.0, 1.0], [10.0, 0.0]])  # crossing, above, beyond, collinear
    hits = ray_hits(np.array([[10.0, 0.0]]), a, b)
    np.testing.assert_array_equal(hits[0], [True, False, False, False])


def test_ego_view_clear_shadowed_far_and_seen() -> None:
    own = objs([[10.0, 0.0], [5.0, 8.0]])
    building = [np.array([[-30.0, 5.0], [-10.0, 5.0], [-10.0, 25.0], [-30.0, 25.0]])]
    view = EgoView(VisibleRegion(range_m=100.0, fov_deg=360.0), own, ORIGIN, building, PC)
    pts = np.array(
        [
            [0.0, -15.0],  # clear, nothing there: contradicted
            [20.0, 0.0],  # behind the own detection at 10 m
            [-20.0, 30.0],  # behind the building
            [-25.0, 0.0],  # clear (the building is to the north-west)
            [40.0, 0.0],  # beyond certain_range_m (30 m)
            [11.0, 0.5],  # near an own detection: seen
            [5.0, 9.5],  # near the other own detection: seen (its own box does not hide it)
        ]
    )
    np.testing.assert_array_equal(view.visible(pts), [True, False, False, True, False, True, True])
    np.testing.assert_array_equal(view(pts), [True, False, False, True, False, False, False])
    # A car only half hidden is not in clear view (three rays across its width).
    np.testing.assert_array_equal(view.visible(np.array([[20.0, 1.9], [20.0, 4.0]])), [False, True])
    # The map's buildings are in the world frame: a rotated, moved ego sees them where they are.
    moved = EgoView(WIDE, ObjectSet.empty(), Pose(-20.0, 0.0, np.pi / 2), building, PC)
    assert not moved.visible(np.array([[20.0, 0.0]]))[0]  # 20 m "ahead" (north) is inside the building
    fov = EgoView(VisibleRegion(range_m=100.0, fov_deg=70.0), ObjectSet.empty(), ORIGIN, (), PC)
    np.testing.assert_array_equal(fov(np.array([[15.0, 0.0], [0.0, 15.0]])), [True, False])


def test_take_senders_keeps_groups_and_queries() -> None:
    obj = objs([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0], [5.0, 0.0]])
    q = np.arange(6, dtype=np.float32).reshape(3, 2)
    s = Senders(obj, np.array([0, 0, 1, 1, 1]), [2, 3], np.array([True, False]), np.array([False, True]), [None, q])
    t = take_senders(s, np.array([2, 4]))
    assert t is not None and t.sizes == [2] and t.group.tolist() == [0, 0]
    np.testing.assert_array_equal(t.obj.pos[:, 0], [3.0, 5.0])
    np.testing.assert_array_equal(t.queries[0], q[[0, 2]])
    assert t.has_vel.tolist() == [False] and t.has_size.tolist() == [True]
    u = take_senders(s, np.array([1, 3]))
    assert u is not None and u.sizes == [1, 1] and u.group.tolist() == [0, 1] and u.queries[0] is None
    assert take_senders(s, np.zeros(0, np.int64)) is None


def test_take_senders_matches_the_regrouping_on_random_rows() -> None:
    """Rows kept from every sender (the groups keep their numbers) or from some: the same points, groups,
    sizes, flags and queries as renumbering the groups that keep points (dtypes included)."""
    rng = np.random.default_rng(3)
    for trial in range(300):
        sizes = [int(k) for k in rng.integers(1, 6, int(rng.integers(1, 5)))]
        m = sum(sizes)
        group = np.repeat(np.arange(len(sizes)), sizes)
        obj = objs(rng.normal(0.0, 10.0, (m, 2)).tolist())
        queries = [rng.normal(size=(k, 3)).astype(np.float32) if rng.random() < 0.4 else None for k in sizes]
        s = Senders(obj, group, sizes, rng.random(len(sizes)) < 0.5, rng.random(len(sizes)) < 0.5, queries)
        rows = np.flatnonzero(rng.random(m) < (0.9 if trial % 2 else 0.5))
        got = take_senders(s, rows)
        if rows.size == 0:
            assert got is None
            continue
        present = np.unique(group[rows])
        starts = np.cumsum([0, *sizes[:-1]])
        assert got is not None and got.sizes == [int(np.count_nonzero(group[rows] == k)) for k in present]
        np.testing.assert_array_equal(got.group, np.searchsorted(present, group[rows]))
        assert got.group.dtype == np.int64 and got.has_vel.dtype == got.has_size.dtype == bool
        np.testing.assert_array_equal(got.has_vel, s.has_vel[present])
        np.testing.assert_array_equal(got.has_size, s.has_size[present])
        np.testing.assert_array_equal(got.obj.pos, obj.pos[rows])
        assert len(got.queries) == present.size
        for q, k in zip(got.queries, present.tolist(), strict=True):
            if queries[k] is None:
                assert q is None
            else:
                np.testing.assert_array_equal(q, queries[k][rows[group[rows] == k] - starts[k]])


# ------------------------------------------------------------------- trust


ATTACKER = Pose(-40.0, -30.0, 0.0)
HONEST = Pose(60.0, 20.0, np.pi)
REAL = [[8.0, -10.0], [-12.0, 6.0], [20.0, 12.0], [-5.0, -20.0], [2.0, 22.0], [-25.0, -3.0]]  # cars all see


def frame(f: RefPtsFusion, k: int, ghost=True, extra=(), own_xy=REAL, shared=2):
    """Sender 1 reports ``shared`` of the real cars (+ the phantom 15 m ahead), sender 2 all of them."""
    t = 0.2 * k
    pts = [*REAL[:shared], [15.0, 0.0]] if ghost else list(REAL[:shared])
    return f.fuse(objs(own_xy), ORIGIN, [rx(1, pts + list(extra), ATTACKER, t), rx(2, REAL, HONEST, t)], t, WIDE)


def test_phantom_ahead_rejected_quarantined_and_forgiven() -> None:
    f = fuser(trust_quarantine=True)
    first = frame(f, 0)
    assert first.stats.n_rejected_los == 1  # a new sender is on probation: its contradicted ghost goes
    assert not first.from_v2v.any()
    for k in range(1, 4):
        frame(f, k)
    scr = f._screen
    assert scr.quarantined(1) and not scr.quarantined(2) and scr.trust(1) < 0.5 < scr.trust(2)
    # Quarantined: its other points go too, also where the ego cannot see (a point behind the ego, 60 m).
    res = frame(f, 4, extra=[[-60.0, 0.0]])
    assert res.stats.n_rejected_los == 4 and not res.from_v2v.any()
    honest_only = frame(fuser(), 4, ghost=False, extra=[[-60.0, 0.0]])
    assert honest_only.from_v2v.sum() == 1  # the same far point from a sender with no record is kept
    default = fuser()  # no quarantine by default: the liar's contradicted points go, the far one stays
    for k in range(4):
        frame(default, k)
    res = frame(default, 4, extra=[[-60.0, 0.0]])
    assert res.stats.n_rejected_los == 1 and res.from_v2v.sum() == 1 and not default._screen.quarantined(1)
    # The attacker stops lying: its evidence decays and it is trusted again.
    for k in range(5, 40):
        frame(f, k, ghost=False, shared=len(REAL))
    assert not scr.quarantined(1) and scr.established(1)
    # One lie among many truths: never quarantined, but each phantom is dropped (probation).
    g = fuser(trust_quarantine=True)
    for k in range(10):
        res = frame(g, k, shared=len(REAL))
        assert res.stats.n_rejected_los == 1 and not res.from_v2v.any()
    assert not g._screen.quarantined(1) and not g._screen.established(1)


def test_checks_off_accept_the_phantom_and_a_blind_ego_is_no_witness() -> None:
    off = fuser(check_trust=False, check_sender=False)
    assert all(frame(off, k).from_v2v.sum() == 1 for k in range(5))
    blind = fuser()
    for k in range(5):  # an ego that never detected anything cannot contradict anyone
        res = frame(blind, k, own_xy=np.zeros((0, 2)))
        assert res.stats.n_rejected_plausibility == 0 and res.from_v2v.sum() == len(REAL) + 1


def test_established_sender_fills_what_the_ego_missed() -> None:
    f = fuser()
    for k in range(12):
        frame(f, k, ghost=False)
    assert f._screen.established(2)
    # The ego misses the car at (8, -10) once: the established honest sender's point fills the gap.
    t = 0.2 * 12
    res = f.fuse(objs(REAL[1:]), ORIGIN, [rx(2, REAL, HONEST, t)], t, WIDE)
    assert res.stats.n_rejected_plausibility == 0 and res.from_v2v.sum() == 1
    # A new sender reporting the same missed car is on probation: the ego's clear view contradicts it.
    g = fuser()
    res = g.fuse(objs(REAL[1:]), ORIGIN, [rx(2, REAL, HONEST, 0.0)], 0.0, WIDE)
    assert res.stats.n_rejected_los == 1


def test_sender_pose_checked_against_the_ego_detection() -> None:
    f = fuser(trust_quarantine=True)
    liar = Pose(12.0, 0.0, 0.0)  # claims to be 12 m ahead of the ego, where the ego sees nothing
    for k in range(4):
        t = 0.2 * k
        f.fuse(objs(REAL), ORIGIN, [rx(1, REAL[:1], liar, t)], t, WIDE)
    assert f._screen._senders[1].contradicted > 3.0 and f._screen.quarantined(1)
    g = fuser()
    honest = Pose(12.0, 0.0, 0.0)
    for k in range(4):  # the ego does see a car where it claims to be
        t = 0.2 * k
        g.fuse(objs([*REAL, [12.0, 0.0]]), ORIGIN, [rx(1, REAL, honest, t)], t, WIDE)
    assert g._screen._senders[1].contradicted == 0.0 and g._screen._senders[1].confirmed > 8


@pytest.mark.parametrize(
    ("second", "counter"),
    [
        (Pose(500.0, 0.0, 0.0), "n_rejected_range"),  # beyond F2MD's 417 m
        (Pose(-20.0, 0.0, 0.0), "n_rejected_motion"),  # jumped 40 m in 0.2 s
        (Pose(-40.0, -30.0, np.pi), "n_rejected_motion"),  # turned 180 degrees in 0.2 s
    ],
)
def test_f2md_sender_checks(second: Pose, counter: str) -> None:
    f = fuser()
    f.fuse(objs(REAL), ORIGIN, [rx(1, REAL, ATTACKER, 0.0)], 0.0, WIDE)
    res = f.fuse(objs(REAL), ORIGIN, [rx(1, REAL, second, 0.2)], 0.2, WIDE)
    assert getattr(res.stats, counter) == len(REAL)
    ok = f.fuse(objs(REAL), ORIGIN, [rx(1, REAL, Pose(-38.0, -30.0, 0.05), 0.4)], 0.4, WIDE)
    assert ok.stats.n_rejected_plausibility == 0  # a plausible next message is accepted again
    assert not MisbehaviourScreen(PlausibilityConfig(check_sender=False)).cfg.check_sender


# ------------------------------------------------------------------- the env


def _ghost_ahead(checks: dict) -> dict:
    base = load_scenario("intersection")
    cfg = load_scenario(
        "intersection",
        fusion="refpts_v",
        duration_s=12.0,
        fusion__plausibility=checks,
        metrics__recorders=(*base.metrics.recorders, "ghosts"),
    )
    agents = list(cfg.agents)
    agents[1] = replace(agents[1], detector="adversarial_ghost_ahead")
    env = RefPtsParallelEnv(replace(cfg, agents=tuple(agents)))
    try:
        return rollout(env, "planner", 1, 1, evaluate_planning=False)[0]
    finally:
        env.close()


def test_phantom_stopped_car_ahead_is_stopped_in_the_env() -> None:
    """adversarial_ghost_ahead on intersection: with range and motion checks only (the old defaults) the
    ego keeps ~1 confirmed phantom track in its lane per frame and stops for it; the default checks now
    leave almost none and the ego drives on."""
    old = _ghost_ahead({"check_trust": False, "check_sender": False})
    new = _ghost_ahead({})
    assert old["phantom_tracks_per_frame"] > 0.8 and old["phantom_tracks_any_per_frame"] > 1.0
    assert new["phantom_tracks_per_frame"] < 0.1
    assert new["progress_m"] > old["progress_m"] + 30.0
