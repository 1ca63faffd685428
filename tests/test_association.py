"""Gated assignment and radius pair search (fusion.association, fusion.neighbors) against scipy, on every path.

``assign`` (Hungarian) must give what a dense ``scipy.optimize.linear_sum_assignment`` gives with
prohibitive gated-out entries (the most pairs, then the least total cost): the same assignment when
the optimum is unique (continuous random costs), the same cardinality and total cost under ties.
``radius_pairs*`` must give the pair sets of ``scipy.spatial.cKDTree.query_ball_point`` under the
strict ``d < radius`` gate. Each test also checks, with a spy on the module's internals, that the
path it is meant for actually ran, so a retuned threshold cannot leave a path silently untested.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

import refpts_env.fusion.association as A  # noqa: N812 (the modules under test, spied on)
import refpts_env.fusion.neighbors as N  # noqa: N812
from refpts_env.fusion import assign, radius_pairs
from refpts_env.fusion.neighbors import radius_pairs_diff, radius_pairs_xy

BIG = 1e9  # a gated-out cell in the dense oracle: dearer than any sum of real costs here


# ---------------------------------------------------------------- helpers
@pytest.fixture
def spy(monkeypatch: pytest.MonkeyPatch) -> Callable[[str], Counter]:
    """``spy(name)`` wraps ``<name>`` of association or neighbors; counts ``calls`` and ``some`` (non-None results)."""

    def install(name: str) -> Counter:
        seen: Counter = Counter()
        module = A if hasattr(A, name) else N
        fn = getattr(module, name)

        def wrapped(*args, **kwargs):
            out = fn(*args, **kwargs)
            seen["calls"] += 1
            seen["some"] += out is not None
            return out

        monkeypatch.setattr(module, name, wrapped)
        return seen

    return install


def oracle(rows, cols, cost, n_rows, n_cols) -> tuple[np.ndarray, np.ndarray]:
    """The optimum by scipy's dense solver: most pairs first, then least cost (distinct pairs)."""
    ur, ri = np.unique(rows, return_inverse=True)  # only the rows and columns that have pairs
    uc, ci = np.unique(cols, return_inverse=True)
    mat = np.full((max(ur.size, 1), max(uc.size, 1)), BIG)
    mat[ri, ci] = cost
    r, c = linear_sum_assignment(mat)
    real = mat[r, c] < BIG
    return ur[r[real]], uc[c[real]]


def check_optimal(rows, cols, cost, n_rows, n_cols, *, unique: bool, **kw) -> tuple[np.ndarray, np.ndarray]:
    """Run ``assign`` (Hungarian) and compare it with the oracle; returns its result."""
    r, c = assign(rows, cols, cost, n_rows, n_cols, "hungarian", **kw)
    lookup = dict(zip(zip(rows.tolist(), cols.tolist(), strict=True), cost.tolist(), strict=True))
    assert all((a, b) in lookup for a, b in zip(r.tolist(), c.tolist(), strict=True)), "a pair that was not offered"
    assert len(set(r.tolist())) == r.size and len(set(c.tolist())) == c.size, "not one-to-one"
    assert np.all(np.diff(r) > 0), "not sorted by row"
    orr, occ = oracle(rows, cols, cost, n_rows, n_cols)
    assert r.size == orr.size, "not a maximum-cardinality matching"
    total = sum(lookup[p] for p in zip(r.tolist(), c.tolist(), strict=True))
    best = sum(lookup[p] for p in zip(orr.tolist(), occ.tolist(), strict=True))
    assert total == pytest.approx(best, rel=1e-12, abs=1e-9)
    if unique:
        o = np.argsort(orr)
        np.testing.assert_array_equal(r, orr[o])
        np.testing.assert_array_equal(c, occ[o])
    return r, c


