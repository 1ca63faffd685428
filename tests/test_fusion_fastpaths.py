"""The sparse fast paths of the misbehaviour screen give exactly what the dense reference tests give.

:func:`~refpts_env.fusion.trust.hit_pairs` (rays against segments), :func:`~refpts_env.fusion.trust.near_any`
and the sparse ellipse gate of the trust evidence skip the pairs that floating-point bounds rule out and
test the rest with the dense functions' arithmetic; the group-wise sender bookkeeping replaces per-row
``np.isin`` and masks. Each is compared with its reference here, bit for bit, including near-degenerate
geometry (segments through the origin, radial segments, rays ending on a segment, integer grids). The
compiled clear-view kernel (numba, :mod:`refpts_env.fusion._trust_kernels`) is compared with the numpy
path the same way.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

import refpts_env.fusion.trust as trust
from refpts_env.comm.message import Fields
from refpts_env.fusion import FusionConfig, ReceivedRefPts, RefPtsFusion, VisibleRegion
from refpts_env.fusion.config import PlausibilityConfig
from refpts_env.fusion.prepare import Senders
from refpts_env.fusion.trust import EgoView, hit_pairs, near_any, near_matrix, ray_hits
from refpts_env.geometry import world_to_local_xy
from refpts_env.kernels import trust_kernels
from refpts_env.types import ObjectSet, Pose

PC = PlausibilityConfig()


def _geometry(rng: np.random.Generator, kind: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n_r, n_k = int(rng.integers(1, 60)), int(rng.integers(1, 80))
    t = rng.uniform(-35, 35, (n_r, 2))
    a = rng.uniform(-60, 60, (n_k, 2))
    b = a + rng.normal(0, 3, (n_k, 2))
    if kind == 1:  # through or next to the origin
        a = rng.normal(0, 1, (n_k, 2)) * rng.choice([1e-12, 1e-6, 1.0, 10.0], (n_k, 1))
        b = -a * rng.uniform(0.1, 3, (n_k, 1))
    elif kind == 2:  # radial, along the rays
        k = rng.integers(0, n_r, n_k)
        s = rng.uniform(0.2, 1.5, (n_k, 1))
        a, b = t[k] * s, t[k] * (s + rng.uniform(-0.5, 0.5, (n_k, 1)))
    elif kind == 3:  # starting (almost) on a ray
        k = rng.integers(0, n_r, n_k)
        a = t[k] * rng.uniform(0.5, 1.0, (n_k, 1)) + rng.normal(0, 1e-9, (n_k, 2))
        b = a + rng.normal(0, 2, (n_k, 2))
    elif kind == 4:  # integer grid: exact collinearity and rays ending on segments
        t = rng.integers(-10, 10, (n_r, 2)).astype(float)
        a = rng.integers(-12, 12, (n_k, 2)).astype(float)
        b = rng.integers(-12, 12, (n_k, 2)).astype(float)
    elif kind == 5:  # far and long
        a = rng.uniform(-1e4, 1e4, (n_k, 2))
        b = a + rng.normal(0, 1e3, (n_k, 2))
    return t, a, b


@pytest.mark.parametrize("kind", range(6))
def test_hit_pairs_are_the_dense_crossings(kind: int) -> None:
    rng = np.random.default_rng(kind)
    hits = 0
    for _ in range(150):
        t, a, b = _geometry(rng, kind)
        ref = ray_hits(t, a, b)
        r, k = hit_pairs(t, a, b)
        got = np.zeros_like(ref)
        got[r, k] = True
        np.testing.assert_array_equal(got, ref)
        hits += int(ref.sum())
    assert hits > 0 or kind in (1, 2)  # (through the origin or along the rays: never a crossing)
    # Non-finite bounds fall back to the dense test.
    t, a, b = _geometry(rng, 0)
    a[0] = [1e308, 1e308]
    with np.errstate(over="ignore", invalid="ignore"):
        r, k = hit_pairs(t, a, b)
        got = np.zeros((len(t), len(a)), bool)
        got[r, k] = True
        np.testing.assert_array_equal(got, ray_hits(t, a, b))


def _objs(rng: np.random.Generator, n: int, side: float) -> ObjectSet:
    return ObjectSet(
        pos=np.column_stack([rng.uniform(-side, side, (n, 2)), np.zeros(n)]),
        vel=rng.normal(0, 5, (n, 2)),
        size=np.tile([4.5, 1.9, 1.6], (n, 1)) * rng.uniform(0.5, 2.0, (n, 1)),
        yaw=rng.uniform(-np.pi, np.pi, n),
        score=rng.uniform(0.3, 1.0, n),
        cls=np.zeros(n, np.int16),
    )


def test_visible_and_seen_near_sparse_equal_dense(monkeypatch: pytest.MonkeyPatch) -> None:
    """Sparse equals dense (numpy paths), and the compiled kernel, where there is one, equals both."""
    kernels = trust_kernels()
    rng = np.random.default_rng(7)
    building = (np.array([[10.0, 5.0], [20.0, 5.0], [20.0, 15.0], [10.0, 15.0]]),)
    for trial in range(12):
        own = _objs(rng, int(rng.integers(0, 120)), 40.0)
        pose = Pose(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
        region = VisibleRegion(range_m=50.0, fov_deg=[360.0, 120.0][trial % 2])
        view = EgoView(region, own, pose, building if trial % 3 else (), PC)
        # Points on own detections (their own box does not hide them), next to them, anywhere.
        pts = np.concatenate([own.pos[:, :2] + rng.normal(0, 1.0, (len(own), 2)), rng.uniform(-35, 35, (80, 2))])
        monkeypatch.setattr(trust, "trust_kernels", lambda: None)
        monkeypatch.setattr(trust, "_DENSE_RAYS", 10**12)
        monkeypatch.setattr(trust, "_DENSE_PAIRS", 10**12)
        vis, seen, con = view.visible(pts), view.seen_near(pts), view(pts)
        monkeypatch.setattr(trust, "_DENSE_RAYS", 0)
        monkeypatch.setattr(trust, "_DENSE_PAIRS", 0)
        np.testing.assert_array_equal(view.visible(pts), vis)
        np.testing.assert_array_equal(view.seen_near(pts), seen)
        np.testing.assert_array_equal(view(pts), con)
        assert 0 < vis.sum() < len(pts) or len(own) == 0
        if kernels is not None:
            monkeypatch.setattr(trust, "trust_kernels", lambda: kernels)
            np.testing.assert_array_equal(view.visible(pts), vis)


@pytest.mark.skipif(trust_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("kind", range(6))
def test_clear_view_kernel_crossings_are_ray_hits(kind: int) -> None:
    """The kernel's crossing test on the degenerate geometries: with no side rays and no own edges it says
    exactly whether ``ray_hits`` has a crossing on each ray."""
    kernels = trust_kernels()
    assert kernels is not None
    rng = np.random.default_rng(40 + kind)
    hits = 0
    for _ in range(150):
        t, a, b = _geometry(rng, kind)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            ref = ray_hits(t, a, b).any(axis=1)
        out = np.empty(len(t), bool)
        rng_t = np.hypot(t[:, 0], t[:, 1])
        kernels.blocked(t, rng_t, 0.0, a, b, np.full(len(a), -1), np.zeros((0, 2)), 1.0, out)
        np.testing.assert_array_equal(out, ref)
        hits += int(ref.sum())
    assert hits > 0 or kind in (1, 2)


def test_near_any_and_ellipse_gate_sparse_equal_dense(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    monkeypatch.setattr(trust, "_DENSE_PAIRS", 0)
    for _ in range(20):
        xy = rng.uniform(-60, 60, (int(rng.integers(1, 200)), 2))
        own = rng.uniform(-60, 60, (int(rng.integers(0, 200)), 2))
        if len(own):
            own[: len(own) // 3] = xy[rng.integers(0, len(xy), len(own) // 3)] + rng.normal(0, 2.5, (len(own) // 3, 2))
        gate = float(rng.uniform(0.5, 5.0))
        ref = near_matrix(xy, own, gate).any(axis=1) if len(own) else np.zeros(len(xy), bool)
        np.testing.assert_array_equal(near_any(xy, own, gate), ref)
        origin = rng.uniform(-100, 100, (len(xy), 2))
        origin[rng.random(len(xy)) < 0.2] = np.nan  # a sender without a claimed pose
        origin[0] = xy[0]  # range zero
        ref = trust._near_along(xy, own, origin, PC).any(axis=1) if len(own) else np.zeros(len(xy), bool)
        np.testing.assert_array_equal(trust._near_along_any(xy, own, origin, PC), ref)


def test_group_bookkeeping_matches_row_masks() -> None:
    obj = _objs(np.random.default_rng(0), 7, 10.0).updated(source=np.array([3, 3, 5, 5, 5, 9, 9], np.int16))
    s = Senders(obj, np.array([0, 0, 1, 1, 1, 2, 2]), [2, 3, 2], np.ones(3, bool), np.ones(3, bool), [None] * 3)
    src = obj.source.astype(np.int64)
    g_src = trust._group_sources(s, src)
    assert g_src == [3, 5, 9]
    for ids in ([3], [5, 9], [], [4]):
        np.testing.assert_array_equal(trust._rows_of(src, ids, s.group, g_src), np.isin(src, ids))
    where = np.array([[1.0, 2.0], [3.0, 4.0]])
    ref = np.full((7, 2), np.nan)
    for k, sid in enumerate([9, 3]):
        ref[src == sid] = where[k]
    np.testing.assert_array_equal(trust._origins(s, src, g_src, [9, 3], where), ref)
    # Rows of one group naming several senders: the per-row reference is used.
    mixed = obj.updated(source=np.array([3, 4, 5, 5, 5, 9, 9], np.int16))
    src2 = mixed.source.astype(np.int64)
    assert trust._group_sources(Senders(mixed, s.group, s.sizes, s.has_vel, s.has_size, s.queries), src2) is None
    np.testing.assert_array_equal(trust._rows_of(src2, [4], s.group, None), np.isin(src2, [4]))


def _frames(seed: int, n: int) -> list[tuple[ObjectSet, Pose, list[ReceivedRefPts], float]]:
    rng = np.random.default_rng(seed)
    world = rng.uniform(-50, 50, (n, 2))
    vel = rng.normal(0, 5, (n, 2))
    poses = [Pose(*rng.uniform(-20, 20, 2), rng.uniform(-np.pi, np.pi)) for _ in range(4)]
    out = []
    for f in range(5):
        t = 0.1 * f
        ego = Pose(0.5 * t, 0.0, 0.2)
        w = world + vel * t
        seen = rng.random(n) < 0.8
        own = ObjectSet(
            pos=np.column_stack(
                [world_to_local_xy(w[seen], ego) + rng.normal(0, 0.3, (seen.sum(), 2)), np.zeros(seen.sum())]
            ),
            vel=np.zeros((seen.sum(), 2)),
            size=np.tile([4.5, 1.9, 1.6], (seen.sum(), 1)),
            yaw=np.zeros(seen.sum()),
            score=np.full(seen.sum(), 0.8),
            cls=np.zeros(seen.sum(), np.int16),
        )
        rx = []
        for k, p in enumerate(poses):
            s = rng.random(n) < 0.85
            xy = world_to_local_xy(w[s], p) + rng.normal(0, 0.3, (s.sum(), 2))
            xy = np.concatenate([xy, rng.uniform(-30, 30, (3, 2))])  # phantoms the ego may contradict
            m = len(xy)
            o = ObjectSet(
                pos=np.column_stack([xy, np.zeros(m)]),
                vel=rng.normal(0, 1, (m, 2)),
                size=np.tile([4.5, 1.9, 1.6], (m, 1)),
                yaw=np.zeros(m),
                score=np.full(m, 0.7),
                cls=np.zeros(m, np.int16),
            )
            rx.append(ReceivedRefPts(k + 1, p, t, Fields.VEL | Fields.SIZE, o))
        out.append((own, ego, rx, t))
    return out


@pytest.mark.parametrize("n", [30, 200])
def test_fusion_with_sparse_paths_equals_dense(monkeypatch: pytest.MonkeyPatch, n: int) -> None:
    """End to end: a fusion forced onto every sparse path returns what the dense one returns."""
    region = VisibleRegion(range_m=80.0)
    building = (np.array([[10.0, 5.0], [20.0, 5.0], [20.0, 15.0], [10.0, 15.0]]),)
    cfg = FusionConfig(plausibility=PlausibilityConfig(check_line_of_sight=True))
    results = []
    kernels = trust_kernels()
    for dense, compiled in ((True, False), (False, False), (True, True)):
        if compiled and kernels is None:
            continue
        monkeypatch.setattr(trust, "trust_kernels", lambda compiled=compiled: kernels if compiled else None)
        monkeypatch.setattr(trust, "_DENSE_RAYS", 10**12 if dense else 0)
        monkeypatch.setattr(trust, "_DENSE_PAIRS", 10**12 if dense else 0)
        fus = RefPtsFusion(cfg, 0)
        run = []
        for own, ego, rx, t in _frames(n, n):
            view = EgoView(region, own, ego, building, cfg.plausibility)
            run.append(fus.fuse(own, ego, rx, t, region, clear_view=view))
        results.append(run)
    for a, b in (pair for other in results[1:] for pair in zip(results[0], other, strict=True)):
        assert a.stats.as_dict() == b.stats.as_dict()
        for name in ("pos", "vel", "size", "yaw", "score", "cls", "source", "age"):
            np.testing.assert_array_equal(getattr(a.objects, name), getattr(b.objects, name))
        for name in ("has_vel", "has_size", "from_v2v", "support"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert sum(r.stats.n_rejected_los for r in results[0]) > 0  # the screen and check (c) did act


@pytest.mark.skipif(trust_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_clear_view_kernel_at_the_thresholds() -> None:
    """Where ``ray_hits`` and the gate draw their lines: a crossing just inside the ray's end margin
    (``t < 1 - 1e-6``) blocks, one inside the margin does not; an own edge whose detection is exactly
    ``gate`` away (``d^2 < gate^2`` fails) still blocks, a hair inside the gate it does not."""
    kernels = trust_kernels()
    assert kernels is not None

    def blocked(p: tuple[float, float], a: list[float], b: list[float], owner: int, own: list[float], g: float) -> bool:
        pt = np.array([p])
        out = np.empty(1, bool)
        own_xy = np.array([own]) if own else np.zeros((0, 2))
        rng = np.hypot(pt[:, 0], pt[:, 1])
        kernels.blocked(pt, rng, 0.0, np.array([a]), np.array([b]), np.array([owner]), own_xy, g, out)
        want = bool(ray_hits(pt, np.array([a]), np.array([b]))[0, 0])
        if owner >= 0 and want:
            want = not bool(near_matrix(pt, own_xy, g)[0, owner])
        assert bool(out[0]) == want
        return bool(out[0])

    for frac, expect in ((1 - 2e-6, True), (1 - 5e-7, False), (0.5, True)):
        x = 10.0 * frac
        assert blocked((10.0, 0.0), [x, -1.0], [x, 1.0], -1, [], 1.0) is expect
    edge_a, edge_b = [27.0 - 0.8, 36.0 + 0.6], [27.0 + 0.8, 36.0 - 0.6]  # crosses the ray to (30, 40) at (27, 36)
    assert blocked((30.0, 40.0), edge_a, edge_b, 0, [27.0, 36.0], 5.0) is True  # 3-4-5: exactly the gate
    assert blocked((30.0, 40.0), edge_a, edge_b, 0, [27.0, 36.0], 5.000001) is False
    assert blocked((30.0, 40.0), edge_a, edge_b, -1, [27.0, 36.0], 5.000001) is True  # a map edge always blocks


@pytest.mark.skipif(trust_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_dense_gates_and_box_edges_equal_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled dense "own detection near" tests (circle and line-of-sight ellipse) and the box edges
    give numpy's booleans and coordinates, bit for bit, also exactly on the gates' boundaries."""
    kernels = trust_kernels()
    rng = np.random.default_rng(11)
    on_gate = 0
    for trial in range(60):
        grid = trial % 3 == 0  # integer coordinates: distances exactly at the gate
        m, n = int(rng.integers(1, 70)), int(rng.integers(1, 90))
        if grid:
            xy = rng.integers(-8, 8, (m, 2)).astype(float)
            own = rng.integers(-8, 8, (n, 2)).astype(float)
            gate = float(rng.choice([1.0, 2.0, 5.0]))
        else:
            xy = rng.uniform(-60, 60, (m, 2))
            own = np.concatenate([xy[rng.integers(0, m, n // 2)] + rng.normal(0, 2, (n // 2, 2)),
                                  rng.uniform(-60, 60, (n - n // 2, 2))])  # fmt: skip
            gate = float(rng.uniform(0.5, 5.0))
        assert m * n <= trust._DENSE_PAIRS  # the dense path is the one compiled
        d2 = ((xy[:, None] - own[None]) ** 2).sum(axis=2)
        on_gate += int((d2 == gate * gate).sum())
        ref = near_matrix(xy, own, gate).any(axis=1)
        np.testing.assert_array_equal(near_any(xy, own, gate), ref)
        origin = rng.uniform(-100, 100, (m, 2))
        if grid:
            origin = rng.integers(-20, 20, (m, 2)).astype(float)
        origin[rng.random(m) < 0.2] = np.nan  # a sender without a claimed pose
        origin[0] = xy[0]  # range zero
        cfg = PlausibilityConfig(trust_gate_m=gate, range_tol_frac=[0.05, 0.0][trial % 2])
        ref = trust._near_along(xy, own, origin, cfg).any(axis=1)
        np.testing.assert_array_equal(trust._near_along_any(xy, own, origin, cfg), ref)
        monkeypatch.setattr(trust, "trust_kernels", lambda: None)
        np.testing.assert_array_equal(near_any(xy, own, gate), near_matrix(xy, own, gate).any(axis=1))
        np.testing.assert_array_equal(trust._near_along_any(xy, own, origin, cfg), ref)
        monkeypatch.setattr(trust, "trust_kernels", lambda: kernels)
    assert on_gate > 0
    # Box edges: the own detections' boxes, corner k to corner k + 1, as box_corners and the roll give them.
    for n in (0, 1, 7, 60):
        o = _objs(rng, n, 50.0)
        yaw = rng.choice([0.0, np.pi, -np.pi / 2, 1e3, rng.uniform(-4, 4)], n)
        o = o.updated(yaw=yaw, size=rng.uniform(0.3, 12.0, (n, 3)))
        a, b = kernels.box_edges(o.pos, np.cos(o.yaw), np.sin(o.yaw), o.size)
        monkeypatch.setattr(trust, "trust_kernels", lambda: None)
        ra, rb = trust._segments(o, [])
        monkeypatch.setattr(trust, "trust_kernels", lambda: kernels)
        ka, kb = trust._segments(o, [])
        for got in ((a, b), (ka, kb)):
            np.testing.assert_array_equal(got[0], ra)
            np.testing.assert_array_equal(got[1], rb)


@pytest.mark.parametrize("rule", ["ego", "max", "noisy_or"])
def test_compiled_candidate_aggregation_equals_numpy(monkeypatch: pytest.MonkeyPatch, rule: str) -> None:
    """aggregate_clusters with the compiled sums, means, merged score and representatives returns numpy's
    candidates bit for bit: clusters of one to many members, velocities and sizes real for some members
    only, tied scores (the first member represents), scores 0 and 1."""
    import refpts_env.fusion.candidates as candidates
    from refpts_env.kernels import candidate_kernels

    kernels = candidate_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(21)
    for trial in range(80):
        m = int(rng.integers(1, 60))
        snd = _objs(rng, m, 80.0)
        snd = snd.updated(
            score=rng.choice([0.0, 0.25, 0.5, 1.0, rng.uniform()], m),  # ties within clusters
            cls=rng.integers(0, 7, m).astype(np.int16),
            vel=rng.choice([0.0, 0.3, 4.0], (m, 1)) * rng.normal(size=(m, 2)),  # some below the moving speed
        )
        left = np.sort(rng.choice(m, int(rng.integers(1, m + 1)), replace=False))
        n_c = int(rng.integers(1, left.size + 1))
        labels = np.concatenate([np.arange(n_c), rng.integers(0, n_c, left.size - n_c)])  # every label used
        rng.shuffle(labels)
        s_vel = rng.random(m) < [1.0, 0.5, 0.0][trial % 3]
        s_size = rng.random(m) < [1.0, 0.6, 0.0][(trial // 3) % 3]
        s_query = rng.normal(size=(m, 4)).astype(np.float32)
        s_hasq = rng.random(m) < 0.5
        args = (snd, left, labels, n_c, s_vel, s_size, s_query, s_hasq, rule)
        got = candidates.aggregate_clusters(*args)
        monkeypatch.setattr(candidates, "candidate_kernels", lambda: None)
        ref = candidates.aggregate_clusters(*args)
        monkeypatch.setattr(candidates, "candidate_kernels", lambda: kernels)
        for name in ("pos", "vel", "size", "yaw", "score", "cls", "gt_id", "source", "age"):
            a, b = getattr(got[0], name), getattr(ref[0], name)
            assert a.dtype == b.dtype and a.shape == b.shape, name
            np.testing.assert_array_equal(a, b, err_msg=name)
        for a, b in zip(got[1:], ref[1:], strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)


@pytest.mark.skipif(trust_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_clear_view_kernel_prunes_only_edges_out_of_reach() -> None:
    """The kernel skips edges farther from the origin than any ray reaches: edges just beyond and just
    within a ray's end (radial, tangential, through the end point) give ray_hits' answer, with side rays."""
    kernels = trust_kernels()
    rng = np.random.default_rng(77)
    hits = misses = 0
    for trial in range(300):
        n = int(rng.integers(1, 8))
        ang = rng.uniform(-np.pi, np.pi, n)
        r = rng.uniform(1.0, [3.0, 60.0][trial % 2], n)  # near points: side rays reach well beyond them
        t = np.column_stack([r * np.cos(ang), r * np.sin(ang)])
        k = rng.integers(0, n, 20)
        # Edges across each ray near its end: centred at the end times (1 +- tiny), or through the end.
        s = 1.0 + rng.choice([-1e-6, -1e-9, 0.0, 1e-9, 1e-6, 0.5, -0.5], 20)[:, None]
        mid = t[k] * s
        d = np.column_stack([-t[k, 1], t[k, 0]]) / r[k, None] * rng.uniform(0.1, 3.0, (20, 1))
        a, b = mid - d, mid + d
        hw = float(rng.choice([0.0, 0.9]))
        rng_t = np.hypot(t[:, 0], t[:, 1])
        # Short edges across a side ray near its end, farther from the origin than the point itself.
        side_end = t + np.column_stack([-t[:, 1], t[:, 0]]) / rng_t[:, None] * 0.9 * rng.choice([1.0, -1.0])
        q = side_end * rng.uniform(0.8, 1.0, (n, 1))
        u = np.column_stack([-side_end[:, 1], side_end[:, 0]]) / np.hypot(*side_end.T)[:, None] * 0.05
        a, b = np.concatenate([a, q - u]), np.concatenate([b, q + u])
        out = np.empty(n, bool)
        kernels.blocked(t, rng_t, hw, a, b, np.full(len(a), -1), np.zeros((0, 2)), 1.0, out)
        side = np.column_stack([-t[:, 1], t[:, 0]]) / np.maximum(rng_t, 1e-9)[:, None] * hw
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            ref = ray_hits(np.concatenate([t, t + side, t - side]), a, b).reshape(3, n, -1).any(axis=(0, 2))
        np.testing.assert_array_equal(out, ref)
        hits += int(ref.sum())
        misses += int((~ref).sum())
    assert hits > 100 and misses > 100


@pytest.mark.parametrize("assignment", ["hungarian", "greedy"])
def test_compiled_clustering_equals_numpy(monkeypatch: pytest.MonkeyPatch, assignment: str) -> None:
    """cluster_leftovers with the compiled running sums, labelling and radius queries labels every leftover
    as the numpy path does: several senders seeing the same objects, sizes real for some senders only,
    points exactly at the gate of a cluster's mean, a sender with more points than the all-pairs limit, crowded
    scenes whose hard parts the compiled loop's call of the association's compiled front leaves to _hungarian."""
    import refpts_env.fusion.candidates as candidates
    from refpts_env.fusion.candidates import cluster_leftovers, log_size
    from refpts_env.kernels import candidate_kernels

    kernels = candidate_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    cfg = FusionConfig(assignment=assignment)
    rng = np.random.default_rng(31)
    joined = 0
    fallbacks = Counter()  # the compiled loop's calls of _hungarian (where the compiled front declines)
    hungarian = candidates._hungarian

    def counted(*args, **kw):
        fallbacks[kernels is not None and candidates.candidate_kernels() is kernels] += 1
        return hungarian(*args, **kw)

    monkeypatch.setattr(candidates, "_hungarian", counted)
    for trial in range(60):
        n_obj = int(rng.integers(1, [12, 150][trial % 10 == 0]))  # (one in ten: thousands of pairs)
        spread = 2.0 if trial % 4 == 1 else 40.0  # (one in four: crowded, hard parts for the dense solver)
        objs = rng.uniform(-spread, spread, (n_obj, 2))
        if trial % 4 == 0:
            objs = np.round(objs)  # integer grid: distances exactly at tau_d = 2 between means and points
        parts, groups = [], []
        for g in range(int(rng.integers(1, 6))):
            seen = rng.random(n_obj) < 0.7
            if spread < 40.0:  # (continuous noise: near-tied blocks and larger hard parts)
                xy = objs[seen] + rng.normal(0.0, 0.5, (int(seen.sum()), 2))
            else:
                xy = objs[seen] + rng.choice([0.0, 0.5, 1.0, 2.0], (int(seen.sum()), 2)) * rng.choice([0, 1], (1, 2))
            parts.append(xy)
            groups.append(np.full(len(xy), g))
        xy = np.concatenate(parts)
        m = len(xy)
        if m == 0:
            continue
        snd = _objs(rng, m, 1.0).updated(pos=np.column_stack([xy, np.zeros(m)]))
        gidx = np.concatenate(groups)
        s_size = rng.random(m) < [1.0, 0.5, 0.0][trial % 3]
        left = np.sort(rng.choice(m, int(rng.integers(1, m + 1)), replace=False))
        s_logsize = log_size(snd.size) if s_size.any() else None
        got = cluster_leftovers(snd, left, gidx, s_size, s_logsize, cfg)
        monkeypatch.setattr(candidates, "candidate_kernels", lambda: None)
        ref = cluster_leftovers(snd, left, gidx, s_size, s_logsize, cfg)
        monkeypatch.setattr(candidates, "candidate_kernels", lambda: kernels)
        assert got[1] == ref[1]
        assert got[0].dtype == ref[0].dtype
        np.testing.assert_array_equal(got[0], ref[0])
        joined += left.size - ref[1]
    assert joined > 100  # points did join clusters
    if assignment == "hungarian":  # the dense solver's problems reached the compiled loop's fallback
        assert fallbacks[True] > 5


def test_compiled_join_pairs_and_size_gate_equal_numpy() -> None:
    """The clustering's compiled pairs (``join_pairs``: radius_pairs_xy's all-pairs path and the mean sizes'
    clamped ratios) and size gate (``size_gate``) equal _join_clusters' numpy arithmetic bit for bit:
    distances exactly at the gate, clusters without real sizes or below the 1e-3 floor, size differences
    exactly at the log ratio, points with and without real sizes, no pairs at all."""
    from refpts_env.fusion.candidates import size_penalty
    from refpts_env.fusion.neighbors import radius_pairs_xy
    from refpts_env.kernels import candidate_kernels

    kernels = candidate_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(47)
    n_pairs = n_dropped = n_ties = 0
    for trial in range(300):
        m, n_c = int(rng.integers(1, 30)), int(rng.integers(1, 25))
        px = rng.uniform(-10, 10, m) if trial % 3 else np.round(rng.uniform(-10, 10, m))
        py = rng.uniform(-10, 10, m) if trial % 3 else np.round(rng.uniform(-10, 10, m))
        rows = np.sort(rng.choice(m, int(rng.integers(0, m + 1)), replace=False))
        sums = np.zeros((6, n_c + int(rng.integers(0, 3))))  # (running sums beyond n_c are unused)
        cnt = rng.integers(1, 4, n_c).astype(float)
        sums[2, :n_c] = cnt
        sums[0, :n_c] = (np.round(rng.uniform(-10, 10, n_c)) if trial % 3 == 0 else rng.uniform(-10, 10, n_c)) * cnt
        sums[1, :n_c] = (np.round(rng.uniform(-10, 10, n_c)) if trial % 3 == 0 else rng.uniform(-10, 10, n_c)) * cnt
        sums[5, :n_c] = np.minimum(rng.integers(0, 4, n_c), cnt)  # some clusters without real sizes
        sums[3, :n_c] = rng.choice([0.0, 1e-4, 4.5, 9.0], n_c) * sums[5, :n_c] + rng.uniform(0, 2, n_c) * (trial % 2)
        sums[4, :n_c] = rng.choice([0.0, 2e-4, 1.9, 3.8], n_c) * sums[5, :n_c]
        s_size = rng.random(m) < [1.0, 0.6, 0.0][trial % 3]
        all_sized = bool(s_size[rows].all())
        tau = [2.0, 1.5, 7.0][trial % 3]
        cap = max(rows.size * n_c, 1)
        ij, dd, ratio = np.empty((2, cap), np.int64), np.empty(cap), np.empty(2 * cap)
        p, sized = kernels.join_pairs(rows, px, py, sums, n_c, tau, tau * tau, s_size, all_sized, ij, dd, ratio)
        mx, my = sums[0, :n_c] / sums[2, :n_c], sums[1, :n_c] / sums[2, :n_c]
        i, j, cost = radius_pairs_xy(px[rows], py[rows], mx, my, tau, sort=False)
        assert p == i.size
        np.testing.assert_array_equal(ij[0, :p], i)
        np.testing.assert_array_equal(ij[1, :p], j)
        np.testing.assert_array_equal(dd[:p], cost)
        c_l, c_w, c_ns = sums[3, :n_c], sums[4, :n_c], sums[5, :n_c]
        den = np.maximum(c_ns[j], 1)
        ref_ratio = np.concatenate([np.maximum(c_l[j] / den, 1e-3), np.maximum(c_w[j] / den, 1e-3)])
        np.testing.assert_array_equal(ratio[: 2 * p], ref_ratio)
        both = None if all_sized else s_size[rows[i]] & (c_ns[j] > 0)
        assert sized == (p > 0 and (both is None or bool(both.any())))
        if p == 0:
            continue
        # The gate, on log sizes of a quarter-metre grid: differences exactly at log_ratio = 0.5.
        lb = np.log(ratio[: 2 * p]) if trial % 2 else rng.integers(0, 8, 2 * p) * 0.25
        la0, la1 = rng.integers(0, 8, m) * 0.25, rng.integers(0, 8, m) * 0.25
        weight, log_ratio = [0.5, 1.0, 3.0][trial % 3], 0.5
        out_i, out_j, out_d = np.empty(p, np.int64), np.empty(p, np.int64), np.empty(p)
        k = kernels.size_gate(
            rows, ij, dd, p, lb, la0, la1, weight, log_ratio, s_size, sums[5], all_sized, out_i, out_j, out_d
        )
        ri = rows[i]
        pen, ok = size_penalty(la0[ri], la1[ri], lb[:p], lb[p:], weight, log_ratio)
        if both is None:
            ref_cost, keep = cost + pen, ok
        else:
            ref_cost, keep = np.where(both, cost + pen, cost), ~both | ok
        assert k == int(np.count_nonzero(keep))
        np.testing.assert_array_equal(out_i[:k], i[keep])
        np.testing.assert_array_equal(out_j[:k], j[keep])
        np.testing.assert_array_equal(out_d[:k], ref_cost[keep])
        n_pairs += p
        n_dropped += p - k
        n_ties += int(np.count_nonzero(np.abs(la0[ri] - lb[:p]) == log_ratio))
    assert n_pairs > 500 and n_dropped > 50 and n_ties > 20


def test_sender_checks_batched_norms_equal_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """_sender_checks with the batched norms (_pose_verdicts) drops the same points, counts the same rejections
    and leaves every sender's trust and reference pose as the per-sender loop: frames of honest, far, jumping
    and turning senders, distances exactly at the limits, headings across +-pi, new and returning senders,
    stale and repeated times, numpy floats and (the loop's) integer coordinates."""
    from refpts_env.fusion.result import FusionStats
    from refpts_env.fusion.trust import MisbehaviourScreen

    cfg = PlausibilityConfig()
    rng = np.random.default_rng(53)
    fast, loop = MisbehaviourScreen(cfg), MisbehaviourScreen(cfg)
    base = {sid: (rng.uniform(-300, 300, 2), rng.uniform(-np.pi, np.pi)) for sid in range(1, 9)}
    n_far = n_jump = n_batched = 0
    calls = []
    real = MisbehaviourScreen._pose_verdicts

    def counting(self: MisbehaviourScreen, poses: dict, ego_pose: Pose) -> list | None:
        out = real(self, poses, ego_pose)
        calls.append(out is not None)
        return out

    for frame in range(300):
        t = 0.1 * frame
        ego = Pose(float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)), 0.0)
        if frame % 7 == 0:
            ego = Pose(0.0, 0.0, 0.0)
        poses: dict[int, tuple[float, Pose]] = {}
        for sid in rng.choice(np.arange(1, 9), int(rng.integers(0, 9)), replace=False).tolist():
            (x, y), yaw = base[sid]
            kind = int(rng.integers(0, 8))
            if kind == 0:  # far away, or exactly at the range from an ego at the origin
                x, y = (cfg.max_plausible_range_m, 0.0) if frame % 7 == 0 else (600.0, -20.0)
            elif kind == 1:
                x += 60.0  # a jump
            elif kind == 2:
                yaw = yaw + np.pi  # a turn (sums beyond pi: the wrap)
            else:
                x, y = x + rng.normal(0, 2), y + rng.normal(0, 2)
                yaw = yaw + rng.normal(0, 0.3)
                base[sid] = (np.array([x, y]), yaw)
            ts = t - [0.0, 0.0, 0.0, 0.1, 0.5, 5.0][int(rng.integers(0, 6))]  # repeats, stale references
            p = Pose(float(x), float(y), float(yaw))
            if frame % 11 == 0:
                p = Pose(np.float64(x), np.float64(y), np.float64(yaw))
            elif frame % 13 == 0:
                p = Pose(int(x), int(y), float(yaw))  # (not floats: the loop)
            poses[int(sid)] = (float(ts), p)
        src = np.repeat(np.array(list(poses) or [0], np.int64), 3)
        monkeypatch.setattr(MisbehaviourScreen, "_pose_verdicts", counting)
        st_f = FusionStats()
        got = fast._sender_checks(poses, ego, src, st_f)
        monkeypatch.setattr(MisbehaviourScreen, "_pose_verdicts", lambda self, poses, ego_pose: None)
        st_l = FusionStats()
        ref = loop._sender_checks(poses, ego, src, st_l)
        np.testing.assert_array_equal(got, ref)
        assert st_f.as_dict() == st_l.as_dict()
        assert fast._senders.keys() == loop._senders.keys()
        for sid, s in loop._senders.items():
            f = fast._senders[sid]
            assert (f.confirmed, f.contradicted, f.last_t, f.last_pose) == (
                s.confirmed,
                s.contradicted,
                s.last_t,
                s.last_pose,
            )
        n_far += st_l.n_rejected_range
        n_jump += st_l.n_rejected_motion
    n_batched = sum(calls)
    assert n_far > 50 and n_jump > 50 and 100 < n_batched < len(calls)


def test_contains_ranged_equals_contains() -> None:
    """VisibleRegion.contains_ranged (the ranges EgoView.visible has already) equals contains: sectors and
    full circles, points exactly on the range and at the origin."""
    rng = np.random.default_rng(59)
    for region in (VisibleRegion(50.0), VisibleRegion(60.0, 120.0, 30.0), VisibleRegion(10.0, 359.0, -90.0)):
        xy = np.concatenate([rng.uniform(-70, 70, (500, 2)), [[region.range_m, 0.0], [0.0, -region.range_m], [0, 0]]])
        got = region.contains_ranged(xy, np.hypot(xy[:, 0], xy[:, 1]))
        np.testing.assert_array_equal(got, region.contains(xy))
        assert 0 < got.sum() < len(xy)


def test_compiled_gate_pairs_equals_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """Step 3's pair gate compiled (``pair_gate``) equals its numpy code bit for bit: distances exactly at
    tau_d (dropped) and NaN, size differences exactly at the log ratio, senders with and without real sizes,
    no log sizes at all, no pairs."""
    import refpts_env.fusion.refpts as refpts
    from refpts_env.kernels import association_kernels

    kernels = association_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(61)
    n_kept = n_dropped = 0
    for trial in range(300):
        cfg = FusionConfig(tau_d=[2.0, 1.0, 3.5][trial % 3], size_weight=[0.5, 1.0, 2.0][trial % 3])
        m, n, p = int(rng.integers(1, 40)), int(rng.integers(1, 30)), int(rng.integers(0, 60))
        i, j = rng.integers(0, m, p), rng.integers(0, n, p)
        d = rng.choice([0.0, 0.5, 1.0, 2.0, 3.5, np.nan], p) if trial % 2 else rng.uniform(0, 4, p)
        # Sizes whose logs differ by exactly log(max_size_ratio) on some pairs.
        own_size = np.exp(rng.integers(0, 4, (n, 3)) * 0.5) if trial % 4 else rng.uniform(0.5, 6, (n, 3))
        snd_size = np.exp(rng.integers(0, 4, (m, 3)) * 0.5) if trial % 4 else rng.uniform(0.5, 6, (m, 3))
        s_size = rng.random(m) < [1.0, 0.5, 0.0, 1.0][trial % 4]
        s_logsize = None if trial % 5 == 0 else refpts.log_size(snd_size)
        got = refpts.gate_pairs(i, j, d, own_size, s_size, s_logsize, cfg)
        monkeypatch.setattr(refpts, "association_kernels", lambda: None)
        ref = refpts.gate_pairs(i, j, d, own_size, s_size, s_logsize, cfg)
        monkeypatch.setattr(refpts, "association_kernels", lambda: kernels)
        for a, b in zip(got, ref, strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        n_kept += ref[0].size
        n_dropped += p - ref[0].size
    assert n_kept > 1000 and n_dropped > 1000


@pytest.mark.skipif(trust_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_evidence_equals_the_three_tests(monkeypatch: pytest.MonkeyPatch) -> None:
    """The trust evidence's one compiled call (``evidence``) gives the booleans of the clear view
    (``EgoView.visible``), ``seen_near`` and the line-of-sight ellipses (``_near_along_any``) on their numpy
    paths: integer grids (distances exactly at the gate, ranges exactly at 0.5 m and the certain range), the
    map's buildings, senders without a claimed pose (NaN) or at the point, no point in range, no edges."""
    kernels = trust_kernels()
    rng = np.random.default_rng(21)
    building = (np.array([[10.0, 5.0], [20.0, 5.0], [20.0, 15.0], [10.0, 15.0]]),)
    kinds = {"blocked": 0, "seen": 0, "near": 0, "none_in_range": 0, "screens": 0}
    for trial in range(150):
        grid = trial % 3 == 0
        n, m, s = int(rng.integers(1, 40)), int(rng.integers(0, 60)), int(rng.integers(0, 6))
        own = _objs(rng, n, 30.0)
        if grid:
            own = own.updated(pos=np.column_stack([rng.integers(-10, 10, (n, 2)).astype(float), np.zeros(n)]))
            xy = rng.integers(-12, 12, (m, 2)).astype(float)
            where = rng.integers(-12, 12, (s, 2)).astype(float)
            if m:
                xy[0] = [0.5, 0.0]
            if m > 1:
                xy[1] = [0.0, PC.certain_range_m]
        else:
            xy = np.concatenate([own.pos[: m // 2, :2] + rng.normal(0, 1.5, (min(n, m // 2), 2)),
                                 rng.uniform(-40, 40, (m - min(n, m // 2), 2))])  # fmt: skip
            where = rng.uniform(-30, 30, (s, 2))
        if trial % 7 == 0:
            xy = xy + 200.0  # nothing in range: no segments built, no rays
        region = VisibleRegion(range_m=[50.0, 12.0][trial % 2], fov_deg=[360.0, 120.0][trial % 4 // 2])
        vcfg = PC if trial % 4 else PlausibilityConfig(trust_gate_m=float(rng.choice([1.0, 3.0])))  # the view's gate
        pose = Pose(*rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi))
        view = EgoView(region, own, pose, building if trial % 3 else (), vcfg)
        near_own = own if trial % 5 else _objs(rng, int(rng.integers(1, 30)), 30.0)  # (the screen's own vs the view's)
        origin = rng.uniform(-50, 50, (m, 2))
        origin[rng.random(m) < 0.2] = np.nan
        if m:
            origin[-1] = xy[-1]
        both = np.concatenate([xy, where])
        monkeypatch.setattr(trust, "trust_kernels", lambda: None)
        ref_vis, ref_seen, ref_view = view.visible(both), view.seen_near(both), view(both)
        ref_near = trust._near_along_any(xy, near_own.pos[:, :2], origin, PC)
        monkeypatch.setattr(trust, "trust_kernels", lambda: kernels)
        assert trust._dense_evidence(len(both), m, view, near_own.pos[:, :2])
        pts, rr, ok = view._in_range(both)
        a, b, owner = view._segments() if ok.any() else trust._NO_EDGES
        los = xy - origin
        vis, seen, near = np.empty(len(both), bool), np.empty(len(both), bool), np.empty(m, bool)
        g = float(vcfg.trust_gate_m)
        kernels.evidence(
            pts, rr, ok, trust.HALF_WIDTH_M, a, b, owner, np.ascontiguousarray(view._own_xy), g, g * g, m,
            np.ascontiguousarray(near_own.pos[:, :2]), los, np.hypot(los[:, 0], los[:, 1]), float(PC.trust_gate_m),
            float(PC.range_tol_frac), float(PC.cross_tol_frac), vis, seen, near,
        )  # fmt: skip
        np.testing.assert_array_equal(vis, ref_vis)
        np.testing.assert_array_equal(seen, ref_seen)
        np.testing.assert_array_equal(near, ref_near)
        np.testing.assert_array_equal(view(both), ref_view)  # (__call__: both tests in one call)
        # Wired into the screen (its own gate for the ellipses, the view's for the rest): the same
        # contradictions and trust as without the kernels.
        if m and s:
            sids = rng.integers(1, 1 + s, m)
            sids.sort()
            sizes = np.bincount(sids, minlength=1 + s)[1:]
            present = sizes > 0
            obj = _objs(rng, m, 1.0).updated(pos=np.column_stack([xy, np.zeros(m)]), source=sids.astype(np.int16))
            senders = Senders(obj, np.cumsum(present)[sids - 1] - 1, sizes[present].tolist(),
                              np.ones(int(present.sum()), bool), np.ones(int(present.sum()), bool),
                              [None] * int(present.sum()))  # fmt: skip
            world = [pose.x + np.cos(pose.yaw) * w[0] - np.sin(pose.yaw) * w[1] for w in where]
            world_y = [pose.y + np.sin(pose.yaw) * w[0] + np.cos(pose.yaw) * w[1] for w in where]
            poses = {k + 1: (0.0, Pose(float(world[k]), float(world_y[k]), 0.0)) for k in range(s)}
            out = []
            for compiled in (False, True):
                monkeypatch.setattr(trust, "trust_kernels", lambda c=compiled: kernels if c else None)
                screen = trust.MisbehaviourScreen(PC)
                src = sids.astype(np.int64)
                contra = screen._collect(
                    senders, src, trust._group_sources(senders, src), poses, poses, near_own, pose, view
                )
                out.append((contra, {k: (v.confirmed, v.contradicted) for k, v in screen._senders.items()}))
            np.testing.assert_array_equal(out[0][0], out[1][0])
            assert out[0][1] == out[1][1]
            kinds["screens"] += 1
        kinds["blocked"] += int((ok & ~vis).sum())
        kinds["seen"] += int(seen.sum())
        kinds["near"] += int(near.sum())
        kinds["none_in_range"] += not ok.any()
    assert all(v > 5 for v in kinds.values()), kinds


def test_compiled_append_kept_equals_take_and_concat(monkeypatch: pytest.MonkeyPatch) -> None:
    """Step 5's compiled gather and append (``append_kept``) gives the numpy path's result bit for bit: every
    field (gt_id and source included), flag, support and stats counter; nothing kept, everything kept, no ego
    rows, points exactly on the region's boundary, line-of-sight on and off, ego queries of the candidates'
    width or another (dropped, as ObjectSet.concat does), NaN velocities carried as they are."""
    import refpts_env.fusion.refpts as refpts
    from refpts_env.fusion.result import FusionStats
    from refpts_env.kernels import candidate_kernels

    kernels = candidate_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(53)
    kinds = Counter()
    for trial in range(300):
        n_own, k = int(rng.integers(0, 8)), int(rng.integers(1, 12))
        los = trial % 3 != 0
        cfg = FusionConfig(plausibility=PlausibilityConfig(check_line_of_sight=los))
        fus = RefPtsFusion(cfg, 2)
        ego = _objs(rng, n_own, 30.0).updated(
            source=np.full(n_own, 2, np.int16), gt_id=rng.integers(-1, 50, n_own), age=rng.uniform(0, 0.2, n_own)
        )
        side = [5.0, 30.0, 200.0][trial % 3]  # all kept, some, none
        c_obj = _objs(rng, k, side).updated(
            source=rng.integers(0, 9, k).astype(np.int16), gt_id=rng.integers(-1, 50, k)
        )
        if trial % 7 == 0:  # exactly on the region's boundary
            c_obj.pos[0, :2] = (50.0, 0.0)
        if trial % 11 == 0:
            c_obj.vel[0, 0] = np.nan
        q_width = [None, 4, 6][trial % 3 if trial % 5 == 0 else 0]
        if q_width is not None:
            ego = ego.updated(query=rng.normal(size=(n_own, q_width)).astype(np.float32))
        cand = (
            c_obj,
            rng.random(k) < 0.5,
            rng.random(k) < 0.5,
            rng.integers(1, 4, k),
            rng.normal(size=(k, 4)).astype(np.float32),
        )
        has_vel, support = rng.random(n_own) < 0.5, rng.integers(1, 4, n_own)
        region = VisibleRegion(range_m=50.0)
        view = EgoView(region, ego, Pose(0.0, 0.0, 0.0), (), cfg.plausibility) if los else None
        out = []
        for compiled in (True, False):
            monkeypatch.setattr(refpts, "candidate_kernels", (lambda: kernels) if compiled else (lambda: None))
            st = FusionStats(n_own=n_own)
            out.append(fus._add_candidates(ego, has_vel.copy(), support.copy(), cand, region, view, st))
        got, ref = out
        for name in ("pos", "vel", "size", "yaw", "score", "cls", "gt_id", "source", "age"):
            a, b = getattr(got.objects, name), getattr(ref.objects, name)
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(a, b)
        assert (got.objects.query is None) == (ref.objects.query is None)
        if ref.objects.query is not None:
            np.testing.assert_array_equal(got.objects.query, ref.objects.query)
        for a, b in ((got.has_vel, ref.has_vel), (got.has_size, ref.has_size), (got.from_v2v, ref.from_v2v)):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        assert got.support.dtype == ref.support.dtype
        np.testing.assert_array_equal(got.support, ref.support)
        assert got.stats.as_dict() == ref.stats.as_dict()
        n_add = len(ref.objects) - n_own
        kinds["none" if n_add == 0 else "all" if n_add == k else "some"] += 1
        kinds["query"] += ref.objects.query is not None
    assert min(kinds["none"], kinds["all"], kinds["some"]) > 30 and kinds["query"] > 5
