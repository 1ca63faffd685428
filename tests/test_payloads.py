"""Sized payloads (feature maps, point clouds) as fragments in tiles, through the channel; Table 4 arithmetic."""

from __future__ import annotations

import math
import tracemalloc

import numpy as np
import pytest

from refpts_env.comm.channel import Channel, ChannelConfig
from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.loss import GilbertElliottLoss, LossConfig
from refpts_env.comm.payloads import (
    GridTiling,
    PolarTiling,
    SizedPayload,
    dense_payload,
    points_payload,
    select_cells,
    sparse_payload,
)
from refpts_env.comm.schemes import SizedScheme, max_payload_bytes
from refpts_env.config import ConfigError, build
from refpts_env.fusion.config import BevConfig, FusionConfig, RawPointsConfig, RawSensor
from refpts_env.perception import PROFILES
from refpts_env.perception.detector import View
from refpts_env.scenario import load_scenario
from refpts_env.types import AgentStates, ObjectSet, WorldState

Z = 4.5


def make_world(xy: np.ndarray, n_agents: int = 2) -> WorldState:
    """Cars at ``xy`` heading +x, standing; the first ``n_agents`` are agents."""
    n = xy.shape[0]
    return WorldState(
        time=0.0,
        ids=np.arange(n) + 100,
        cls=np.zeros(n, np.int16),
        pos=np.column_stack([xy, np.full(n, 0.8)]),
        yaw=np.zeros(n),
        vel=np.zeros((n, 2)),
        size=np.tile([4.6, 1.9, 1.6], (n, 1)),
        is_agent=np.arange(n) < n_agents,
        agent_rows=np.arange(n_agents),
        agents=AgentStates(*[np.zeros(n_agents)] * 12),
    )


def pos2(n: int) -> np.ndarray:
    return np.column_stack([np.arange(n) * 10.0, np.zeros(n)])


def test_table4_arithmetic_is_exact() -> None:
    """The paper's Table 4 rows are float32 arithmetic; the defaults reproduce them exactly."""
    codec = Codec(CodecConfig(layout="paper"))
    kib = {m: max_payload_bytes(FusionConfig(method=m), codec, "lidar_long") / 1024 for m in ("refpts", "refpts_v")}
    assert kib == {"refpts": 900 * 12 / 1024, "refpts_v": 900 * 20 / 1024}
    assert round(max_payload_bytes(FusionConfig(method="refpts_s"), codec, "x") / 1024, 1) == 21.1
    assert max_payload_bytes(FusionConfig(method="refpts_vs"), codec, "x") == 28_800  # 28.1 KiB (paper: 28.2)
    q = max_payload_bytes(FusionConfig(method="queries"), codec, "x")
    assert q == 900 * 267 * 4 == 961_200 and round(q / 1024) == 939  # UniV2X: 939 KB, 4,693 KB/s at 5 Hz
    assert round(q * 5 / 1024) == 4693
    bev = max_payload_bytes(FusionConfig(method="bev_features"), codec, "x")
    assert bev == 200 * 200 * 256 * 4 and bev / 1024 == 40_000.0  # M3CAD: 40,000 KB, 200,000 KB/s
    light = BevConfig(preset="opencood_compressed")
    assert light.map_bytes() * 8 / 1e6 == pytest.approx(1.98, abs=0.005)  # OpenCOOD compressed: 1.98 Mb
    assert light.map_bytes() * 64 * 8 / 1e6 == pytest.approx(126.8, abs=0.1)  # its raw map: 126.8 Mb


