"""Constant-velocity Kalman tracker: identity, velocity priors, size-aware association, life cycle."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.config import ConfigError, build
from refpts_env.kernels import kalman_kernels
from refpts_env.tracking import Tracker, TrackerConfig, cv_model, predict, update
from refpts_env.tracking.gating import near_pairs, within
from refpts_env.tracking.kalman import mahalanobis2, matmul, predict_numpy, solve_spd, update_numpy
from refpts_env.types import ObjectSet

CAR = (4.5, 1.9, 1.6)
DT = 0.2


def dets(xy, vel=None, size=CAR, score=0.9, cls=0, gt=None) -> ObjectSet:
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    return ObjectSet(
        pos=np.column_stack([xy, np.zeros(n)]),
        vel=np.zeros((n, 2)) if vel is None else np.asarray(vel, float).reshape(n, 2),
        size=np.tile(np.asarray(size, float), (n, 1)) if np.ndim(size) == 1 else np.asarray(size, float),
        yaw=np.zeros(n),
        score=np.broadcast_to(np.asarray(score, float), (n,)),
        cls=np.broadcast_to(np.asarray(cls), (n,)),
        gt_id=gt,
    )


def test_config_build_and_errors():
    cfg = build(TrackerConfig, {"gate": "mahalanobis", "n_confirm": 3})
    assert cfg.gate == "mahalanobis" and cfg.n_confirm == 3
    with pytest.raises(ConfigError, match=r"tracker\.gate_m"):
        TrackerConfig(gate_m=-1.0)
    with pytest.raises(ConfigError, match=r"tracker\.n_confirm must be an integer"):
        TrackerConfig(n_confirm=1.5)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="unknown key"):
        build(TrackerConfig, {"gates": 1})


def test_kalman_update_exact_scalar_case():
    x = np.array([[0.0, 0.0, 0.0, 0.0]])
    p = np.diag([4.0, 4.0, 1.0, 1.0])[None]
    x2, p2 = update(x, p, np.array([[2.0, -2.0]]), np.eye(2))
    np.testing.assert_allclose(x2[0], [1.6, -1.6, 0.0, 0.0])  # gain 4 / (4 + 1)
    np.testing.assert_allclose(np.diag(p2[0]), [0.8, 0.8, 1.0, 1.0])
    f, q = cv_model(0.5, 2.0)
    x3, p3 = predict(np.array([[1.0, 2.0, 4.0, -2.0]]), np.zeros((1, 4, 4)), f, q)
    np.testing.assert_allclose(x3[0], [3.0, 1.0, 4.0, -2.0])
    assert p3[0, 0, 0] == pytest.approx(0.5**4 / 4 * 4.0) and p3[0, 2, 2] == pytest.approx(0.25 * 4.0)


def test_blas_free_products_and_solve_match_numpy_within_rounding():
    """``matmul`` and ``solve_spd`` (fixed-order elementwise arithmetic) are numpy's ``@`` and
    ``linalg.solve`` up to rounding, on covariance-like inputs of every tracker shape."""
    rng = np.random.default_rng(3)
    for n in (0, 1, 5, 40):
        a = rng.normal(size=(n, 4, 4))
        p = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(4)
        f, _ = cv_model(0.2, 3.0)
        for x, y in ((f, p), (p, f.T), (p, p), (rng.normal(size=(n, 1, 4)), f.T), (p[:, :, :2], np.eye(2))):
            np.testing.assert_allclose(matmul(x, y), x @ y, rtol=1e-13, atol=1e-13)
        for k in (2, 4):
            s = p[:, :k, :k] + np.eye(k)
            b = rng.normal(size=(n, k, 4))
            got = solve_spd(s, b)
            np.testing.assert_allclose(got, np.linalg.solve(s, b), rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(matmul(s, got), b, rtol=1e-10, atol=1e-12)  # it solves the system
    d = rng.normal(size=(7, 2))
    a = rng.normal(size=(7, 2, 2))
    s2 = a @ np.swapaxes(a, 1, 2) + np.eye(2)
    np.testing.assert_allclose(mahalanobis2(d, s2), np.einsum("pi,pij,pj->p", d, np.linalg.inv(s2), d), rtol=1e-12)
    # Index-order sums, each product and sum rounded once: exactly this expression, in floats.
    x, y = rng.normal(size=(1, 3)), rng.normal(size=(3, 1))
    assert matmul(x, y)[0, 0] == (x[0, 0] * y[0, 0] + x[0, 1] * y[1, 0]) + x[0, 2] * y[2, 0]


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_kalman_gives_the_numpy_bits():
    """The compiled predict and update equal the numpy ones bit for bit: covariance-like and arbitrary
    inputs, signed zeros, huge and tiny scales, every measurement size, no track at all."""
    rng = np.random.default_rng(11)
    f, q = cv_model(0.2, 3.0)
    for n in (0, 1, 3, 64):
        for scale in (1.0, 1e-150, 1e150):
            a = rng.normal(size=(n, 4, 4))
            p = (a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(4)) * scale
            x = rng.normal(0.0, 30.0, (n, 4))
            x[: n // 2, 2:] = -0.0  # tracks born at rest, as signed zeros
            got, want = predict(x, p, f, q), predict_numpy(x, p, f, q)
            assert got[0].tobytes() == want[0].tobytes() and got[1].tobytes() == want[1].tobytes()
            for k, r in ((2, np.eye(2) * 0.25), (4, np.diag([0.25, 0.25, 1.0, 1.0]))):
                z = x[:, :k] + rng.normal(0.0, 1.0, (n, k))
                if n:
                    z[0] = x[0, :k]  # a zero innovation
                got, want = update(x, p, z, r), update_numpy(x, p, z, r)
                assert got[0].tobytes() == want[0].tobytes(), (n, scale, k)
                assert got[1].tobytes() == want[1].tobytes(), (n, scale, k)
    # Views and non-contiguous inputs (as the tracker passes them) give the same bits.
    p = np.tile(np.eye(4), (6, 1, 1)) * 2.0
    x = rng.normal(size=(12, 4))[::2]
    z = rng.normal(size=(6, 4))[:, :2]
    assert update(x, p, z, np.eye(2))[1].tobytes() == update_numpy(x, p, z, np.eye(2))[1].tobytes()


def test_constant_velocity_stable_id_and_velocity_converges():
    rng = np.random.default_rng(1)
    tr = Tracker()
    v = np.array([8.0, 4.0])
    ids, vel = [], None
    for k in range(30):
        xy = np.array([5.0, -3.0]) + v * k * DT + rng.normal(0, 0.2, 2)
        out = tr.update(dets([xy], gt=[42]), False, k * DT)
        assert len(out) == 1
        ids.append(int(out.ids[0]))
        vel = out.objects.vel[0]
        if k == 0:
            assert not out.confirmed[0] and out.objects.score[0] == pytest.approx(0.45)  # tentative, scaled
        if k == 1:
            assert out.confirmed[0]
    assert set(ids) == {0}
    assert np.linalg.norm(vel - v) < 0.6
    assert out.objects.yaw[0] == pytest.approx(np.arctan2(vel[1], vel[0]))
    assert out.objects.gt_id[0] == 42 and out.hits[0] == 30 and out.age_s[0] == pytest.approx(29 * DT)


def test_supplied_velocity_survives_missed_frame():
    """The paper's Fig. 4: a V2V-introduced object with velocity is predicted correctly and survives."""
    v = np.array([15.0, 0.0])

    def run(has_vel: bool):
        tr = Tracker()
        t0 = tr.update(dets([[0.0, 0.0]], vel=[v]), np.array([has_vel]), 0.0)
        t1 = tr.update(ObjectSet.empty(), np.zeros(0, bool), DT)  # missed detection: coast
        t2 = tr.update(dets([v * 2 * DT]), np.array([False]), 2 * DT)  # seen again by the ego
        return t0, t1, t2

    w0, w1, w2 = run(True)
    assert w1.objects.pos[0, 0] == pytest.approx(3.0)  # predicted where the object is
    np.testing.assert_allclose(w1.objects.vel[0], v)
    assert list(w2.ids) == list(w0.ids) and w2.confirmed[0] and w2.hits[0] == 2
    _, n1, n2 = run(False)
    assert n1.objects.pos[0, 0] == pytest.approx(0.0)  # lags 3.0 m behind: outside nuScenes' 2 m match
    assert list(n2.ids) == [1] and not n2.confirmed[0]  # the first track died; a new one starts over
    assert w1.misses[0] == 1 and n1.misses[0] == 1


