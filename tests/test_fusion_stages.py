"""The compiled stages of RefPtsFusion's common path give what the numpy code they join gave, bit for bit.

The merge of the matched pairs and the leftover rows (``merge_matched``) is compared with
``RefPtsFusion._merge_matched`` and the leftover mask over random and edge-case pairs.

Step 3's gate and matching (``gate_matching``: the pair gate, the senders' blocks of ego columns and the
Hungarian path's common cases) are compared with the gate, column blocks and ``_hungarian`` calls they join,
dense solver included.

The trust evidence's rows (``evidence_rows``: the points, the senders' claimed positions and each point's line
of sight in one buffer) are compared with the concatenation and :func:`~refpts_env.fusion.trust._origins`'
gather they replace, over random and edge-case senders (no claims, claims without points, NaN and -0.0
coordinates, ties of ids, negative or repeated ids, which the kernel leaves to the numpy path).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_fusion_percall import _objects

import refpts_env.fusion.prepare as prepare
import refpts_env.fusion.refpts as refpts
import refpts_env.fusion.trust as trust
from refpts_env.fusion import FusionConfig, RefPtsFusion
from refpts_env.fusion.association import _hungarian, assign
from refpts_env.fusion.result import FusionStats
from refpts_env.kernels import association_kernels, candidate_kernels, trust_kernels
from refpts_env.types import ObjectSet


def _senders(group: np.ndarray, sizes: list[int], pos: np.ndarray) -> prepare.Senders:
    n_g = len(sizes)
    obj = ObjectSet.empty() if pos.shape[0] == 0 else None
    return prepare.Senders(obj, group, sizes, np.ones(n_g, bool), np.ones(n_g, bool), [None] * n_g)  # type: ignore[arg-type]


@pytest.mark.skipif(trust_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_evidence_rows_equal_concat_and_origins() -> None:
    """``evidence_rows`` writes ``[xy; where; xy - origin]`` exactly as the numpy path builds them."""
    kernels = trust_kernels()
    rng = np.random.default_rng(31)
    kinds = {"done": 0, "refused": 0, "no_claim": 0, "empty": 0}
    for trial in range(400):
        n_g = int(rng.integers(1, 7))
        sizes = rng.integers(0 if trial % 5 == 0 else 1, 6, n_g).tolist() if trial % 17 else [0] * n_g
        group = np.repeat(np.arange(n_g), sizes)
        m = int(group.size)
        g_src = rng.choice(np.arange(0, 12), n_g, replace=False).tolist()
        src = np.array(g_src, np.int64)[group] if m else np.zeros(0, np.int64)
        pool = [*g_src, *rng.integers(12, 16, 2).tolist()]
        ids = [] if trial % 6 == 0 else list(dict.fromkeys(rng.choice(pool, int(rng.integers(1, len(pool))))))
        if trial % 11 == 0 and ids:
            ids.append(ids[0])  # a repeated claim: the kernel refuses
        if trial % 13 == 0 and m:
            src = src.copy()
            src[-1] = -1 - int(rng.integers(0, 3))  # a negative sender: the kernel refuses
        xyz = rng.normal(0, 30, (m, 3))
        if trial % 3 == 0 and m:
            xyz[rng.random(m) < 0.3, :2] = -0.0
            xyz[rng.random(m) < 0.1, 0] = np.nan
        where = rng.normal(0, 30, (len(ids), 2)) if ids else np.zeros((0, 2))
        if trial % 4 == 0 and len(ids):
            where[0] = [-0.0, np.nan]
        buf = np.empty((2 * m + len(ids), 2))
        top = kernels.evidence_rows(xyz, where, False, *trust._NO_FRAME, src, np.array(ids, np.int64), buf)
        done = top >= -1  # (claims already in the ego frame; -2: refused)
        if (src < 0).any() or len(set(ids)) < len(ids):
            assert not done
            kinds["refused"] += 1
            continue
        assert done and top == max([-1, *src.tolist(), *ids])
        senders = _senders(group, sizes, xyz)
        origin = trust._origins(senders, src, None, ids, where)  # (the loop over senders: any group layout)
        ref = np.concatenate([xyz[:, :2], where, xyz[:, :2] - origin])
        assert buf.shape == ref.shape and buf.tobytes() == ref.tobytes()
        kinds["done"] += 1
        kinds["no_claim"] += int(np.isnan(origin).any())
        kinds["empty"] += m == 0
    assert all(v > 5 for v in kinds.values()), kinds


def _bits(*arrays: np.ndarray) -> list[tuple[str, tuple[int, ...], bytes]]:
    return [(str(a.dtype), a.shape, a.tobytes()) for a in arrays]


@pytest.mark.skipif(candidate_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_merge_matched_equals_numpy() -> None:
    """``_merged_compiled`` (``merge_matched``) gives ``_merge_matched``'s ego rows, flags and support and the
    leftovers of ``_refpts`` bit for bit: noisy-or and ego merges, velocity filling on and off, ego rows with
    and without velocities (NaN velocities where they have none), -0.0 velocities, scores of 0 and 1, several
    senders on one ego row, no pairs, no ego rows, rows below the minimum score; queries and ``max`` refused."""
    rng = np.random.default_rng(41)
    kinds = {"filled": 0, "no_pairs": 0, "left": 0, "refused": 0, "multi": 0}
    for trial in range(400):
        rule = ["noisy_or", "ego", "max"][trial % 3] if trial % 10 else "noisy_or"
        cfg = FusionConfig(method="refpts_vs", score_merge=rule, fill_missing_velocity=bool(trial % 4))
        fus = RefPtsFusion(cfg, 0)
        n, m = int(rng.integers(0, 12)) if trial % 13 else 0, int(rng.integers(0, 20))
        own, snd = _objects(rng, n), _objects(rng, m)
        own_vel = rng.random(n) < [0.0, 0.5, 1.0][trial % 3]
        own.vel[~own_vel & (rng.random(n) < 0.5)] = np.nan
        snd.vel[rng.random(m) < 0.2] = -0.0
        snd.score[rng.random(m) < 0.1] = rng.choice([0.0, 1.0])
        s_vel = rng.random(m) < 0.7
        p = min(m, int(rng.integers(0, 15))) if n else 0
        mi = np.sort(rng.choice(m, p, replace=False)).astype(np.int64)
        me = rng.integers(0, max(n, 1), p).astype(np.int64)  # (several senders may land on one ego row)
        claims = rng.random(m) < 0.8
        s_hasq = np.zeros(m, bool)
        got = fus._merged_compiled(own, own_vel, snd, mi, me, s_vel, s_hasq, claims)
        if rule == "max":
            assert got is None
            kinds["refused"] += 1
            continue
        matched_ego = np.full(m, -1, np.int64)
        matched_ego[mi] = me
        st = FusionStats(n_own=n)
        ego, has_vel, support = fus._merge_matched(own, own_vel, snd, mi, matched_ego, s_vel, np.zeros((m, 0)),
                                                   s_hasq, st)  # fmt: skip
        left = ((matched_ego < 0) & claims).nonzero()[0]
        g_ego, g_has_vel, g_support, g_left = got  # type: ignore[misc]
        assert _bits(g_ego.score, g_ego.vel, g_has_vel, g_support, g_left) == _bits(
            ego.score, ego.vel, has_vel, support, left
        )
        for name in ("pos", "size", "yaw", "cls", "gt_id", "source", "age"):
            assert getattr(g_ego, name) is getattr(ego, name) or _bits(getattr(g_ego, name)) == _bits(
                getattr(ego, name)
            )
        kinds["filled"] += int((has_vel & ~own_vel).sum())
        kinds["no_pairs"] += p == 0
        kinds["left"] += int(left.size)
        kinds["multi"] += int(p > len(set(me.tolist())))
    assert all(v > 5 for v in kinds.values()), kinds


def _reference_association(
    i: np.ndarray,
    j: np.ndarray,
    d: np.ndarray,
    own_size: np.ndarray,
    s_size: np.ndarray,
    s_logsize: tuple[np.ndarray, np.ndarray] | None,
    gidx: np.ndarray,
    n_rows: int,
    n_own: int,
    n_g: int,
    cfg: FusionConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """``_associate``'s steps after the distances, as they were before ``gate_matching``."""
    i, j, cost = refpts.gate_pairs(i, j, d, own_size, s_size, s_logsize, cfg)
    cols = j + gidx[i] * n_own
    if i.size:
        r, c = _hungarian(i, cols, cost, n_rows, n_own * n_g, distinct=True, by_index=True)
    else:
        r, c = assign(i, cols, cost, n_rows, n_own * n_g, "hungarian", check=False, ties="index")
    return r, c % n_own


