"""Propagation on the channel: 3GPP TR 37.885 / WINNER+ B1 path loss, shadowing, buildings, blocking vehicles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from refpts_env.comm.channel import Channel, ChannelConfig
from refpts_env.comm.propagation import (
    LOS,
    NLOS,
    PropagationConfig,
    blockage_params,
    fer,
    path_loss_db,
    pdr_closed_form,
    segments_blocking,
    segments_blocking_numpy,
    segments_cross,
    segments_cross_numpy,
    segments_hit_boxes,
    segments_hit_boxes_numpy,
)
from refpts_env.config import ConfigError, build
from refpts_env.kernels import radio_kernels
from refpts_env.types import AgentStates, WorldState

Z = 4.5  # standard errors allowed


def ring(n: int, d: float, phase: float) -> np.ndarray:
    th = phase + 2 * math.pi * np.arange(n) / n
    return np.column_stack([d * np.cos(th), d * np.sin(th)])


def simulated_pdr(prop: PropagationConfig, dists: list[float], n_rx: int, frames: int, seed: int) -> np.ndarray:
    """Sender 0 at the origin, ``n_rx`` receivers on a ring per distance; every frame the rings turn by a
    random angle (the links move far beyond the decorrelation distance: independent shadowing)."""
    cfg = ChannelConfig(
        propagation=prop, comm_range_m=5000.0, jitter="none", max_age_s=10.0, capacity_bps=6e6, queue_limit_s=10.0
    )
    n = 1 + n_rx * len(dists)
    ch = Channel(cfg, n, np.random.default_rng(seed))
    motion = np.random.default_rng(seed + 1)
    present = np.ones(n, bool)
    for f in range(frames):
        pos = np.vstack([[0.0, 0.0], *[ring(n_rx, d, motion.uniform(0, 2 * math.pi)) for d in dists]])
        ch.send(f * 1.0, 0, [b"x" * 100], measured_at=f * 1.0)
        ch.deliver(f * 1.0 + 0.5, pos, present)
    rep = ch.frame_report()
    ok = rep.packets_delivered[0, 1:].reshape(len(dists), n_rx).sum(axis=1)
    return ok / (n_rx * frames)


@pytest.mark.parametrize(
    ("model", "env", "dists"),
    [
        ("3gpp", "highway", [100.0, 600.0, 900.0, 1200.0]),
        ("3gpp", "urban", [100.0, 1500.0, 2500.0]),
        ("winner_b1", "highway", [100.0, 280.0, 320.0, 400.0]),
    ],
)
def test_pdr_vs_distance_matches_closed_form(model: str, env: str, dists: list[float]) -> None:
    prop = PropagationConfig(model=model, environment=env)  # type: ignore[arg-type]
    n_rx, frames = 60, 40
    got = simulated_pdr(prop, dists, n_rx, frames, seed=3)
    want = pdr_closed_form(prop, np.array(dists), 6e6)
    n = n_rx * frames
    for g, w in zip(got, want, strict=True):
        assert abs(g - w) <= Z * math.sqrt(max(w * (1 - w), 1e-4) / n), (got, want)
    assert want[0] > 0.99 and want[-1] < want[0]  # the curve really falls off over the tested range


def test_closed_form_limits_and_formulas() -> None:
    p = PropagationConfig(model="3gpp", environment="highway", carrier_ghz=5.9)
    # TR 37.885 highway LOS: 32.4 + 20 log10 d + 20 log10 fc.
    assert path_loss_db(p, np.array([100.0]))[0] == pytest.approx(32.4 + 40 + 20 * math.log10(5.9))
    u = PropagationConfig(model="3gpp", environment="urban")
    assert path_loss_db(u, np.array([100.0]))[0] == pytest.approx(38.77 + 33.4 + 18.2 * math.log10(5.9))
    assert path_loss_db(u, np.array([100.0]), NLOS)[0] == pytest.approx(36.85 + 60 + 18.9 * math.log10(5.9))
    # Without shadowing the PDR is 1 - FER above the sensing threshold and 0 below it.
    flat = PropagationConfig(model="3gpp", shadowing=False)
    d = np.array([10.0, 3000.0])
    pdr = pdr_closed_form(flat, d, 6e6)
    rx = 23.0 - path_loss_db(flat, d)
    assert pdr[1] == 0.0 and rx[1] < -85.0
    assert pdr[0] == pytest.approx(1.0 - fer(rx[0] + 95.0 + 10 * math.log10(10e6 / 6e6)))
    assert fer(np.array([-3.0, 10.0, 40.0])).tolist() == [1.0, 0.4, 1e-3]


def test_nlos_through_building_below_los_at_same_distance() -> None:
    prop = PropagationConfig(model="3gpp", environment="urban")
    d = 150.0
    cfg = ChannelConfig(propagation=prop, comm_range_m=5000.0, jitter="none", max_age_s=10.0)
    # Receivers at +-x; a building between the sender and the receivers on the +x side.
    n = 61
    ch = Channel(cfg, n, np.random.default_rng(0))
    building = (np.array([[40.0, -200.0], [60.0, -200.0], [60.0, 200.0], [40.0, 200.0]]),)
    motion = np.random.default_rng(1)
    for f in range(60):
        y = motion.uniform(-30, 30, 30)
        pos = np.vstack([[0.0, 0.0], np.column_stack([np.full(30, d), y]), np.column_stack([np.full(30, -d), y])])
        world = WorldState(
            time=f * 1.0,
            ids=np.arange(n),
            cls=np.zeros(n, np.int16),
            pos=np.column_stack([pos, np.full(n, 0.8)]),
            yaw=np.zeros(n),
            vel=np.zeros((n, 2)),
            size=np.tile([0.1, 0.1, 1.5], (n, 1)),
            is_agent=np.ones(n, bool),
            agent_rows=np.arange(n),
            agents=AgentStates(*[np.zeros(n)] * 12),
            occluders=building,
        )
        ch.set_scene(world)
        ch.send(f * 1.0, 0, [b"x" * 100], measured_at=f * 1.0)
        ch.deliver(f * 1.0 + 0.5, pos, np.ones(n, bool))
    rep = ch.frame_report()
    nlos = rep.packets_delivered[0, 1:31].sum() / (30 * 60)
    los = rep.packets_delivered[0, 31:].sum() / (30 * 60)
    # Distances 150-153 m; the closed forms bracket the measured ratios.
    want_los = pdr_closed_form(prop, np.array([150.0, 153.0]), 6e6)
    want_nlos = pdr_closed_form(prop, np.array([150.0, 153.0]), 6e6, cond=NLOS)
    assert los > 0.99 and los >= want_los.min() - 0.01
    assert nlos < 0.05 and abs(nlos - want_nlos.mean()) < Z * math.sqrt(max(want_nlos.mean(), 1e-3) / 1800) + 0.01
    assert nlos < los


def test_shadowing_decorrelates_with_motion() -> None:
    """Same positions: the same shadowing, so a link above/below threshold stays so; moving far: new draws."""
    prop = PropagationConfig(model="3gpp", environment="highway")
    cfg = ChannelConfig(propagation=prop, comm_range_m=5000.0, jitter="none", max_age_s=10.0)
    n = 201
    ch = Channel(cfg, n, np.random.default_rng(4))
    pos = np.vstack([[0.0, 0.0], ring(n - 1, 1150.0, 0.0)])  # near the sensing edge: shadowing decides
    # Static links keep their shadowing: who can sense the sender does not change between frames.
    sensed_sets = []
    for f in range(3):
        ch.deliver(f * 1.0, pos, np.ones(n, bool))
        sensed_sets.append(set(np.flatnonzero(ch._radio.sensed[0])))  # type: ignore[union-attr]
    assert sensed_sets[0] == sensed_sets[1] == sensed_sets[2]
    assert 20 < len(sensed_sets[0]) < 180
    moved = np.vstack([[0.0, 0.0], ring(n - 1, 1150.0, 0.5)])  # ~570 m per link: decorrelated
    ch.deliver(10.0, moved, np.ones(n, bool))
    after = set(np.flatnonzero(ch._radio.sensed[0]))  # type: ignore[union-attr]
    assert after != sensed_sets[0]


def test_vehicle_blockage_geometry_and_loss() -> None:
    a0, a1 = np.array([[0.0, 0.0]]), np.array([[100.0, 0.0]])
    boxes = np.array([[50.0, 0.0], [50.0, 10.0]])
    half = np.array([[2.3, 0.9], [2.3, 0.9]])
    hit = segments_hit_boxes(a0, a1, boxes, np.zeros(2), half, np.full((1, 2), -1))
    assert hit.tolist() == [[True, False]]
    assert segments_hit_boxes(a0, a1, boxes, np.zeros(2), half, np.array([[-1, 0]])).tolist() == [[False, False]]
    assert segments_cross(a0, a1, np.array([[50.0, -5.0, 50.0, 5.0], [50.0, 5.0, 50.0, 20.0]])).tolist() == [True]
    mu, sig, active = blockage_params(np.array([100.0]), np.array([1.5]), np.array([1.5]), np.array([1.6]))
    assert mu[0] == pytest.approx(9.0 + max(0.0, 15 * 2 - 41)) and sig[0] == 4.5 and active[0]
    mu, sig, active = blockage_params(np.array([1000.0]), np.array([1.5]), np.array([3.0]), np.array([1.6]))
    assert mu[0] == pytest.approx(5.0 + 4.0) and sig[0] == 4.0
    _, _, active = blockage_params(np.array([100.0]), np.array([3.0]), np.array([3.0]), np.array([1.6]))
    assert not active[0]


def test_bad_propagation_config_names_field() -> None:
    with pytest.raises(ConfigError, match=r"propagation\.model"):
        build(ChannelConfig, {"propagation": {"model": "rayleigh"}})
    with pytest.raises(ConfigError, match="environment"):
        PropagationConfig(environment="rural")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="contention"):
        build(ChannelConfig, {"contention": {"model": "sepulcre"}})  # needs a propagation model
    with pytest.raises(ConfigError, match="penetration"):
        ChannelConfig(penetration=1.5)
    with pytest.raises(ConfigError, match="penetration"):
        build(ChannelConfig, {"penetration": -0.1})


def test_los_is_default_condition() -> None:
    p = PropagationConfig(model="3gpp")
    assert path_loss_db(p, np.array([50.0]), LOS)[0] == path_loss_db(p, np.array([50.0]))[0]


def _degenerate_geometry(rng: np.random.Generator, n_l: int, n_b: int) -> tuple[np.ndarray, ...]:
    """Segments and boxes on a coarse grid (ends on edges, corners, axis-parallel and zero-length segments,
    zero-size boxes), with some NaN and infinite coordinates."""
    a0 = rng.integers(-4, 5, (n_l, 2)).astype(float) * 0.5
    a1 = np.where(rng.random((n_l, 1)) < 0.15, a0, rng.integers(-4, 5, (n_l, 2)) * 0.5)
    centre = rng.integers(-3, 4, (n_b, 2)) * 0.5
    yaw = rng.choice([0.0, math.pi / 2, math.pi, -math.pi / 4, 0.3], n_b)
    half = rng.choice([0.0, 0.25, 0.5, 1.0], (n_b, 2))
    for arr in (a0, a1, centre):
        bad = rng.random(arr.shape) < 0.03
        arr[bad] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
    return a0, a1, centre, yaw, half


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # inf - inf in the numpy reference
def test_geometry_kernels_give_the_numpy_booleans(grid: bool) -> None:
    """The compiled slab and crossing tests equal the numpy ones on every pair, edge cases included."""
    rng = np.random.default_rng(17 + grid)
    n_hits = n_cross = 0
    for _ in range(40):
        n_l, n_b = int(rng.integers(1, 12)), int(rng.integers(1, 40))
        if grid:
            a0, a1, centre, yaw, half = _degenerate_geometry(rng, n_l, n_b)
        else:
            a0, a1 = rng.normal(0.0, 60.0, (n_l, 2)), rng.normal(0.0, 60.0, (n_l, 2))
            centre, yaw = rng.normal(0.0, 40.0, (n_b, 2)), rng.uniform(-math.pi, math.pi, n_b)
            half = rng.uniform(0.5, 6.0, (n_b, 2))
        exclude = rng.integers(-1, n_b, (n_l, 2))
        got = segments_hit_boxes(a0, a1, centre, yaw, half, exclude)
        want = segments_hit_boxes_numpy(a0, a1, centre, yaw, half, exclude)
        np.testing.assert_array_equal(got, want)
        n_hits += int(want.sum())
        step = rng.integers(-4, 5, (n_b, 2)) * 0.5 if grid else rng.normal(0.0, 40.0, (n_b, 2))
        seg = np.concatenate([centre, centre + step], axis=1)
        got_c, want_c = segments_cross(a0, a1, seg), segments_cross_numpy(a0, a1, seg)
        np.testing.assert_array_equal(got_c, want_c)
        n_cross += int(want_c.sum())
    assert n_hits > 30 and n_cross > 30  # both outcomes occur


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # inf - inf in the numpy reference
def test_blocking_kernel_gives_the_numpy_hits_and_heights(grid: bool) -> None:
    """The compiled "any box hit, tallest box hit" per segment equals the numpy reduction of the slab test:
    degenerate geometry, every box excluded, one box, equal, zero, negative and NaN heights."""
    rng = np.random.default_rng(31 + grid)
    n_any = n_tall = 0
    for trial in range(60):
        n_l, n_b = int(rng.integers(1, 12)), int(rng.integers(1, 40)) if trial % 7 else 1
        if grid:
            a0, a1, centre, yaw, half = _degenerate_geometry(rng, n_l, n_b)
        else:
            a0, a1 = rng.normal(0.0, 60.0, (n_l, 2)), rng.normal(0.0, 60.0, (n_l, 2))
            centre, yaw = rng.normal(0.0, 40.0, (n_b, 2)), rng.uniform(-math.pi, math.pi, n_b)
            half = rng.uniform(0.5, 6.0, (n_b, 2))
        exclude = rng.integers(-1, n_b, (n_l, 2))
        if trial % 5 == 0 and n_b <= 2:
            exclude[:, :n_b] = np.arange(n_b)  # every box excluded: nothing hit
        height = rng.choice([0.0, 1.5, 1.5, 3.2, -1.0, np.nan], n_b, p=[0.1, 0.3, 0.2, 0.3, 0.05, 0.05])
        got = segments_blocking(a0, a1, centre, yaw, half, exclude, height)
        want = segments_blocking_numpy(a0, a1, centre, yaw, half, exclude, height)
        for g, w in zip(got, want, strict=True):
            assert g.dtype == w.dtype and g.tobytes() == w.tobytes()
        n_any += int(want[0].sum())
        n_tall += int((want[1] > 1.5).sum())
    assert n_any > 30 and n_tall > 5  # hits and tall blockers occur
    with pytest.raises(ValueError):  # no box at all: numpy's empty reduction, on both paths
        segments_blocking(a0, a1, centre[:0], yaw[:0], half[:0], np.full((n_l, 2), -1), height[:0])
