"""Selective top-K query fusion (the paper's Eqs. 6-8) on hand-made tensors, and its regressions."""

from __future__ import annotations

import importlib
import subprocess
import sys
from dataclasses import replace
from types import ModuleType

import numpy as np
import pytest

from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.message import Fields, RefPtsMessage
from refpts_env.comm.policy import PolicyConfig, SharingPolicy
from refpts_env.config import ConfigError
from refpts_env.fusion import FusionConfig, ReceivedRefPts, RefPtsFusion, VisibleRegion
from refpts_env.fusion.query import fuse_queries, split_query
from refpts_env.perception.queries import QueryPerceptionConfig, require_torch
from refpts_env.pipeline import FramePipeline
from refpts_env.scenario import load_scenario
from refpts_env.types import ObjectSet, Pose

F32_MAX = float(np.finfo(np.float32).max)


def test_fused_queries_stay_finite_for_large_legal_values() -> None:
    """Issue 15, item 7: float32 queries near the float32 maximum summed to inf (Eq. 7 overflowed).

    Every value here is a legal, finite float32 (the paper layout carries any of them), so the fused
    query must be finite too: it saturates at the float32 range instead of overflowing.
    """
    ego = np.array([[1.0, -2.0, F32_MAX, -F32_MAX], [0.0, 0.0, 1.0, 1.0]], np.float32)
    sender = np.array([[5.0, 5.0, F32_MAX, -F32_MAX]], np.float32)
    fused, cos = fuse_queries(ego, np.array([0]), sender, 1.0)
    assert fused.dtype == np.float32
    assert np.isfinite(fused).all()
    np.testing.assert_array_equal(fused[0], [1.0, -2.0, F32_MAX, -F32_MAX])  # saturated, positional half kept
    np.testing.assert_array_equal(fused[1], ego[1])  # unmatched row untouched
    assert np.isfinite(cos).all() and abs(cos[0] - 1.0) < 1e-12


# --- Eqs. 6-8 on hand-made tensors -------------------------------------------------------------


def test_eq7_adds_lambda_times_each_senders_semantic_half_and_eq8_keeps_the_positional_half() -> None:
    ego = np.array([[1, 2, 3, 4, 5, 6], [0, 0, 0, 1, 1, 1]], np.float32)  # d = 3: [pos | sem]
    s1 = np.array([10, 10, 10, 2, 0, 4], np.float32)
    s2 = np.array([-7, -7, -7, 0, 8, 0], np.float32)
    fused, cos = fuse_queries(ego, np.array([0, 0]), np.stack([s1, s2]), 0.25)
    np.testing.assert_array_equal(fused[0, :3], ego[0, :3])  # Eq. 8: q_pos unchanged
    np.testing.assert_array_equal(fused[0, 3:], ego[0, 3:] + 0.25 * s1[3:] + 0.25 * s2[3:])  # Eq. 7, per sender
    np.testing.assert_array_equal(fused[1], ego[1])
    e = ego[0, 3:].astype(float)
    np.testing.assert_allclose(
        cos, [e @ s1[3:] / np.linalg.norm(e) / np.linalg.norm(s1[3:]), e @ s2[3:] / 8 / np.linalg.norm(e)]
    )
    with pytest.raises(ValueError, match="widths differ"):
        fuse_queries(ego, np.array([0]), np.zeros((1, 4), np.float32), 0.5)
    with pytest.raises(ValueError, match="even width"):
        split_query(np.zeros((2, 5), np.float32))


def _objs(xy, score, query=None) -> ObjectSet:
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    return ObjectSet(
        pos=np.column_stack([xy, np.zeros(n)]),
        vel=np.zeros((n, 2)),
        size=np.tile([4.5, 1.9, 1.6], (n, 1)),
        yaw=np.zeros(n),
        score=np.broadcast_to(np.asarray(score, float), (n,)),
        cls=np.zeros(n, np.int16),
        query=query,
    )


def _head(q: np.ndarray) -> np.ndarray:
    """A hand-made 'head' on (N, 4) queries: the first semantic value / 10."""
    return q[:, 2].astype(np.float64) / 10.0


ORIGIN = Pose(0.0, 0.0, 0.0)
WIDE = VisibleRegion(range_m=100.0)


