"""The per-call trims of RefPtsFusion give what the code they replace gave, bit for bit.

The compiled delay step of the ego's own detections (``own_lag`` behind
:func:`~refpts_env.fusion.refpts.own_to_present`) is compared with its numpy path on random and edge-case
rows (no velocity, ages at and around zero, -0.0 ages and positions, empty sets); so are the trust
evidence's counts (``evidence_counts``) and the candidates' yaw (``candidate_yaw``); the misbehaviour
screen's one-pass standing and gathered origins with the per-sender tests and loop they replace; the
prepared senders' cheaper type checks with the numpy path they guard.
"""

from __future__ import annotations

import numpy as np
import pytest

import refpts_env.fusion.candidates as candidates
import refpts_env.fusion.prepare as prepare
import refpts_env.fusion.refpts as refpts
import refpts_env.fusion.trust as trust
from refpts_env.comm.message import Fields
from refpts_env.fusion import FusionConfig, ReceivedRefPts
from refpts_env.fusion.config import PlausibilityConfig
from refpts_env.fusion.plausibility import SenderHistory
from refpts_env.fusion.result import FusionStats
from refpts_env.kernels import candidate_kernels, prepare_kernels, trust_kernels
from refpts_env.types import ObjectSet, Pose


def _objects(rng: np.random.Generator, n: int) -> ObjectSet:
    return ObjectSet(
        pos=np.column_stack([rng.uniform(-40, 40, (n, 2)), rng.uniform(-1, 1, n)]),
        vel=rng.normal(0, 8, (n, 2)),
        size=rng.uniform(1, 5, (n, 3)),
        yaw=rng.uniform(-3, 3, n),
        score=rng.uniform(0, 1, n),
        cls=rng.integers(0, 3, n).astype(np.int16),
        gt_id=rng.integers(0, 100, n),
        age=rng.uniform(0, 0.2, n),
    )