def test_size_inconsistent_association_avoided():
    def run(has_size: bool):
        tr = Tracker()
        for k in range(3):
            tr.update(dets([[0.0, 0.0]]), False, k * DT)
        big_and_car = dets([[0.5, 0.0], [2.0, 0.0]], size=np.array([(12.0, 2.9, 3.9), CAR]), gt=[7, 8])
        return tr.update(big_and_car, False, 3 * DT, has_size=np.array([has_size, has_size]))

    out = run(True)
    old = out.ids == 0
    assert out.objects.gt_id[old][0] == 8  # the car-sized detection continues the car track
    out = run(False)
    assert out.objects.gt_id[out.ids == 0][0] == 7  # nearest wins when size is unknown


def test_class_gating():
    tr = Tracker()
    tr.update(dets([[0.0, 0.0]], cls=0), False, 0.0)
    out = tr.update(dets([[0.3, 0.0]], cls=6, size=(0.7, 0.7, 1.8)), False, DT)
    assert sorted(out.ids.tolist()) == [0, 1]


def test_coasting_and_death():
    cfg = TrackerConfig(max_misses=3, coast_score_decay=0.5)
    tr = Tracker(cfg)
    for k in range(3):
        tr.update(dets([[k * 2.0, 0.0]], score=0.8), False, k * DT)
    scores = []
    for k in range(3, 7):
        out = tr.update(ObjectSet.empty(), False, k * DT)
        scores.append(out.objects.score.tolist())
    assert scores[:3] == [[pytest.approx(0.4)], [pytest.approx(0.2)], [pytest.approx(0.1)]]
    assert scores[3] == []  # fourth miss > max_misses
    assert tr.num_tracks == 0
    tr2 = Tracker(TrackerConfig(report_coasting=False))
    tr2.update(dets([[0.0, 0.0]]), False, 0.0)
    tr2.update(dets([[0.0, 0.0]]), False, DT)
    assert len(tr2.update(ObjectSet.empty(), False, 2 * DT)) == 0 and tr2.num_tracks == 1


def test_report_confirmed_only():
    tr = Tracker(TrackerConfig(report="confirmed"))
    assert len(tr.update(dets([[0.0, 0.0]]), False, 0.0)) == 0
    assert len(tr.update(dets([[0.1, 0.0]]), False, DT)) == 1


def test_mahalanobis_gate():
    def run(gate: str, miss_m: float):
        tr = Tracker(TrackerConfig(gate=gate, gate_m=10.0))  # type: ignore[arg-type]
        for k in range(5):
            out = tr.update(dets([[10.0 * k * DT, 0.0]]), False, k * DT)
        assert out.ids.tolist() == [0]
        return sorted(tr.update(dets([[10.0 - miss_m, 0.0]]), False, 5 * DT).ids.tolist())

    assert run("mahalanobis", 1.0) == [0]
    assert run("mahalanobis", 4.0) == [0, 1]  # 4 m off a converged track: outside the chi2 gate
    assert run("euclidean", 4.0) == [0]  # the plain 10 m gate takes it


def test_deterministic_and_ignores_gt_id():
    def run(gt_seed: int):
        rng = np.random.default_rng(3)
        gt_rng = np.random.default_rng(gt_seed)
        tr = Tracker()
        outs = []
        for k in range(15):
            xy = np.array([[0.0, 0.0], [0.0, 6.0], [20.0, 3.0]]) + np.array([[10, 0], [8, 0], [-5, 1]]) * k * DT
            keep = rng.random(3) < 0.8
            d = dets(xy[keep] + rng.normal(0, 0.3, (int(keep.sum()), 2)), gt=gt_rng.integers(0, 99, int(keep.sum())))
            outs.append(tr.update(d, False, k * DT))
        return outs

    a, b, c = run(0), run(0), run(1)
    for x, y, z in zip(a, b, c, strict=True):
        np.testing.assert_array_equal(x.ids, y.ids)
        np.testing.assert_array_equal(x.objects.pos, y.objects.pos)
        np.testing.assert_array_equal(x.objects.gt_id, y.objects.gt_id)
        np.testing.assert_array_equal(x.ids, z.ids)  # different gt ids, same tracking
        np.testing.assert_array_equal(x.objects.pos, z.objects.pos)
    assert len(a[-1]) == 3


