"""SharingPolicy.select's rows against the reference formula (rank, confident, encodable), bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_same_objects

from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.message import LEVELS, Fields
from refpts_env.comm.policy import PolicyConfig, SharingPolicy
from refpts_env.types import ObjectSet


def _dets(rng: np.random.Generator, n: int, qdim: int | None) -> ObjectSet:
    """Detections with tied and NaN scores, and rows out of the codec's ranges (huge, NaN, inf positions)."""
    score = rng.choice([0.2, 0.5, 0.5, 0.7, 0.9, np.nan], n) if n else np.zeros(0)
    pos = np.c_[rng.uniform(-100, 100, (n, 2)), np.zeros(n)]
    if n:
        bad = rng.random(n) < 0.2
        pos[bad, 0] = rng.choice([1e6, np.nan, np.inf, -4e3], int(bad.sum()))
    return ObjectSet(
        pos=pos,
        vel=rng.uniform(-20, 20, (n, 2)),
        size=np.tile([4.5, 1.8, 1.5], (n, 1)),
        yaw=rng.uniform(-3, 3, n),
        score=score,
        cls=np.zeros(n, np.int16),
        query=None if qdim is None else rng.normal(size=(n, qdim)).astype(np.float32),
        gt_id=np.arange(n),
    )


def _reference_rows(codec: Codec, cfg: PolicyConfig, d: ObjectSet) -> np.ndarray:
    """The rows a fixed / top_n policy shares, as the two-step formula computes them."""
    ranked = np.argsort(-d.score, kind="stable")
    order = ranked[d.score[ranked] >= cfg.min_score]
    rows = order[codec.encodable(d, LEVELS[cfg.level])[order]]
    return rows[: cfg.max_objects] if cfg.kind == "top_n" else rows


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("kind", ["fixed", "top_n"])
@pytest.mark.parametrize("level", list(LEVELS))
def test_select_rows_equal_the_reference(seed: int, kind: str, level: str) -> None:
    rng = np.random.default_rng(seed)
    codec = Codec(CodecConfig())
    cfg = PolicyConfig(kind=kind, level=level, max_objects=5, min_score=0.5)  # type: ignore[arg-type]
    for n in (0, 1, 7, 40):
        d = _dets(rng, n, None)
        sel = SharingPolicy(cfg, codec).select(d)
        assert_same_objects(sel.objects, d.take(_reference_rows(codec, cfg, d)))
        # No queries shared: the empty query set is the zero-row take of the detections.
        assert_same_objects(sel.query_objects, d.take(np.zeros(0, np.intp)))
        assert len(sel.query_objects) == 0 and sel.fields == LEVELS[level] and sel.level == level


@pytest.mark.parametrize("seed", range(3))
def test_select_with_queries_keeps_the_query_message(seed: int) -> None:
    """With queries the query rows are a take of the top rows; the main message holds the others."""
    rng = np.random.default_rng(100 + seed)
    codec = Codec(CodecConfig())
    cfg = PolicyConfig(kind="fixed", level="pos_vel_size", top_k_queries=3, min_score=0.5)
    d = _dets(rng, 30, 8)
    sel = SharingPolicy(cfg, codec).select(d)
    rows = _reference_rows(codec, cfg, d)
    q = rows[codec.encodable(d, LEVELS["pos_vel_size"] | Fields.QUERY)[rows]][:3]
    assert_same_objects(sel.query_objects, d.take(q))
    assert_same_objects(sel.objects, d.take(rows[~np.isin(rows, q)]).updated(query=None))


def test_empty_query_sets_follow_the_query_width() -> None:
    """The reused zero-row sets: one per query width, each equal to the zero-row take of its detections."""
    rng = np.random.default_rng(7)
    pol = SharingPolicy(PolicyConfig(kind="fixed", level="pos_vel", min_score=0.5), Codec(CodecConfig()))
    for qdim in (None, 8, None, 4, 8):
        d = _dets(rng, 12, qdim)
        sel = pol.select(d)
        assert_same_objects(sel.query_objects, d.take(np.zeros(0, np.intp)))
        assert (sel.query_objects.query is None) == (qdim is None)