def _scene() -> tuple[ObjectSet, list[ReceivedRefPts]]:
    own = _objs([[10.0, 0.0], [30.0, 0.0]], [0.5, 0.6], np.array([[1, 1, 2, 0], [1, 1, 1, 1]], np.float32))
    q1 = np.array([[9, 9, 4, 0], [7, 7, 6, 0]], np.float32)
    s1 = ReceivedRefPts(1, ORIGIN, 0.0, Fields.QUERY, _objs([[10.2, 0.0], [50.0, 0.0]], 0.8, q1))  # top-K message
    s2 = ReceivedRefPts(2, ORIGIN, 0.0, Fields(0), _objs([[10.3, 0.0], [30.2, 0.0]], [0.5, 0.4]))  # no queries
    return own, [s1, s2]


def test_the_head_scores_fused_and_riding_queries() -> None:
    own, received = _scene()
    fz = RefPtsFusion(FusionConfig(method="refpts", query_lambda=0.5, score_merge="noisy_or"), 0, scorer=_head)
    res = fz.fuse(own, ORIGIN, received, 0.0, WIDE)
    o = res.objects
    assert len(o) == 3 and res.from_v2v.tolist() == [False, False, True]
    np.testing.assert_array_equal(o.query[0], [1, 1, 4, 0])  # Eq. 7: [2, 0] + 0.5 * [4, 0]; Eq. 8: pos kept
    np.testing.assert_array_equal(o.query[1], own.query[1])  # no query matched it
    np.testing.assert_array_equal(o.query[2], [7, 7, 6, 0])  # unmatched: the query rides with its point
    # Row 0: the head on the fused query (0.4), noisy-or with sender 2, which sent no query (0.5).
    # Row 1: plain RefPtsFusion, noisy-or of 0.6 and 0.4. Row 2: the head on the riding query (0.6, not 0.8).
    np.testing.assert_allclose(o.score, [1 - 0.6 * 0.5, 1 - 0.4 * 0.6, 0.6], rtol=0, atol=1e-12)
    assert res.stats.n_queries_fused == 1 and res.support.tolist() == [3, 2, 1]


def test_without_a_head_queries_only_bump_matched_scores() -> None:
    own, received = _scene()
    res = RefPtsFusion(FusionConfig(method="refpts", query_lambda=0.5), 0).fuse(own, ORIGIN, received, 0.0, WIDE)
    # noisy-or over both senders, then the legacy bump by cos((2, 0), (4, 0)) = 1 with gain 0.2.
    np.testing.assert_allclose(res.objects.score, [1 - (0.5 * 0.2 * 0.5) * 0.8, 1 - 0.4 * 0.6, 0.8], atol=1e-12)


def test_without_use_queries_nothing_is_fused_or_rescored() -> None:
    own, received = _scene()
    cfg = FusionConfig(method="refpts", use_queries=False, query_score_gain=0.0)
    res = RefPtsFusion(cfg, 0, scorer=_head).fuse(own, ORIGIN, received, 0.0, WIDE)
    np.testing.assert_array_equal(res.objects.query[:2], own.query)
    np.testing.assert_allclose(res.objects.score, [1 - 0.5 * 0.2 * 0.5, 1 - 0.4 * 0.6, 0.8], atol=1e-12)
    assert res.stats.n_queries_fused == 0


# --- top-K by confidence, exact bytes ------------------------------------------------------------


def _dets(n: int, qdim: int, seed: int = 0) -> ObjectSet:
    g = np.random.default_rng(seed)
    return ObjectSet(
        pos=np.column_stack([g.uniform(-50, 50, (n, 2)), np.zeros(n)]),
        vel=g.normal(size=(n, 2)),
        size=np.tile([4.5, 1.9, 1.6], (n, 1)),
        yaw=g.uniform(-3, 3, n),
        score=g.uniform(0, 1, n),
        cls=np.zeros(n, np.int16),
        query=g.normal(0, 1, (n, qdim)).astype(np.float32),
        gt_id=np.arange(n),
    )


