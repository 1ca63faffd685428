"""Speed of RefPtsFusion and the tracker (prints figures; nothing is asserted).

Scene: N objects scattered over a square whose side grows with sqrt(N) (about 10 m mean spacing).
The ego and each sender see every object with 90 % probability and 0.3 m noise, plus 5 % false
alarms; senders sit at random poses and report in their own frames. Targets (DESIGN brief):
4 senders x 900 points into 900 ego points under 2 ms; tracker 100 tracks x 100 detections under 1 ms.

Run: ``python benchmarks/fusion.py [--repeats R] [--only fusion|tracker] [--quick] [--history]``

``--quick``: 10 repeats and no late fusion at 900 points (its NMS takes tens of ms per call).
``--history``: also time fusion in the steady state, each sender's previous report present (the
motion check (b) then associates every point with the sender's last frame).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from timing import best_mean_us

from refpts_env.comm.message import Fields
from refpts_env.fusion import FusionConfig, ReceivedRefPts, RefPtsFusion, VisibleRegion
from refpts_env.geometry import world_to_local_xy
from refpts_env.tracking import Tracker
from refpts_env.types import ObjectSet, Pose

FUSION_TARGET_MS = 2.0  # 4 senders x 900 points into 900 ego points
PER_CALL_TARGET_US = 100.0  # one fuse() of 1 sender x 50 points (issue 13; benchmarks/scale.py::per_call)
TRACKER_TARGET_MS = 1.0  # 100 tracks x 100 detections


def _observe(rng: np.random.Generator, world_xy: np.ndarray, pose: Pose) -> ObjectSet:
    seen = rng.random(len(world_xy)) < 0.9
    xy = world_to_local_xy(world_xy[seen], pose) + rng.normal(0, 0.3, (int(seen.sum()), 2))
    n_fa = int(0.05 * len(world_xy))
    xy = np.concatenate([xy, world_to_local_xy(rng.uniform(world_xy.min(0), world_xy.max(0), (n_fa, 2)), pose)])
    n = len(xy)
    return ObjectSet(
        pos=np.column_stack([xy, np.zeros(n)]),
        vel=rng.normal(0, 5, (n, 2)),
        size=np.tile([4.5, 1.9, 1.6], (n, 1)) * rng.uniform(0.9, 1.1, (n, 1)),
        yaw=rng.uniform(-np.pi, np.pi, n),
        score=rng.uniform(0.3, 1.0, n),
        cls=np.zeros(n, np.int16),
    )


def _time(fn, repeats: int) -> tuple[float, float]:
    """(min, median) milliseconds; the minimum is the figure least disturbed by a shared machine."""
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.min(ts)) * 1e3, float(np.median(ts)) * 1e3


def _scenes(rng: np.random.Generator) -> dict[tuple[int, int], tuple]:
    """(senders S, objects N) -> (own detections, ego pose, received reference points, visible region)."""
    scenes = {}
    for n in (50, 900):
        side = 10.0 * np.sqrt(n)
        world = rng.uniform(-side / 2, side / 2, (n, 2))
        ego_pose = Pose(0.0, 0.0, 0.3)
        own = _observe(rng, world, ego_pose)
        for s in (1, 4, 8):
            received = []
            for k in range(s):
                p = Pose(*rng.uniform(-side / 4, side / 4, 2), rng.uniform(-np.pi, np.pi))
                received.append(ReceivedRefPts(k + 1, p, 0.0, Fields.VEL | Fields.SIZE, _observe(rng, world, p)))
            scenes[(s, n)] = (own, ego_pose, received, VisibleRegion(range_m=side))
    return scenes


def bench_fusion(repeats: int, quick: bool = False) -> dict[tuple[str, int, int], float]:
    """Prints the fusion table; returns the minimum ms per (method, senders, objects)."""
    print("fusion: ms per fuse() call (ego + S senders, N objects each), min and median of repeats")
    print(f"{'method':<10} {'S':>2} {'N':>4} {'min ms':>8} {'med ms':>8} {'out':>5} {'matched':>7} {'added':>5}")
    rng = np.random.default_rng(0)
    best: dict[tuple[str, int, int], float] = {}
    for (s, n), (own, ego_pose, received, region) in _scenes(rng).items():
        for method in ("refpts", "refpts_vs", "late"):
            if quick and method == "late" and n > 100:
                continue
            fus = RefPtsFusion(FusionConfig(method=method), 0)  # type: ignore[arg-type]

            def call(fus=fus, own=own, pose=ego_pose, received=received, region=region) -> object:
                fus.reset()  # same work every repeat (no motion history)
                return fus.fuse(own, pose, received, 0.0, region)

            lo, med = _time(call, repeats)
            best[(method, s, n)] = lo
            res = call()
            st = res.stats  # type: ignore[attr-defined]
            row = f"{method:<10} {s:>2} {n:>4} {lo:>8.3f} {med:>8.3f} {len(res.objects):>5}"  # type: ignore[attr-defined]
            print(f"{row} {st.n_matched:>7} {st.n_added:>5}")
    for method in ("refpts", "refpts_vs"):
        lo = best[(method, 4, 900)]
        verdict = "met" if lo < FUSION_TARGET_MS else "NOT met"
        print(f"target: {method} 4 senders x 900 points under {FUSION_TARGET_MS:g} ms: {lo:.3f} ms min, {verdict}")
    us = per_call_us(max(repeats, 5))
    verdict = "met" if us <= PER_CALL_TARGET_US else "NOT met"
    print(f"target: refpts_vs 1 sender x 50 points per call, at most {PER_CALL_TARGET_US:g} us: {us:.1f} us, {verdict}")
    return best


def per_call_us(repeats: int, inner: int = 50) -> float:
    """Microseconds per fuse() of 1 sender x 50 points (refpts_vs): the best of ``repeats`` means over
    ``inner`` calls, as ``benchmarks/scale.py::per_call`` times it."""
    own, ego_pose, received, region = _scenes(np.random.default_rng(0))[(1, 50)]
    fus = RefPtsFusion(FusionConfig(method="refpts_vs"), 0)

    def fuse() -> object:
        fus.reset()  # same work every call (no motion history)
        return fus.fuse(own, ego_pose, received, 0.0, region)

    return best_mean_us(fuse, repeats, inner)


def bench_fusion_history(repeats: int) -> None:
    """Steady state: each sender's previous report (0.1 s earlier) present, so check (b) associates."""
    print("\nfusion with motion history: ms per fuse() call, the previous frame fused before each timed one")
    print(f"{'method':<10} {'S':>2} {'N':>4} {'min ms':>8} {'med ms':>8}")
    rng = np.random.default_rng(0)
    for (s, n), (own, ego_pose, received, region) in _scenes(rng).items():
        if n < 900:
            continue
        nxt = []
        for r in received:
            o = r.objects
            moved = o.with_(pos=o.pos + np.column_stack([o.vel * 0.1, np.zeros(len(o))]))
            nxt.append(ReceivedRefPts(r.sender, r.sender_pose, 0.1, r.fields, moved))
        for method in ("refpts", "refpts_vs"):
            fus = RefPtsFusion(FusionConfig(method=method), 0)  # type: ignore[arg-type]
            ts = []
            for _ in range(repeats + 1):
                fus.reset()
                fus.fuse(own, ego_pose, received, 0.0, region)
                t0 = time.perf_counter()
                fus.fuse(own, ego_pose, nxt, 0.1, region)
                ts.append(time.perf_counter() - t0)
            ts = ts[1:]  # the first is the warm-up
            print(f"{method:<10} {s:>2} {n:>4} {np.min(ts) * 1e3:>8.3f} {np.median(ts) * 1e3:>8.3f}")


