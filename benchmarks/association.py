"""Does each fast path of ``fusion/association.py`` and ``fusion/neighbors.py`` pay? (prints figures only).

Records the ``assign`` and radius-pair calls that RefPtsFusion (4 senders x 50 / 900 points into
50 / 900 ego points, first frame and steady state with motion history) and the tracker (100 and
1,000 tracks) make on the scenes of ``benchmarks/fusion.py``, then replays each call with one fast
path switched off at a time, the variants interleaved call by call (the minimum over repeats is
the figure least disturbed by a shared machine). Every variant's result is checked to be the same.

Assignment: the general path is lone pairs and stars taken directly (vectorized), everything else
to one solver call (dense, or LAPJVsp beyond ``_DENSE_MAX`` cells). The fast paths: up to
``_TINY_MAX`` pairs that are not lone are classified and unambiguous 2 x 2 blocks read off in plain
Python; before LAPJVsp, 2 x 2 blocks are read off vectorized. "solver only" also sends lone pairs
and stars to the solver.
Pair search: the general path is the KD-tree; the fast paths are all distances for small inputs,
a sorted sweep and a uniform grid.

Run: ``python benchmarks/association.py [--repeats R]``
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np
from fusion import _moving, _scenes  # benchmarks/fusion.py (run from the benchmarks folder or with it on the path)

import refpts_env.fusion.association as assoc
import refpts_env.fusion.candidates as candidates
import refpts_env.fusion.neighbors as neighbors
import refpts_env.fusion.plausibility as plaus
import refpts_env.fusion.refpts as refpts
import refpts_env.tracking.gating as gating
from refpts_env.fusion import FusionConfig, ReceivedRefPts, RefPtsFusion
from refpts_env.tracking import Tracker

Call = tuple[str, str, Callable, tuple, dict]


def _none(*_a: object, **_k: object) -> None:
    return None


def _solver_only(
    rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, n_rows: int, n_cols: int, **_: object
) -> tuple[np.ndarray, np.ndarray]:
    """Every pair to the solver, lone pairs and stars included (distinct pairs only)."""
    r, c = assoc._solve_hard(rows, cols, cost, n_rows, n_cols, False)
    o = np.argsort(r)
    return r[o], c[o]


ASSIGN_VARIANTS: dict[str, dict[str, object]] = {
    "fast paths": {},
    "no few-pair Python": {"_TINY_MAX": -1},
    "no 2x2 before LAPJVsp": {"_two_by_two": _none},
    "general": {"_TINY_MAX": -1, "_two_by_two": _none},
    "solver only": {"_TINY_MAX": -1, "_two_by_two": _none, "_hungarian": _solver_only},
}
PAIR_VARIANTS: dict[str, dict[str, object]] = {
    "fast paths": {},
    "no brute force": {"_BRUTE_MAX": -1},
    "no sweep": {"_sweep_pairs": _none},
    "no grid": {"_grid_pairs": _none},
    "KD-tree (general)": {"_BRUTE_MAX": -1, "_sweep_pairs": _none, "_grid_pairs": _none},
}


@contextmanager
def _patched(module: object, changes: dict[str, object]) -> Iterator[None]:
    old = {k: getattr(module, k) for k in changes}
    for k, v in changes.items():
        setattr(module, k, v)
    try:
        yield
    finally:
        for k, v in old.items():
            setattr(module, k, v)


def record() -> list[Call]:
    """The calls made while fusing and tracking the benchmark scenes: (scene, kind, function, args, kwargs)."""
    calls: list[Call] = []
    scene = ["?"]
    wrapped: dict[tuple[object, str], Callable] = {}

    def spy(module: object, name: str, kind: str) -> None:
        fn = getattr(assoc if kind == "assign" else neighbors, name)

        def g(*a: object, **k: object) -> object:
            calls.append((scene[0], kind, fn, a, k))
            return fn(*a, **k)

        wrapped[(module, name)] = getattr(module, name)
        setattr(module, name, g)

    for module in (refpts, candidates, plaus, gating):  # every caller of assign / the radius search
        if hasattr(module, "assign"):
            spy(module, "assign", "assign")
    for module in (refpts, candidates, plaus):
        for name in ("radius_pairs_xy", "radius_pairs_diff"):
            if hasattr(module, name):
                spy(module, name, "pairs")
    try:
        for (s, n), (own, pose, received, region) in _scenes(np.random.default_rng(0)).items():
            if s != 4:
                continue
            moved = [
                ReceivedRefPts(
                    r.sender,
                    r.sender_pose,
                    0.1,
                    r.fields,
                    r.objects.updated(
                        pos=r.objects.pos + np.column_stack([r.objects.vel * 0.1, np.zeros(len(r.objects))])
                    ),
                )
                for r in received
            ]
            for method in ("refpts", "refpts_vs"):
                fus = RefPtsFusion(FusionConfig(method=method), 0)
                scene[0] = f"fusion {method} 4 x {n}"
                fus.fuse(own, pose, received, 0.0, region)
                scene[0] = f"fusion {method} 4 x {n}, history"
                fus.fuse(own, pose, moved, 0.1, region)
        for n in (100, 1000):
            rng = np.random.default_rng(1)
            side = 10.0 * np.sqrt(n)
            xy0 = rng.uniform(-side / 2, side / 2, (n, 2))
            vel = rng.normal(0, 8, (n, 2))
            tr = Tracker()
            scene[0] = f"tracker {n} x {n}"
            for k in range(8):
                tr.update(_moving(rng, xy0 + vel * 0.2 * k), False, 0.2 * k)
    finally:
        for (module, name), fn in wrapped.items():
            setattr(module, name, fn)
    return calls


def _same(a: tuple, b: tuple, ordered: bool) -> bool:
    if not ordered:  # pairs in any order: compare sorted by (i, j)
        oa, ob = np.lexsort((a[1], a[0])), np.lexsort((b[1], b[0]))
        a, b = tuple(x[oa] for x in a[:3]), tuple(x[ob] for x in b[:3])
    return all(np.array_equal(x, y) for x, y in zip(a, b, strict=False))


def replay(calls: list[Call], repeats: int) -> None:
    tot: dict[tuple[str, str, str], float] = defaultdict(float)
    differs: set[tuple[str, str, str]] = set()
    order_rng = np.random.default_rng(0)
    for scene, kind, fn, args, kwargs in calls:
        variants = ASSIGN_VARIANTS if kind == "assign" else PAIR_VARIANTS
        module = assoc if kind == "assign" else neighbors
        ordered = kind == "assign" or kwargs.get("sort", fn is not neighbors.radius_pairs_diff)
        ref = fn(*args, **kwargs)
        best = dict.fromkeys(variants, np.inf)
        for name, changes in variants.items():
            with _patched(module, changes):
                if not _same(ref, fn(*args, **kwargs), ordered):
                    differs.add((scene, kind, name))
        names = list(variants)
        for _ in range(repeats):
            # A fresh random order each round: a variant run right after a heavy one (the KD-tree)
            # finds colder caches, which must not always be the same variant.
            for name in (names[i] for i in order_rng.permutation(len(names))):
                with _patched(module, variants[name]):
                    t0 = time.perf_counter()
                    fn(*args, **kwargs)
                    best[name] = min(best[name], time.perf_counter() - t0)
        for name, t in best.items():
            tot[(scene, kind, name)] += t * 1e3
    for kind, variants in (("assign", ASSIGN_VARIANTS), ("pairs", PAIR_VARIANTS)):
        print(f"\n{kind}: ms per frame (sum over the frame's calls of the min over repeats)")
        print(f"{'scene':<32}" + "".join(f"{v:>24}" for v in variants))
        for scene in dict.fromkeys(c[0] for c in calls if c[1] == kind):
            row = "".join(
                f"{tot[(scene, kind, v)]:>23.3f}{'!' if (scene, kind, v) in differs else ' '}" for v in variants
            )
            print(f"{scene:<32}{row}")
    if differs:
        print("\n! a variant's result differed from the fast paths' result")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=30, help="timed replays of each call per variant")
    args = ap.parse_args()
    replay(record(), args.repeats)


if __name__ == "__main__":
    main()