def test_empty_inputs_and_errors():
    tr = Tracker()
    out = tr.update(ObjectSet.empty(), np.zeros(0, bool), 0.0)
    assert len(out) == 0 and out.objects.pos.shape == (0, 3)
    out = tr.update(dets([[1.0, 2.0]]), np.array([False]), DT)
    assert out.ids.tolist() == [0]
    with pytest.raises(ValueError, match="backwards"):
        tr.update(ObjectSet.empty(), False, 0.0)
    with pytest.raises(ValueError, match="has_vel"):
        tr.update(dets([[1.0, 2.0]]), np.array([True, False]), DT)
    with pytest.raises(ValueError, match="non-finite"):
        tr.update(dets([[np.nan, 2.0]]), False, DT)
    tr.reset()
    assert tr.update(dets([[1.0, 2.0]]), False, 0.0).ids.tolist() == [0]


def test_birth_exclusion_drops_a_second_report_of_a_tracked_object_only():
    """A V2V leftover next to a track updated this frame is a duplicate; farther ones are new objects."""

    def run(excl: float, second_x: float, v2v: bool = True) -> int:
        tr = Tracker(TrackerConfig(birth_exclusion_m=excl))
        tr.update(dets([[0.0, 0.0]]), False, 0.0)
        # the tracked car again, plus a second (noisier) report of it or a car in the next lane
        out = tr.update(dets([[0.1, 0.0], [0.1 + second_x, 0.0]]), False, DT, from_v2v=np.array([False, v2v]))
        return len(out)

    assert TrackerConfig().birth_exclusion_m == 3.0
    assert run(3.0, 2.8) == 1  # 2.8 m from the updated track: the same car, no new track
    assert run(3.0, 3.3) == 2  # beyond 3 m (a car side by side in a 3.2-3.5 m lane): a new track
    assert run(0.0, 2.8) == 2  # disabled: the duplicate starts a track
    assert run(3.0, 2.8, v2v=False) == 2  # the ego's own detections are never duplicates of each other
    # only tracks updated *this* frame exclude: a coasting track's neighbourhood stays open
    tr = Tracker(TrackerConfig(birth_exclusion_m=3.0, gate_m=1.0, unknown_vel_gate_mps=0.0))
    tr.update(dets([[0.0, 0.0]]), False, 0.0)
    out = tr.update(dets([[2.0, 0.0]]), False, DT, from_v2v=True)  # outside the 1 m gate: the old track coasts
    assert len(out) == 2


def test_v2v_only_tentative_tracks_hidden_when_configured():
    """With report_v2v_tentative off, a track only V2V points support shows once confirmed; own-sensor ones at once."""
    tr = Tracker(TrackerConfig(report_v2v_tentative=False))
    two = dets([[0.0, 0.0], [0.0, 20.0]])
    out = tr.update(two, False, 0.0, from_v2v=np.array([False, True]))
    assert out.objects.pos[:, 1].tolist() == [0.0]  # the V2V-only tentative track is not reported
    assert tr.num_tracks == 2  # but it is kept
    out = tr.update(dets([[0.0, 0.0], [0.0, 20.0]]), False, DT, from_v2v=np.array([False, True]))
    assert sorted(out.objects.pos[:, 1].round(3).tolist()) == [0.0, 20.0]  # confirmed by a second frame
    # the default reports tentative V2V tracks (ranked low by the tentative score scale)
    tr = Tracker()
    out = tr.update(two, False, 0.0, from_v2v=np.array([False, True]))
    assert len(out) == 2
    with pytest.raises(ValueError, match="from_v2v"):
        tr.update(two, False, DT, from_v2v=np.array([True]))


def test_v2v_only_tracks_rank_low_until_corroborated():
    """v2v_tentative_score_scale applies to V2V-only tracks with fewer than v2v_min_hits hits only."""
    tr = Tracker(TrackerConfig(v2v_tentative_score_scale=0.3, v2v_min_hits=3))
    scores = []
    for k in range(4):
        out = tr.update(dets([[0.0, 0.0], [0.0, 20.0]], score=0.8), False, k * DT, from_v2v=np.array([False, True]))
        o = np.argsort(out.objects.pos[:, 1])
        scores.append(out.objects.score[o].round(6).tolist())
    # own track: 0.8 * 0.5 while tentative, then 0.8; V2V-only: also x 0.3 until its third hit
    assert scores == [[0.4, 0.12], [0.8, 0.24], [0.8, 0.8], [0.8, 0.8]]
    with pytest.raises(ConfigError, match="v2v_min_hits"):
        TrackerConfig(v2v_min_hits=0)


@pytest.mark.parametrize("seed", range(4))
def test_candidate_pair_search_never_misses_a_pair_within_the_radius(seed):
    """The tracker's sweep (a radius per track) keeps every pair closer than that track's radius."""
    rng = np.random.default_rng(seed)
    for na, nb, side in ((5, 7, 30.0), (150, 120, 200.0), (300, 300, 60.0), (40, 400, 2000.0)):
        a, b = rng.uniform(0, side, (na, 2)), rng.uniform(0, side, (nb, 2))
        if seed % 2:
            b[:, 0] = b[:, 1] * 0.01  # spread along y: the sweep runs along y instead of x
        radius = rng.uniform(1.0, 6.0, na)
        i, j = near_pairs(a, b, radius)
        assert np.all(np.diff(i) >= 0)  # rows ascending
        d = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
        want = set(zip(*np.nonzero(d < radius[:, None]), strict=True))
        got = set(zip(i.tolist(), j.tolist(), strict=True))
        assert want <= got and len(got) == i.size
        # within(): the points of b closer than a common radius to some point of a (root of summed squares).
        near = within(a, b, 3.0)
        d2 = np.sqrt((a[:, None, 0] - b[None, :, 0]) ** 2 + (a[:, None, 1] - b[None, :, 1]) ** 2)
        assert set(near.tolist()) == set(np.nonzero((d2 < 3.0).any(axis=0))[0].tolist())