def _moving(rng: np.random.Generator, xy_true: np.ndarray) -> ObjectSet:
    n = len(xy_true)
    return ObjectSet(
        pos=np.column_stack([xy_true + rng.normal(0, 0.3, (n, 2)), np.zeros(n)]),
        vel=np.zeros((n, 2)),
        size=np.tile([4.5, 1.9, 1.6], (n, 1)),
        yaw=np.zeros(n),
        score=np.full(n, 0.8),
        cls=np.zeros(n, np.int16),
    )


def bench_tracker(repeats: int) -> None:
    print("\ntracker: ms per update() with T live tracks and D detections (min / median)")
    rng = np.random.default_rng(1)
    best = float("nan")
    for n in (10, 100, 300):
        side = 10.0 * np.sqrt(n)
        xy0 = rng.uniform(-side / 2, side / 2, (n, 2))
        vel = rng.normal(0, 8, (n, 2))

        frames = [_moving(rng, xy0 + vel * 0.2 * k) for k in range(repeats + 6)]
        tr = Tracker()
        for k in range(5):
            tr.update(frames[k], False, 0.2 * k)
        ts = []
        for k in range(5, repeats + 5):
            t0 = time.perf_counter()
            out = tr.update(frames[k], False, 0.2 * k)
            ts.append(time.perf_counter() - t0)
        lo, med = np.min(ts) * 1e3, np.median(ts) * 1e3
        print(f"T=D={n:>4}: {lo:8.3f} / {med:8.3f} ms   (tracks {len(out)}, confirmed {int(out.confirmed.sum())})")
        if n == 100:
            best = lo
    verdict = "met" if best < TRACKER_TARGET_MS else "NOT met"
    print(f"target: tracker 100 tracks x 100 detections under {TRACKER_TARGET_MS:g} ms: {best:.3f} ms min, {verdict}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per row (default 30; 10 with --quick)")
    ap.add_argument("--only", choices=("fusion", "tracker"), default=None, help="run one of the two benchmarks")
    ap.add_argument("--quick", action="store_true", help="fewer repeats, no late fusion at 900 points")
    ap.add_argument("--history", action="store_true", help="also time fusion with motion history")
    args = ap.parse_args()
    repeats = args.repeats if args.repeats is not None else (10 if args.quick else 30)
    if args.only in (None, "fusion"):
        bench_fusion(repeats, quick=args.quick)
        if args.history:
            bench_fusion_history(repeats)
    if args.only in (None, "tracker"):
        bench_tracker(repeats)


if __name__ == "__main__":
    main()
