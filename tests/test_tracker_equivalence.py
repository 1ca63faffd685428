"""The optimized tracker (issue 13) reports exactly what the tracker before it reported, bit for bit.

``tracker_reference.ReferenceTracker`` is a frozen copy of the tracker before the speed work. Both
run the same random frame sequences (moving objects with noise, dropouts, clutter, several classes
and sizes, per-row velocity / size / V2V flags, lagging detections, repeated and uneven frame times,
frames large enough for the sweep) under many configurations; every reported array must agree in
dtype, shape and bytes, every frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import assert_identical
from tracker_reference import ReferenceTracker

from refpts_env.geometry import wrap_angle
from refpts_env.tracking import Tracker, TrackerConfig, Tracks
from refpts_env.tracking.tracker import _wrap_angle
from refpts_env.types import ObjectSet

CONFIGS: dict[str, TrackerConfig] = {
    "default": TrackerConfig(),
    "mahalanobis": TrackerConfig(gate="mahalanobis"),
    "greedy": TrackerConfig(assignment="greedy"),
    "no_class_gating": TrackerConfig(class_gating=False, gate_m=4.0),
    "confirmed_only": TrackerConfig(report="confirmed", report_coasting=False),
    "v2v_hidden": TrackerConfig(report_v2v_tentative=False, v2v_tentative_score_scale=0.5, birth_exclusion_m=0.0),
    "no_age": TrackerConfig(compensate_age=False, use_det_velocity=False, unknown_vel_gate_mps=0.0),
    "maha_greedy_wide": TrackerConfig(gate="mahalanobis", assignment="greedy", gate_m=6.0, size_weight=0.0),
    "long_life": TrackerConfig(max_misses=8, max_misses_tentative=3, n_confirm=3, birth_min_score=0.3),
}


def _frames(
    seed: int, n_obj: int, n_frames: int, stable: bool = False
) -> list[tuple[ObjectSet, np.ndarray, float, np.ndarray, np.ndarray]]:
    """Frames ``(detections, has_vel, t, has_size, from_v2v)`` of ``n_obj`` objects moving in a plane.

    ``stable``: every object seen every frame, in the same order, without clutter (the steady state
    where every track is updated by the detection in its own row).
    """
    rng = np.random.default_rng(seed)
    side = 12.0 * np.sqrt(max(n_obj, 1))
    xy0 = rng.uniform(-side / 2, side / 2, (n_obj, 2))
    vel = rng.normal(0, 8, (n_obj, 2)) * (rng.random((n_obj, 1)) < 0.8)  # some at rest
    cls = rng.choice([0, 0, 0, 1, 2, 3], n_obj).astype(np.int16)
    size = np.where((cls == 1)[:, None], [10.0, 2.5, 3.2], [4.5, 1.9, 1.6]) * rng.uniform(0.9, 1.1, (n_obj, 3))
    out = []
    t = 0.0
    for _ in range(n_frames):
        t += float(rng.choice([0.2, 0.2, 0.2, 0.1, 0.0, 0.4]))
        seen = rng.random(n_obj) < (2.0 if stable else 0.85)
        idx = np.flatnonzero(seen)
        n_clutter = 0 if stable else int(rng.integers(0, 3))
        m = idx.size + n_clutter
        moved = xy0[idx] + vel[idx] * t + rng.normal(0, 0.3, (idx.size, 2))
        xy = np.concatenate([moved, rng.uniform(-side, side, (n_clutter, 2))])
        v = np.concatenate([vel[idx] + rng.normal(0, 0.5, (idx.size, 2)), rng.normal(0, 3, (n_clutter, 2))])
        c = np.concatenate([cls[idx], rng.integers(0, 4, n_clutter).astype(np.int16)])
        sz = np.concatenate([size[idx], np.tile([4.5, 1.9, 1.6], (n_clutter, 1))]) * rng.uniform(0.95, 1.05, (m, 3))
        order = np.arange(m) if stable else rng.permutation(m)
        age = np.where(rng.random(m) < 0.3, rng.uniform(0.0, 0.15, m), 0.0)
        if rng.random() < 0.1:
            age[: m // 2] = -0.01  # negative ages are clamped
        det = ObjectSet(
            pos=np.column_stack([xy, rng.normal(0, 0.1, m)])[order],
            vel=v[order],
            size=sz[order],
            yaw=rng.uniform(-np.pi, np.pi, m),
            score=rng.uniform(0.1, 1.0, m),
            cls=c[order],
            gt_id=np.concatenate([idx, -np.ones(n_clutter, np.int64)])[order],
            source=rng.integers(0, 3, m).astype(np.int16),
            age=age,
        )
        mode = rng.random()
        has_vel = rng.random(m) < 0.5 if mode < 0.5 else np.full(m, mode < 0.75)
        has_size = rng.random(m) < 0.7 if rng.random() < 0.5 else np.ones(m, bool)
        from_v2v = rng.random(m) < 0.4 if rng.random() < 0.6 else np.zeros(m, bool)
        out.append((det, has_vel, t, has_size, from_v2v))
    return out


def _same(a: Tracks, b: Tracks) -> None:
    assert_identical(
        {k: getattr(a, k) for k in ("ids", "confirmed", "age_s", "hits", "misses")},
        {k: getattr(b, k) for k in ("ids", "confirmed", "age_s", "hits", "misses")},
    )
    assert_identical(vars(a.objects), vars(b.objects))


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize(("n_obj", "seed"), [(0, 0), (1, 1), (3, 2), (10, 3), (10, 4), (40, 5)])
def test_tracker_is_bit_identical_to_the_reference(name: str, n_obj: int, seed: int) -> None:
    cfg = CONFIGS[name]
    new, ref = Tracker(cfg), ReferenceTracker(cfg)
    for det, hv, t, hs, fv in _frames(seed, n_obj, 40):
        _same(new.update(det, hv, t, hs, fv), ref.update(det, hv, t, hs, fv))
        assert new.num_tracks == ref.num_tracks


@pytest.mark.parametrize("name", ["default", "mahalanobis", "no_age"])
@pytest.mark.parametrize("n_obj", [4, 10])
def test_stable_order_matches_the_reference(name: str, n_obj: int) -> None:
    """Every track matched by the detection in its own row (the whole-array path), flags varying."""
    cfg = CONFIGS[name]
    new, ref = Tracker(cfg), ReferenceTracker(cfg)
    for det, hv, t, hs, fv in _frames(11 + n_obj, n_obj, 40, stable=True):
        _same(new.update(det, hv, t, hs, fv), ref.update(det, hv, t, hs, fv))
    new, ref = Tracker(cfg), ReferenceTracker(cfg)
    for det, _, t, _, _ in _frames(13 + n_obj, n_obj, 40, stable=True):
        _same(new.update(det, False, t), ref.update(det, False, t))


def test_wrap_angle_shortcut_equals_wrap_angle() -> None:
    pi = np.pi
    edges = [pi, -pi, 0.0, -0.0, 3 * pi, -3 * pi, 2 * pi, 7.0, -7.0, 1e3, np.nan, np.inf]
    edges += [np.nextafter(pi, 0), np.nextafter(pi, 4), np.nextafter(-pi, 0), np.nextafter(-pi, -4)]
    rng = np.random.default_rng(0)
    for a in ([*edges], rng.uniform(-pi, pi, 1000), rng.uniform(-10, 10, 100), np.zeros(0)):
        a = np.asarray(a, float)
        with np.errstate(invalid="ignore"):  # np.mod of inf
            assert_identical(_wrap_angle(a), wrap_angle(a))
            for v in a[:20]:
                assert_identical(_wrap_angle(np.array([v, 0.5])), wrap_angle(np.array([v, 0.5])))


@pytest.mark.parametrize("n_obj", [10, 60])
def test_scalar_flags_and_empty_frames_match_the_reference(n_obj: int) -> None:
    """Scalar flags (the env's usual call), empty frames in between, and a reset mid-sequence."""
    new, ref = Tracker(), ReferenceTracker()
    for k, (det, _, t, _, _) in enumerate(_frames(7 + n_obj, n_obj, 30)):
        if k == 15:
            new.reset()
            ref.reset()
        if k % 7 == 3:
            det = ObjectSet.empty()
        flags = (bool(k % 2), True, bool(k % 3 == 0))
        _same(new.update(det, flags[0], t, flags[1], flags[2]), ref.update(det, flags[0], t, flags[1], flags[2]))


def test_reference_configs_are_distinct() -> None:
    assert len({dataclasses.astuple(c) for c in CONFIGS.values()}) == len(CONFIGS)


def test_validation_matches_the_reference() -> None:
    """Finite values whose sum overflows pass; a non-finite value or a bad class raises the same error."""
    big = ObjectSet(
        pos=np.array([[1.5e308, 0.0, 0.0], [1.5e308, 3.0, 0.0]]),
        vel=np.zeros((2, 2)),
        size=np.tile([4.5, 1.9, 1.6], (2, 1)),
        yaw=np.zeros(2),
        score=np.full(2, 0.8),
        cls=np.zeros(2, np.int16),
    )
    with np.errstate(over="ignore", invalid="ignore"):
        _same(Tracker().update(big, False, 0.0), ReferenceTracker().update(big, False, 0.0))
    bad_pos = big.updated(pos=np.array([[0.0, np.inf, 0.0], [1.0, 1.0, 0.0]]))
    bad_cls = big.updated(pos=np.zeros((2, 3)), cls=np.array([0, -1], np.int16))
    too_big = big.updated(pos=np.zeros((2, 3)), cls=np.array([0, 99], np.int16))
    for det, match in ((bad_pos, "1 rows with non-finite"), (bad_cls, "cls must be"), (too_big, "cls must be")):
        for tr in (Tracker(), ReferenceTracker()):
            with pytest.raises(ValueError, match=match):
                tr.update(det, False, 0.0)
