"""Step 3 of small inputs in one compiled call (``near_matching``) gives the numpy association bit for bit.

``RefPtsFusion._associate`` with the kernels is compared with the same call on the numpy path (no association
or neighbour kernels: the radius query's numpy distances, ``np.hypot``, the numpy gate and ``_hungarian``) over
random and edge-case inputs: tied distances (integer coordinates), NaN positions and ages, ages of -0.0, points
that lag (the kernel hands those back), size penalties on and off, pairs exactly at ``tau_d``, no pairs at all
and several senders sharing ego rows.
"""

from __future__ import annotations

import numpy as np
import pytest

import refpts_env.fusion.association as association
import refpts_env.fusion.neighbors as neighbors
import refpts_env.fusion.refpts as refpts
from refpts_env.fusion import FusionConfig, RefPtsFusion
from refpts_env.kernels import association_kernels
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