def blocks(rng, sizes, p_edge=1.0, shuffle=True) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Disjoint components: one random bipartite block per ``(rows, cols)`` of ``sizes``; labels shuffled."""
    rs, cs = [], []
    r0 = c0 = 0
    for nr, nc in sizes:
        m = rng.random((nr, nc)) < p_edge
        m[rng.integers(0, nr), rng.integers(0, nc)] = True
        rr, cc = np.nonzero(m)
        rs.append(rr + r0)
        cs.append(cc + c0)
        r0 += nr
        c0 += nc
    rows, cols = np.concatenate(rs), np.concatenate(cs)
    if shuffle:
        rows = rng.permutation(r0)[rows]
        cols = rng.permutation(c0)[cols]
        o = rng.permutation(rows.size)
        rows, cols = rows[o], cols[o]
    return rows, cols, r0, c0


def sequential_greedy(rows, cols, cost) -> set[tuple[int, int]]:
    used_r, used_c, out = set(), set(), set()
    for k in np.lexsort((cols, rows, cost)):
        if rows[k] not in used_r and cols[k] not in used_c:
            used_r.add(int(rows[k]))
            used_c.add(int(cols[k]))
            out.add((int(rows[k]), int(cols[k])))
    return out


# ---------------------------------------------------------------- assign: degenerate inputs
def test_empty_and_one_sided_inputs():
    e = np.zeros(0, np.int64)
    for method in ("hungarian", "greedy"):
        for n_rows, n_cols in ((0, 0), (5, 0), (0, 7), (4, 4)):
            r, c = assign(e, e, np.zeros(0), n_rows, n_cols, method)  # type: ignore[arg-type]
            assert r.size == c.size == 0 and r.dtype == c.dtype == np.int64
    with pytest.raises(ValueError, match="finite"):
        assign(np.array([0]), np.array([0]), np.array([np.nan]), 1, 1)
    with pytest.raises(ValueError, match="out of range"):
        assign(np.array([0]), np.array([3]), np.array([1.0]), 1, 3)
    with pytest.raises(ValueError, match="equal-length"):
        assign(np.array([0, 1]), np.array([0]), np.array([1.0]), 2, 2)
    with pytest.raises(ValueError, match="hungarian"):
        assign(np.array([0]), np.array([0]), np.array([1.0]), 1, 1, "auction")  # type: ignore[arg-type]


def test_lone_pairs_only_skip_every_solver(spy):
    rng = np.random.default_rng(1)
    rows = rng.permutation(500)[:300]
    cols = rng.permutation(400)[:300]
    solver = spy("_solve_hard")
    r, _ = check_optimal(rows, cols, rng.random(300), 500, 400, unique=True)
    assert r.size == 300 and solver["calls"] == 0


# ---------------------------------------------------------------- assign: stars and ties
def test_stars_take_the_cheapest_edge_ties_by_order_or_index(spy):
    # Row star: row 3 near columns 5, 1, 8 (costs 0.7, 0.2, 0.2); column star: column 0 near rows 9, 2 (0.4, 0.4).
    rows = np.array([3, 3, 3, 9, 2])
    cols = np.array([5, 8, 1, 0, 0])
    cost = np.array([0.7, 0.2, 0.2, 0.4, 0.4])
    solver = spy("_solve_hard")
    r, c = assign(rows, cols, cost, 10, 10)  # ties="order": the earlier pair in the input
    assert list(zip(r.tolist(), c.tolist(), strict=True)) == [(3, 8), (9, 0)]
    r, c = assign(rows, cols, cost, 10, 10, ties="index")  # the smaller (row, col)
    assert list(zip(r.tolist(), c.tolist(), strict=True)) == [(2, 0), (3, 1)]
    assert solver["calls"] == 0  # stars never reach a solver


def test_many_stars_and_lone_pairs_match_scipy(spy):
    rng = np.random.default_rng(2)
    sizes = [(1, int(k)) for k in rng.integers(1, 5, 150)] + [(int(k), 1) for k in rng.integers(2, 5, 150)]
    rows, cols, nr, nc = blocks(rng, sizes)
    solver = spy("_solve_hard")
    check_optimal(rows, cols, rng.random(rows.size), nr, nc, unique=True)
    assert solver["calls"] == 0


@pytest.mark.parametrize("seed", range(6))
def test_ties_index_does_not_depend_on_pair_order(seed):
    rng = np.random.default_rng(seed)
    sizes = [tuple(int(x) for x in rng.integers(1, 4, 2)) for _ in range(120)] + [(6, 5), (9, 9)]
    rows, cols, nr, nc = blocks(rng, sizes, p_edge=0.7)
    cost = rng.integers(0, 4, rows.size) * 0.5  # many exact ties (sums exact in binary)
    ref = check_optimal(rows, cols, cost, nr, nc, unique=False, check=False, ties="index")
    for _ in range(3):
        o = rng.permutation(rows.size)
        r, c = assign(rows[o], cols[o], cost[o], nr, nc, check=False, ties="index")
        np.testing.assert_array_equal(r, ref[0])
        np.testing.assert_array_equal(c, ref[1])
    s = np.lexsort((cols, rows))  # sorted by (row, col): both tie rules agree
    r1, c1 = assign(rows[s], cols[s], cost[s], nr, nc, ties="order")
    r2, c2 = assign(rows[s], cols[s], cost[s], nr, nc, ties="index")
    np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(c1, c2)


# ---------------------------------------------------------------- assign: the solvers
def test_small_hard_components_use_the_dense_solver(spy):
    rng = np.random.default_rng(3)
    dense = spy("linear_sum_assignment")
    sparse = spy("_lapjvsp")
    for _ in range(30):
        sizes = [tuple(int(x) for x in rng.integers(1, 5, 2)) for _ in range(int(rng.integers(1, 12)))]
        rows, cols, nr, nc = blocks(rng, sizes, p_edge=float(rng.uniform(0.3, 1.0)))
        check_optimal(rows, cols, rng.random(rows.size), nr, nc, unique=True)
    assert dense["calls"] > 10 and sparse["calls"] == 0


@pytest.mark.parametrize("compiled", [False, True])
def test_a_few_2x2_blocks_are_read_off_without_a_solver(spy, monkeypatch, compiled):
    """Up to _TINY_MAX hard pairs, all in 2x2 blocks or paths: decided in plain Python (or, with numba, in the
    compiled pass, the Python blocks then deciding nothing more); else the solver decides."""
    from refpts_env.kernels import association_kernels

    if compiled and association_kernels() is None:
        pytest.skip("numba not installed: only the numpy path runs")
    if not compiled:
        monkeypatch.setattr(A, "association_kernels", lambda: None)
    rng = np.random.default_rng(15)
    tiny, dense = spy("_tiny_blocks"), spy("linear_sum_assignment")
    for n_blocks in range(1, 8):
        rows, cols, nr, nc = blocks(rng, [(2, 2)] * n_blocks + [(1, 3), (1, 1)], p_edge=0.75)
        check_optimal(rows, cols, rng.random(rows.size), nr, nc, unique=True)
    if compiled:  # the same problems reach the solver as without the compiled pass (seed 15: 3)
        assert dense["calls"] == 3
    else:
        assert tiny["calls"] == tiny["some"] > 0 and dense["calls"] == 3 < tiny["calls"]
    # A tie (1 + 3 = 2 + 2), a 3x3 block, too many pairs: the solver decides.
    tied = (np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1]), np.array([1.0, 2.0, 2.0, 3.0]))
    three = blocks(rng, [(3, 3)], p_edge=1.0)[:2]
    many = blocks(rng, [(2, 2)] * 12, p_edge=1.0)[:2]
    for rows, cols, cost in (tied, (*three, rng.random(9)), (*many, rng.random(48))):
        before = (tiny["some"], dense["calls"])
        check_optimal(rows, cols, cost, int(rows.max()) + 1, int(cols.max()) + 1, unique=cost is not tied[2])
        assert tiny["some"] == before[0] and dense["calls"] == before[1] + 1


def test_hundreds_of_2x2_blocks_are_read_off_before_the_sparse_solver(spy):
    """Full 2x2 blocks (clear and near-tied), 2x2 paths, 3x3 and larger blocks: k x u beyond the dense limit."""
    rng = np.random.default_rng(4)
    full = [(2, 2)] * 200
    sizes = full + [(3, 3)] * 60 + [(2, 3), (3, 2)] * 30 + [(6, 6)] * 5
    rows, cols, nr, nc = blocks(rng, sizes, p_edge=1.0, shuffle=False)
    cost = rng.random(rows.size)
    # Some full blocks whose two matchings tie exactly (1 + 3 = 2 + 2): the solver decides those.
    tied = (np.arange(0, 40, 4)[:, None] * 4 + np.arange(4)).ravel()
    cost[tied] = np.tile([1.0, 2.0, 2.0, 3.0], tied.size // 4)
    # Paths r - c - r' - c' (three pairs): drop one corner of some full blocks.
    drop = np.zeros(rows.size, bool)
    drop[np.arange(80, 120) * 4 + 3] = True
    rows, cols, cost = rows[~drop], cols[~drop], cost[~drop]
    o = rng.permutation(rows.size)
    rows, cols, cost = rows[o], cols[o], cost[o]
    two = spy("_two_by_two")
    sparse = spy("_lapjvsp")
    assert rows.size > 1000
    check_optimal(rows, cols, cost, nr, nc, unique=False, check=False, ties="index")
    check_optimal(rows, cols, cost + rng.random(rows.size) * 1e-3, nr, nc, unique=True)
    assert two["some"] == 2 and sparse["calls"] == 2


def test_only_2x2_blocks_need_no_solver(spy):
    rng = np.random.default_rng(5)
    rows, cols, nr, nc = blocks(rng, [(2, 2)] * 200, p_edge=0.8)
    two = spy("_two_by_two")
    sparse = spy("_lapjvsp")
    dense = spy("linear_sum_assignment")
    check_optimal(rows, cols, rng.random(rows.size), nr, nc, unique=True)
    assert two["some"] == 1 and sparse["calls"] == 0 and dense["calls"] == 0


def test_cycles_of_degree_two_are_not_mistaken_for_2x2_blocks(spy):
    """Rows and columns of degree 2 in 6- and 8-cycles: the 2x2 reader must leave them to the solver."""
    rng = np.random.default_rng(13)
    rows, cols = [], []
    base = 0
    for n in rng.integers(3, 5, 150):  # a cycle r0 c0 r1 c1 ... r(n-1) c(n-1) r0
        r = base + np.arange(n)
        rows += [r, r]
        cols += [r, base + (np.arange(n) + 1) % n]
        base += n
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    perm_r, perm_c = rng.permutation(base), rng.permutation(base)
    two, sparse = spy("_two_by_two"), spy("_lapjvsp")
    check_optimal(perm_r[rows], perm_c[cols], rng.random(rows.size), base, base, unique=True)
    assert two["calls"] == 1 and two["some"] == 0 and sparse["calls"] == 1


def test_a_few_hard_pairs_among_many_points(spy):
    """Index compression by sorting when the hard pairs are few for the index range."""
    rng = np.random.default_rng(14)
    rows, cols, nr, nc = blocks(rng, [(3, 3), (2, 4), (4, 2)], p_edge=0.8)
    big_r, big_c = rng.permutation(20_000)[:nr], rng.permutation(30_000)[:nc]
    dense = spy("linear_sum_assignment")
    check_optimal(big_r[rows], big_c[cols], rng.random(rows.size), 20_000, 30_000, unique=True)
    assert dense["calls"] == 1


def test_large_blocks_without_2x2_go_to_the_sparse_solver(spy):
    rng = np.random.default_rng(6)
    sizes = [(int(a), int(b)) for a, b in rng.integers(3, 9, (60, 2))]
    rows, cols, nr, nc = blocks(rng, sizes, p_edge=0.9)
    two = spy("_two_by_two")
    sparse = spy("_lapjvsp")
    check_optimal(rows, cols, rng.random(rows.size), nr, nc, unique=True)
    assert two["some"] == 0 and sparse["calls"] == 1


def test_dense_blocks_match_scipy():
    rng = np.random.default_rng(7)
    for n_rows, n_cols, p in ((40, 40, 1.0), (60, 25, 0.6), (25, 80, 0.3), (150, 150, 0.05), (300, 280, 0.02)):
        m = rng.random((n_rows, n_cols)) < p
        rows, cols = np.nonzero(m)
        check_optimal(rows, cols, rng.random(rows.size) * 3, n_rows, n_cols, unique=True)
        check_optimal(rows, cols, np.round(rng.random(rows.size) * 3), n_rows, n_cols, unique=False)


def test_repeated_pairs_still_give_a_maximum_matching(spy):
    rng = np.random.default_rng(8)
    for sizes in ([(3, 3)] * 5, [(3, 4)] * 120 + [(2, 2)] * 100):
        rows, cols, nr, nc = blocks(rng, sizes, p_edge=0.8)
        rep = rng.integers(0, rows.size, 20)
        r_all, c_all = np.concatenate([rows, rows[rep]]), np.concatenate([cols, cols[rep]])
        cost = rng.random(r_all.size)
        single, coo = spy("_single"), spy("coo_matrix")
        r, c = assign(r_all, c_all, cost, nr, nc)
        offered = set(zip(r_all.tolist(), c_all.tolist(), strict=True))
        assert set(zip(r.tolist(), c.tolist(), strict=True)) <= offered
        assert len(set(c.tolist())) == c.size
        assert r.size == oracle(rows, cols, np.ones(rows.size), nr, nc)[0].size
        assert single["calls"] > 0
    assert coo["calls"] == 1  # the large case: the sparse solver, with scipy summing repeated pairs
    # A 2x2 block with a repeated pair among few pairs: never read off as a block, the solver decides.
    tiny, dense = spy("_tiny_blocks"), spy("linear_sum_assignment")
    r, c = assign(np.array([0, 0, 1, 1, 0]), np.array([0, 1, 0, 1, 0]), np.array([0.1, 0.5, 0.6, 0.2, 0.3]), 2, 2)
    assert r.tolist() == [0, 1] and sorted(c.tolist()) == [0, 1] and tiny["calls"] == 0 and dense["calls"] == 1


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 7), st.integers(0, 7), st.integers(0, 3)), max_size=40, unique_by=lambda t: t[:2])
)
def test_hypothesis_small_problems_match_scipy(pairs):
    rows = np.array([p[0] for p in pairs], np.int64)
    cols = np.array([p[1] for p in pairs], np.int64)
    cost = np.array([p[2] for p in pairs], float) * 0.25
    check_optimal(rows, cols, cost, 8, 8, unique=False)
    gr, gc = assign(rows, cols, cost, 8, 8, "greedy")
    assert set(zip(gr.tolist(), gc.tolist(), strict=True)) == sequential_greedy(rows, cols, cost)


# ---------------------------------------------------------------- greedy
def test_greedy_equals_the_sequential_loop(spy):
    rng = np.random.default_rng(9)
    rounds = spy("_greedy")
    for n_rows, n_cols, p in ((12, 10, 0.3), (200, 150, 0.05), (60, 60, 0.5)):
        m = rng.random((n_rows, n_cols)) < p
        rows, cols = np.nonzero(m)
        cost = np.round(rng.random(rows.size) * 4, 1)  # ties
        gr, gc = assign(rows, cols, cost, n_rows, n_cols, "greedy")
        assert set(zip(gr.tolist(), gc.tolist(), strict=True)) == sequential_greedy(rows, cols, cost)
        assert np.all(np.diff(gr) > 0)
        hr, _ = assign(rows, cols, cost, n_rows, n_cols, "hungarian")
        assert hr.size >= gr.size  # maximum cardinality first
    assert rounds["calls"] == 3


# ---------------------------------------------------------------- radius pairs
def keys(i: np.ndarray, j: np.ndarray, nb: int) -> np.ndarray:
    return np.sort(i.astype(np.int64) * nb + j)


def tree_pairs(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """Sorted keys ``i * len(b) + j`` of the pairs cKDTree.query_ball_point finds, under the strict gate.

    The tree's radius is widened a little, then the documented test decides: squared distance at
    most ``radius**2`` and distance ``sqrt(dx * dx + dy * dy)`` below ``radius``.
    """
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.int64)
    hits = cKDTree(b).query_ball_point(a, radius * (1 + 1e-9) + 1e-12)
    i = np.repeat(np.arange(len(a)), [len(h) for h in hits])
    j = np.array([x for h in hits for x in h], np.int64)
    dx, dy = a[i, 0] - b[j, 0], a[i, 1] - b[j, 1]
    d2 = dx * dx + dy * dy
    ok = (d2 <= radius * radius) & (np.sqrt(d2) < radius)
    return keys(i[ok], j[ok], len(b))


def check_pairs(a: np.ndarray, b: np.ndarray, radius: float, expect: np.ndarray | None = None) -> None:
    """All three entry points against the oracle's pair keys; distances and differences exact."""
    nb = len(b)
    expect = tree_pairs(a, b, radius) if expect is None else np.sort(np.asarray(expect, np.int64))
    i, j, d = radius_pairs(a, b, radius)
    np.testing.assert_array_equal(i * nb + j, expect)  # also: sorted by (i, j), no repeats
    dx, dy = a[i, 0] - b[j, 0], a[i, 1] - b[j, 1]
    np.testing.assert_array_equal(d, np.sqrt(dx * dx + dy * dy))
    assert np.all(d < radius)
    i2, j2, _ = radius_pairs_xy(a[:, 0], a[:, 1], b[:, 0], b[:, 1], radius, sort=False)
    np.testing.assert_array_equal(keys(i2, j2, nb), expect)
    i3, j3, d3, u, v = radius_pairs_diff(a[:, 0], a[:, 1], b[:, 0], b[:, 1], radius)
    np.testing.assert_array_equal(keys(i3, j3, nb), expect)
    # (u, v): the coordinate differences up to sign and order (a sweep along y swaps them).
    got = np.sort(np.abs(np.column_stack([u, v])), axis=1)
    want = np.sort(np.abs(np.column_stack([a[i3, 0] - b[j3, 0], a[i3, 1] - b[j3, 1]])), axis=1)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(d3, np.sqrt(u * u + v * v))
    np.testing.assert_array_equal(np.hypot(u, v), np.hypot(a[i3, 0] - b[j3, 0], a[i3, 1] - b[j3, 1]))


