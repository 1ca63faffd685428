"""The compiled stages of RefPtsFusion's common path give what the numpy code they join gave, bit for bit.

The trust evidence's rows (``evidence_rows``: the points, the senders' claimed positions and each point's line
of sight in one buffer) are compared with the concatenation and :func:`~refpts_env.fusion.trust._origins`'
gather they replace, over random and edge-case senders (no claims, claims without points, NaN and -0.0
coordinates, ties of ids, negative or repeated ids, which the kernel leaves to the numpy path).
"""

from __future__ import annotations

import numpy as np
import pytest

import refpts_env.fusion.prepare as prepare
import refpts_env.fusion.trust as trust
from refpts_env.kernels import trust_kernels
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
        done = kernels.evidence_rows(xyz, where, src, np.array(ids, np.int64), buf)
        if (src < 0).any() or len(set(ids)) < len(ids):
            assert not done
            kinds["refused"] += 1
            continue
        assert done
        senders = _senders(group, sizes, xyz)
        origin = trust._origins(senders, src, None, ids, where)  # (the loop over senders: any group layout)
        ref = np.concatenate([xyz[:, :2], where, xyz[:, :2] - origin])
        assert buf.shape == ref.shape and buf.tobytes() == ref.tobytes()
        kinds["done"] += 1
        kinds["no_claim"] += int(np.isnan(origin).any())
        kinds["empty"] += m == 0
    assert all(v > 5 for v in kinds.values()), kinds