def test_lagging_detection_without_velocity_is_compensated_by_the_track_velocity():
    """A detection 0.3 s old and without a velocity lies 3 m behind a 10 m/s track: brought forward, it matches."""
    for compensate, n_tracks in ((True, 1), (False, 2)):
        tr = Tracker(TrackerConfig(compensate_age=compensate))
        tr.update(dets([[0.0, 0.0]], vel=[[10.0, 0.0]]), True, 0.0)
        late = dets([[-1.0, 0.0]]).updated(age=np.array([0.3]))  # where the object was at t = -0.1
        out = tr.update(late, False, DT)
        assert len(out) == n_tracks
        if compensate:
            assert out.ids.tolist() == [0] and out.hits.tolist() == [2]
            assert out.objects.pos[0, 0] == pytest.approx(2.0, abs=0.3)  # updated near the true position


def test_wide_gate_takes_only_what_nearby_tracks_leave():
    """A track born without a velocity reaches far for its second detection, after the normal gates."""
    for wide, n_tracks in ((40.0, 2), (0.0, 3)):
        tr = Tracker(TrackerConfig(unknown_vel_gate_mps=wide))
        tr.update(dets([[0.0, 0.0], [8.0, 0.0]], vel=[[0.0, 0.0], [0.0, 0.0]]), np.array([False, True]), 0.0)
        # (6, 0) is 2 m from the known-velocity track and 6 m from the young one: the near track keeps it;
        # (-7, 0) is only in the young track's wide gate (2.5 + 40 * 0.2 m).
        out = tr.update(dets([[6.0, 0.0], [-7.0, 0.0]]), False, DT)
        assert len(out) == n_tracks
        if wide:
            assert out.ids.tolist() == [0, 1] and out.hits.tolist() == [2, 2]
            assert out.objects.pos[1, 0] == pytest.approx(6.0, abs=1.0)
            assert out.objects.pos[0, 0] < -3.0


