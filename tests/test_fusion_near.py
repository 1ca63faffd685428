"""Step 3 of small inputs in one compiled call (``near_matching``) gives the numpy association bit for bit.

``RefPtsFusion._associate`` with the kernels is compared with the same call on the numpy path (no association
or neighbour kernels: the radius query's numpy distances, ``np.hypot``, the numpy gate and ``_hungarian``) over
random and edge-case inputs: tied distances (integer coordinates), NaN positions and ages, ages of -0.0, points
that lag (the kernel hands those back), size penalties on and off, pairs exactly at ``tau_d``, no pairs at all
and several senders sharing ego rows.

Steps 4-5 after the clustering in one compiled call (``candidates_appended``) are compared with the numpy
``aggregate_clusters`` and ``_add_candidates``: candidates outside the range (and NaN positions), ties of scores,
default sizes, headings that need numpy (handed back), each score rule, no ego rows, all-around and sector
regions.

One sender's merge, candidates and result in one compiled call (``merged_appended``) are compared with
``_refpts`` on the numpy path: every sender point matched or none, points below ``min_score``, each score
rule, velocities filled or not, rows without velocities or sizes, NaN velocities of rows without one, no ego rows.

The clustering of one sender's leftovers (every point its own cluster, without the sender loop) is compared
with the compiled sender loop it skips.
"""

from __future__ import annotations

import numpy as np
import pytest

import refpts_env.fusion.association as association
import refpts_env.fusion.candidates as candidates
import refpts_env.fusion.neighbors as neighbors
import refpts_env.fusion.prepare as prepare
import refpts_env.fusion.refpts as refpts
from refpts_env.fusion import FusionConfig, RefPtsFusion, VisibleRegion
from refpts_env.fusion.result import FusionResult, FusionStats
from refpts_env.kernels import association_kernels, candidate_kernels
from refpts_env.types import ObjectSet


def _points(rng: np.random.Generator, n: int, grid: bool) -> ObjectSet:
    xy = rng.integers(-4, 5, (n, 2)).astype(float) if grid else rng.uniform(-8, 8, (n, 2))
    return ObjectSet(
        pos=np.column_stack([xy, rng.uniform(-1, 1, n)]),
        vel=rng.normal(0, 8, (n, 2)),
        size=np.exp(rng.integers(0, 4, (n, 3)) * 0.5),
        yaw=rng.uniform(-3, 3, n),
        score=rng.uniform(0, 1, n),
        cls=rng.integers(0, 3, n).astype(np.int16),
        gt_id=rng.integers(0, 100, n),
        age=np.zeros(n),
    )


def _edges(rng: np.random.Generator, obj: ObjectSet, trial: int) -> None:
    """Edge cases written into ``obj`` in place, by trial."""
    n = len(obj)
    if trial % 7 == 0:
        obj.pos[rng.random(n) < 0.2, int(rng.integers(0, 2))] = np.nan
    if trial % 5 == 1:
        obj.age[rng.random(n) < 0.5] = -0.0
    if trial % 6 == 2:
        obj.age[int(rng.integers(0, n))] = 0.05  # a lagging point: the numpy path decides
    if trial % 11 == 3:
        obj.age[int(rng.integers(0, n))] = np.nan  # (max is NaN: no lag)


def _associate(fus: RefPtsFusion, own: ObjectSet, snd: ObjectSet, gidx: np.ndarray, n_g: int, rng_state: int):
    rng = np.random.default_rng(rng_state)
    own_vel = rng.random(len(own)) < 0.5
    s_size = rng.random(len(snd)) < [1.0, 0.5, 0.0][rng_state % 3]
    s_logsize = None if rng_state % 4 == 0 else refpts.log_size(snd.size)
    return fus._associate(own, own_vel, snd, gidx, n_g, s_size, s_logsize)