def _same(a: ObjectSet, b: ObjectSet) -> None:
    for name in ("pos", "vel", "size", "yaw", "score", "cls", "gt_id", "source", "age"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name


@pytest.mark.skipif(prepare_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_own_lag_equals_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """``own_to_present`` compiled equals its numpy path bit for bit (and returns the set itself where nothing
    lags): random ages, ages of exactly 0, -0.0 and negative, -0.0 positions and velocities, rows without a
    velocity, all or none with one, empty sets."""
    kernels = prepare_kernels()
    rng = np.random.default_rng(13)
    counts = {0: 0, 1: 0, 2: 0}
    for trial in range(400):
        n = int(rng.integers(0, 30)) if trial % 10 else 0
        o = _objects(rng, n)
        kind = trial % 5
        age = o.age.copy()
        if kind == 1:  # ages at and around zero, signed zeros
            age = rng.choice([0.0, -0.0, -0.05, 0.1, 1e-300], n)
        elif kind == 2:  # nothing lags
            age = rng.choice([0.0, -0.1], n)
        pos, vel = o.pos.copy(), o.vel.copy()
        if kind == 3:  # signed zeros where the lag adds nothing
            pos[:, :2] = rng.choice([0.0, -0.0, 1.5], (n, 2))
            vel = rng.choice([0.0, -0.0, 2.0, -3.0], (n, 2))
        o = o.updated(pos=pos, vel=vel, age=age)
        has_vel = rng.random(n) < [0.5, 1.0, 0.0, 0.7, 1.0][trial % 5] if trial % 3 else np.ones(n, bool)
        lagged = kernels.own_lag(o.pos, o.vel, o.age, has_vel)
        status = int(lagged[0])
        counts[status] += 1
        if status == 0:  # nothing lags: the inputs come back (nothing allocated)
            assert lagged[1] is o.pos and lagged[2] is o.age
        got = refpts.own_to_present(o, has_vel)
        monkeypatch.setattr(refpts, "prepare_kernels", lambda: None)
        ref = refpts.own_to_present(o, has_vel)
        monkeypatch.setattr(refpts, "prepare_kernels", lambda: kernels)
        assert (got is o) == (ref is o)
        _same(got, ref)
    assert min(counts.values()) > 10  # every answer of the kernel was exercised


def test_own_to_present_moves_lagging_rows_only() -> None:
    """The delay step's meaning: rows with a velocity and a positive age move by ``vel * age`` and get age 0."""
    o = _objects(np.random.default_rng(2), 4).updated(age=np.array([0.1, 0.1, -0.2, 0.0]))
    has_vel = np.array([True, False, True, True])
    out = refpts.own_to_present(o, has_vel)
    np.testing.assert_array_equal(out.pos[0, :2], o.pos[0, :2] + o.vel[0] * 0.1)
    np.testing.assert_array_equal(out.pos[1:], o.pos[1:])
    np.testing.assert_array_equal(out.age, [0.0, 0.1, -0.2, 0.0])
    assert refpts.own_to_present(o, np.zeros(4, bool)) is o


def _reference_standing(screen: trust.MisbehaviourScreen, ids: list[int]) -> tuple[list[int], list[int]]:
    bad = [s for s in ids if screen.quarantined(s)]
    return bad, [s for s in ids if s not in bad and not screen.established(s)]


def test_standing_equals_quarantined_and_established() -> None:
    """The screen's one-pass standing gives the quarantined and probation lists of the per-sender tests: at
    the thresholds (scores and counts exactly at them), for unknown senders and with quarantine off."""
    rng = np.random.default_rng(5)
    for quarantine in (True, False):
        pc = PlausibilityConfig(trust_quarantine=quarantine)
        screen = trust.MisbehaviourScreen(pc)
        for sid in range(40):
            s = screen._senders[sid] = trust._Trust()
            s.confirmed = float(rng.choice([0.0, 1.0, 2.0, pc.trust_min_confirmed, 5.0, 20.0]))
            s.contradicted = float(rng.choice([0.0, 1.0, pc.trust_min_contradictions, 3.0, 10.0]))
        ids = sorted({*range(0, 50, 1)})  # 40..49 never judged
        assert screen._standing(ids) == _reference_standing(screen, ids)
        bad, probation = screen._standing(ids)
        assert set(range(40, 50)) <= set(probation)
        assert not quarantine or bad


def test_origins_gather_equals_the_group_loop() -> None:
    """Each point's sender origin, gathered in one call, equals the loop over groups it replaces (NaN rows
    where a group's sender made no claim; senders claimed but without points; no claims at all)."""
    rng = np.random.default_rng(8)
    for trial in range(200):
        n_g = int(rng.integers(1, 8))
        sizes = rng.integers(1, 6, n_g).tolist()
        group = np.repeat(np.arange(n_g), sizes)
        g_src = rng.choice(np.arange(1, 20), n_g, replace=False).tolist()
        pool = [*g_src, *rng.integers(20, 30, 3).tolist()]
        ids = [] if trial % 7 == 0 else rng.choice(pool, int(rng.integers(1, len(pool))), replace=False).tolist()
        where = rng.normal(0, 30, (len(ids), 2)) if ids else np.zeros((0, 2))
        senders = prepare.Senders(ObjectSet.empty(), group, sizes, np.ones(n_g, bool), np.ones(n_g, bool), [None] * n_g)
        got = trust._origins(senders, np.array(g_src)[group], g_src, ids, where)
        at = {sid: k for k, sid in enumerate(ids)}
        ref = np.full((n_g, 2), np.nan)
        for g, sid in enumerate(g_src):
            if sid in at:
                ref[g] = where[at[sid]]
        ref = ref[group]
        assert got.dtype == ref.dtype and got.shape == ref.shape and got.tobytes() == ref.tobytes()


def _message(sender: object, pose: Pose, t: object, rng: np.random.Generator) -> ReceivedRefPts:
    return ReceivedRefPts(sender, pose, t, Fields.VEL | Fields.SIZE, _objects(rng, 6))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("pose", "t", "sender"),
    [
        (Pose(1.0, 2.0, 0.3), 0.0, 1),
        (Pose(np.float64(1.0), 2.0, np.float64(0.3)), np.float64(0.0), 1),  # float subclasses: compiled
        (Pose(1, 2, 0), 0.0, 1),  # integer coordinates: the numpy path
        (Pose(1.0, 2.0, 0.3), 0.0, np.int64(2)),  # a numpy integer sender: the numpy path
        (Pose(1.0, 2.0, 0.3), 0.0, 40000),  # beyond int16: the numpy path's error
    ],
)
def test_prepared_senders_type_checks(monkeypatch: pytest.MonkeyPatch, pose: Pose, t: object, sender: object) -> None:
    """Poses, times and sender ids of any type give the numpy path's senders and counts (or its error)."""

    def run() -> object:
        st = FusionStats()
        rng = np.random.default_rng(3)
        received = [_message(sender, pose, t, rng), _message(3, Pose(4.0, -1.0, 1.0), 0.0, rng)]
        try:
            out = prepare.prepare_senders(
                received, Pose(0.0, 0.0, 0.1), 0.0, FusionConfig(), 0, SenderHistory(), np.zeros(2), st
            )
        except (OverflowError, ValueError) as e:
            return type(e)
        assert out is not None
        o = out.obj
        return [getattr(o, n).tobytes() for n in ("pos", "vel", "size", "yaw", "age", "source")], st.as_dict()

    got = run()
    monkeypatch.setattr(prepare, "prepare_kernels", lambda: None)
    assert got == run()


@pytest.mark.skipif(trust_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_evidence_counts_equal_numpy() -> None:
    """``evidence_counts`` gives ``evidence``'s booleans, the contradictions ``vis & ~seen & ~near`` and the
    senders' counts of ``np.bincount`` (as floats, zeros for senders without points), and leaves a negative
    sender to the numpy path; no points, no edges, a sender with every point."""
    kernels = trust_kernels()
    rng = np.random.default_rng(17)
    seen_kinds = {"near": 0, "contra": 0, "refused": 0}
    for trial in range(300):
        m, s = int(rng.integers(0, 40)), int(rng.integers(0, 5))
        pts = rng.integers(-15, 15, (m + s, 2)).astype(float)  # integer grid: distances exactly at the gates
        rr = np.hypot(pts[:, 0], pts[:, 1])
        ok = rng.random(m + s) < 0.7
        n_e = int(rng.integers(0, 6)) if trial % 3 else 0
        a, b = rng.uniform(-15, 15, (n_e, 2)), rng.uniform(-15, 15, (n_e, 2))
        owner = rng.integers(-1, 3, n_e)
        view_xy = rng.integers(-15, 15, (int(rng.integers(1, 10)), 2)).astype(float)
        own_xy = rng.integers(-15, 15, (int(rng.integers(1, 10)), 2)).astype(float)
        los = rng.integers(-20, 20, (m, 2)).astype(float)
        n_g = int(rng.integers(1, 6))
        src = rng.integers(0, n_g, m) if trial % 10 else rng.integers(-1, n_g, m)
        args = (pts, rr, ok, 0.9, a, b, owner, view_xy, 2.0, 4.0, m, own_xy, los, np.hypot(los[:, 0], los[:, 1]),
                2.0, 0.05, 0.02)  # fmt: skip
        vis, seen, near = np.empty(m + s, bool), np.empty(m + s, bool), np.empty(m, bool)
        kernels.evidence(*args, vis, seen, near)
        vis2, seen2, near2 = np.empty(m + s, bool), np.empty(m + s, bool), np.empty(m, bool)
        contra, counts = np.empty(m, bool), np.zeros((2, n_g))
        done = kernels.evidence_counts(*args, vis2, seen2, near2, src.astype(np.int64), contra, counts)
        for x, y in ((vis, vis2), (seen, seen2), (near, near2)):
            np.testing.assert_array_equal(x, y)
        ref_contra = vis[:m] & ~seen[:m] & ~near
        if (src < 0).any():  # (the numpy path then counts, or raises where a negative sender is counted)
            assert not done
            seen_kinds["refused"] += 1
            continue
        assert done
        np.testing.assert_array_equal(contra, ref_contra)
        ref = trust._evidence_counts(src, near, ref_contra, n_g)
        assert counts.tolist() == ref and np.array(ref).tobytes() == counts.tobytes()
        seen_kinds["near"] += int(near.sum())
        seen_kinds["contra"] += int(contra.sum())
    assert all(v > 5 for v in seen_kinds.values()), seen_kinds


@pytest.mark.skipif(candidate_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_candidate_yaw_equals_numpy() -> None:
    """The candidates' yaw with ``candidate_yaw`` equals the numpy path bit for bit: representatives with and
    without real sizes, no or tiny mean velocities, norms exactly at the moving speed (the numpy path's
    ``hypot`` decides), -0.0 components, no candidates."""
    kernels = candidate_kernels()
    rng = np.random.default_rng(23)
    states = {0: 0, 1: 0, 2: 0}
    for trial in range(400):
        m, n_c = int(rng.integers(1, 30)), int(rng.integers(0, 20)) if trial % 9 else 0
        at = rng.integers(0, m, n_c)
        s_yaw = rng.uniform(-np.pi, np.pi, m)
        s_size = rng.random(m) < [0.0, 0.5, 1.0, 0.3][trial % 4]
        if trial % 3 == 0:  # at and around the moving speed (0.5 m/s), signed zeros
            vel = rng.choice([0.0, -0.0, 0.3, -0.4, 0.4, 0.5, -0.5, 0.35355339059327373], (n_c, 2))
        else:
            vel = rng.normal(0, 1.0, (n_c, 2)) * rng.choice([1e-3, 0.5, 5.0], (n_c, 1))
        has_vel = rng.random(n_c) < 0.8
        got = candidates._candidate_yaw(kernels, at, s_yaw, s_size, vel, has_vel)
        ref = candidates._candidate_yaw(None, at, s_yaw, s_size, vel, has_vel)
        assert got.dtype == ref.dtype and got.shape == ref.shape and got.tobytes() == ref.tobytes()
        states[int(kernels.candidate_yaw(at, s_yaw, s_size, vel, has_vel, *candidates._MOVING_BOUNDS)[0])] += 1
    assert min(states.values()) > 10, states
    # The bounds themselves: a squared norm of exactly lo is near (hypot decides), exactly hi is not above.
    one = (np.zeros(1, np.int64), np.zeros(1), np.zeros(1, bool), np.array([[0.5, 0.0]]), np.ones(1, bool))
    assert [int(kernels.candidate_yaw(*one, hi, 0.25)[0]) for hi in (0.3, 0.25, 0.2499)] == [2, 2, 1]


@pytest.mark.skipif(prepare_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_own_rows_equal_the_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    """``RefPtsFusion._own_rows`` through ``own_rows`` (one call) equals the steps one by one without numba, bit
    for bit, and raises the same error: invalid rows (NaN, score above 1, unknown class), huge values, ages of
    -0.0 and zero, rows with and without velocities, empty sets, ``min_score`` and no delay compensation."""
    kernels = prepare_kernels()
    rng = np.random.default_rng(21)
    seen = {"fast": 0, "invalid": 0, "lag": 0, "declined": 0}
    calls = []
    orig = kernels.own_rows

    def spy(*args: object) -> tuple:
        out = orig(*args)
        calls.append(out)
        return out

    monkeypatch.setattr(kernels, "own_rows", spy)
    for trial in range(300):
        n = int(rng.integers(0, 12)) if trial % 15 else 0
        o = _objects(rng, n)
        kind = trial % 6
        if kind == 1 and n:  # an invalid row
            field = ["pos", "score", "cls"][trial % 3]
            arr = getattr(o, field).copy()
            arr.flat[0] = {"pos": np.nan, "score": 1.5, "cls": 99}[field]
            o = o.updated(**{field: arr})
        elif kind == 2 and n:  # huge values: the numpy path decides
            pos = o.pos.copy()
            pos[0, 0] = 1e300
            o = o.updated(pos=pos)
        elif kind == 3:
            o = o.updated(age=rng.choice([0.0, -0.0, 0.1], n))
        elif kind == 4:
            o = o.updated(age=np.zeros(n))
        cfg = FusionConfig(min_score=0.3 if trial % 7 == 6 else 0.0, compensate_delay=trial % 11 != 10)
        has_vel = [True, False, np.bool_(True), np.ones(n, bool)][trial % 4]
        outs = []
        for compiled in (True, False):
            k = kernels if compiled else None
            monkeypatch.setattr(refpts, "prepare_kernels", lambda k=k: k)
            monkeypatch.setattr(prepare, "prepare_kernels", lambda k=k: k)
            n_calls = len(calls)
            try:
                own, own_vel = refpts.RefPtsFusion(cfg, 0)._own_rows(o, has_vel)
                outs.append(("ok", own, own_vel))
            except ValueError as e:
                outs.append(("error", str(e)))
            if compiled:
                used = len(calls) > n_calls
                seen["fast"] += used and calls[-1][0] == 0 and calls[-1][2] != 2
                seen["invalid"] += used and calls[-1][0] == 1
                seen["lag"] += used and calls[-1][0] == 0 and calls[-1][2] == 1
                seen["declined"] += not used
        a, b = outs
        assert a[0] == b[0]
        if a[0] == "error":
            assert a[1] == b[1]
        else:
            _same(a[1], b[1])
            assert a[2].dtype == b[2].dtype and a[2].tobytes() == b[2].tobytes()
    assert min(seen.values()) > 10, seen
