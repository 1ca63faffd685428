"""Query perception and top-K query fusion: per-frame cost on CPU at K = 10 and 100 (torch needed).

On the synthetic 100-vehicle highway of ``perception.py`` (4 agents, all ``lidar_short``: one
model), per agent-frame: the query pool's evidence (numpy: candidates and background queries, 100
rows), the backbone + head forward of the whole pool in one torch call (query generation and
scoring), the plain detector for comparison; then the head alone on the 3 K received queries; then
the ego's fusion with 3 senders (main messages: their detections scoring >= 0.5; query messages:
the top K of each pool) at K = 0 (no queries), 10 and 100 (Eq. 7 on the matched pairs, the head on
the fused and received queries). Best of ``--repeats`` means (the least disturbed by other
processes).

Run: ``python benchmarks/queries.py [--frames 200] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch
from perception import synthetic_highway

from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.policy import PolicyConfig, SharingPolicy
from refpts_env.fusion import FusionConfig, ReceivedRefPts, RefPtsFusion, VisibleRegion
from refpts_env.perception import PROFILES, Detector
from refpts_env.perception.query_detector import QueryDetector, query_detectors
from refpts_env.types import ObjectSet, WorldState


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
    prof = PROFILES["lidar_short"]
    qds = query_detectors([prof] * 4)
    qd = qds[0]
    assert qd is not None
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

    dets = [q.detect(world, a, np.random.default_rng(a)) for a, q in enumerate(qds) if q is not None]
    print("\n| K | received queries | head on them (ms) | fusion, 3 senders (ms) | query bytes per sender-frame |")
    print("|---|---|---|---|---|")
    for k in (0, 10, 100):
        n_q, t_head, t_fuse, qbytes = fusion_cost(world, qd, dets, k, n, args.repeats)
        print(f"| {k} | {n_q} | {1e3 * t_head:.3f} | {1e3 * t_fuse:.3f} | {qbytes:.0f} |")


def fusion_cost(
    world: WorldState, qd: QueryDetector, dets: list[ObjectSet], k: int, n: int, repeats: int
) -> tuple[int, float, float, float]:
    """Agent 0 fusing the three others' messages at top-K ``k``: queries received, head and fusion
    seconds per call, query bytes per sender (compact layout, float16 queries)."""
    codec = Codec(CodecConfig())
    pol = SharingPolicy(PolicyConfig(level="pos", top_k_queries=k, min_score=0.5, top_k_min_score=0.0), codec)
    received, qbytes = [], 0
    for s in (1, 2, 3):
        for fields, objs in pol.select(dets[s]):
            received.append(ReceivedRefPts(s, world.agent_pose(s), 0.0, fields, objs))
            if objs.query is not None:
                qbytes += codec.message_bytes(len(objs), fields, objs.query.shape[1])
    rq = [r.objects.query for r in received if r.objects.query is not None]
    q_all = np.concatenate(rq) if rq else np.zeros((0, qd.qcfg.query_dim), np.float32)
    fz = RefPtsFusion(FusionConfig(method="refpts", min_score=qd.qcfg.det_threshold), 0, scorer=qd.score)
    prof = qd.cfg
    region = VisibleRegion(prof.range_m, prof.fov_deg, prof.mount_yaw_deg)
    pose = world.agent_pose(0)

    def fuse() -> object:
        fz.reset()
        return fz.fuse(dets[0], pose, received, 0.0, region)

    t_head = best_of(lambda: qd.score(q_all), n, repeats) if len(q_all) else 0.0
    return len(q_all), t_head, best_of(fuse, n, repeats), qbytes / 3


if __name__ == "__main__":
    main()
