"""Core types and frame transforms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from refpts_env.geometry import (
    box_corners,
    local_to_world_xy,
    relative_transform,
    rotate_xy,
    world_to_local_xy,
    wrap_angle,
)
from refpts_env.types import ObjectSet, Pose


def _objs(n: int) -> ObjectSet:
    r = np.random.default_rng(0)
    return ObjectSet(
        pos=r.normal(size=(n, 3)),
        vel=r.normal(size=(n, 2)),
        size=np.ones((n, 3)),
        yaw=np.zeros(n),
        score=np.full(n, 0.5),
        cls=np.zeros(n),
        gt_id=np.arange(n),
    )


def test_objectset_shapes_select_concat() -> None:
    o = _objs(5)
    assert len(o) == 5 and o.source.tolist() == [-1] * 5 and o.age.tolist() == [0.0] * 5
    s = o.select(np.array([True, False, True, False, False]))
    assert s.gt_id.tolist() == [0, 2]
    c = ObjectSet.concat([o, s])
    assert len(c) == 7 and c.query is None
    np.testing.assert_array_equal(c.pos[5:], o.pos[[0, 2]])
    with pytest.raises(ValueError, match="boolean mask of 5 rows"):
        o.select(np.array([True, False]))
    with pytest.raises(ValueError, match="score has 4 rows"):
        ObjectSet(
            pos=np.zeros((5, 3)),
            vel=np.zeros((5, 2)),
            size=np.zeros((5, 3)),
            yaw=np.zeros(5),
            score=np.zeros(4),
            cls=np.zeros(5),
        )
    with pytest.raises(ValueError, match=r"expected shape \(N, 3\)"):
        ObjectSet(
            pos=np.zeros((5, 2)),
            vel=np.zeros((5, 2)),
            size=np.zeros((5, 3)),
            yaw=np.zeros(5),
            score=np.zeros(5),
            cls=np.zeros(5),
        )


def test_local_world_roundtrip_and_known_values() -> None:
    pose = Pose(10.0, 5.0, np.pi / 2)  # facing north
    # A point 3 m ahead and 1 m left of a north-facing car is 1 m west and 3 m north of it.
    w = local_to_world_xy(np.array([[3.0, 1.0]]), pose)
    np.testing.assert_allclose(w, [[9.0, 8.0]], atol=1e-12)
    np.testing.assert_allclose(world_to_local_xy(w, pose), [[3.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(rotate_xy(np.array([[1.0, 0.0]]), np.pi / 2), [[0.0, 1.0]], atol=1e-12)


def test_relative_transform_matches_composition() -> None:
    sender, ego = Pose(50.0, -3.0, 0.7), Pose(10.0, 2.0, -0.4)
    r, t, dyaw = relative_transform(sender, ego)
    p_s = np.array([[4.0, -2.0], [0.0, 0.0], [-7.5, 3.3]])
    via_world = world_to_local_xy(local_to_world_xy(p_s, sender), ego)
    np.testing.assert_allclose(p_s @ r.T + t, via_world, atol=1e-12)
    assert dyaw == pytest.approx(1.1)


def test_wrap_and_corners() -> None:
    np.testing.assert_allclose(wrap_angle(np.array([3 * np.pi, -np.pi, 0.5])), [np.pi, np.pi, 0.5])
    c = box_corners(np.array([[0.0, 0.0]]), np.array([0.0]), np.array([4.0]), np.array([2.0]))
    np.testing.assert_allclose(c[0], [[2, 1], [-2, 1], [-2, -1], [2, -1]])


def test_fast_constructors_leave_the_constructors_state() -> None:
    """``from_canonical``, ``updated`` and ``take`` (instance dicts written directly) give the state that
    the validating constructor gives, and share no state with their source."""
    rng = np.random.default_rng(0)
    n = 6
    kw = dict(
        pos=rng.normal(size=(n, 3)),
        vel=rng.normal(size=(n, 2)),
        size=rng.uniform(1, 5, (n, 3)),
        yaw=rng.normal(size=n),
        score=rng.uniform(size=n),
        cls=rng.integers(0, 7, n).astype(np.int16),
        query=rng.normal(size=(n, 4)).astype(np.float32),
        gt_id=np.arange(n, dtype=np.int64),
        source=np.full(n, 2, np.int16),
        age=rng.uniform(size=n),
    )
    ref = ObjectSet(**kw)
    fast = ObjectSet.from_canonical(kw)
    assert list(fast.__dict__) == list(ref.__dict__)  # every field, in declaration order, nothing else
    for name, v in ref.__dict__.items():
        np.testing.assert_array_equal(getattr(fast, name), v)
    score = np.linspace(0, 1, n)
    up = ref.updated(score=score)
    assert list(up.__dict__) == list(ref.__dict__)
    assert up.score is score and ref.score is not score and up.pos is ref.pos
    with pytest.raises(dataclasses.FrozenInstanceError):
        up.score = score  # type: ignore[misc]
    with pytest.raises(TypeError, match="no field 'scores'"):
        ref.updated(scores=score)  # a misspelt field is an error, not ignored
    with pytest.raises(KeyError):
        ObjectSet.from_canonical({k: v for k, v in kw.items() if k != "age"})
    sub = ref.take(np.array([4, 1]))
    np.testing.assert_array_equal(sub.pos, ref.pos[[4, 1]])
    assert list(sub.__dict__) == list(ref.__dict__)


def _wrap_reference(a: object) -> np.ndarray:
    """wrap_angle's numpy definition: ``pi - mod(pi - a, 2 pi)``."""
    with np.errstate(invalid="ignore"):
        return np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2.0 * np.pi)


