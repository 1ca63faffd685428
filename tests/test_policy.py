"""Tests of the sharing policies (refpts_env.comm.policy)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from refpts_env.comm.channel import Channel, ChannelConfig
from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.message import LEVELS, Fields, RefPtsMessage
from refpts_env.comm.policy import PolicyConfig, SharingPolicy
from refpts_env.comm.receiver import Receiver
from refpts_env.config import ConfigError, build
from refpts_env.types import ObjectSet, Pose

CODEC = Codec(CodecConfig())  # compact: 8 / 12 / 13 / 17 B per object, 36 B per packet


def dets(n: int, seed: int = 0, qdim: int | None = None) -> ObjectSet:
    rng = np.random.default_rng(seed)
    return ObjectSet(
        pos=np.c_[rng.uniform(-100, 100, (n, 2)), np.zeros(n)],
        vel=rng.uniform(-20, 20, (n, 2)),
        size=np.tile([4.5, 1.8, 1.5], (n, 1)),
        yaw=rng.uniform(-3, 3, n),
        score=rng.permutation(np.linspace(0.05, 0.99, n)) if n else np.zeros(0),
        cls=np.zeros(n, np.int16),
        query=None if qdim is None else rng.normal(size=(n, qdim)).astype(np.float32),
        gt_id=np.arange(n),
    )


def policy(**kw: object) -> SharingPolicy:
    return SharingPolicy(PolicyConfig(**kw), CODEC)  # type: ignore[arg-type]


def roundtrip(fields: Fields, objs: ObjectSet) -> RefPtsMessage:
    msg = RefPtsMessage(0, 1, 0.0, Pose(0.0, 0.0, 0.0), fields, objs)
    pk = CODEC.encode(msg)
    assert sum(map(len, pk)) == CODEC.message_bytes(len(objs), fields, 0 if objs.query is None else objs.query.shape[1])
    rx = Receiver(CODEC)
    (back,) = rx.accept_many(pk)
    assert rx.counts["accepted"] == len(pk) and rx.rejected == 0
    return back


@pytest.mark.parametrize("level", list(LEVELS))
def test_fixed_level_fields_and_all_confident_objects(level: str) -> None:
    d = dets(40)
    sel = policy(kind="fixed", level=level, min_score=0.5).select(d, budget_bytes=10.0)  # budget ignored
    assert sel.fields == LEVELS[level] and sel.level == level
    want = np.flatnonzero(d.score >= 0.5)
    assert sorted(sel.objects.gt_id.tolist()) == want.tolist()
    assert np.all(np.diff(sel.objects.score) <= 0)  # most confident first
    assert len(sel.query_objects) == 0 and sel.objects.query is None
    [(f, o)] = list(sel)
    back = roundtrip(f, o)
    assert back.fields == LEVELS[level] and len(back.objects) == want.size


def test_top_n_keeps_most_confident() -> None:
    d = dets(30, seed=1)
    sel = policy(kind="top_n", level="pos_vel", max_objects=7).select(d)
    top = np.argsort(-d.score)[:7]
    assert sel.objects.gt_id.tolist() == top.tolist()
    assert sel.fields == Fields.VEL
    assert len(policy(kind="top_n", max_objects=100).select(d).objects) == 30


@pytest.mark.parametrize(
    ("budget", "level", "n"),
    [
        (5000, "pos_vel_size", 50),
        (886, "pos_vel_size", 50),  # 50 x 17 + 36 exactly
        (885, "pos_vel", 50),  # one byte short: drop size (636 B)
        (636, "pos_vel", 50),
        (635, "pos", 50),  # pos_size needs 686: positions only (436 B)
        (436, "pos", 50),
        (435, "pos", 49),  # now fewer objects: (435 - 36) // 8
        (100, "pos", 8),
        (43, "pos", 0),  # not even one object (36 + 8 = 44)
    ],
)
def test_adaptive_degrades_level_then_count(budget: int, level: str, n: int) -> None:
    d = dets(50, seed=2)
    sel = policy(kind="adaptive").select(d, budget)
    assert (sel.level, len(sel.objects)) == (level, n)
    assert sel.payload_bytes(CODEC) <= budget or n == 0
    assert sel.objects.gt_id.tolist() == np.argsort(-d.score, kind="stable")[:n].tolist()


def test_adaptive_fits_exactly_across_budgets_multi_packet() -> None:
    d = dets(900, seed=3)
    pol = policy(kind="adaptive")
    prev_rank, prev_n, prev_bytes = -1, 900, math.inf
    rank = {lv: i for i, lv in enumerate(("pos_vel_size", "pos_vel", "pos_size", "pos"))}  # richest first
    for budget in np.linspace(20000, 50, 60):
        sel = pol.select(d, float(budget))
        f, n = sel.fields, len(sel.objects)
        size = CODEC.message_bytes(n, f)
        assert size <= budget
        assert n == 900 or CODEC.message_bytes(n + 1, f) > budget  # N + 1 would not fit
        # Degradation as the budget shrinks: size and N never grow; while all 900 fit, the level gets poorer.
        assert size <= prev_bytes and n <= prev_n
        if n == 900:
            assert rank[sel.level] >= prev_rank
            prev_rank = rank[sel.level]
        prev_n, prev_bytes = n, size
    assert prev_rank == 3 and prev_n == 1
    # With room for one object only, it goes with the richest level that fits it (36 + 12 <= 50 < 36 + 13).
    assert sel.level == "pos_vel"


def test_adaptive_coverage_cap_and_unlimited() -> None:
    d = dets(50, seed=4)
    # Half coverage is enough: richest level with (500 - 36) // 17 = 27 >= 25 objects.
    sel = policy(kind="adaptive", min_coverage=0.5).select(d, 500)
    assert (sel.level, len(sel.objects)) == ("pos_vel_size", 27)
    assert len(policy(kind="adaptive", max_objects=10).select(d, 1e6).objects) == 10
    sel = policy(kind="adaptive").select(d, None)
    assert sel.level == "pos_vel_size" and len(sel.objects) == 50


def test_queries_only_for_top_k() -> None:
    d = dets(20, seed=5, qdim=32)
    sel = policy(kind="fixed", level="pos_vel", top_k_queries=3).select(d)
    top = np.argsort(-d.score)
    assert sel.query_objects.gt_id.tolist() == top[:3].tolist()
    assert np.array_equal(sel.query_objects.query, d.query[top[:3]])
    assert sel.objects.query is None and sel.objects.gt_id.tolist() == top[3:].tolist()
    msgs = sel.messages()
    assert [f for f, _ in msgs] == [Fields.VEL | Fields.QUERY, Fields.VEL]  # query message first
    back = [roundtrip(f, o) for f, o in msgs]
    assert back[0].fields & Fields.QUERY and back[0].objects.query.shape == (3, 32)
    assert not back[1].fields & Fields.QUERY and len(back[1].objects) == 17
    assert sel.n_objects == 20
    # No queries in the detections (heterogeneous models): no query message.
    assert len(policy(top_k_queries=3).select(dets(20, seed=5)).messages()) == 1


def test_adaptive_queries_fit_budget() -> None:
    d = dets(30, seed=6, qdim=32)
    pol = policy(kind="adaptive", top_k_queries=10)
    f = LEVELS["pos_vel_size"]
    base = CODEC.message_bytes(30, f)  # 546: all geometry at the richest level
    q1 = pol._cost(29, 1, f, 32) - base  # what moving one row into a query message costs
    budget = base + q1 + 4 * 64 + 10  # room for a few queries, not ten (each adds 64 B)
    sel = pol.select(d, budget)
    k = len(sel.query_objects)
    assert sel.level == "pos_vel_size" and sel.n_objects == 30 and 1 <= k < 10
    assert sel.payload_bytes(CODEC) <= budget
    assert pol._cost(30 - k - 1, k + 1, f, 32) > budget  # one more query would not fit
    assert len(pol.select(d, base).query_objects) == 0


def test_estimate_budget_exact() -> None:
    pol = policy(kind="adaptive", safety_factor=0.5, min_loss_scale=0.25)
    ch = ChannelConfig()  # 6 Mb/s, 1398 + 44 B packets
    # 6e6 / 8 * 0.2 / 4 * 0.5 = 18750 B on air -> 14 packets -> minus 14 x 44.
    assert pol.estimate_budget(ch, 4, 0.2, 1.0) == 18750 - 14 * 44
    assert pol.estimate_budget(ch, 4, 0.2, 0.5) == 9375 - 7 * 44
    assert pol.estimate_budget(ch, 4, 0.2, 0.1) == pol.estimate_budget(ch, 4, 0.2, 0.25)  # floor of the scaling
    assert pol.estimate_budget(ch, 4, 0.2, math.nan) == pol.estimate_budget(ch, 4, 0.2, 1.0)
    per = ChannelConfig(medium="per_sender")
    assert pol.estimate_budget(per, 4, 0.2) == 75000 - 53 * 44  # no sharing of the medium
    assert pol.estimate_budget(ChannelConfig(capacity_bps=math.inf), 4, 0.2) == math.inf
    with pytest.raises(ValueError, match="n_senders"):
        pol.estimate_budget(ch, 0, 0.2)
    with pytest.raises(ValueError, match="recent_delivery_ratio"):
        pol.estimate_budget(ch, 1, 0.2, 1.5)


def test_adaptive_keeps_the_channel_uncongested() -> None:
    """Closed loop: adaptive budgets keep 4 senders within capacity; fixed full messages overflow the queue."""
    cap = 0.5e6
    ccfg = ChannelConfig(capacity_bps=cap, queue_limit_s=0.05, jitter="none")
    drops = {}
    for kind in ("adaptive", "fixed"):
        pol = policy(kind=kind)
        ch = Channel(ccfg, 4, np.random.default_rng(0))
        pos, pres = np.c_[np.arange(4.0) * 10, np.zeros(4)], np.ones(4, bool)
        for k in range(10):
            t = 0.2 * k
            ch.deliver(t, pos, pres)
            for s in range(4):
                budget = pol.estimate_budget(ccfg, 4, 0.2, ch.recent_delivery_ratio(s))
                sel = pol.select(dets(300, seed=10 * k + s), budget)
                if kind == "adaptive":
                    assert sel.payload_bytes(CODEC) <= budget
                for f, o in sel:
                    ch.send(t, s, CODEC.encode(RefPtsMessage(s, k, t, Pose(0, 0, 0), f, o)), measured_at=t)
            ch.deliver(t + 0.19, pos, pres)
            rep = ch.frame_report()
            drops[kind] = drops.get(kind, 0) + int(rep.dropped_queue.sum() + rep.dropped_expired_tx.sum())
    assert drops["adaptive"] == 0
    assert drops["fixed"] > 50


def test_bad_config_and_input() -> None:
    with pytest.raises(ConfigError, match="kind"):
        PolicyConfig(kind="greedy")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="level"):
        PolicyConfig(level="pos_query")
    with pytest.raises(ConfigError, match="max_objects"):
        PolicyConfig(kind="top_n")  # needs max_objects >= 1
    with pytest.raises(ConfigError, match=r"adaptive_levels\[1\]"):
        build(PolicyConfig, {"adaptive_levels": ["pos_vel", "everything"]})
    with pytest.raises(ConfigError, match="min_coverage"):
        build(PolicyConfig, {"min_coverage": 0})
    cfg = build(PolicyConfig, {"kind": "adaptive", "adaptive_levels": ["pos_vel", "pos"], "top_k_queries": 5})
    assert cfg.adaptive_levels == ("pos_vel", "pos")
    with pytest.raises(ValueError, match="budget_bytes"):
        policy(kind="adaptive").select(dets(3), -1.0)
    with pytest.raises(TypeError, match="ObjectSet"):
        policy().select(None, 100.0)  # type: ignore[arg-type]


def test_unencodable_rows_are_skipped() -> None:
    d = dets(5, seed=7)
    pos = d.pos.copy()
    pos[2, 0] = 500.0  # beyond the compact layout's +-327.67 m
    d = d.with_(pos=pos)
    sel = policy().select(d)
    assert 2 not in sel.objects.gt_id.tolist() and len(sel.objects) == 4
    roundtrip(sel.fields, sel.objects)  # encodes without MessageError