def test_dense_map_fragments_and_tiles() -> None:
    til = GridTiling(200, 200, 0.512, 1, 1)
    p = dense_payload(til, 256 * 4, 4)
    assert p.n_fragments == p.n_tiles == 40_000
    assert np.all(p.sizes == 1028) and p.content_bytes == 40_960_000
    assert p.on_air_bytes(44) == 40_000 * (1028 + 44)
    assert sorted(p.tiles.tolist()) == list(range(40_000))
    d = np.hypot(*til.tile_centres()[p.tiles].T)
    assert np.all(np.diff(d) >= -1e-9)  # centre-out: nearest the sender first
    coarse = GridTiling(352, 176, 0.4, 16, 16)
    q = dense_payload(coarse, 4, 4)
    assert q.n_fragments == 22 * 11 and q.content_bytes == 352 * 176 * 4 and q.sizes.max() == 16 * 16 * 4 + 4


def test_fragment_counts_and_airtime_exact_through_the_channel() -> None:
    cap, lat = 6e6, 0.002
    cfg = ChannelConfig(capacity_bps=cap, jitter="none", latency_s=lat, max_age_s=100.0, queue_limit_s=100.0)
    sizes_tiles = GridTiling(30, 20, 0.5, 1, 1)
    p = dense_payload(sizes_tiles, 1000, 4)  # 600 fragments of 1,004 B
    ch = Channel(cfg, 2, np.random.default_rng(0))
    ch.send_payload(0.0, 0, p, measured_at=0.0)
    a = (1004 + 44) * 8 / cap
    # Fragment k (0-based) ends its airtime at (k + 1) a and arrives L later.
    ch.deliver(10.5 * a + lat, pos2(2), np.ones(2, bool))
    (got,) = ch.payload_deliveries()
    assert got.arrived.sum() == 10 and got.arrived[:10].all() and got.new_bytes == 10 * 1004
    ch.deliver(600 * a + lat + 1e-9, pos2(2), np.ones(2, bool))
    (got,) = ch.payload_deliveries()
    assert got.arrived.all() and got.delivered_tiles().all()
    rep = ch.frame_report()
    assert rep.packets_offered[0] == rep.packets_sent[0] == 600 == rep.packets_delivered[0, 1]
    assert rep.bytes_offered[0] == 600 * 1004 and rep.bytes_sent[0] == 600 * 1048
    assert rep.airtime_s[0] == pytest.approx(600 * a, rel=1e-12)
    assert ch.pending == 0


def test_a_40000_kb_map_is_never_materialized() -> None:
    """A whole 40,000 KB map crosses an unlimited channel to 3 receivers while the traced memory stays under a
    tenth of the map (about 1.9 MB here): the channel holds per-fragment sizes and states, never the map's bytes.
    A first run outside the trace loads the modules and kernels, whose import allocations are not the map's."""

    def cross() -> tuple[SizedPayload, list]:
        p = dense_payload(GridTiling(200, 200, 0.512, 1, 1), 256 * 4, 4)
        ch = Channel(ChannelConfig(capacity_bps=math.inf, jitter="none"), 4, np.random.default_rng(0))
        ch.send_payload(0.0, 0, p, measured_at=0.0)
        ch.deliver(0.5, pos2(4), np.ones(4, bool))
        return p, ch.payload_deliveries()

    cross()
    tracemalloc.start()
    try:
        p, got = cross()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert p.content_bytes == 40_960_000
    assert sorted(g.dst for g in got) == [1, 2, 3] and all(g.arrived.all() for g in got)
    assert peak < p.content_bytes / 10, peak


def test_burst_queue_keeps_the_head_and_counts_drops() -> None:
    cfg = ChannelConfig(capacity_bps=6e6, jitter="none")  # 0.1 s of backlog at 6 Mb/s = 75,000 B
    p = dense_payload(GridTiling(200, 200, 0.512, 1, 1), 1024, 4)
    ch = Channel(cfg, 2, np.random.default_rng(0))
    ch.send_payload(0.0, 0, p, measured_at=0.0)
    kept = 1 + 75_000 // 1072  # one on air at once + the backlog
    assert ch.backlog_s(0) == pytest.approx((kept - 1) * 1072 * 8 / 6e6)
    ch.deliver(0.05, pos2(2), np.ones(2, bool))
    (got,) = ch.payload_deliveries()
    n = int(got.arrived.sum())
    assert got.arrived[:n].all() and n == math.floor((0.05 - 0.002) / (1072 * 8 / 6e6))  # the head, in order
    rep = ch.frame_report()
    assert rep.dropped_queue[0] == 40_000 - kept