def test_wrap_angle_fast_paths_equal_numpy_mod(monkeypatch: pytest.MonkeyPatch) -> None:
    """Scalars (Python's float %), the compiled kernel and the numpy shortcut all give ``np.mod``'s wrap,
    bit for bit: random angles, the shortcut's range edges, multiples of pi, huge values, -0.0, inf, NaN."""
    import refpts_env.geometry as geometry
    from refpts_env.kernels import geometry_kernels

    rng = np.random.default_rng(3)
    two_pi = 2.0 * np.pi
    edges = [0.0, -0.0, np.pi, -np.pi, two_pi, -two_pi, 3 * np.pi, -3 * np.pi, np.pi + 2 * two_pi, -np.pi - two_pi]
    edges += [np.nextafter(e, d) for e in list(edges) for d in (-np.inf, np.inf)]
    edges += [1e300, -1e300, 5e15, 1e-300, np.inf, -np.inf, np.nan]
    samples = [np.array(edges), rng.uniform(-2 * np.pi, 2 * np.pi, 500), rng.uniform(-40, 40, 500)]
    samples += [rng.uniform(-np.pi, np.pi, (7, 3)), rng.uniform(-3 * np.pi, np.pi, 64)]  # a 2-D array; all in range
    samples += [np.array([e]) for e in edges]  # one by one: an array with one value out of range is all np.mod
    paths = [geometry_kernels(), None] if geometry_kernels() is not None else [None]
    for kernels in paths:
        monkeypatch.setattr(geometry, "geometry_kernels", lambda k=kernels: k)
        for a in samples:
            with np.errstate(invalid="ignore"):
                got = wrap_angle(a)
            ref = _wrap_reference(a)
            assert got.shape == a.shape and got.dtype == np.float64
            np.testing.assert_array_equal(got, ref)
            assert np.array_equal(np.signbit(got), np.signbit(ref))  # -0.0 stays -0.0
            for x in a.reshape(-1)[:200].tolist():  # scalars, Python float and numpy float64
                for s in (x, np.float64(x)):
                    with np.errstate(invalid="ignore"):
                        w = wrap_angle(s)
                    r = _wrap_reference(x)
                    assert type(w) is np.float64 and (w == r or (np.isnan(w) and np.isnan(r)))
                    assert np.signbit(w) == np.signbit(r)
        with np.errstate(invalid="ignore"):
            assert wrap_angle(np.zeros(0)).shape == (0,) and wrap_angle([1.0, 7.0]).tolist() == [1.0, 7.0 - two_pi]


def test_compiled_frame_transforms_equal_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """world_to_local_xy, local_to_world_xy and rotate_xy through the compiled kernels give numpy's
    coordinates bit for bit: (N, 2) and (N, 3) inputs, strided rows, huge and non-finite values, -0.0; the
    inputs they do not take (float32, empty, 1-D) give numpy's result too."""
    import refpts_env.geometry as geometry
    from refpts_env.geometry import local_to_world_xy, rotate_xy, world_to_local_xy
    from refpts_env.kernels import geometry_kernels

    kernels = geometry_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(4)
    specials = np.array([0.0, -0.0, 1e308, -1e308, np.inf, np.nan, 1e-310])
    for trial in range(80):
        n = int(rng.integers(1, 40))
        xy = rng.normal(0, [1.0, 100.0, 1e5][trial % 3], (n, [2, 3][trial % 2]))
        if trial % 5 == 0:
            xy[rng.integers(0, n)] = rng.choice(specials, xy.shape[1])
        if trial % 7 == 0:
            xy = np.asfortranarray(xy)  # columns contiguous, rows strided
        pose = Pose(*rng.normal(0, 300, 2), float(rng.choice([0.0, np.pi, -np.pi / 2, rng.uniform(-4, 4)])))
        yaw = float(pose.yaw)
        for fn, args in ((world_to_local_xy, (xy, pose)), (local_to_world_xy, (xy, pose)), (rotate_xy, (xy, yaw))):
            with np.errstate(all="ignore"):
                got = fn(*args)
                monkeypatch.setattr(geometry, "geometry_kernels", lambda: None)
                ref = fn(*args)
                monkeypatch.setattr(geometry, "geometry_kernels", lambda: kernels)
            assert got.shape == ref.shape == (n, 2) and got.dtype == ref.dtype == np.float64
            np.testing.assert_array_equal(got, ref)
            assert np.array_equal(np.signbit(got), np.signbit(ref))
    pose = Pose(1.0, 2.0, 0.3)
    for xy in (np.zeros((0, 2)), np.full((3, 2), 1.1, np.float32)):
        got = world_to_local_xy(xy, pose)
        monkeypatch.setattr(geometry, "geometry_kernels", lambda: None)
        ref = world_to_local_xy(xy, pose)
        monkeypatch.setattr(geometry, "geometry_kernels", lambda: kernels)
        assert got.dtype == ref.dtype and got.shape == ref.shape
        np.testing.assert_array_equal(got, ref)