def _path(module: str, compiled: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run ``refpts_env.tracking.<module>`` on its compiled kernels (skip without numba) or on numpy."""
    from refpts_env.tracking import gating, tracker

    if not compiled:
        monkeypatch.setattr(gating if module == "gating" else tracker, "kalman_kernels", lambda: None)
    elif kalman_kernels() is None:
        pytest.skip("numba not installed")


def _clutter_run(seed: int, cfg: TrackerConfig) -> list[tuple]:
    """Tracks of a random crowded scene (objects close together, misses, clutter, lag, sizes of mixed realness,
    classes), every reported array, frame by frame; at most 400 track-detection pairs (the dense gate)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 14))
    xy = rng.uniform(0.0, 25.0, (n, 2))
    vel = rng.normal(0.0, 6.0, (n, 2))
    size = np.column_stack([rng.uniform(1.0, 6.0, n), rng.uniform(0.5, 2.5, n), np.full(n, 1.6)])
    cls = rng.integers(0, 3, n)
    tr = Tracker(cfg)
    out = []
    for k in range(25):
        xy = xy + vel * DT
        seen = rng.random(n) < 0.85
        m = int(seen.sum())
        k_fp = int(rng.integers(0, 3))
        pos = np.concatenate([xy[seen] + rng.normal(0.0, 0.4, (m, 2)), rng.uniform(0.0, 25.0, (k_fp, 2))])
        if len(pos) * max(tr.num_tracks, 1) > 400:
            pos = pos[: 400 // max(tr.num_tracks, 1)]
        q = len(pos)
        sz = np.concatenate([size[seen], np.tile(CAR, (k_fp, 1))])[:q] * rng.choice([1.0, 1.8], (q, 1))
        d = dets(pos, vel=np.concatenate([vel[seen], np.zeros((k_fp, 2))])[:q], size=sz,
                 cls=np.concatenate([cls[seen], np.zeros(k_fp, int)])[:q])  # fmt: skip
        d = d.updated(age=rng.choice([0.0, 0.0, 0.1], q))
        hv = rng.random(q) < 0.5 if seed % 2 else False
        hs = rng.random(q) < 0.7 if seed % 3 else True
        d = d.updated(gt_id=rng.integers(0, 99, q), source=rng.integers(0, 4, q).astype(np.int16))
        fv = rng.random(q) < 0.4 if seed % 5 else False
        t = tr.update(d, hv, k * DT, hs, fv)
        o = t.objects
        arrays = [getattr(o, f).tobytes() for f in ("pos", "vel", "size", "yaw", "score", "cls", "gt_id", "source")]
        out.append(
            (t.ids.tolist(), t.hits.tolist(), t.misses.tolist(), t.confirmed.tolist(), t.age_s.tobytes(), *arrays)
        )
    return out


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("part", ["gating", "tracker"])
@pytest.mark.parametrize("seed", range(12))
def test_compiled_tracker_parts_give_the_numpy_tracks(seed: int, part: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The dense gate (tracking._kernels.gate_dense: size costs and size gating, class gating, young tracks'
    wide gates, conflicts left to the assignment) and the matched tracks' bookkeeping (bookkeep: real and
    default sizes, V2V-only hits) compiled give the numpy tracks, every reported array bit for bit."""
    from refpts_env.tracking import gating, tracker

    cfg = TrackerConfig(
        class_gating=bool(seed % 2),
        unknown_vel_gate_mps=20.0 if seed % 4 < 2 else 0.0,
        report_v2v_tentative=seed % 3 != 1,  # own hits decide what is reported, and how V2V-only tracks score
        v2v_tentative_score_scale=0.5,
        v2v_min_hits=4,
        n_confirm=3,
    )
    compiled = _clutter_run(seed, cfg)
    monkeypatch.setattr(gating if part == "gating" else tracker, "kalman_kernels", lambda: None)
    assert _clutter_run(seed, cfg) == compiled


def _life_cycle_run(seed: int, cfg: TrackerConfig) -> list[tuple]:
    """Births, deaths and their boundaries, every reported array and the next id, frame by frame: scores exactly at
    ``birth_min_score``, V2V-only leftovers exactly at and just inside ``birth_exclusion_m`` from a matched track
    (dyadic coordinates: exact distances), tracks missing past their limits, empty frames, ages NaN, -0.0 and
    negative, yaws outside (-pi, pi] and exactly pi for slow tracks, coordinates with -0.0."""
    rng = np.random.default_rng(seed)
    tr = Tracker(cfg)
    out = []
    anchors = np.array([[0.0, 0.0], [20.0, 0.0], [0.0, 20.0]])
    r = cfg.birth_exclusion_m
    for k in range(30):
        if k % 9 == 8:
            pos = np.zeros((0, 2))
        else:
            keep = rng.random(len(anchors)) < 0.8
            pos = anchors[keep] + (0.0 if k < 2 else rng.choice([0.0, 0.25], (int(keep.sum()), 2)))
            # Leftovers next to anchor 0 (matched or not): exactly at the exclusion radius, just inside, far away.
            pos = np.vstack([pos, [[r, 0.0], [0.0, np.nextafter(r, 0.0)], [-0.0, -r], [50.0 + k, -0.0]]])
            pos = pos[rng.random(len(pos)) < 0.85]
        q = len(pos)
        d = dets(pos, vel=rng.choice([0.0, 1.5, -0.0], (q, 2)), score=rng.choice([0.0, 0.25, 0.5, 0.9], q))
        yaw = rng.choice([0.0, np.pi, -np.pi, 4.0, -3.5, 1.0], q)
        age = rng.choice([0.0, -0.0, 0.1, -0.1, np.nan], q) if seed % 2 else np.zeros(q)
        d = d.updated(yaw=yaw, age=age, gt_id=rng.integers(0, 99, q), source=rng.integers(0, 4, q).astype(np.int16))
        hv = rng.random(q) < 0.5 if seed % 3 else bool(seed % 4)
        fv = rng.random(q) < 0.6 if seed % 4 else True
        t = tr.update(d, hv, k * DT, rng.random(q) < 0.7, fv)
        o = t.objects
        arrays = [getattr(o, f).tobytes() for f in ("pos", "vel", "size", "yaw", "score", "cls", "gt_id", "source")]
        out.append((t.ids.tolist(), t.hits.tolist(), t.misses.tolist(), t.confirmed.tolist(), t.age_s.tobytes(),
                    o.age.tobytes(), tr._next_id, *arrays))  # fmt: skip
    return out


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("seed", range(16))
def test_compiled_life_cycle_gives_the_numpy_tracks(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled prediction in place, ``fwd`` (forward), matched update (update_matched), misses and deletions
    (age_misses), births (birth_rows, rebuild) and the report's yaw (report_yaw) give the numpy tracks bit for
    bit, over configurations that move each boundary (one hit confirms; no age compensation; no detected
    velocity in the filter; no exclusion; a birth score threshold; no coasting)."""
    from refpts_env.tracking import gating, tracker

    cfg = TrackerConfig(
        n_confirm=1 if seed % 4 == 0 else 2,
        max_misses=int(seed % 3),
        max_misses_tentative=int(seed % 2),
        compensate_age=seed % 5 != 1,
        use_det_velocity=seed % 6 != 2,
        birth_exclusion_m=0.0 if seed % 7 == 3 else 2.5,
        birth_min_score=0.25 if seed % 2 else 0.0,
        report_coasting=seed % 8 != 5,
        yaw_min_speed=1.0,
    )
    compiled = _life_cycle_run(seed, cfg)
    for module in (gating, tracker):
        monkeypatch.setattr(module, "kalman_kernels", lambda: None)
    assert _life_cycle_run(seed, cfg) == compiled


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_forward_and_report_yaw_match_numpy_on_edge_values() -> None:
    """forward: ``np.maximum(age, 0.0)`` (NaN kept, -0.0 to +0.0), ``pos + where(hv, vel * age, 0.0)`` and
    ``lagged``; report_yaw: ``_wrap_angle(where(speed > min, heading, yaw))``, its general path signalled."""
    from refpts_env.tracking.tracker import _wrap_angle

    k = kalman_kernels()
    rng = np.random.default_rng(0)
    edge = np.array([0.0, -0.0, np.nan, -0.1, 0.1, np.inf, 1e-300])
    for n in (0, 1, 3, 17):
        for hv_any in (False, True):
            for comp in (False, True):
                pos, vel = rng.choice([0.0, -0.0, 1.5, -2.25], (n, 3)), rng.choice([0.0, -0.0, 3.0], (n, 2))
                age_in, hv = rng.choice(edge, n), (rng.random(n) < 0.5) & hv_any
                age = np.maximum(age_in, 0.0) if comp else np.zeros(n)
                with np.errstate(invalid="ignore"):  # inf * 0
                    fwd = pos[:, :2] + (np.where(hv[:, None], vel * age[:, None], 0.0) if hv_any else 0.0)
                lagged = bool(np.count_nonzero(age[~hv]))
                got_age, got_fwd = np.empty(n), np.empty((n, 2))
                assert k.forward(pos, vel, age_in, hv, hv_any, comp, got_age, got_fwd) == lagged
                assert got_age.tobytes() == age.tobytes() and got_fwd.tobytes() == fwd.tobytes()
        speed = rng.choice([0.0, 1.0, np.nextafter(1.0, 2.0), 5.0], n)
        heading = rng.uniform(-np.pi, np.pi, n)
        for yaw in (rng.choice([0.0, -0.0, np.pi, 1.0], n), rng.choice([np.pi, -np.pi, 4.0, np.nan, 2.0], n)):
            pre = np.where(speed > 1.0, heading, yaw)
            got = np.empty(n)
            inside = k.report_yaw(speed, heading, yaw, 1.0, got)
            b = np.pi - pre
            assert inside == bool(n == 0 or (b.min() >= 0.0 and b.max() < 2.0 * np.pi))
            assert got.tobytes() == (_wrap_angle(pre) if inside else pre).tobytes()


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_birth_rows_and_age_misses_match_numpy() -> None:
    """birth_rows: the unmatched rows at or above the score threshold, less the V2V-only ones ``within`` the
    exclusion radius of a matched track (ties at the radius kept); age_misses: misses, limits and kept count;
    young_gate: the young tracks' wide gates."""
    k = kalman_kernels()
    rng = np.random.default_rng(1)
    for trial in range(300):
        nt, nd = int(rng.integers(0, 8)), int(rng.integers(0, 9))
        x = rng.choice([0.0, 0.5, 1.0, 2.0, -0.0], (nt, 4))
        fwd = rng.choice([0.0, 0.5, 1.0, 2.0, 3.0], (nd, 2))
        ti = np.sort(rng.choice(nt, min(nt, int(rng.integers(0, nd + 1))), replace=False)).astype(np.int64)
        di = rng.choice(nd, ti.size, replace=False).astype(np.int64)
        score, fv = rng.choice([0.0, 0.25, 0.5], nd), rng.random(nd) < 0.6
        radius, exclude = float(rng.choice([0.5, 1.0, 2.0])), bool(trial % 3)
        new = np.ones(nd, bool)
        new[di] = False
        new &= score >= 0.25
        if exclude and ti.size and (new & fv).any():
            cand = np.flatnonzero(new & fv)
            new[cand[within(x[ti, :2], fwd[cand], radius)]] = False
        got = np.empty(nd, np.int64)
        m = k.birth_rows(nd, di, score, 0.25, fv, exclude and ti.size > 0, radius, x, ti, fwd, got)
        assert got[:m].tolist() == np.flatnonzero(new).tolist()
        misses, confirmed = rng.integers(0, 4, nt), rng.random(nt) < 0.5
        want = misses + 1
        want[ti] = 0
        keep_want = want <= np.where(confirmed, 2, 1)
        keep = np.empty(nt, bool)
        assert k.age_misses(ti, misses, confirmed, 2, 1, keep) == int(keep_want.sum())
        assert misses.tolist() == want.tolist() and keep.tolist() == keep_want.tolist()
        hits, born_vel = rng.integers(1, 3, nt), rng.random(nt) < 0.5
        young = (hits == 1) & ~born_vel & (misses == 0)
        gate = np.empty(nt)
        assert k.young_gate(hits, born_vel, misses, 2.5, 2.5 + 40.0 * 0.1, gate) == bool(young.any())
        assert gate.tobytes() == np.where(young, 2.5 + 40.0 * 0.1, 2.5).tobytes()


def _conflict_run(seed: int) -> list[tuple]:
    """Objects packed within a metre, sizes within the ratio limit: every frame's pairs conflict and the size
    cost (length and width differing) decides the assignment; detections exactly at the gate and exactly at
    ``gate_m`` from a young track's prediction (the boundaries)."""
    rng = np.random.default_rng(seed)
    n = 6
    tr = Tracker(TrackerConfig(unknown_vel_gate_mps=10.0, size_weight=3.0))
    out = []
    base = np.column_stack([-0.5 * np.arange(n), 0.25 * np.arange(n)])  # on a dyadic grid, track 0 easternmost
    for k in range(8):
        sz = np.column_stack([rng.uniform(2.0, 3.9, n), rng.uniform(1.0, 1.9, n), np.full(n, 1.6)])
        pos = base if k == 0 else base + rng.uniform(-0.3, 0.3, (n, 2))
        if k == 1:
            # Track 0 was born at rest: predicted where it was born. Exactly gate_m (2.5 m: a 3-4-5 triangle) from
            # it, a detection inside its young wide gate (2.5 + 10 * 0.2 m), and one exactly at that gate (4.5 m).
            pos = np.vstack([pos[1:], [[1.5, 2.0], [4.5, 0.0]]])
            sz = np.vstack([sz[1:], [CAR, CAR]])
        t = tr.update(dets(pos, size=sz), False, k * DT)
        o = t.objects
        out.append((t.ids.tolist(), o.pos[:, :2].tolist(), o.size.tobytes(), t.hits.tolist()))
    return out


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("seed", range(6))
def test_compiled_dense_gate_resolves_conflicts_by_size_as_numpy(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    from refpts_env.tracking import gating

    compiled = _conflict_run(seed)
    monkeypatch.setattr(gating, "kalman_kernels", lambda: None)
    assert _conflict_run(seed) == compiled


@pytest.mark.parametrize("compiled", [True, False])
def test_a_detection_exactly_at_the_gate_is_outside_it(compiled: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """``dist < gate``, strictly, on both paths: the normal gate (2.5 m) and a young track's wide one (4.5 m)."""
    _path("gating", compiled, monkeypatch)
    for wide, at in ((0.0, 2.5), (10.0, 4.5)):
        for dx in (at, np.nextafter(at, 0.0)):
            tr = Tracker(TrackerConfig(unknown_vel_gate_mps=wide))
            tr.update(dets([[0.0, 0.0]]), False, 0.0)  # born at rest: predicted where it was
            assert len(tr.update(dets([[dx, 0.0]]), False, DT)) == (2 if dx == at else 1)


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("field", ["pos", "vel", "size", "score", "yaw"])
def test_non_finite_detections_are_refused_and_huge_finite_ones_kept(
    field: str, compiled: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Any NaN or inf is refused, naming the count of rows, on both paths; finite values whose sum overflows
    are not (the numpy path's sum test then falls back to the per-row test)."""
    _path("tracker", compiled, monkeypatch)
    d = dets([[0.0, 0.0], [1.0, 1.0]])
    for bad in (np.nan, np.inf, -np.inf):
        a = getattr(d, field).copy()
        a.flat[-1] = bad
        with pytest.raises(ValueError, match="1 rows with non-finite values"):
            Tracker().update(d.updated(**{field: a}), False, 0.0)
    assert len(Tracker().update(dets([[1e308, 0.0], [1e308, 1.0]]), False, 0.0)) == 2


@pytest.mark.parametrize("compiled", [True, False])
def test_reported_scores_are_clipped_to_the_unit_interval(compiled: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """A detector score above 1 (the tracker does not refuse it) reports as 1 on both paths; 0 stays 0."""
    _path("tracker", compiled, monkeypatch)
    tr = Tracker(TrackerConfig(tentative_score_scale=1.0))
    out = tr.update(dets([[0.0, 0.0], [20.0, 0.0]], score=np.array([1.7, 0.0])), False, 0.0)
    assert out.objects.score.tolist() == [1.0, 0.0]
    assert np.signbit(out.objects.score).tolist() == [False, False]


def _frame_kernels_run(seed: int, cfg: TrackerConfig) -> list[tuple]:
    """Every branch of the compiled update's two frame kernels (frame_start, frame_match) and report_all, frame by
    frame: no tracks, no detections, repeated frame times, the dense gate's last size (``nt * nd`` exactly 400) and
    one past it (the sweep), pairs in conflict (the assignment), none gated, sizes at and below the 1e-3 clamp
    (0.0, -0.0), frames without a real size, refused frames (a NaN, a class code out of range: the state is left
    as it was), then every reported array and the next id."""
    rng = np.random.default_rng(seed)
    tr = Tracker(cfg)
    out = []
    t = 0.0
    for k in range(40):
        t += float(rng.choice([0.0, DT, DT, 0.1]))
        n_tr = tr.num_tracks
        mode = k % 8
        if mode == 3:
            n = 0
        elif mode == 5 and n_tr:
            n = 400 // n_tr + int(rng.integers(0, 2))  # exactly 400 pairs, or one row more (past the dense gate)
        else:
            n = int(rng.integers(1, 14))
        xy = rng.choice([0.0, 0.5, 1.0, 2.5, 6.0, -3.0], (n, 2)) * float(rng.choice([1.0, 3.0])) + rng.normal(
            0.0, 0.05 * (k % 2), (n, 2)
        )
        size = rng.choice([4.5, 1.9, 1e-3, np.nextafter(1e-3, 0.0), 0.0, -0.0, 9.0], (n, 3))
        d = dets(xy, vel=rng.choice([0.0, -0.0, 2.0], (n, 2)), size=size, score=rng.choice([0.1, 0.5, 0.9], n),
                 cls=rng.integers(0, 3, n))  # fmt: skip
        d = d.updated(age=rng.choice([0.0, 0.0, 0.05, -0.0], n), gt_id=rng.integers(0, 99, n))
        hv = rng.random(n) < 0.5 if seed % 2 else bool(k % 3)
        hs = rng.random(n) < 0.6 if k % 4 == 1 else (k % 4 != 2)  # every third kind of frame: no real size
        fv = rng.random(n) < 0.5 if seed % 3 else False
        if n and k % 11 == 10:  # refused: nothing changes
            bad = d.updated(cls=np.full(n, 99, np.int16)) if k % 2 else d.updated(score=np.full(n, np.nan))
            with pytest.raises(ValueError):
                tr.update(bad, hv, t, hs, fv)
        r = tr.update(d, hv, t, hs, fv)
        o = r.objects
        arrays = [getattr(o, f).tobytes() for f in ("pos", "vel", "size", "yaw", "score", "cls", "gt_id", "age")]
        out.append((r.ids.tolist(), r.hits.tolist(), r.misses.tolist(), r.confirmed.tolist(), r.age_s.tobytes(),
                    tr._next_id, *arrays))  # fmt: skip
    return out


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("seed", range(10))
def test_compiled_frame_kernels_give_the_numpy_tracks(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled update (frame_start, frame_match, report_all, their fallbacks to the assignment and the sweep)
    gives the numpy tracker's tracks bit for bit, over configurations that move their boundaries."""
    from refpts_env.tracking import gating, tracker

    cfg = TrackerConfig(
        class_gating=seed % 2 == 0,
        unknown_vel_gate_mps=0.0 if seed % 5 == 4 else 20.0,
        n_confirm=1 if seed % 4 == 3 else 2,
        max_misses=int(seed % 3),
        birth_exclusion_m=0.0 if seed % 3 == 2 else 2.5,
        report_coasting=seed % 6 != 1,
        report_v2v_tentative=seed % 7 != 2,
        size_weight=0.0 if seed % 8 == 5 else 1.0,
    )
    compiled = _frame_kernels_run(seed, cfg)
    for module in (gating, tracker):
        monkeypatch.setattr(module, "kalman_kernels", lambda: None)
    assert _frame_kernels_run(seed, cfg) == compiled


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_frame_start_clamps_sizes_as_numpy() -> None:
    """frame_start's clamped sizes (for numpy's log) are ``np.maximum(size[:, :2], 1e-3)`` of the tracks then the
    detections (at, just below and far below the clamp, -0.0), its flags the check codes, ``lagged``, young
    tracks and whether sizes count; on a refused input nothing is predicted."""
    k = kalman_kernels()
    rng = np.random.default_rng(3)
    edge = [1e-3, np.nextafter(1e-3, 0.0), np.nextafter(1e-3, 1.0), 0.0, -0.0, -2.0, 4.5]
    f, q = cv_model(DT, 3.0)
    for trial in range(200):
        nt, nd = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        s_size, size = rng.choice(edge, (nt, 3)), rng.choice(edge, (nd, 3))
        has_size, hs = rng.random(nt) < 0.5, rng.random(nd) < 0.5
        hs_all = bool(trial % 3 == 0)
        x, p = rng.normal(0.0, 2.0, (nt, 4)), np.tile(np.eye(4), (nt, 1, 1))
        x0 = x.copy()
        pos, vel = rng.normal(0.0, 2.0, (nd, 3)), rng.normal(0.0, 1.0, (nd, 2))
        cls = rng.integers(0, 3 if trial % 7 else 9, nd).astype(np.int16)
        score = np.where(rng.random(nd) < (0.1 if trial % 5 == 0 else 0.0), np.nan, 0.5)
        age_in, hv = rng.choice([0.0, 0.1], nd), rng.random(nd) < 0.5
        hits, born_vel, misses = rng.integers(1, 3, nt), rng.random(nt) < 0.5, rng.integers(0, 2, nt)
        gate, diff, clamp = np.empty(nt), np.empty((2, nt, nd)), np.full((nt + nd, 2), 7.0)
        age, fwd = np.empty(nd), np.empty((nd, 2))
        flags = k.frame_start(
            pos, vel, size, score, np.zeros(nd), cls, 4, age_in, hv, True, True, x, p, f, q, True, True, hits,
            born_vel, misses, 2.5, 6.5, gate, True, diff, s_size, has_size, hs, hs_all, clamp, age, fwd,
        )  # fmt: skip
        code = 1 if np.isnan(score).any() else (2 if cls.max() >= 4 else 0)
        assert flags & 3 == code
        if code:
            assert x.tobytes() == x0.tobytes()
            continue
        assert flags & 4 == (4 if (age_in[~hv] != 0).any() else 0)
        assert flags & 8 == (8 if ((hits == 1) & ~born_vel & (misses == 0)).any() else 0)
        sized = has_size.any() and (hs_all or hs.any())
        assert flags & 16 == (16 if sized else 0)
        want = np.maximum(np.vstack([s_size[:, :2], size[:, :2]]), 1e-3)
        assert clamp.tobytes() == (want if sized else np.full((nt + nd, 2), 7.0)).tobytes()


def _random_state(rng: np.random.Generator, n: int):
    """``n`` tracks with random values in every field (the numpy TrackState)."""
    from refpts_env.tracking.state import N_CLASSES, TrackState

    return TrackState(
        ids=rng.integers(0, 1000, n), x=rng.normal(0.0, 5.0, (n, 4)), p=rng.normal(0.0, 1.0, (n, 4, 4)),
        z=rng.normal(0.0, 1.0, n), size=rng.uniform(0.5, 5.0, (n, 3)), has_size=rng.random(n) < 0.5,
        yaw=rng.uniform(-4.0, 4.0, n), votes=rng.integers(0, 5, (n, N_CLASSES)), score_sum=rng.uniform(0.0, 9.0, n),
        hits=rng.integers(1, 9, n), own_hits=rng.integers(0, 9, n), misses=rng.integers(0, 4, n),
        born=rng.uniform(0.0, 9.0, n), born_vel=rng.random(n) < 0.5, last_t=rng.uniform(0.0, 9.0, n),
        gt_id=rng.integers(-1, 99, n), source=rng.integers(0, 4, n).astype(np.int16), confirmed=rng.random(n) < 0.5,
    )  # fmt: skip


def _same_state(a, b) -> bool:
    return all(
        x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes()
        for x, y in zip(a.arrays(), b.arrays(), strict=True)
    )


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_packed_tracks_layout_is_the_kernels_layout() -> None:
    """PackedTracks.state() and the kernels' views name the same columns of the blocks, field by field; a state
    packed (from_state), grown (reserve) and copied back is the state."""
    from refpts_env.tracking.state import PackedTracks

    k = kalman_kernels()
    rng = np.random.default_rng(3)
    for n in (0, 1, 5, 40):
        s = _random_state(rng, n)
        pk = PackedTracks.from_state(s)
        assert pk.cap >= max(n, 16) and _same_state(pk.state().copy(), s)
        got = k.views(pk.f, pk.p, pk.i, pk.b, pk.src, n)
        for a, b in zip(got, pk.state().arrays(), strict=True):
            assert a.shape == b.shape and a.dtype == b.dtype and a.strides == b.strides
            assert a.__array_interface__["data"][0] == b.__array_interface__["data"][0] or a.size == 0
        cap = pk.cap
        pk.reserve(cap + 1)
        assert pk.cap >= 2 * cap and _same_state(pk.state().copy(), s)


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("born_confirmed", [False, True])
def test_compiled_compact_is_select_then_births(born_confirmed: bool) -> None:
    """compact (in place in the blocks): ``TrackState.select(keep).extend(Tracker._birth(...))`` bit for bit, over
    empty states and frames, none kept, all kept, no births, and blocks filled to their last row."""
    from refpts_env.tracking.state import PackedTracks

    k = kalman_kernels()
    rng = np.random.default_rng(4)
    cfg = TrackerConfig()
    for trial in range(200):
        nt, nd = int(rng.integers(0, 12)), int(rng.integers(0, 10))
        s = _random_state(rng, nt)
        keep = rng.random(nt) < [0.0, 1.0, 0.6][trial % 3]
        idx = np.sort(rng.choice(nd, int(rng.integers(0, nd + 1)), replace=False)).astype(np.int64)
        d = dets(rng.normal(0.0, 9.0, (nd, 2)), vel=rng.choice([0.0, -0.0, 2.5], (nd, 2)), score=rng.random(nd))
        d = d.updated(yaw=rng.uniform(-4, 4, nd), gt_id=rng.integers(0, 99, nd), cls=rng.integers(0, 3, nd),
                      source=rng.integers(0, 4, nd).astype(np.int16))  # fmt: skip
        fwd = rng.normal(0.0, 9.0, (nd, 2))
        hv, hs, fv = rng.random(nd) < 0.5, rng.random(nd) < 0.5, rng.random(nd) < 0.5
        tr = Tracker(cfg)
        tr._next_id = next_id = int(rng.integers(0, 50))
        want = s.select(keep).extend(tr._birth(d, idx, fwd[idx], hv[idx], hs[idx], fv[idx], 1.5))
        if born_confirmed:
            want.confirmed[int(keep.sum()) :] = True
        pk = PackedTracks.from_state(s)
        if trial % 4 == 0:  # no spare row
            pk.f, pk.p, pk.i, pk.b, pk.src = (getattr(pk, a)[: max(nt, int(keep.sum()) + idx.size)].copy()
                                              for a in ("f", "p", "i", "b", "src"))  # fmt: skip
        else:
            pk.reserve(nt + nd)
        pk.n = k.compact(
            keep, int(keep.sum()), idx, pk.f, pk.p, pk.i, pk.b, pk.src, nt, fwd, hv, hs, fv, d.vel, d.pos, d.size,
            d.yaw, d.cls, d.score, d.gt_id, d.source, tr._pos_var, tr._vel_var, next_id, 1.5, born_confirmed,
        )  # fmt: skip
        assert _same_state(pk.state().copy(), want)


@pytest.mark.skipif(kalman_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("seed", range(4))
def test_tracks_survive_switching_between_compiled_and_numpy(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """A tracker that goes from the compiled path (packed tracks) to numpy and back mid-run reports what a tracker
    on numpy throughout reports, every array bit for bit (the tracks are packed and unpacked on the way)."""
    from refpts_env.tracking import gating, tracker

    cfg = TrackerConfig(n_confirm=3, report_v2v_tentative=seed % 2 == 0)
    real = tracker.kalman_kernels
    frames = iter(range(100))

    def switching():  # compiled for 5 frames, numpy for 3, ...
        return real() if next(frames) % 8 < 5 else None

    monkeypatch.setattr(tracker, "kalman_kernels", switching)
    mixed = _clutter_run(seed, cfg)
    for module in (gating, tracker):
        monkeypatch.setattr(module, "kalman_kernels", lambda: None)
    assert _clutter_run(seed, cfg) == mixed
