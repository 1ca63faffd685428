"""``screen_all_around`` (one compiled call for a full-circle region's trust evidence) equals the three steps it
joins: ``evidence_rows``, numpy's ``np.hypot`` of its buffer and ``screen_evidence`` with ``range_mode`` 1, bit for
bit (contradicted points, counts, the edges it builds, refusals), over random scenes with NaN points, claims in and
out of range, no claims, repeated and negative sender ids, integer grids (ties at the gates) and given segments.
Also the small array helpers of :mod:`refpts_env.fusion._arrays` against the numpy calls they replace."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.fusion._arrays import all_set, any_set, filled
from refpts_env.kernels import trust_kernels

KERNELS = trust_kernels()


def _scene(rng: np.random.Generator, trial: int) -> dict:
    m, s, n = int(rng.integers(0, 25)), int(rng.integers(0, 4)), int(rng.integers(0, 12))
    grid = trial % 3 == 0  # (integer coordinates: distances exactly at the gates and ranges)
    pts = rng.integers(-30, 30, (m, 2)).astype(float) if grid else rng.uniform(-45, 45, (m, 2))
    pos = np.column_stack([pts, np.zeros(m)])
    if trial % 4 == 1 and m:
        pos[rng.random(m) < 0.2, rng.integers(0, 2)] = np.nan
    box = np.column_stack([rng.uniform(-30, 30, (n, 2)), np.zeros(n)])
    if grid:
        box[:, :2] = np.round(box[:, :2])
    yaw = rng.uniform(-np.pi, np.pi, n)
    size = np.tile([4.5, 1.9, 1.6], (n, 1)) * rng.uniform(0.5, 2.0, (n, 1))
    ids = rng.choice(np.arange(0, 6), s, replace=False).astype(np.int64)
    src = (ids[rng.integers(0, s, m)] if s and trial % 5 else rng.integers(0, 6, m)).astype(np.int64)
    if trial % 11 == 0 and m:
        src[0] = -1
    if trial % 13 == 0 and s > 1:
        ids[1] = ids[0]
    to_local = trial % 2 == 0
    claimed = rng.uniform(-40, 40, (s, 2))
    yaw_e = rng.uniform(-np.pi, np.pi)
    frame = (*rng.uniform(-5, 5, 2).tolist(), float(np.cos(yaw_e)), float(np.sin(yaw_e)))
    own_xy = box[:, :2].copy() if trial % 7 else box[: n // 2, :2].copy()
    return {
        "pos": pos, "claimed": claimed, "to_local": to_local, "frame": frame if to_local else (0.0, 0.0, 1.0, 0.0),
        "range_m": [50.0, 12.0, 30.0][trial % 3], "certain_m": [40.0, 25.0][trial % 2], "box": box, "yaw": yaw,
        "size": size, "gate": [2.5, 1.0, 3.0][trial % 3], "own_xy": own_xy, "src": src, "ids": ids,
        "fresh": rng.random(s) < 0.7, "tols": ([0.1, 0.0][trial % 2], 0.05),
    }  # fmt: skip


def _edges(sc: dict) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    n4 = 4 * sc["box"].shape[0]
    boxes = (sc["box"], np.cos(sc["yaw"]), np.sin(sc["yaw"]), sc["size"])
    return (np.full((n4, 2), -9.0), np.full((n4, 2), -9.0), np.full(n4, -9, np.int64)), boxes


def _tail(sc: dict, edges: tuple, build: bool, boxes: tuple) -> tuple:
    return (
        *edges, build, *boxes, sc["box"][:, :2].copy(), sc["gate"], sc["own_xy"], 2.0, *sc["tols"],
        sc["src"], sc["ids"], sc["fresh"],
    )  # fmt: skip


def _steps(sc: dict, edges: tuple, build: bool, boxes: tuple) -> tuple:
    """The three calls ``screen_all_around`` joins (what ``MisbehaviourScreen._dense_tests`` makes)."""
    m = sc["pos"].shape[0]
    ms = m + sc["claimed"].shape[0]
    buf = np.empty((ms + m, 2))
    top = KERNELS.evidence_rows(sc["pos"], sc["claimed"], sc["to_local"], *sc["frame"], sc["src"], sc["ids"], buf)
    contra = np.zeros(m, bool)
    if top < -1:
        return top, False, np.zeros((2, 0)), contra
    h = np.hypot(buf[:, 0], buf[:, 1])
    counts = np.zeros((2, max(top, 0) + 1))
    built = KERNELS.screen_evidence(
        buf, h, m, np.empty(ms, bool), 1, sc["range_m"], sc["certain_m"], 0.9, *_tail(sc, edges, build, boxes),
        contra, counts,
    )  # fmt: skip
    return top, built, counts, contra


def _joined(sc: dict, edges: tuple, build: bool, boxes: tuple) -> tuple:
    contra = np.zeros(sc["pos"].shape[0], bool)
    top, built, counts = KERNELS.screen_all_around(
        sc["pos"], sc["claimed"], sc["to_local"], *sc["frame"], sc["range_m"], sc["certain_m"], 0.9,
        *_tail(sc, edges, build, boxes), contra,
    )  # fmt: skip
    return top, built, counts, contra


def _same(x: object, y: object) -> None:
    if isinstance(x, np.ndarray):
        assert isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
    else:
        assert x == y, (x, y)


@pytest.mark.skipif(KERNELS is None, reason="numba not installed: only the numpy path runs")
def test_screen_all_around_equals_its_steps() -> None:
    rng = np.random.default_rng(8)
    kinds = {"refused": 0, "built": 0, "given": 0, "contra": 0, "counted": 0}
    for trial in range(400):
        sc = _scene(rng, trial)
        for build in (True, False):
            outs = []
            for run in (_steps, _joined):
                edges, boxes = _edges(sc)
                if not build:  # segments given: the box edges built beforehand
                    KERNELS.fill_box_edges(*boxes, edges[0], edges[1])
                    edges[2][:] = np.arange(edges[2].size) // 4
                    boxes = (np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros((0, 3)))
                outs.append((*run(sc, edges, build, boxes), *edges))
            for x, y in zip(*outs, strict=True):
                _same(x, y)
            top, built, counts, contra = outs[0][:4]
            kinds["refused"] += top < -1
            kinds["built"] += bool(built)
            kinds["given"] += not build and top >= -1
            kinds["contra"] += bool(contra.any())
            kinds["counted"] += bool(counts.size and counts.any())
    assert all(v > 10 for v in kinds.values()), kinds


def test_array_helpers_equal_numpy() -> None:
    for value, dtype in [(True, bool), (False, bool), (3, np.int16), (-1, np.int64), (1, np.int64), (np.nan, float)]:
        for n in (0, 1, 7):
            want, got = np.full(n, value, dtype), filled(n, value, dtype)
            assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
    masks = [np.zeros(0, bool), np.ones(3, bool), np.array([False, True]), np.zeros(4, bool), np.array([np.nan, 0.0])]
    for mask in masks:
        assert any_set(mask) == bool(mask.any()) and all_set(mask) == bool(mask.all())