def test_fragment_loss_law() -> None:
    p_loss = 0.2
    cfg = ChannelConfig(capacity_bps=math.inf, loss=LossConfig(model="bernoulli", p_loss=p_loss))
    ch = Channel(cfg, 4, np.random.default_rng(1))
    pay = dense_payload(GridTiling(100, 100, 1.0, 1, 1), 100, 0)
    ch.send_payload(0.0, 0, pay, measured_at=0.0)
    ch.deliver(0.1, pos2(4), np.ones(4, bool))
    rep = ch.frame_report()
    lost = rep.dropped_loss[0, 1:]
    assert np.all(np.abs(lost / 10_000 - p_loss) < Z * math.sqrt(p_loss * (1 - p_loss) / 10_000))
    assert rep.packets_delivered[0, 1:].sum() + lost.sum() == 30_000


def test_gilbert_elliott_burst_equals_the_per_packet_chain() -> None:
    """The vectorized chain gives what ``n`` per-packet steps give on the same uniforms."""
    for p_gb, p_bg in ((0.2, 0.3), (0.6, 0.7), (0.9, 0.05)):
        cfg = LossConfig(model="gilbert_elliott", p_gb=p_gb, p_bg=p_bg, loss_good=0.05, loss_bad=0.9)
        m = GilbertElliottLoss(cfg, 3)
        m.bad[0, 2] = m.started[0, 2] = True  # one link already running, in the bad state
        rng = np.random.default_rng(7)
        state = rng.bit_generator.state
        got = m.lost_burst(0, np.array([1, 2]), np.zeros(2), 300, rng)
        rng.bit_generator.state = state
        u_state, u_loss = rng.random((2, 300, 2))
        bad, started = np.array([False, True]), np.array([False, True])
        want = np.zeros((300, 2), bool)
        for t in range(300):
            stepped = np.where(bad, u_state[t] >= p_bg, u_state[t] < p_gb)
            bad = np.where(~started, u_state[t] < p_gb / (p_gb + p_bg), stepped)
            started[:] = True
            want[t] = u_loss[t] < np.where(bad, 0.9, 0.05)
        assert np.array_equal(got, want) and np.array_equal(m.bad[0, [1, 2]], bad)


def test_lost_tiles_remove_exactly_their_regions() -> None:
    """A receiver covers an object of the sender's view exactly when the tile holding it arrived."""
    cfg = load_scenario("intersection", fusion="bev_features").fusion
    det = PROFILES["perfect"]
    scheme = SizedScheme(cfg, ["perfect", "perfect"], [det, det], 1398)
    rng = np.random.default_rng(0)
    xy = np.vstack([[0.0, 0.0], [30.0, 0.0], rng.uniform(-60, 90, (40, 2))])  # ego, sender, 40 cars
    world = make_world(xy)
    rows = np.arange(2, 42)
    view = View(1, rows, np.ones(40), np.ones(40), np.ones(40), np.ones(40))
    tiles = scheme.grid.tile_of(xy[rows] - xy[1])  # the sender faces +x: its frame is the world shifted
    on_map = tiles >= 0
    assert 5 < on_map.sum() < 40  # some cars lie off the sender's 102.4 m map
    for _ in range(20):
        delivered = rng.random(scheme.grid.n_tiles) < 0.5
        got = scheme.covered(1, view, world, delivered)
        assert np.array_equal(got, on_map & delivered[np.maximum(tiles, 0)])
    assert np.array_equal(scheme.covered(1, view, world, np.ones(scheme.grid.n_tiles, bool)), on_map)