@pytest.mark.parametrize("k", [0, 1, 5, 10, 40])
def test_top_k_queries_go_with_the_most_confident_shared_objects(k: int) -> None:
    dets = _dets(30, 512)
    codec = Codec(CodecConfig())
    sel = SharingPolicy(PolicyConfig(level="pos_vel", top_k_queries=k, min_score=0.2), codec).select(dets)
    shared = np.flatnonzero(dets.score >= 0.2)
    ranked = shared[np.argsort(-dets.score[shared], kind="stable")]
    assert sel.query_objects.gt_id.tolist() == ranked[:k].tolist()
    np.testing.assert_array_equal(sel.query_objects.query, dets.query[ranked[:k]])
    assert sorted(sel.objects.gt_id.tolist()) == sorted(ranked[k:].tolist()) and sel.objects.query is None


@pytest.mark.parametrize(
    ("layout", "qdtype", "qdim", "bpo"), [("compact", "float16", 512, 12 + 1024), ("paper", "float32", 256, 20 + 1024)]
)
def test_query_bytes_are_exact(layout: str, qdtype: str, qdim: int, bpo: int) -> None:
    """K queries of width D cost K records of (level bytes + D x dtype bytes), in packets of 36 B header + CRC."""
    codec = Codec(CodecConfig(layout=layout, query_dtype=qdtype))
    dets = _dets(25, qdim, seed=3)
    for k in (0, 1, 10, 25):
        sel = SharingPolicy(PolicyConfig(level="pos_vel", top_k_queries=k), codec).select(dets)
        packets = [p for f, o in sel for p in codec.encode(RefPtsMessage(1, 0, 0.0, ORIGIN, f, o))]
        assert sum(map(len, packets)) == sel.payload_bytes(codec)
        assert codec.bytes_per_object(Fields.VEL | Fields.QUERY, qdim) == bpo
        per_packet = (1398 - 36) // bpo
        q_bytes = k * bpo + -(-k // per_packet) * 36 if k else 0
        main = codec.message_bytes(25 - k, Fields.VEL)
        assert sel.payload_bytes(codec) == q_bytes + (main if k < 25 else 0)


# --- torch stays optional --------------------------------------------------------------------------


def test_query_perception_without_torch_names_the_extra() -> None:
    """With torch hidden, the env and fusion import; asking for query perception says what to install."""
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import refpts_env.env, refpts_env.fusion, refpts_env.perception.queries, refpts_env.perception.evidence\n"
        "from refpts_env.perception.queries import QueryPerceptionConfig; QueryPerceptionConfig()\n"
        "import refpts_env.perception.query_detector\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    assert "ImportError: query perception (the simulated backbone and its scoring head) needs torch" in r.stderr
    assert 'pip install "refpts-env[learn]"' in r.stderr


def test_a_scenario_asking_for_query_perception_without_torch_names_the_learn_extra(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """torch hidden from importlib: the config loads, building the pipeline says to install ``learn``."""
    real = importlib.import_module

    def no_torch(name: str, package: str | None = None) -> ModuleType:
        if name.partition(".")[0] == "torch":
            raise ModuleNotFoundError("No module named 'torch'", name="torch")
        return real(name, package)

    monkeypatch.setattr(importlib, "import_module", no_torch)
    monkeypatch.delitem(sys.modules, "refpts_env.perception.query_detector", raising=False)  # imported afresh
    with pytest.raises(ImportError, match=r'needs torch: pip install "refpts-env\[learn\]"') as e:
        require_torch()
    assert isinstance(e.value.__cause__, ModuleNotFoundError)
    cfg = load_scenario("intersection", perception__queries={})  # the configuration itself needs no torch
    with pytest.raises(ImportError, match=r"query perception .* needs torch: pip install \"refpts-env\[learn\]\""):
        FramePipeline(cfg)
    assert "refpts_env.perception.query_detector" not in sys.modules
    FramePipeline(load_scenario("intersection"))  # without [perception.queries] nothing asks for torch


def test_config_is_validated() -> None:
    assert QueryPerceptionConfig().query_dim == 512
    with pytest.raises(ConfigError, match=r"perception\.queries\.det_threshold must be in \(0, 1\)"):
        QueryPerceptionConfig(det_threshold=1.0)
    with pytest.raises(ConfigError, match=r"perception\.queries\.sem_dim must be an integer"):
        QueryPerceptionConfig(sem_dim=2.5)  # type: ignore[arg-type]


def test_fusion_min_score_fuses_only_detections_and_drops_rows_left_below_it() -> None:
    own, received = _scene()  # own scores 0.5 and 0.6; senders 1 (0.8, 0.8 with queries) and 2 (0.5, 0.4)
    cfg = FusionConfig(method="refpts", query_lambda=0.5, min_score=0.55)
    res = RefPtsFusion(cfg, 0, scorer=_head).fuse(own, ORIGIN, received, 0.0, WIDE)
    # Own row 0 (0.5) is no detection. Sender 2's points (0.5, 0.4) claim nothing at 0.55: they never
    # become candidates, but 0.4 still merges into the own row it matches (1 - 0.4 * 0.6 = 0.76). Sender 1's
    # point at (10.2, 0) takes the head's 0.4 on its query and is dropped; its riding query scores 0.6.
    np.testing.assert_allclose(res.objects.score, [0.76, 0.6], atol=1e-12)
    assert res.from_v2v.tolist() == [False, True] and res.stats.n_own == 1 and res.support.tolist() == [2, 1]
    res = RefPtsFusion(replace(cfg, min_score=0.65), 0, scorer=_head).fuse(own, ORIGIN, received, 0.0, WIDE)
    assert len(res.objects) == 0 and res.has_vel.shape == res.support.shape == (0,)  # 0.4 and 0.6 are left below
    alone = RefPtsFusion(FusionConfig(method="none", min_score=0.55), 0).fuse(own, ORIGIN, received, 0.0, WIDE)
    assert alone.objects.score.tolist() == [0.6] and alone.from_v2v.tolist() == [False]
    keep_all = RefPtsFusion(FusionConfig(method="none"), 0).fuse(own, ORIGIN, received, 0.0, WIDE)
    assert len(keep_all.objects) == 2
    with pytest.raises(ConfigError, match=r"fusion\.min_score"):
        FusionConfig(min_score=1.5)


def test_top_k_can_rank_the_whole_pool_while_the_main_message_keeps_min_score() -> None:
    dets = _dets(30, 64, seed=5)
    codec = Codec(CodecConfig())
    cfg = PolicyConfig(level="pos", top_k_queries=12, min_score=0.6, top_k_min_score=0.0)
    sel = SharingPolicy(cfg, codec).select(dets)
    ranked = np.argsort(-dets.score, kind="stable")
    assert sel.query_objects.gt_id.tolist() == ranked[:12].tolist()  # shared or not: the 12 most confident
    assert (dets.score[ranked[:12]] < 0.6).any()
    assert sorted(sel.objects.gt_id.tolist()) == sorted(set(np.flatnonzero(dets.score >= 0.6)) - set(ranked[:12]))
    legacy = SharingPolicy(PolicyConfig(level="pos", top_k_queries=12, min_score=0.6), codec).select(dets)
    assert (dets.score[legacy.query_objects.gt_id] >= 0.6).all()
    with pytest.raises(ConfigError, match="top_k_min_score needs kind"):
        PolicyConfig(kind="adaptive", top_k_min_score=0.0)


def test_a_senders_query_and_main_messages_are_fused_together() -> None:
    """With K > 0 a sender sends two messages per frame (top-K with queries, the rest without), same time
    and pose. Both must be fused: the main message's points were rejected as 'invalid' (fields differ)."""
    own = _objs([[10.0, 0.0], [30.0, 0.0]], [0.9, 0.9], np.array([[1, 1, 2, 0], [1, 1, 1, 1]], np.float32))
    q = ReceivedRefPts(1, ORIGIN, 0.0, Fields.QUERY, _objs([[10.2, 0.0]], 0.8, np.array([[9, 9, 4, 0]], np.float32)))
    main = ReceivedRefPts(1, ORIGIN, 0.0, Fields(0), _objs([[30.2, 0.0], [60.0, 0.0]], [0.7, 0.6]))
    for received in ([q, main], [main, q]):
        res = RefPtsFusion(FusionConfig(method="refpts"), 0, scorer=_head).fuse(own, ORIGIN, received, 0.0, WIDE)
        st = res.stats
        assert st.n_rejected_invalid == 0 and st.n_received == 3 and st.n_matched == 2 and st.n_added == 1
        assert st.n_queries_fused == 1
        np.testing.assert_array_equal(res.objects.query[0], [1, 1, 4, 0])
        np.testing.assert_array_equal(res.objects.query[1], own.query[1])  # matched by a point without a query
        np.testing.assert_allclose(res.objects.score, [0.4, 1 - 0.1 * 0.3, 0.6], atol=1e-12)