def pair_keys(pairs: set[tuple[int, int]], nb: int) -> np.ndarray:
    return np.array(sorted(i * nb + j for i, j in pairs), np.int64)


def test_pairs_empty_and_one_sided():
    z = np.zeros((0, 2))
    for a, b in ((z, z), (z, np.ones((5, 2))), (np.ones((5, 2)), z)):
        i, j, d = radius_pairs(a, b, 2.0)
        assert i.size == j.size == d.size == 0
        i, j, d, u, v = radius_pairs_diff(a[:, 0], a[:, 1], b[:, 0], b[:, 1], 2.0)
        assert i.size == u.size == v.size == 0


def test_gate_is_strict_at_exact_distances(spy):
    a = np.array([[0.0, 0.0], [10.0, 10.0]])
    b = np.array([[2.0, 0.0], [0.0, -2.0], [1.2, 1.5], [13.0, 14.0], [10.0, 12.0]])  # 2, 2, <2, 5, 2
    brute = spy("_brute_pairs")
    check_pairs(a, b, 2.0, expect=pair_keys({(0, 2)}, 5))
    check_pairs(a, b, 5.0, expect=pair_keys({(0, 0), (0, 1), (0, 2), (1, 4)}, 5))  # (1, 3) is exactly 5 away
    assert brute["calls"] == 6
    # The same exact distances on a lattice big enough for the indexed paths.
    g = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0)), -1).reshape(-1, 2)
    sweep, grid = spy("_sweep_pairs"), spy("_grid_pairs")
    expect = {(k, k + 1) for k in range(len(g) - 1) if (k + 1) % 40} | {(k, k - 1) for k in range(1, len(g)) if k % 40}
    expect |= {(k, k + 40) for k in range(len(g) - 40)} | {(k, k - 40) for k in range(40, len(g))}
    expect |= {(k, k) for k in range(len(g))}
    check_pairs(g, g, 1.0 + 1e-12, expect=pair_keys(expect, len(g)))
    check_pairs(g, g, 1.0, expect=pair_keys({(k, k) for k in range(len(g))}, len(g)))
    assert sweep["calls"] + grid["calls"] > 0


