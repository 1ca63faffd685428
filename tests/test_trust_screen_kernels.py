"""The misbehaviour screen's compiled evidence (``evidence_rows`` and ``screen_evidence`` of
:mod:`refpts_env.fusion._trust_kernels`) gives the numpy path's results bit for bit.

Whole screens over several frames are run twice, with and without the kernels, and compared: the points kept,
every counter, each sender's evidence and last pose, and the view's segments. The scenes mix the cases the
compiled call must get right: claims in and out of the view (stale, future, NaN, at the ego), points with NaN
coordinates, a full-circle region (ranged in the kernel) and a sector (ranged in numpy), the map's buildings,
segments built by the kernel or cached before, no point in range, integer grids (distances exactly at the gates).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import astuple

import numpy as np
import pytest

import refpts_env.fusion.trust as trust
from refpts_env.comm.message import Fields
from refpts_env.fusion import ReceivedRefPts, VisibleRegion
from refpts_env.fusion.config import PlausibilityConfig
from refpts_env.fusion.prepare import Senders
from refpts_env.fusion.result import FusionStats
from refpts_env.geometry import world_to_local_xy
from refpts_env.kernels import trust_kernels
from refpts_env.types import ObjectSet, Pose

KERNELS = trust_kernels()
pytestmark = pytest.mark.skipif(KERNELS is None, reason="numba not installed: only the numpy path runs")
BUILDING = (np.array([[10.0, 5.0], [20.0, 5.0], [20.0, 15.0], [10.0, 15.0]]),)


def _objs(rng: np.random.Generator, xy: np.ndarray, source: np.ndarray | None = None) -> ObjectSet:
    n = len(xy)
    return ObjectSet(
        pos=np.column_stack([xy, np.zeros(n)]),
        vel=rng.normal(0, 5, (n, 2)),
        size=np.tile([4.5, 1.9, 1.6], (n, 1)) * rng.uniform(0.5, 2.0, (n, 1)),
        yaw=rng.uniform(-np.pi, np.pi, n),
        score=rng.uniform(0.3, 1.0, n),
        cls=np.zeros(n, np.int16),
        source=None if source is None else source.astype(np.int16),
    )


def _frame(
    rng: np.random.Generator, trial: int, t: float, ego: Pose
) -> tuple[Senders, list[ReceivedRefPts], ObjectSet, list[bool]]:
    """One frame's senders' points (ego frame), received entries (claimed poses), own detections."""
    grid = trial % 3 == 0
    n, n_s = int(rng.integers(1, 30)), int(rng.integers(1, 5))
    own_xy = rng.integers(-12, 12, (n, 2)).astype(float) if grid else rng.uniform(-30, 30, (n, 2))
    sids = np.sort(rng.choice(np.arange(1, 9), n_s, replace=False))
    sizes = rng.integers(1, 15, n_s)
    m = int(sizes.sum())
    xy = rng.integers(-12, 12, (m, 2)).astype(float) if grid else rng.uniform(-35, 35, (m, 2))
    k = min(n, m // 2)
    xy[:k] = own_xy[:k] + rng.normal(0, 1.5, (k, 2))  # some points seen by the ego
    if grid:  # exactly at 0.5 m, the certain range and each region's range
        edge = np.array([[0.5, 0.0], [0.0, -30.0], [-12.0, 0.0], [0.0, 50.0], [30.0, 0.0]])
        xy[-len(edge) :] = edge[-m:]
    if trial % 5 == 1:
        xy[rng.random(m) < 0.1] = np.nan
    if trial % 11 == 2:
        xy += 300.0  # no point (but perhaps a claim) in range
    src = np.repeat(sids, sizes)
    senders = Senders(_objs(rng, xy, src), np.repeat(np.arange(n_s), sizes), sizes.tolist(),
                      np.ones(n_s, bool), np.ones(n_s, bool), [None] * n_s)  # fmt: skip
    received = []
    c, s = np.cos(ego.yaw), np.sin(ego.yaw)
    for sid in sids.tolist():
        if rng.random() < 0.15:
            continue  # no claim this frame
        lx, ly = rng.integers(-12, 12, 2).astype(float) if grid else rng.uniform(-35, 35, 2)
        if rng.random() < 0.3:
            lx, ly = own_xy[int(rng.integers(n))]  # where the ego sees something
        pose = Pose(float(ego.x + c * lx - s * ly), float(ego.y + s * lx + c * ly), float(rng.uniform(-3, 3)))
        if rng.random() < 0.05:
            pose = Pose(float("nan"), pose.y, pose.yaw)
        age = float(rng.choice([0.0, 0.05, 0.3, 1.5, -0.5]))  # fresh, fresh, stale, too old, from the future
        received.append(ReceivedRefPts(sid, pose, t - age, Fields.VEL, _objs(rng, np.zeros((1, 2)))))
    return senders, received, _objs(rng, own_xy), [bool(v) for v in rng.random(3) < 0.5]


def _outcome(kept: Senders | None, st: FusionStats, screen: trust.MisbehaviourScreen, view: trust.EgoView) -> list:
    out: list = [st.as_dict()]
    if kept is not None:
        out += [astuple(kept.obj), kept.group, kept.sizes, kept.has_vel, kept.has_size]
    out += [(k, s.confirmed, s.contradicted, s.last_t, s.last_pose) for k, s in sorted(screen._senders.items())]
    return out + list(view._segments())  # (the segments the kernel built, if it did, are the view's)


def _same(x: object, y: object) -> None:
    if isinstance(x, np.ndarray):
        assert isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()
    elif isinstance(x, (list, tuple)):
        assert type(x) is type(y) and len(x) == len(y)
        for a, b in zip(x, y, strict=True):
            _same(a, b)
    else:
        assert (x != x and y != y) or x == y, (x, y)  # (NaN equals NaN here)


def test_compiled_screen_equals_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """Five frames per scene, each screened with and without the kernels: the same bits throughout."""
    kinds = {"dense": 0, "dropped": 0, "built": 0, "sector": 0, "map": 0, "quarantined": 0, "kept_all": 0}
    calls = []
    orig, orig_all = KERNELS.screen_evidence, KERNELS.screen_all_around

    def spy(*args: object) -> bool:
        built = orig(*args)
        calls.append(built)
        return built

    def spy_all(*args: object) -> tuple[int, bool, np.ndarray]:
        out = orig_all(*args)
        calls.append(out[1])
        return out

    monkeypatch.setattr(KERNELS, "screen_evidence", spy)
    monkeypatch.setattr(KERNELS, "screen_all_around", spy_all)
    for trial in range(120):
        cfg = PlausibilityConfig(
            trust_gate_m=[2.5, 1.0, 3.0][trial % 3],
            check_sender=trial % 4 != 3,
            range_tol_frac=[0.1, 0.0][trial % 2],
            trust_quarantine=trial % 5 < 2,  # (quarantined senders: every point dropped)
            trust_min_contradictions=1.0,
            trust_min_confirmed=[5.0, 1.0][trial % 2],  # (established senders: their points kept)
        )
        region = VisibleRegion(range_m=[50.0, 12.0, 30.0][trial % 3], fov_deg=[360.0, 120.0][trial % 4 // 3])
        outs = []
        for compiled in (True, False):
            monkeypatch.setattr(trust, "trust_kernels", lambda c=compiled: KERNELS if c else None)
            rng = np.random.default_rng(trial)
            screen = trust.MisbehaviourScreen(cfg)
            ego = Pose(*rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi))
            frames = []
            for f in range(5):
                t = 0.1 * f
                senders, received, own, (use_map, cached, _) = _frame(rng, trial, t, ego)
                view = trust.EgoView(region, own, ego, BUILDING if use_map else (), cfg)
                if cached:
                    view._segments()
                st = FusionStats()
                n_calls = len(calls)
                kept = screen.screen(senders, received, own, ego, view, st, t)
                frames.append(_outcome(kept, st, screen, view))
                if compiled:
                    kinds["dense"] += len(calls) > n_calls
                    kinds["built"] += len(calls) > n_calls and calls[-1]
                    kinds["dropped"] += kept is None or len(kept.obj) < len(senders.obj)
                    kinds["sector"] += region.fov_deg < 360.0
                    kinds["map"] += use_map
                    kinds["quarantined"] += any(screen.quarantined(k) for k in screen._senders)
                    kinds["kept_all"] += kept is senders
            outs.append(frames)
        _same(outs[0], outs[1])
    assert all(v > 20 for v in kinds.values()), kinds


def test_evidence_rows_equal_the_gather() -> None:
    """``evidence_rows`` writes the points, their claims in the ego frame (``world_to_local_xy``'s compiled
    operations, or claims already local) and the lines of sight (``_origins``' gather, NaN for no claim), and
    returns the largest sender id; a negative or repeated id is refused (-2)."""
    rng = np.random.default_rng(3)
    refused = 0
    for trial in range(300):
        m, s = int(rng.integers(0, 30)), int(rng.integers(0, 5))
        pos = np.column_stack([rng.uniform(-40, 40, (m, 2)), np.zeros(m)])
        if trial % 4 == 0 and m:
            pos[rng.random(m) < 0.2, 0] = np.nan
        ids = rng.choice(np.arange(0, 8), s, replace=False).astype(np.int64)
        src = rng.integers(0, 8, m).astype(np.int64)
        if trial % 10 == 0 and m:
            src[0] = -1
        if trial % 10 == 5 and s > 1:
            ids[1] = ids[0]
        world = rng.uniform(-50, 50, (s, 2))
        pose = Pose(*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi))
        c, sn = np.cos(pose.yaw), np.sin(pose.yaw)
        where = world_to_local_xy(world, pose) if s else np.zeros((0, 2))
        bufs = []
        for to_local in (True, False):
            buf = np.full((2 * m + s, 2), -7.0)
            claims = world if to_local else np.ascontiguousarray(where)
            frame = (float(pose.x), float(pose.y), float(c), float(sn))
            bufs.append((KERNELS.evidence_rows(pos, claims, to_local, *frame, src, ids, buf), buf))
        (top, buf), (top2, buf2) = bufs
        assert top == top2
        if (src < 0).any() or len(set(ids.tolist())) < s:
            assert top == -2
            refused += 1
            continue
        assert top == max([-1, *src.tolist(), *ids.tolist()])
        origin = np.full((m, 2), np.nan)
        for k, sid in enumerate(ids.tolist()):
            origin[src == sid] = where[k]
        ref = np.concatenate([pos[:, :2], where, pos[:, :2] - origin])
        assert ref.tobytes() == buf.tobytes() == buf2.tobytes()
    assert refused > 20


def test_negative_sender_raises_the_same(monkeypatch: pytest.MonkeyPatch) -> None:
    """A negative sender id is refused by the kernel and meets the numpy path's error."""
    rng = np.random.default_rng(5)
    ego = Pose(0.0, 0.0, 0.0)
    senders, received, own, _ = _frame(rng, 1, 0.0, ego)
    senders.obj.source[:] = -1
    view = trust.EgoView(VisibleRegion(), own, ego, (), PlausibilityConfig())
    errors = []
    for compiled in (True, False):
        monkeypatch.setattr(trust, "trust_kernels", lambda c=compiled: KERNELS if c else None)
        with pytest.raises(ValueError) as err:
            trust.MisbehaviourScreen(PlausibilityConfig()).screen(senders, received, own, ego, view, FusionStats(), 0.0)
        errors.append(str(err.value))
    assert errors[0] == errors[1]


def test_screen_keep_equals_the_masks() -> None:
    """``screen_keep`` keeps the rows the numpy path's masks keep (sender checks, then quarantine, then
    probation's contradicted rows), counts them per group as ``np.bincount`` does and the rows the standing
    dropped; a group outside the standing's range is refused."""
    rng = np.random.default_rng(11)
    refused = 0
    for trial in range(400):
        n_g, m = int(rng.integers(1, 6)), int(rng.integers(0, 40))
        group = np.sort(rng.integers(0, n_g, m))
        if trial % 13 == 0 and m:
            group[-1] = [n_g, -1][trial % 2]
        drop, contra = rng.random(m) < [0.0, 0.2, 1.0][trial % 3], rng.random(m) < 0.4
        standing = rng.integers(0, 3, n_g).astype(np.int8)
        keep, counts = np.full(m, -5, np.int64), np.full(n_g, -5, np.int64)
        n, n_los = KERNELS.screen_keep(drop, contra, group, standing, keep, counts)
        if ((group < 0) | (group >= n_g)).any():
            assert (n, n_los) == (-1, 0)
            refused += 1
            continue
        g = np.clip(group, 0, n_g - 1)
        los = ~drop & ((standing[g] == 1) | ((standing[g] == 2) & contra))
        ref = (~drop & ~los).nonzero()[0]
        assert n == ref.size and n_los == int(np.count_nonzero(los))
        assert keep[:n].tolist() == ref.tolist()
        assert counts.tolist() == np.bincount(group[ref], minlength=n_g).tolist()
    assert refused > 10


def test_clear_view_box_prune_keeps_every_crossing() -> None:
    """The clear-view kernel's box prune (edges whose widened box misses the box of a point's rays) skips no
    edge that ``ray_hits`` reports crossed: rays along the axes (boxes of zero width), edges touching a ray's
    box from outside by 0, 1e-12 and 1e-6, edges through a ray's end or the origin, huge, NaN and infinite
    edges, with and without side rays."""
    from refpts_env.fusion.trust import ray_hits

    rng = np.random.default_rng(19)
    hits = 0
    for trial in range(400):
        n = int(rng.integers(1, 6))
        if trial % 2:  # along the axes
            t = rng.choice([-1.0, 1.0], (n, 1)) * rng.uniform(1.0, 40.0, (n, 1)) * np.eye(2)[rng.integers(0, 2, n)]
        else:
            t = rng.integers(-20, 20, (n, 2)).astype(float)
            t[(t == 0).all(axis=1)] = [3.0, 0.0]
        k = rng.integers(0, n, 30)
        off = rng.choice([0.0, 1e-12, -1e-12, 1e-6, -1e-6, 0.5], (30, 2))
        frac = rng.choice([0.0, 1e-9, 0.5, 1.0 - 1e-9, 1.0, 1.0 + 1e-9], (30, 1))
        mid = t[k] * frac + off
        d = rng.normal(0, 1, (30, 2)) * rng.choice([1e-9, 0.1, 2.0, 50.0], (30, 1))
        a, b = mid - d * rng.choice([0.0, 1.0], (30, 1)), mid + d
        if trial % 7 == 0:
            a[0], b[1], a[2] = [np.nan, 1.0], [np.inf, 0.0], [1e300, -1e300]
        hw = float(rng.choice([0.0, 0.9]))
        rng_t = np.hypot(t[:, 0], t[:, 1])
        out = np.empty(n, bool)
        KERNELS.blocked(t, rng_t, hw, a, b, np.full(len(a), -1), np.zeros((0, 2)), 1.0, out)
        side = np.column_stack([-t[:, 1], t[:, 0]]) / np.maximum(rng_t, 1e-9)[:, None] * hw
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            ref = ray_hits(np.concatenate([t, t + side, t - side]), a, b).reshape(3, n, -1).any(axis=(0, 2))
        np.testing.assert_array_equal(out, ref)
        hits += int(ref.sum())
    assert hits > 100


def test_ellipse_gate_prefilter_keeps_every_detection_inside() -> None:
    """``near_along_any``'s distance prefilter (detections beyond the larger semi-axis skipped) gives
    ``_near_along``'s answer: detections exactly on the ellipse's axes and just inside or outside it, lines of
    sight of length 0, below 1e-9 (a shorter direction vector: no prefilter), NaN and infinite, huge
    coordinates, tolerances of 0."""
    rng = np.random.default_rng(23)
    inside = 0
    for trial in range(400):
        m, n = int(rng.integers(1, 20)), int(rng.integers(1, 20))
        xy = rng.integers(-6, 6, (m, 2)).astype(float)
        own = xy[rng.integers(0, m, n)] + rng.choice([0.0, 1.0, 2.0, 2.0 + 1e-12, 2.5, 3.0], (n, 1)) * np.eye(2)[
            rng.integers(0, 2, n)
        ] * rng.choice([-1.0, 1.0], (n, 1))
        los = rng.integers(-30, 30, (m, 2)).astype(float) * rng.choice([1.0, 1e-10, 0.0, 1e-300], (m, 1))
        if trial % 5 == 0:
            los[0], own[0] = [np.nan, 1.0], [np.inf, 0.0]
        if trial % 9 == 0:
            xy[-1], own[-1] = [1e200, -1e200], [-1e200, 1e200]
        cfg = PlausibilityConfig(
            trust_gate_m=float(rng.choice([1.0, 2.0])),
            range_tol_frac=float(rng.choice([0.0, 0.1])),
            cross_tol_frac=float(rng.choice([0.0, 0.05])),
        )
        with np.errstate(over="ignore", invalid="ignore"):
            origin = xy - los
            los = xy - origin  # (the line of sight as _near_along computes it)
            ref = trust._near_along(xy, own, origin, cfg).any(axis=1)
        r = np.hypot(los[:, 0], los[:, 1])
        out = np.empty(m, bool)
        KERNELS.near_along_any(xy, own, los, r, cfg.trust_gate_m, cfg.range_tol_frac, cfg.cross_tol_frac, out)
        np.testing.assert_array_equal(out, ref)
        inside += int(ref.sum())
    assert inside > 200


def test_group_sources_compiled_equals_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """``_group_sources`` through ``group_sources`` gives the numpy path's senders, None where a group's rows
    name several, and the same error where a group or a first row is not an index (negative groups, a group
    past the last, sizes past the rows, empty groups at the end)."""
    rng = np.random.default_rng(29)
    kinds = Counter()
    for trial in range(500):
        n_g = int(rng.integers(1, 6))
        sizes = rng.integers(0 if trial % 4 == 0 else 1, 6, n_g)
        group = np.repeat(np.arange(n_g), sizes)
        m = int(group.size)
        src = rng.choice(np.arange(0, 20), n_g, replace=False)[group].astype(np.int64)
        if trial % 3 == 0 and m:
            src[int(rng.integers(m))] = 99  # another sender in some group
        if trial % 7 == 0 and m:
            group[int(rng.integers(m))] = int(rng.choice([-1, -n_g, n_g, -n_g - 1]))
        if trial % 11 == 0:
            sizes[-1] += 2  # (sizes past the rows: the last group's first row may not exist)
        senders = Senders(_objs(rng, np.zeros((m, 2)), src), group, sizes.tolist(), np.ones(n_g, bool),
                          np.ones(n_g, bool), [None] * n_g)  # fmt: skip
        got = []
        for compiled in (True, False):
            monkeypatch.setattr(trust, "trust_kernels", lambda c=compiled: KERNELS if c else None)
            try:
                got.append(trust._group_sources(senders, src))
            except IndexError as err:
                got.append(("IndexError", str(err)))
        assert got[0] == got[1]
        kinds["error" if isinstance(got[1], tuple) else "none" if got[1] is None else "senders"] += 1
    assert all(kinds[k] > 20 for k in ("error", "none", "senders")), kinds
