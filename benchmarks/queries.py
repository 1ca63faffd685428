"""Query perception and top-K query fusion: per-frame cost on CPU at K = 10 and 100 (torch needed).

Query perception is built as a scenario builds it: ``highway`` with ``perception__queries={}``,
``fusion = "refpts"`` and all 4 agents on ``lidar_short`` (one model), through
:class:`~refpts_env.pipeline.FramePipeline` (its query detectors, its fusion settings and heads, its
codec and the senders' sharing policy); the world is the synthetic 100-vehicle highway of
``perception.py``. Per agent-frame: the query pool's evidence (numpy: candidates and background
queries, 100 rows), the backbone + head forward of the whole pool in one torch call (query
generation and scoring), the plain detector for comparison; then the head alone on the 3 K received
queries; then the ego's fusion with 3 senders (main messages: their detections scoring >=
``comm.policy.min_score`` = 0.5; query messages: the top K of each pool, float16 on the compact
layout) at K = 0 (no queries), 10 and 100 (Eq. 7 on the matched pairs, the head on the fused and
received queries). Best of ``--repeats`` means (the least disturbed by other processes).

Run: ``python benchmarks/queries.py [--frames 200] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
from perception import synthetic_highway

from refpts_env.comm.policy import SharingPolicy
from refpts_env.fusion import ReceivedRefPts, RefPtsFusion
from refpts_env.perception import Detector
from refpts_env.perception.query_detector import QueryDetector
from refpts_env.pipeline import FramePipeline, sharing_policy
from refpts_env.scenario import ScenarioConfig, load_scenario
from refpts_env.types import ObjectSet, WorldState


def scenario() -> ScenarioConfig:
    """``highway`` with query perception, RefPtsFusion and one model (``lidar_short``) on every agent."""
    cfg = load_scenario("highway", fusion="refpts", perception__queries={})
    return replace(cfg, agents=tuple(replace(a, detector="lidar_short") for a in cfg.agents))


def best_of(fn: Callable[[], object], n: int, repeats: int) -> float:
    """Best-of-``repeats`` mean seconds per call of ``fn`` (``n`` calls each)."""
    fn()
    reps = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        reps.append((time.perf_counter() - t0) / n)
    return float(min(reps))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    world = synthetic_highway()
    cfg = scenario()
    pipe = FramePipeline(cfg)
    qds = pipe.detectors
    qd = qds[0]
    assert all(isinstance(q, QueryDetector) for q in qds) and len(qds) == 4
    prof = qd.cfg
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread; query width {qd.qcfg.query_dim} float32")
    cand = qd.evidence.candidates(world, 0, rng)
    print(f"synthetic highway, lidar_short: {len(cand)} candidates per agent-frame at agent 0\n")
    plain = Detector(prof)
    n = args.frames
    rows = [
        ("plain detector (detect)", best_of(lambda: plain.detect(world, 0, rng), n, args.repeats)),
        ("evidence: candidates (numpy)", best_of(lambda: qd.evidence.candidates(world, 0, rng), n, args.repeats)),
        ("backbone + head, one batch (torch)", best_of(lambda: qd.encode(cand), n, args.repeats)),
        ("QueryDetector.detect (all of it)", best_of(lambda: qd.detect(world, 0, rng), n, args.repeats)),
    ]
    print("| per agent-frame | ms |\n|---|---|")
    for name, t in rows:
        print(f"| {name} | {1e3 * t:.3f} |")

    dets = [q.detect(world, a, np.random.default_rng(a)) for a, q in enumerate(qds)]
    print("\n| K | received queries | head on them (ms) | fusion, 3 senders (ms) | query bytes per sender-frame |")
    print("|---|---|---|---|---|")
    for k in (0, 10, 100):
        n_q, t_head, t_fuse, qbytes = fusion_cost(world, pipe, dets, k, n, args.repeats)
        print(f"| {k} | {n_q} | {1e3 * t_head:.3f} | {1e3 * t_fuse:.3f} | {qbytes:.0f} |")


def fusion_cost(
    world: WorldState, pipe: FramePipeline, dets: list[ObjectSet], k: int, n: int, repeats: int
) -> tuple[int, float, float, float]:
    """Agent 0 fusing the three others' messages at top-K ``k``: queries received, head and fusion
    seconds per call, query bytes per sender (the scenario's codec: compact layout, float16 queries)."""
    qd = pipe.detectors[0]
    cfg = pipe.cfg
    cfg = replace(cfg, comm=replace(cfg.comm, policy=replace(cfg.comm.policy, top_k_queries=k, top_k_min_score=0.0)))
    pol, codec = SharingPolicy(sharing_policy(cfg)[0], pipe.codec), pipe.codec
    received, qbytes = [], 0
    for s in (1, 2, 3):
        for fields, objs in pol.select(dets[s]):
            received.append(ReceivedRefPts(s, world.agent_pose(s), 0.0, fields, objs))
            if objs.query is not None:
                qbytes += codec.message_bytes(len(objs), fields, objs.query.shape[1])
    rq = [r.objects.query for r in received if r.objects.query is not None]
    q_all = np.concatenate(rq) if rq else np.zeros((0, qd.qcfg.query_dim), np.float32)
    fz = RefPtsFusion(pipe.fusion_cfg, 0, scorer=pipe.scorers[0])
    region = pipe.regions[0]
    pose = world.agent_pose(0)

    def fuse() -> object:
        fz.reset()
        return fz.fuse(dets[0], pose, received, 0.0, region)

    t_head = best_of(lambda: qd.score(q_all), n, repeats) if len(q_all) else 0.0
    return len(q_all), t_head, best_of(fuse, n, repeats), qbytes / 3


if __name__ == "__main__":
    main()
