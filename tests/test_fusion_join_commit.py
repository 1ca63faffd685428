"""``join_commit`` (one sender's size gate, matching front and commit in one compiled call) equals the steps it
joins: ``size_gate``, ``few_matching`` and ``commit`` called one by one, bit for bit, with the same fallback."""

import numpy as np
import pytest

from refpts_env.fusion import association
from refpts_env.kernels import association_kernels, candidate_kernels

LIMITS = association._TINY_MAX, association._STARS_MAX, association._DENSE_MAX


def _case(rng: np.random.Generator, trial: int) -> dict:
    """Join_pairs' output for one sender against running clusters: random, on a grid (ties), crowded, NaN."""
    m, n_c = int(rng.integers(1, 25)), int(rng.integers(1, 20))
    spread = [10.0, 2.0, 10.0][trial % 3]
    px, py = rng.uniform(-spread, spread, m + 5), rng.uniform(-spread, spread, m + 5)
    if trial % 3 == 2:
        px, py = np.round(px), np.round(py)  # exact ties of distances
    rows = np.sort(rng.choice(m + 5, m, replace=False))
    sums = np.zeros((6, n_c + m))
    cnt = rng.integers(1, 4, n_c).astype(float)
    sums[2, :n_c] = cnt
    sums[0, :n_c] = rng.uniform(-spread, spread, n_c) * cnt
    sums[1, :n_c] = rng.uniform(-spread, spread, n_c) * cnt
    sums[5, :n_c] = np.minimum(rng.integers(0, 4, n_c), cnt)
    sums[3, :n_c] = rng.uniform(0.5, 5.0, n_c) * sums[5, :n_c]
    sums[4, :n_c] = rng.uniform(0.5, 2.0, n_c) * sums[5, :n_c]
    size = rng.uniform(0.5, 5.0, (m + 5, 3))
    s_size = rng.random(m + 5) < [1.0, 0.5, 0.0][trial % 3]
    tau = [2.0, 1.5, 4.0][trial % 3]
    cap = max(m * n_c, 1)
    ij, dd, ratio = np.empty((2, cap), np.int64), np.empty(cap), np.empty(2 * cap)
    all_sized = bool(s_size[rows].all())
    p, sized = candidate_kernels().join_pairs(rows, px, py, sums, n_c, tau, tau * tau, s_size, all_sized, ij, dd, ratio)
    if trial % 7 == 3 and p:
        dd[int(rng.integers(0, p))] = np.nan  # (NaN costs: few_matching's own rules)
    lb = np.log(ratio[: 2 * p]) if sized else np.zeros(0)
    la0, la1 = np.log(size[:, 0]), np.log(size[:, 1])
    return dict(rows=rows, ij=ij, dd=dd, p=p, sized=sized, lb=lb, la=(la0, la1), s_size=s_size, all_sized=all_sized,
                sums=sums, n_c=n_c, px=px, py=py, size=size, cap=cap, lo=int(rng.integers(0, 3)))  # fmt: skip


def _steps(c: dict, gate: tuple[float, float], update: bool) -> tuple:
    """The three kernels one by one, as ``_cluster_compiled`` called them; None where few_matching declines."""
    ck, ak = candidate_kernels(), association_kernels()
    rows, ij, dd, p, cap = c["rows"], c["ij"], c["dd"], c["p"], c["cap"]
    i, j, cost = _gated(c, gate) if c["sized"] else (ij[0, :p], ij[1, :p], dd[:p])
    r = cc = np.zeros(0, np.int64)
    if i.size:
        n_r = rows.size
        m_r, m_c, m_h = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap, np.int64)
        match = np.empty(n_r + 3, np.int64)
        km = ak.few_matching(i, j, cost, n_r, c["n_c"], True, *LIMITS, match[:n_r], m_h, m_r, m_c)
        if km < 0:
            return None, i.size
        r, cc = m_r[:km], m_c[:km]
    labels, sums = np.full(rows.size + c["lo"], -7, np.int64), c["sums"].copy()
    n_c = ck.commit(r, cc, rows, c["lo"], c["n_c"], labels, sums, c["px"], c["py"], c["size"], c["s_size"], update)
    return (n_c, labels, sums), i.size


def test_join_commit_equals_steps() -> None:
    ak = association_kernels()
    if ak is None or candidate_kernels() is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(61)
    seen = {"settled": 0, "declined": 0, "empty": 0, "sized": 0}
    for trial in range(400):
        c = _case(rng, trial)
        gate = ([0.5, 1.0, 3.0][trial % 3], float(np.log(2.0)))
        update = trial % 5 != 0
        ref, k_ref = _steps(c, gate, update)
        labels, sums = np.full(c["rows"].size + c["lo"], -7, np.int64), c["sums"].copy()
        work, out_d = np.empty((5, c["cap"]), np.int64), np.empty(c["cap"])
        match = np.empty(c["rows"].size + 3, np.int64)
        n_c, k = ak.join_commit(c["rows"], c["ij"], c["dd"], c["p"], c["sized"], c["lb"], *c["la"], gate, c["s_size"],
                                c["all_sized"], work, out_d, match, LIMITS, c["lo"], c["n_c"], labels, sums, c["px"],
                                c["py"], c["size"], update)  # fmt: skip
        seen["sized"] += bool(c["sized"])
        if ref is None:  # declined: the caller's pairs are the gated ones
            assert n_c == -1 and k == k_ref
            if c["sized"]:
                ref_i = _gated(c, gate)
                np.testing.assert_array_equal(work[0, :k], ref_i[0])
                np.testing.assert_array_equal(work[1, :k], ref_i[1])
                assert out_d[:k].tobytes() == ref_i[2].tobytes()
            seen["declined"] += 1
            continue
        assert n_c == ref[0] and k == k_ref
        np.testing.assert_array_equal(labels, ref[1])
        assert sums.tobytes() == ref[2].tobytes()
        seen["settled" if k else "empty"] += 1
    assert seen["settled"] > 100 and seen["declined"] > 5 and seen["empty"] > 10 and seen["sized"] > 100, seen


def _gated(c: dict, gate: tuple[float, float]) -> tuple:
    """size_gate's pairs of join_pairs' output."""
    cap, p = c["cap"], c["p"]
    oi, oj, od = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
    k = candidate_kernels().size_gate(
        c["rows"], c["ij"], c["dd"], p, c["lb"], *c["la"], *gate, c["s_size"], c["sums"][5], c["all_sized"], oi, oj, od
    )
    return oi[:k], oj[:k], od[:k]