def test_sparse_cells_follow_confident_detections() -> None:
    til = GridTiling(100, 100, 0.5, 1, 1)
    objs = ObjectSet(
        pos=np.array([[10.0, 0.0, 0.8], [-10.0, 5.0, 0.8]]),
        vel=np.zeros((2, 2)),
        size=np.array([[4.0, 2.0, 1.6], [4.0, 2.0, 1.6]]),
        yaw=np.zeros(2),
        score=np.array([0.9, 0.3]),
        cls=np.zeros(2, np.int16),
    )
    sel = select_cells(til, objs, threshold=0.5, margin_m=0.0)
    assert sel.sum() == 8 * 4  # a 4 x 2 m box over 0.5 m cells; the 0.3 box is not sent
    cells = np.flatnonzero(sel)
    centres = np.column_stack([(cells // 100 + 0.5) * 0.5 - 25.0, (cells % 100 + 0.5) * 0.5 - 25.0])
    assert np.all(np.abs(centres[:, 0] - 10.0) <= 2.0) and np.all(np.abs(centres[:, 1]) <= 1.0)
    p = sparse_payload(til, sel, 1024, 2, 4)
    assert p.n_fragments == 32 and np.all(p.sizes == 1024 + 2 + 4) and p.content_bytes == 32 * 1026
    top = select_cells(til, objs, threshold=0.5, margin_m=0.0, top_fraction=40 / til.n_cells)
    assert top.sum() == 40 and sel[top].sum() == 32  # the confident box first, then the other's cells


def test_raw_points_in_polar_tiles() -> None:
    t = PolarTiling.for_points(60.0, 690)
    assert t.n_tiles >= 690
    p = points_payload(t, 60_000, 16, 4)
    assert p.content_bytes == 60_000 * 16 and p.sizes.max() <= 1398
    assert abs(p.sizes.max() - p.sizes.min()) <= 16  # equal shares of points
    xy = np.array([[10.0, 0.0], [-59.0, 1.0], [0.0, 61.0]])
    tiles = t.tile_of(xy)
    assert tiles[2] == -1 and tiles[0] != tiles[1]


def test_bad_payload_configs_name_the_field() -> None:
    with pytest.raises(ConfigError, match="tile_cells"):
        BevConfig(tile_cells=(2, 1))  # 2 x 1,024 B + header > one packet
    with pytest.raises(ConfigError, match="tile_cells"):
        SizedScheme(FusionConfig(method="bev_features"), ["x"], [PROFILES["gt"]], 1000)  # channel packets are smaller
    with pytest.raises(ConfigError, match="bytes_per_point"):
        bad = RawPointsConfig(sensors={"default": RawSensor("lidar", 10, 1397)})
        SizedScheme(FusionConfig(method="raw_points", raw_points=bad), ["x"], [PROFILES["gt"]], 1398)
    with pytest.raises(ConfigError, match=r"fusion\.method"):
        build(FusionConfig, {"method": "bev_magic"})
    with pytest.raises(ConfigError, match="preset"):
        BevConfig(preset="huge")
    with pytest.raises(ConfigError, match="query_dim"):
        build(FusionConfig, {"queries": {"query_dim": 259}})


def test_air_bytes_and_fragment_index_are_the_cached_arrays_of_the_formula() -> None:
    """SizedPayload.air_bytes(o) is ``(sizes + o)`` as float64 and fragment_index() ``arange(F)``: read-only, one
    array per overhead (the scheduler slices them instead of computing a row's sizes)."""
    sizes = np.array([1, 1398, 700, 5], np.int64)
    p = SizedPayload("bev_features", sizes, np.arange(4, dtype=np.int64), int(sizes.sum()), 4)
    for o in (0, 44):
        a = p.air_bytes(o)
        assert a.dtype == np.float64 and a.tobytes() == (sizes + o).astype(np.float64).tobytes()
        assert p.air_bytes(o) is a and not a.flags.writeable
    idx = p.fragment_index()
    assert idx.dtype == np.int64 and idx.tolist() == [0, 1, 2, 3] and not idx.flags.writeable