@pytest.mark.skipif(association_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_near_matching_equals_numpy_association(monkeypatch: pytest.MonkeyPatch) -> None:
    """``_associate`` through ``near_matching`` equals its numpy path bit for bit (values and dtypes)."""
    kernels = association_kernels()
    rng = np.random.default_rng(71)
    kinds = {"matched": 0, "none": 0, "lag": 0, "ties": 0, "shared": 0}
    for trial in range(400):
        fus = RefPtsFusion(FusionConfig(method="refpts_vs", tau_d=[2.0, 1.0, 3.0, np.sqrt(2.0)][trial % 4]), 0)
        grid = trial % 2 == 0
        n_g = int(rng.integers(1, 4))
        sizes = rng.integers(1, 9, n_g)
        gidx = np.repeat(np.arange(n_g), sizes).astype(np.int64)
        own, snd = _points(rng, int(rng.integers(1, 10)), grid), _points(rng, int(gidx.size), grid)
        if trial % 13 == 4:
            snd.pos[:, :2] += 100.0  # no pair in the radius
        _edges(rng, snd, trial)
        _edges(rng, own, trial + 3)
        near = refpts._near_matched(kernels, own, snd, gidx, n_g, snd.size.all(axis=1), None, fus.cfg)
        got = _associate(fus, own, snd, gidx, n_g, trial)
        with monkeypatch.context() as mp:
            for module in (refpts, association):
                mp.setattr(module, "association_kernels", lambda: None)
            mp.setattr(neighbors, "neighbor_kernels", lambda: None)
            ref = _associate(fus, own, snd, gidx, n_g, trial)
        for a, b in zip(got, ref, strict=True):
            assert (a.dtype, a.shape, a.tobytes()) == (b.dtype, b.shape, b.tobytes())
        kinds["matched"] += near is not None and ref[0].size > 0
        kinds["none"] += near is not None and ref[0].size == 0
        kinds["lag"] += near is None
        kinds["ties"] += grid and ref[0].size > 1
        kinds["shared"] += n_g > 1 and len(set(ref[1].tolist())) < ref[1].size
    assert all(v > 5 for v in kinds.values()), kinds


@pytest.mark.skipif(association_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_near_matching_pairs_equal_numpy_gate(monkeypatch: pytest.MonkeyPatch) -> None:
    """``near_matching``'s gated pairs (before the matching) are the numpy radius query's, ``np.hypot`` of its
    differences gated by ``gate_pairs`` and moved to the senders' column blocks, bit for bit and in order."""
    kernels = association_kernels()
    rng = np.random.default_rng(72)
    monkeypatch.setattr(refpts, "association_kernels", lambda: None)
    monkeypatch.setattr(neighbors, "neighbor_kernels", lambda: None)
    n_pairs = 0
    for trial in range(300):
        cfg = FusionConfig(method="refpts_vs", tau_d=[2.0, 1.0, 3.0, np.sqrt(2.0)][trial % 4])
        n_g = int(rng.integers(1, 4))
        gidx = np.repeat(np.arange(n_g), rng.integers(1, 9, n_g)).astype(np.int64)
        own, snd = _points(rng, int(rng.integers(1, 10)), trial % 2 == 0), _points(rng, int(gidx.size), False)
        if trial % 7 == 0:
            snd.pos[rng.random(len(snd)) < 0.2, 0] = np.nan
        s_size = rng.random(len(snd)) < [1.0, 0.5, 0.0][trial % 3]
        s_logsize = None if trial % 4 == 0 else refpts.log_size(snd.size)
        n_rows, n_own = len(snd), len(own)
        buf = refpts._buffers(n_rows * n_own, n_rows)
        gate = refpts._gate_args(True, own.size, s_size, s_logsize, cfg)
        lag, q, p, _ = kernels.near_matching(
            snd.pos, own.pos, snd.age, own.age, gate, gidx, n_g, association.FEW_LIMITS, *buf
        )
        i, j, _, u, v = neighbors.radius_pairs_diff(
            snd.pos[:, 0], snd.pos[:, 1], own.pos[:, 0], own.pos[:, 1], cfg.tau_d
        )
        assert not lag and q == i.size
        i, j, cost = refpts.gate_pairs(i, j, np.hypot(u, v), own.size, s_size, s_logsize, cfg)
        got = (buf[0][:p], buf[1][:p], buf[2][:p]) if q else (i[:0], j[:0], cost[:0])
        ref = (i, j + gidx[i] * n_own, cost)
        for a, b in zip(got, ref, strict=True):
            assert (a.dtype, a.tobytes()) == (b.dtype, b.tobytes())
        n_pairs += p
    assert n_pairs > 500


@pytest.mark.skipif(candidate_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_one_sender_clusters_equal_sender_loop() -> None:
    """``cluster_leftovers`` of leftovers from one sender (alone or among others; co-located points, NaN
    positions, real sizes or none) gives the compiled sender loop's labels and count, dtypes included."""
    kernels = candidate_kernels()
    rng = np.random.default_rng(73)
    for trial in range(200):
        cfg = FusionConfig(method="refpts_vs", assignment=["hungarian", "greedy"][trial % 2])
        n_g = int(rng.integers(1, 4))
        gidx = np.repeat(np.arange(n_g), rng.integers(1, 9, n_g)).astype(np.int64)
        snd = _points(rng, int(gidx.size), trial % 3 == 0)
        _edges(rng, snd, trial)
        one = (gidx == rng.integers(0, n_g)).nonzero()[0]
        left = np.sort(rng.choice(one, int(rng.integers(1, one.size + 1)), replace=False))
        s_size = rng.random(len(snd)) < [1.0, 0.5, 0.0][trial % 3]
        s_logsize = refpts.log_size(snd.size) if s_size.any() else None
        got = candidates.cluster_leftovers(snd, left, gidx, s_size, s_logsize, cfg)
        ref = candidates._cluster_compiled(kernels, snd, left, gidx, s_size, s_logsize, cfg)
        assert got[1] == ref[1] and (got[0].dtype, got[0].tobytes()) == (ref[0].dtype, ref[0].tobytes())
    empty = candidates.cluster_leftovers(snd, left[:0], gidx, s_size, s_logsize, cfg)
    ref = candidates._cluster_compiled(kernels, snd, left[:0], gidx, s_size, s_logsize, cfg)
    assert empty[1] == ref[1] == 0 and empty[0].dtype == ref[0].dtype and empty[0].size == 0


def _result_bits(res: FusionResult) -> list:
    o = res.objects
    fields = [getattr(o, n) for n in ("pos", "vel", "size", "yaw", "score", "cls", "gt_id", "source", "age")]
    flags = [res.has_vel, res.has_size, res.from_v2v, res.support]
    return [(a.dtype, a.shape, a.tobytes()) for a in fields + flags] + [o.query, res.stats.as_dict()]


@pytest.mark.skipif(candidate_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_candidates_appended_equals_numpy_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    """``_candidates_compiled`` gives numpy's ``aggregate_clusters`` then ``_add_candidates`` bit for bit."""
    rng = np.random.default_rng(74)
    kinds = {"done": 0, "numpy": 0, "outside": 0, "defaults": 0, "sector": 0}
    for trial in range(300):
        rule = ["noisy_or", "max", "ego"][trial % 3]
        fus = RefPtsFusion(FusionConfig(method="refpts_vs", score_merge=rule), 0)
        m, n_own = int(rng.integers(1, 20)), int(rng.integers(0, 6))
        snd = _points(rng, m, False)
        snd.pos[:, :2] *= rng.choice([1.0, 2.0])  # (some beyond the 10 m range)
        if trial % 7 == 0:
            snd.pos[rng.random(m) < 0.2, 0] = np.nan
        if trial % 4 == 0:
            snd.score[:] = rng.choice([0.25, 0.5], m)  # tied scores: the first member represents
        snd = snd.updated(source=rng.integers(1, 4, m).astype(np.int16))
        ego = _points(rng, n_own, False).updated(source=np.zeros(n_own, np.int16))
        left = np.sort(rng.choice(m, int(rng.integers(1, m + 1)), replace=False)).astype(np.int64)
        n_c = int(rng.integers(1, left.size + 1))
        labels = np.concatenate([np.arange(n_c), rng.integers(0, n_c, left.size - n_c)]).astype(np.int64)
        s_vel = rng.random(m) < [1.0, 0.5, 0.0][trial % 3]
        s_size = rng.random(m) < [1.0, 0.7, 0.0][(trial // 3) % 3]
        if trial % 5 == 0:
            snd.vel[:] = 0.1  # slow: no heading needed, so default sizes and yaw 0 stay compiled
        has_vel, support = rng.random(n_own) < 0.5, rng.integers(1, 4, n_own).astype(np.int64)
        # All around (the range test in the kernel) or a sector (numpy's bearing between two kernel calls).
        region = [VisibleRegion(range_m=10.0), VisibleRegion(range_m=10.0, fov_deg=90.0, mount_yaw_deg=30.0)][trial % 2]
        st = FusionStats(n_own=n_own)
        got = refpts._candidates_compiled(
            fus.cfg, ego, has_vel, support, snd, left, labels, n_c, s_vel, s_size, region, st
        )
        with monkeypatch.context() as mp:
            for module in (refpts, candidates):
                mp.setattr(module, "candidate_kernels", lambda: None)
            cand = candidates.aggregate_clusters(
                snd, left, labels, n_c, s_vel, s_size, np.zeros((m, 0), np.float32), np.zeros(m, bool), rule
            )
            ref = fus._add_candidates(ego, has_vel, support, cand, region, None, FusionStats(n_own=n_own))
        kinds["numpy"] += got is None
        if got is not None:
            assert _result_bits(got) == _result_bits(ref)
            kinds["done"] += 1
            kinds["outside"] += ref.stats.n_rejected_outside > 0
            kinds["defaults"] += not ref.has_size.all()
            kinds["sector"] += region.fov_deg < 360.0 and ref.stats.n_added > 0
    assert all(v > 5 for v in kinds.values()), kinds


@pytest.mark.skipif(candidate_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_one_sender_merged_appended_equals_numpy_refpts(monkeypatch: pytest.MonkeyPatch) -> None:
    """``_refpts`` of one sender through ``_one_sender_compiled`` equals its numpy path bit for bit."""
    rng = np.random.default_rng(75)
    kinds = {"done": 0, "all_matched": 0, "added": 0, "outside": 0, "below": 0, "filled": 0}
    compiled = refpts._one_sender_compiled
    calls: list = []  # the compiled call's answers (None: _refpts went on)

    def spy(*args: object) -> object:
        calls.append(compiled(*args))
        return calls[-1]

    monkeypatch.setattr(refpts, "_one_sender_compiled", spy)
    for trial in range(300):
        cfg = FusionConfig(
            method="refpts_vs",
            score_merge=["noisy_or", "ego"][trial % 2],
            fill_missing_velocity=trial % 3 != 0,
            min_score=0.3 if trial % 5 == 0 else 0.0,
        )
        fus = RefPtsFusion(cfg, 0)
        n_own, m = (0 if trial % 10 == 7 else int(rng.integers(1, 10))), int(rng.integers(1, 12))  # (no ego rows)
        own = _points(rng, n_own, trial % 2 == 0).updated(source=np.zeros(n_own, np.int16))
        snd = _points(rng, m, trial % 2 == 0).updated(source=np.ones(m, np.int16))
        if trial % 6 == 0:  # every sender point on an ego point
            snd.pos[:] = own.pos[rng.integers(0, n_own, m)]
        own_vel = rng.random(n_own) < [1.0, 0.5, 0.0][trial % 3]
        own.vel[~own_vel & (rng.random(n_own) < 0.5)] = np.nan
        senders = prepare.Senders(
            snd, np.zeros(m, np.int64), [m], np.array([trial % 4 != 1]), np.array([trial % 4 != 2]), [None]
        )
        region = VisibleRegion(range_m=[10.0, 6.0][trial % 2])
        calls.clear()
        got = fus._refpts(own, own_vel, senders, region, None, FusionStats(n_own=n_own))
        with monkeypatch.context() as mp:
            for module in (refpts, candidates):
                mp.setattr(module, "candidate_kernels", lambda: None)
            ref = fus._refpts(own, own_vel, senders, region, None, FusionStats(n_own=n_own))
        assert _result_bits(got) == _result_bits(ref)
        if calls and calls[0] is not None:
            kinds["done"] += 1
            kinds["all_matched"] += ref.stats.n_matched == m
            kinds["added"] += ref.stats.n_added > 0
            kinds["outside"] += ref.stats.n_rejected_outside > 0
            kinds["below"] += cfg.min_score > 0 and bool((snd.score < cfg.min_score).any())
            kinds["filled"] += bool((ref.has_vel[:n_own] & ~own_vel).any())
    assert all(v > 5 for v in kinds.values()), kinds