@pytest.mark.parametrize("seed", range(3))
def test_brute_force_path(spy, seed):
    rng = np.random.default_rng(seed)
    brute = spy("_brute_pairs")
    for na, nb in ((1, 1), (50, 100), (90, 90), (3, 2000)):
        a, b = rng.uniform(0, 30, (na, 2)), rng.uniform(0, 30, (nb, 2))
        check_pairs(a, b, 2.0)
        check_pairs(np.round(a), np.round(b), 2.0)  # exact ties at the radius
    assert brute["calls"] == 24


def test_sweep_path_along_x_and_y(spy):
    rng = np.random.default_rng(10)
    sweep = spy("_sweep_pairs")
    for axis in (0, 1):
        for na, nb in ((400, 400), (3600, 900), (900, 3600)):
            a, b = rng.uniform(0, 8, (na, 2)), rng.uniform(0, 8, (nb, 2))
            a[:, axis] *= 1000.0  # a long road
            b[:, axis] *= 1000.0
            check_pairs(a, b, 2.0)
    assert sweep["some"] == 18  # 3 entry points x 6 problems


def test_grid_path_at_fusion_sizes(spy):
    rng = np.random.default_rng(11)
    grid = spy("_grid_pairs")
    for na, nb in ((3600, 900), (900, 900), (900, 3600)):
        side = 10.0 * np.sqrt(max(na, nb))
        a, b = rng.uniform(-side / 2, side / 2, (na, 2)), rng.uniform(-side / 2, side / 2, (nb, 2))
        check_pairs(a, b, 2.0)
        check_pairs(a, b, 7.5)
    assert grid["some"] == 18


