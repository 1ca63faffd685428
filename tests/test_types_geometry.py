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
