"""The tracker's per-call shortcuts give the values of the code they replace, bit for bit: ``cv_model``'s scalar
stores, the report's table of coasting factors (``_kernels.report_packed``), the assignment's skipped sort of
row-major pairs and the empty frames' direct finish."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.kernels import kalman_kernels
from refpts_env.tracking import Tracker, TrackerConfig, cv_model
from refpts_env.tracking.gating import assign_pairs
from refpts_env.types import ObjectSet

needs_numba = pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")


def _cv_model_arrays(dt: float, accel_std: float) -> tuple[np.ndarray, np.ndarray]:
    """``cv_model`` as it was written: the 2x2 block as an array product, placed with ``np.ix_``."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    q2 = np.array([[dt**4 / 4.0, dt**3 / 2.0], [dt**3 / 2.0, dt**2]]) * accel_std**2
    q = np.zeros((4, 4))
    q[np.ix_([0, 2], [0, 2])] = q2
    q[np.ix_([1, 3], [1, 3])] = q2
    return f, q


def test_cv_model_is_the_array_formulation() -> None:
    rng = np.random.default_rng(0)
    steps = [*rng.uniform(0.0, 2.0, 300), 0.0, -0.0, 1e-300, 0.1, 0.2, np.nan, np.inf, -np.inf]
    for dt in steps:
        for accel in (0.0, 0.5, 3.0, float(rng.uniform(0.0, 10.0)), np.float64(2.2)):
            for d in (float(dt), np.float64(dt)):
                with np.errstate(all="ignore"):
                    want, got = _cv_model_arrays(d, accel), cv_model(d, accel)
                assert [a.tobytes() for a in got] == [a.tobytes() for a in want], (d, accel)


def dets(xy: np.ndarray, rng: np.random.Generator) -> ObjectSet:
    n = len(xy)
    return ObjectSet(
        pos=np.column_stack([xy, np.zeros(n)]),
        vel=rng.choice([0.0, 1.5, -2.0], (n, 2)),
        size=np.tile([4.5, 1.9, 1.6], (n, 1)),
        yaw=rng.uniform(-3.0, 3.0, n),
        score=rng.choice([0.3, 0.6, 0.9], n),
        cls=np.zeros(n, np.int16),
        gt_id=np.arange(n),
    )


def _report_bytes(r) -> list[bytes]:
    o = r.objects
    fields = ("pos", "vel", "size", "yaw", "score", "cls", "gt_id", "source", "age")
    return [a.tobytes() for a in (r.ids, r.confirmed, r.age_s, r.hits, r.misses, *(getattr(o, f) for f in fields))]


@needs_numba
@pytest.mark.parametrize("decay", [0.7, 0.0, 1.0, 0.3333333333333333])
def test_report_table_of_coasting_factors_is_the_per_track_power(decay: float) -> None:
    """``report_packed`` with the table ``decay ** k`` gives the report of the numpy powers per track
    (``_report_shown``), for every miss count in the table (0 included, and none coasting); misses outside the
    table (no update leaves them) return -1 with nothing written, and the report then takes the powers."""
    k = kalman_kernels()
    cfg = TrackerConfig(max_misses=5, max_misses_tentative=2, coast_score_decay=decay)
    tr = Tracker(cfg)
    rng = np.random.default_rng(1)
    xy = rng.uniform(-40.0, 40.0, (8, 2))
    for step in range(3):
        tr.update(dets(xy + step * 0.3, rng), True, step * 0.2)
    pk = tr._pk
    n = pk.n
    assert n == 8
    for misses in ([0] * n, list(range(n)), [5, 0, 3, 1, 2, 4, 5, 5], [6, 0, 0, 0, 0, 0, 0, 0], [0] * 7 + [-1]):
        pk.i[:n, 3] = misses
        with np.errstate(divide="ignore"):  # (0.0 ** -1)
            want = _report_bytes(tr._report_shown(0.8, k, pk.state()))
            for coasting in (True, None):
                assert _report_bytes(tr._report_compiled(0.8, k, coasting)) == want, misses
    pk.i[:n, 3] = [0] * 7 + [6]
    pos = np.full((n, 3), 7.0)
    f8, i8 = (lambda *shape: np.empty(shape)), (lambda dtype: np.empty(n, dtype))
    flag = k.report_packed(
        pk.f, pk.i, pk.b, n, tr._decay_of, True, 0.5, 0.5, 2, f8(n), f8(n), 0.5, 0.8,
        pos, f8(n, 2), f8(n), i8(np.int16), f8(n), f8(n), f8(n), f8(n, 3), i8(np.int64), i8(np.int16),
        pk.src, i8(np.int64), i8(bool), i8(np.int64), i8(np.int64),
    )  # fmt: skip
    assert flag == -1 and np.all(pos == 7.0)


def _row_major_pairs(rng: np.random.Generator, nt: int, nd: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ok = rng.random((nt, nd)) < 0.5
    r, c = ok.nonzero()
    cost = rng.choice([0.5, 1.0, 1.0, 2.0, 3.5], r.size)  # ties: the solver's order decides them
    return r, c, cost


@pytest.mark.parametrize("method", ["hungarian", "greedy"])
def test_assign_pairs_of_row_major_pairs_skips_only_an_identity_sort(method: str) -> None:
    rng = np.random.default_rng(2)
    for _ in range(300):
        nt, nd = int(rng.integers(1, 9)), int(rng.integers(1, 9))
        r, c, cost = _row_major_pairs(rng, nt, nd)
        want = assign_pairs(r, c, cost, nt, nd, method)
        got = assign_pairs(r, c, cost, nt, nd, method, row_major=True)
        assert [a.tobytes() for a in got] == [a.tobytes() for a in want]
    empty = np.zeros(0, np.int64)
    assert [a.size for a in assign_pairs(empty, empty, np.zeros(0), 3, 3, method, row_major=True)] == [0, 0]


def _empty_frames_run(cfg: TrackerConfig, seed: int) -> list[list[bytes]]:
    """Frames with no detections (every track misses, some die) and frames reaching no track (births only; V2V
    rows, scores below the birth threshold), between ordinary ones."""
    rng = np.random.default_rng(seed)
    tr = Tracker(cfg)
    out = []
    for k in range(30):
        n = 0 if k % 3 == 1 or k % 7 == 0 else int(rng.integers(1, 8))
        d = dets(rng.uniform(-30.0, 30.0, (n, 2)), rng)
        hv = rng.random(n) < 0.5 if k % 2 else True
        fv = rng.random(n) < 0.5 if seed % 2 else False
        r = tr.update(d, hv, 0.2 * k, rng.random(n) < 0.7, fv)
        out.append([*_report_bytes(r), bytes([tr.num_tracks, tr._next_id])])
    return out


@needs_numba
@pytest.mark.parametrize("seed", range(6))
def test_empty_frames_compiled_give_the_numpy_tracks(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    from refpts_env.tracking import gating, tracker

    cfg = TrackerConfig(
        n_confirm=1 if seed % 3 == 0 else 2,
        max_misses=seed % 3,
        max_misses_tentative=seed % 2,
        birth_min_score=0.5 if seed % 2 else 0.0,
        birth_exclusion_m=2.5 if seed % 4 else 0.0,
    )
    compiled = _empty_frames_run(cfg, seed)
    for module in (gating, tracker):
        monkeypatch.setattr(module, "kalman_kernels", lambda: None)
    assert _empty_frames_run(cfg, seed) == compiled