def test_kdtree_fallbacks(spy):
    rng = np.random.default_rng(12)
    kd = spy("_kdtree_pairs")
    grid = spy("_grid_pairs")
    # A dense clump in a wide field: the grid would hold too many candidates.
    clump = np.concatenate([rng.normal(0, 0.5, (600, 2)), rng.uniform(-2000, 2000, (600, 2))])
    check_pairs(clump, clump[::-1].copy(), 2.0)
    assert grid["calls"] == 3 and grid["some"] == 0
    # Coordinates too large for the grid's rounding margin.
    far = rng.uniform(0, 100, (200, 2)) + 1e9
    check_pairs(far, far + rng.normal(0, 1, far.shape), 3.0)
    n_tree = kd["calls"]
    assert n_tree == 6
    # Non-finite coordinates: such points never pair, the others as usual.
    a, b = rng.uniform(0, 60, (300, 2)), rng.uniform(0, 60, (300, 2))
    a[::7, 0] = np.nan
    b[::11, 1] = np.inf
    fin_a, fin_b = np.isfinite(a).all(1), np.isfinite(b).all(1)
    ia, ib = fin_a.nonzero()[0], fin_b.nonzero()[0]
    sub = tree_pairs(a[fin_a], b[fin_b], 2.0)
    check_pairs(a, b, 2.0, expect=ia[sub // ib.size] * len(b) + ib[sub % ib.size])
    assert kd["calls"] == n_tree + 3
    # Only non-finite points on one side: no pairs at all.
    nan = np.full((200, 2), np.nan)
    check_pairs(nan, b, 2.0, expect=np.zeros(0, np.int64))
    check_pairs(a, nan, 2.0, expect=np.zeros(0, np.int64))
    # Points that are not 2-D pairs by their full Euclidean distance, through the tree.
    p3, q3 = rng.uniform(0, 10, (40, 3)), rng.uniform(0, 10, (30, 3))
    i, j, d = radius_pairs(p3, q3, 2.0)
    want = cKDTree(q3).query_ball_point(p3, 2.0)
    assert set(zip(i.tolist(), j.tolist(), strict=True)) == {(a_, b_) for a_, hs in enumerate(want) for b_ in hs}
    np.testing.assert_allclose(d, np.linalg.norm(p3[i] - q3[j], axis=1), rtol=1e-15)
    # A radius that is not positive and finite.
    small = rng.uniform(0, 5, (20, 2))
    check_pairs(small, small, np.inf, expect=np.arange(400))
    assert radius_pairs(small, small, 0.0)[0].size == 0


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.integers(0, 1000),
    st.integers(0, 1000),
    st.sampled_from([0.5, 1.0, 2.0, 7.5]),
    st.sampled_from([20.0, 100.0, 400.0, 3000.0]),
    st.booleans(),
)
def test_hypothesis_pairs_match_the_kdtree(seed, na, nb, radius, side, lattice):
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(0, side, (na, 2)), rng.uniform(0, side, (nb, 2))
    if lattice:  # coordinates on a 0.5 m lattice: many distances exactly at the radius
        a, b = np.round(a * 2) / 2, np.round(b * 2) / 2
    check_pairs(a, b, radius)


def test_compiled_brute_pairs_equal_numpy(monkeypatch):
    """The compiled small radius query returns numpy's pairs, distances and differences, bit for bit and in
    its (row-major) order: exact ties at the radius, strided columns, NaN and infinite coordinates."""
    import refpts_env.fusion.neighbors as neighbors
    from refpts_env.kernels import neighbor_kernels

    kernels = neighbor_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(5)
    for trial in range(60):
        na, nb = int(rng.integers(1, 60)), int(rng.integers(1, 60))
        a, b = rng.uniform(0, 20, (na, 3)), rng.uniform(0, 20, (nb, 3))  # columns of (N, 3): strided views
        if trial % 3 == 0:
            a, b = np.round(a), np.round(b)  # distances exactly at the radius
        if trial % 5 == 0:
            a[rng.integers(0, na)] = rng.choice([np.nan, np.inf, -np.inf])
        radius = float(rng.choice([1.0, 2.0, 2.5, 5.0]))
        for diffs in (False, True):
            got = neighbors._brute_pairs(a[:, 0], a[:, 1], b[:, 0], b[:, 1], radius, diffs)
            monkeypatch.setattr(neighbors, "neighbor_kernels", lambda: None)
            with np.errstate(invalid="ignore", over="ignore"):
                ref = neighbors._brute_pairs(a[:, 0], a[:, 1], b[:, 0], b[:, 1], radius, diffs)
            monkeypatch.setattr(neighbors, "neighbor_kernels", lambda: kernels)
            for g, r in zip(got, ref, strict=True):
                if r is None:
                    assert g is None
                    continue
                assert g.dtype == r.dtype
                np.testing.assert_array_equal(g, r)
    # Not float64 (never on the fusion's paths): numpy's arithmetic, not the kernel's.
    ints = np.arange(6).reshape(3, 2)
    i, j, d, _, _ = neighbors._brute_pairs(ints[:, 0], ints[:, 1], ints[:, 0], ints[:, 1], 3.0, False)
    assert i.tolist() == [0, 0, 1, 1, 1, 2, 2] and j.tolist() == [0, 1, 0, 1, 2, 1, 2] and d.dtype == np.float64


def test_compiled_lone_pairs_equal_the_numpy_path(monkeypatch):
    """Problems whose pairs are all lone take the compiled shortcut and get the numpy path's matching (every
    pair, sorted by row); problems with one shared row or column take the numpy path whole."""
    from refpts_env.kernels import association_kernels

    kernels = association_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(8)
    shortcut = 0
    for trial in range(200):
        n_rows, n_cols = int(rng.integers(1, 40)), int(rng.integers(1, 40))
        p = int(rng.integers(1, min(n_rows, n_cols) + 1))
        rows = rng.permutation(n_rows)[:p]
        cols = rng.permutation(n_cols)[:p]
        if trial % 2:  # one more pair on a used row or column: not all lone
            rows = np.append(rows, rows[0] if trial % 4 == 1 else rng.integers(0, n_rows))
            cols = np.append(cols, rng.integers(0, n_cols) if trial % 4 == 1 else cols[0])
        cost = rng.random(rows.size)
        for method in ("hungarian", "greedy"):
            got = assign(rows, cols, cost, n_rows, n_cols, method, check=False, ties="index")
            monkeypatch.setattr(A, "association_kernels", lambda: None)
            ref = assign(rows, cols, cost, n_rows, n_cols, method, check=False, ties="index")
            monkeypatch.setattr(A, "association_kernels", lambda: kernels)
            for g, r in zip(got, ref, strict=True):
                assert g.dtype == r.dtype == np.int64
                np.testing.assert_array_equal(g, r)
        ok, _, _ = kernels.lone_matching(rows.astype(np.int64), cols.astype(np.int64), n_rows, n_cols)
        shortcut += ok
        assert ok == (trial % 2 == 0 or len(set(rows.tolist())) == len(set(cols.tolist())) == rows.size)
    assert 90 <= shortcut < 200
    # Out-of-range indices (an unchecked caller's mistake) never reach the shortcut's arrays.
    ok, _, _ = kernels.lone_matching(np.array([0, 5]), np.array([0, 1]), 2, 2)
    assert not ok


@pytest.mark.parametrize("ties", ["order", "index"])
def test_compiled_stars_equal_the_python_classification(monkeypatch, ties):
    """A few pairs that are not lone: the compiled star classification gives the plain-Python path's
    matching, with row and column stars, equal costs, 2 x 2 blocks and other hard parts, repeated pairs."""
    from refpts_env.kernels import association_kernels

    kernels = association_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(12 + (ties == "index"))
    kinds = Counter()
    for trial in range(400):
        n_rows, n_cols = int(rng.integers(2, 9)), int(rng.integers(2, 9))
        p = int(rng.integers(2, 12))
        rows, cols = rng.integers(0, n_rows, p), rng.integers(0, n_cols, p)
        unique = trial % 3 != 0
        if unique:  # distinct pairs (the fusion's callers); else repeats allowed (checked callers)
            keys_ = np.unique(rows * n_cols + cols)
            rng.shuffle(keys_)
            rows, cols = keys_ // n_cols, keys_ % n_cols
        cost = rng.choice([0.5, 1.0, 1.5, rng.uniform()], rows.size)  # many equal costs
        got = assign(rows, cols, cost, n_rows, n_cols, check=not unique, ties=ties)
        monkeypatch.setattr(A, "association_kernels", lambda: None)
        ref = assign(rows, cols, cost, n_rows, n_cols, check=not unique, ties=ties)
        monkeypatch.setattr(A, "association_kernels", lambda: kernels)
        for g, r in zip(got, ref, strict=True):
            assert g.dtype == r.dtype
            np.testing.assert_array_equal(g, r)
        deg_r, deg_c = np.bincount(rows, minlength=n_rows), np.bincount(cols, minlength=n_cols)
        rest = ~((deg_r[rows] == 1) & (deg_c[cols] == 1))
        if 0 < rest.sum() <= A._TINY_MAX:
            _, _, hard, dups = kernels.stars(
                rows[rest], cols[rest], cost[rest], deg_r[rows][rest], deg_c[cols][rest], n_rows, ties == "index"
            )
            kinds["hard" if hard.size else "stars"] += 1
            kinds["dups"] += dups
    assert kinds["stars"] > 30 and kinds["hard"] > 30 and kinds["dups"] > 5


@pytest.mark.parametrize("by_index", [False, True])
def test_compiled_few_matching_equals_the_numpy_path(monkeypatch, by_index):
    """The compiled front of _hungarian (lone pairs, stars, 2 x 2 blocks and paths; the hard rest's dense matrix
    for the dense solver) gives the numpy/Python path's matching bit for bit, and declines (-1) where that path
    needs more: repeated hard pairs, more than _STARS_MAX pairs not lone, NaN costs, out-of-range indices.
    Tied and near-tied blocks (the margin) and larger hard parts go to the dense solver; empty problems too."""
    from refpts_env.kernels import association_kernels

    kernels = association_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(31 + by_index)
    taken = Counter()
    for trial in range(1800):
        kind = trial % 8
        if kind == 0:  # blocks of 2 x 2 (full or path) among lone pairs and stars
            sizes = [(2, 2)] * int(rng.integers(1, 4)) + [(1, 3), (3, 1), (1, 1)]
            rows, cols, n_rows, n_cols = blocks(rng, sizes, p_edge=float(rng.uniform(0.6, 1.0)))
        elif kind == 1:  # one full block whose two matchings differ by about the margin or tie exactly
            rows, cols = np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])
            n_rows = n_cols = 2
        elif kind in (6, 7):  # more pairs not lone than the few path takes (up to beyond _STARS_MAX)
            sizes = [tuple(int(x) for x in rng.integers(1, 5, 2)) for _ in range(int(rng.integers(4, 30)))]
            rows, cols, n_rows, n_cols = blocks(rng, sizes, p_edge=float(rng.uniform(0.4, 1.0)))
            order = rng.permutation(rows.size)
            rows, cols = rows[order], cols[order]
        else:  # random small problems (larger hard parts, repeats when kind == 5)
            n_rows, n_cols = int(rng.integers(1, 9)), int(rng.integers(1, 9))
            p = int(rng.integers(0, 16))
            rows, cols = rng.integers(0, n_rows, p), rng.integers(0, n_cols, p)
            if kind != 5:
                keys_ = np.unique(rows * n_cols + cols)
                rng.shuffle(keys_)
                rows, cols = keys_ // n_cols, keys_ % n_cols
        rows, cols = rows.astype(np.int64), cols.astype(np.int64)
        cost = rng.choice([0.5, 1.0, 1.5, 2.0, rng.uniform()], rows.size) if trial % 4 else rng.random(rows.size)
        if kind == 1:
            cost = np.array([1.0, 2.0, 2.0, 1.0 + float(rng.choice([1.0, 1e-12, 1e-8, 5e-9, 3e-8]))])
        if trial % 97 == 0 and rows.size:
            cost[int(rng.integers(0, rows.size))] = np.nan
        if trial % 89 == 0 and rows.size:  # an unchecked caller's out-of-range index
            rows = rows.copy()
            rows[0] = n_rows
        try:
            monkeypatch.setattr(A, "association_kernels", lambda: None)
            ref = A._hungarian(rows, cols, cost, n_rows, n_cols, distinct=kind != 5, by_index=by_index)
        except (ValueError, IndexError):
            ref = None
        finally:
            monkeypatch.setattr(A, "association_kernels", lambda: kernels)
        p = rows.size
        out_r, out_c, hard = np.empty(p, np.int64), np.empty(p, np.int64), np.empty(p, np.int64)
        k = kernels.few_matching(
            rows, cols, cost, n_rows, n_cols, by_index, A._TINY_MAX, A._STARS_MAX, A._DENSE_MAX,
            np.empty(n_rows, np.int64), hard, out_r, out_c,
        )  # fmt: skip
        if ref is None:
            assert k == -1
            continue
        got = A._hungarian(rows, cols, cost, n_rows, n_cols, distinct=kind != 5, by_index=by_index)
        for g, r in zip(got, ref, strict=True):
            assert g.dtype == r.dtype == np.int64
            np.testing.assert_array_equal(g, r)
        if k >= 0:
            np.testing.assert_array_equal(out_r[:k], ref[0])
            np.testing.assert_array_equal(out_c[:k], ref[1])
        deg_r, deg_c = np.bincount(rows, minlength=n_rows), np.bincount(cols, minlength=n_cols)
        lone = (deg_r[rows] == 1) & (deg_c[cols] == 1)
        n_rest = int((~lone).sum())
        taken["lone" if lone.all() else "few" if k >= 0 else "dense" if k < -1 else "declined"] += 1
        taken["block"] += k >= 0 and kind == 1
        taken["many"] += k != -1 and n_rest > A._TINY_MAX
    assert taken["lone"] > 50 and taken["few"] > 300 and taken["dense"] > 300 and taken["declined"] > 30
    assert taken["block"] > 50 and taken["many"] > 100


