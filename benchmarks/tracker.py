"""Tracker update per call, before and after issue 13's speed work, in one process (nothing is asserted).

"before" is ``tests/tracker_reference.py`` (a frozen copy of the tracker as it was, on the library's
BLAS-free Kalman filter since that changed), "after" the package's :class:`~refpts_env.tracking.Tracker`.
Both run the same frames: ``scale.py``'s per-call
case (10 moving objects, scalar flags, 10 tracks x 10 detections) and ``fusion.py``'s T = D = 10,
100, 300. Each figure is the best of ``--repeats`` means over ``--inner`` updates (microseconds),
the two trackers alternating, so load on the machine hits both alike. Every reported array is
also checked to be identical between the two (a mismatch is printed, not raised).

Run: ``python benchmarks/tracker.py [--repeats 7] [--inner 300]``
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from fusion import _moving  # benchmarks/fusion.py (run from the benchmarks folder or with it on the path)

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from tracker_reference import ReferenceTracker

from refpts_env.tracking import Tracker


def _case(n: int, seed: int, n_frames: int, side: float) -> list:
    """``n_frames`` frames of ``n`` objects moving at ~8 m/s in a square of ``side`` metres, 5 Hz."""
    rng = np.random.default_rng(seed)
    xy0, vel = rng.uniform(-side / 2, side / 2, (n, 2)), rng.normal(0, 8, (n, 2))
    return [_moving(rng, xy0 + vel * 0.2 * k) for k in range(n_frames)]


def _runner(make: Callable[[], object], frames: list, warm: int) -> Callable[[int], list]:
    """A function running the next ``k`` updates of a fresh tracker (after ``warm`` updates); their outputs."""
    tr = make()
    pos = [0]

    def run(k: int) -> list:
        i = pos[0]
        out = [tr.update(frames[j], False, 0.2 * j) for j in range(i, i + k)]
        pos[0] = i + k
        return out

    run(warm)
    return run


def _same(a: object, b: object) -> bool:
    arrays = lambda tr: [tr.ids, tr.confirmed, tr.age_s, tr.hits, tr.misses, *vars(tr.objects).values()]  # noqa: E731
    return all(
        (x is None and y is None) or (x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes())
        for x, y in zip(arrays(a), arrays(b), strict=True)
    )


def bench(label: str, frames_of: Callable[[int], list], repeats: int, inner: int, warm: int) -> None:
    """Before/after best-of-``repeats`` us per update on the same frames, and their ratio."""
    frames = frames_of(warm + repeats * inner + 1)
    before, after = _runner(ReferenceTracker, frames, warm), _runner(Tracker, frames, warm)
    best = {"before": float("inf"), "after": float("inf")}
    same = True
    for _ in range(repeats):
        outs = {}
        for name, run in (("before", before), ("after", after)):
            t0 = time.perf_counter()
            outs[name] = run(inner)
            best[name] = min(best[name], (time.perf_counter() - t0) / inner * 1e6)
        same &= all(_same(a, b) for a, b in zip(outs["before"], outs["after"], strict=True))
    b, a = best["before"], best["after"]
    print(f"{label:<34} {b:9.1f} {a:9.1f} {b / a:7.2f}x   {'identical' if same else 'OUTPUTS DIFFER'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--inner", type=int, default=300)
    args = ap.parse_args()
    print(f"tracker.update(), us per call, best of {args.repeats} x {args.inner} (before = tests/tracker_reference.py)")
    print(f"{'case':<34} {'before':>9} {'after':>9} {'ratio':>8}")
    bench("scale.py per_call 10 x 10", lambda k: _case(10, 1, k, 30.0), args.repeats, args.inner, 1)
    for n in (10, 100, 300):
        inner = max(args.inner * 10 // n, 5)
        bench(f"fusion.py T = D = {n}", lambda k, n=n: _case(n, 1, k, 10.0 * np.sqrt(n)), args.repeats, inner, 5)
    print("issue 13 target: tracker update 10 x 10 <= 50 us")


if __name__ == "__main__":
    main()