@pytest.mark.skipif(association_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_gate_matching_equals_gate_then_hungarian() -> None:
    """``_gate_matched`` (``gate_matching``) gives the gate, the senders' column blocks and ``_hungarian`` of
    before bit for bit: lone pairs, stars, tied costs (integer distances), hard blocks for the dense solver,
    distances at tau_d and NaN, size penalties on and off, every pair gated away."""
    kernels = association_kernels()
    rng = np.random.default_rng(43)
    kinds = {"matched": 0, "hard": 0, "empty_gate": 0, "ties": 0}
    for trial in range(500):
        cfg = FusionConfig(method="refpts_vs", tau_d=[2.0, 1.0, 3.5][trial % 3])
        n_g, n_own = int(rng.integers(1, 5)), int(rng.integers(1, 12))
        sizes = rng.integers(1, 8, n_g)
        gidx = np.repeat(np.arange(n_g), sizes).astype(np.int64)
        m = int(gidx.size)
        dense = trial % 4 == 0  # many pairs per row and column: hard blocks
        p = int(rng.integers(0, m * n_own + 1)) if dense else int(rng.integers(0, 2 * m))
        flat = rng.choice(m * n_own, min(p, m * n_own), replace=False)
        i, j = (flat // n_own).astype(np.int64), (flat % n_own).astype(np.int64)
        rng.shuffle(order := np.arange(i.size))
        i, j = i[order], j[order]
        d = rng.choice([0.0, 0.5, 1.0, 1.5, 2.0, 3.5, np.nan], i.size) if trial % 2 else rng.uniform(0, 4, i.size)
        if trial % 9 == 0:
            d = np.full(i.size, 9.0)  # every pair beyond the gate
        own_size = np.exp(rng.integers(0, 4, (n_own, 3)) * 0.5)
        s_size = rng.random(m) < [1.0, 0.5, 0.0][trial % 3]
        s_logsize = None if trial % 5 == 0 else refpts.log_size(np.exp(rng.integers(0, 4, (m, 3)) * 0.5))
        args = (i, j, d, own_size, s_size, s_logsize, gidx, m, n_own, n_g, cfg)
        ref = _reference_association(*args)
        if not i.size:
            continue
        got = refpts._gate_matched(kernels, *args)
        assert _bits(*got) == _bits(*ref)
        kinds["matched"] += int(ref[0].size)
        kinds["hard"] += dense and ref[0].size > 1
        kinds["empty_gate"] += ref[0].size == 0
        kinds["ties"] += trial % 2 == 1 and i.size > len(set(d.tolist()))
    assert all(v > 5 for v in kinds.values()), kinds