def test_compiled_objects_to_world_equals_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """objects_to_world's one-pass kernel gives the separate numpy transforms' sets bit for bit (positions
    with height, velocities, wrapped yaw; strided rows, huge and non-finite values, -0.0, yaws that need
    np.mod), and the same arrays' dtypes, shapes and strides; other fields are the input's."""
    import refpts_env.geometry as geometry
    from refpts_env.geometry import objects_to_world
    from refpts_env.kernels import geometry_kernels

    kernels = geometry_kernels()
    if kernels is None:
        pytest.skip("numba not installed: only the numpy path runs")
    rng = np.random.default_rng(5)
    specials = np.array([0.0, -0.0, 1e308, -1e308, np.inf, np.nan, 1e-310])
    yaws = [0.0, np.pi, -np.pi, 3 * np.pi, -np.pi / 2]
    for trial in range(120):
        n = int(rng.integers(0, 30))
        pos = rng.normal(0, [1.0, 100.0, 1e5][trial % 3], (n, 3))
        vel = rng.normal(0, 20.0, (n, 2))
        yaw = rng.uniform(-np.pi, np.pi, n) * (10.0 if trial % 4 == 0 else 1.0)
        if trial % 5 == 0 and n:
            pos[rng.integers(0, n)] = rng.choice(specials, 3)
            vel[rng.integers(0, n)] = rng.choice(specials, 2)
            yaw[rng.integers(0, n)] = rng.choice(specials)
        if trial % 7 == 0:
            pos = np.hstack([pos, pos])[:, 2:5]  # rows strided
        objs = ObjectSet(pos=pos, vel=vel, size=np.ones((n, 3)), yaw=yaw, score=np.ones(n), cls=np.zeros(n))
        pose = Pose(*rng.normal(0, 300, 2), float(rng.choice([*yaws, rng.uniform(-4, 4)])), float(rng.normal()))
        with np.errstate(all="ignore"):
            got = objects_to_world(objs, pose)
            monkeypatch.setattr(geometry, "geometry_kernels", lambda: None)
            ref = objects_to_world(objs, pose)
            monkeypatch.setattr(geometry, "geometry_kernels", lambda: kernels)
        for name in ("pos", "vel", "size", "yaw", "score", "cls", "gt_id", "source", "age", "query"):
            a, b = getattr(got, name), getattr(ref, name)
            if b is None:
                assert a is None
                continue
            assert a.dtype == b.dtype and a.shape == b.shape and a.strides == b.strides, name
            assert a.tobytes() == b.tobytes(), name  # bit for bit: -0.0 and NaN payloads too


def test_select_takes_the_rows_fancy_indexing_takes() -> None:
    """select by an integer index (negative entries too) or a boolean mask gives the rows numpy's fancy
    indexing gives, with queries; out-of-range indices and other index types raise as numpy does."""
    rng = np.random.default_rng(2)
    n = 7
    o = ObjectSet(
        pos=rng.normal(size=(n, 3)), vel=rng.normal(size=(n, 2)), size=rng.uniform(1, 5, (n, 3)),
        yaw=rng.normal(size=n), score=rng.uniform(size=n), cls=rng.integers(0, 7, n).astype(np.int16),
        query=rng.normal(size=(n, 3)).astype(np.float32), gt_id=np.arange(n) + 10, age=rng.uniform(size=n),
    )  # fmt: skip
    for idx in (np.array([3, 0, 3, -1]), np.array([], np.int64), rng.random(n) < 0.5, np.arange(n, dtype=np.uint8)):
        got = o.select(idx)
        for name in ("pos", "vel", "size", "yaw", "score", "cls", "query", "gt_id", "source", "age"):
            ref = getattr(o, name)[idx]
            assert getattr(got, name).dtype == ref.dtype
            np.testing.assert_array_equal(getattr(got, name), ref)
    with pytest.raises(IndexError):
        o.select(np.array([n]))
    with pytest.raises(IndexError):
        o.select(np.array([0.0]))  # a float index: numpy's error
    with pytest.raises(ValueError, match="boolean mask"):
        o.select(np.ones(n + 1, bool))