def test_compiled_pair_check_equals_the_numpy_checks(monkeypatch):
    """assign's compiled input check (non-finite costs first, then indices out of range) raises what the numpy
    checks raise, with the same message, and passes what they pass, on random problems with NaN, +-inf,
    indices at -1 and exactly at n_rows / n_cols, empty sides, numpy-integer and huge sizes (numpy checks)."""
    from refpts_env.kernels import association_kernels

    kernels = association_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")

    def outcome(*args):
        try:
            r, c = assign(*args)
        except ValueError as err:
            return str(err)
        except OverflowError:  # a huge size past the checks (numpy's or numba's conversion, in the solver)
            return "overflow"
        return r.tolist(), c.tolist()

    rng = np.random.default_rng(77)
    seen = Counter()
    for trial in range(1500):
        n_rows, n_cols = int(rng.integers(0, 8)), int(rng.integers(0, 8))
        p = int(rng.integers(1, 12))
        rows = rng.integers(-1, n_rows + 2, p) if trial % 3 == 0 else rng.integers(0, max(n_rows, 1), p)
        cols = rng.integers(-1, n_cols + 2, p) if trial % 5 == 0 else rng.integers(0, max(n_cols, 1), p)
        cost = rng.random(p)
        if trial % 7 == 0:
            cost[int(rng.integers(0, p))] = rng.choice([np.nan, np.inf, -np.inf])
        if trial % 11 == 0:  # exactly at the bounds
            rows[0], cols[-1] = n_rows, n_cols
        sizes = (
            (np.int64(n_rows), n_cols) if trial % 13 == 0 else (n_rows, 2**63 + n_cols if trial % 17 == 0 else n_cols)
        )
        args = (rows, cols, cost, *sizes)
        monkeypatch.setattr(A, "association_kernels", lambda: None)
        ref = outcome(*args)
        monkeypatch.setattr(A, "association_kernels", lambda: kernels)
        assert outcome(*args) == ref
        code = 0 if not isinstance(ref, str) else 1 if "finite" in ref else 2 if "range" in ref else 3
        if type(sizes[0]) is int and sizes[1] < 2**62 and code < 3:
            assert kernels.pair_check(rows, cols, cost, *sizes) == code
        seen[code] += 1
    e = np.zeros(0, np.int64)
    assert kernels.pair_check(e, e, np.zeros(0), 0, 0) == 0
    assert seen[0] > 300 and seen[1] > 100 and seen[2] > 300 and seen[3] > 20
