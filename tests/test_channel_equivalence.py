"""The channel's per-frame shortcuts give exactly what the computations they replace give.

Each shortcut (cached link geometry, integer bin counts, the mean fragment size from the cumulative sum,
the per-delivery cache of the radio's loss probabilities, the cached fragment budget, forgetting finished
bursts) is checked against the original expression, bit for bit: none of them reorders a floating-point
sum, so no tolerance is needed. The whole channel is checked end to end by the fingerprint of issue 10's
report (seeded episodes, every counter, delivery and track identical to the previous code).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import pickle

import numpy as np
import pytest
from channel_fingerprints import SCENARIOS, run_scenario
from random_channels import GRID_STEP, random_timing
from test_contention import highway_world
from test_contention import loaded as loaded_channel

from refpts_env.comm import bursts, scheduler
from refpts_env.comm.bursts import Burst
from refpts_env.comm.channel import Channel, ChannelConfig
from refpts_env.comm.channel_config import Delivery, new_delivery
from refpts_env.comm.payloads import GridTiling, SizedPayload, dense_payload
from refpts_env.comm.propagation import PropagationConfig
from refpts_env.comm.report import ChannelReport
from refpts_env.frozen import frozen_record


def _payload(n: int, rng: np.random.Generator) -> SizedPayload:
    sizes = rng.integers(1, 1399, n).astype(np.int64)
    return SizedPayload("bev_features", sizes, np.arange(n, dtype=np.int64), int(sizes.sum()), n)


def test_link_geometry_rows_equal_per_sender_distances_and_bins() -> None:
    rng = np.random.default_rng(3)
    ch = Channel(ChannelConfig(), 5, np.random.default_rng(0))
    pos = rng.normal(0.0, 150.0, (5, 2))
    pos[3] = np.nan  # never seen
    ch._last_pos[:] = pos
    ch._link_geometry()
    for s in range(5):
        ref = np.hypot(*(pos - pos[s]).T)
        np.testing.assert_array_equal(ch._dist[s], ref)  # exact, NaN where unknown
        bins = np.searchsorted(ch._bins, ref, side="right") - 1
        np.testing.assert_array_equal(ch._dist_bin[s], bins)
    np.testing.assert_array_equal(ch._pos_known, [True, True, True, False, True])


def test_count_bins_equals_bincount_formula() -> None:
    rng = np.random.default_rng(4)
    ch = Channel(ChannelConfig(pdr_bin_edges_m=(0.0, 50.0, 100.0, 300.0)), 6, np.random.default_rng(0))
    nb = ch._bins.size - 1
    tried_ref = np.zeros((6, nb), np.int64)
    ok_ref = np.zeros((6, nb), np.int64)
    for _ in range(50):
        ch._last_pos[:] = rng.uniform(-400.0, 400.0, (6, 2))
        ch._link_geometry()
        src = int(rng.integers(6))
        dst = np.flatnonzero(rng.random(6) < 0.7)
        n = int(rng.integers(1, 80))
        ok = rng.integers(0, n * 3 + 1, dst.size)
        ch._count_bins(src, dst, n, ok)
        b = np.searchsorted(ch._bins, ch._dist[src, dst], side="right") - 1  # the original expression
        use = (b >= 0) & (b < nb)
        tried_ref[src] += np.bincount(b[use], minlength=nb) * n
        ok_ref[src] += np.bincount(b[use], weights=ok[use], minlength=nb).astype(np.int64)
    np.testing.assert_array_equal(ch._c_tried, tried_ref)
    np.testing.assert_array_equal(ch._c_ok, ok_ref)
    assert ch._c_tried.sum() > 0 and ch._c_ok.sum() > 0


def test_mean_fragment_size_from_cum_is_the_numpy_mean() -> None:
    rng = np.random.default_rng(5)
    for n in (1, 7, 70, 40_000):
        p = _payload(n, rng)
        b = Burst(0, 0, p, 0.0, 0.0, 0, 2, n)
        for _ in range(20):
            lo = int(rng.integers(0, n))
            k = int(rng.integers(lo + 1, n + 1))
            ref = float(p.sizes[np.arange(lo, k)].mean())
            assert float(b.cum[k] - b.cum[lo]) / (k - lo) == ref


def test_fragment_budget_cache_matches_searchsorted() -> None:
    rng = np.random.default_rng(6)
    p = _payload(3000, rng)
    for budget in (0.0, 1441.0, 75_000.0, 75_000.5, 1e9, math.inf):
        for o in (0, 44):
            want = (
                p.n_fragments if math.isinf(budget) else int(np.searchsorted(np.cumsum(p.sizes + o), budget, "right"))
            )
            assert p.fragments_within(budget, o) == want
            assert p.fragments_within(budget, o) == want  # cached answer


def test_loss_probability_cache_returns_the_uncached_values() -> None:
    cfg = ChannelConfig(
        penetration=1.0,
        propagation=PropagationConfig(model="3gpp"),
    )
    ch = Channel(cfg, 4, np.random.default_rng(0))
    radio = ch._radio
    assert radio is not None
    pos = np.array([[0.0, 0.0], [80.0, 3.0], [210.0, -4.0], [420.0, 0.0]])
    radio.prepare(pos, np.ones(4, bool))
    dst = np.array([1, 2, 3])
    air = np.array([0.0019])
    sen, p = radio.loss_probability(0, dst, air)
    sen_ref, p_ref = radio._loss_probability(0, dst, air)
    np.testing.assert_array_equal(sen, sen_ref)
    np.testing.assert_array_equal(p, p_ref)
    assert radio.loss_probability(0, dst, air)[1] is p  # the same delivery: served from the cache
    assert p[2, 0] > p[0, 0]  # farther receivers lose more
    radio.prepare(pos + 5.0, np.ones(4, bool))
    assert radio.loss_probability(0, dst, air)[1] is not p  # a new delivery recomputes


@pytest.mark.parametrize("loaded", [False, True])
def test_packet_losses_rows_equal_the_per_packet_probabilities(loaded: bool) -> None:
    """A delivery's packets computed together (``Radio.packet_losses``) give each packet's own answer."""
    # Background CAMs around the agents and Sepulcre's contention: the collision terms are on.
    cfg = (
        loaded_channel(1.0, capacity_bps=6e6) if loaded else ChannelConfig(propagation=PropagationConfig(model="3gpp"))
    )
    ch = Channel(cfg, 4, np.random.default_rng(2))
    radio = ch._radio
    assert radio is not None
    world = highway_world(120, spacing=6.0)
    radio.set_scene(world)
    pos = world.pos[:4, :2] * np.array([[1.0], [4.0], [10.0], [20.0]])  # 0, 80, 400, 1200 m along the road
    radio.prepare(pos, np.ones(4, bool))
    assert (radio._cont is not None) == loaded
    src = np.array([0, 0, 0, 1, 1, 3, 2, 2])
    dst = np.array([1, 2, 3, 0, 2, 1, 0, 3])
    air = np.array([4e-4, 4e-4, 4e-4, 1.9e-3, 1.9e-3, 7e-5, 3e-4, 3e-4])
    sen, p = radio.packet_losses(src, dst, air)
    for m in range(src.size):
        sen_1, p_1 = radio.loss_probability(int(src[m]), dst[m : m + 1], air[m : m + 1])
        assert sen[m] == sen_1[0] and p[m].tobytes() == p_1[0, 0].tobytes()
    assert (p > 0).all() and (p < 1).sum() >= 6  # (the 1200 m link is never sensed: p = 1)


def test_finished_bursts_are_forgotten_and_results_unchanged() -> None:
    """A map too big for the channel: its unsent tail expires; the burst is forgotten, not kept forever."""
    tiling = GridTiling(200, 200, 0.512)
    payload = dense_payload(tiling, 1024, 4)
    ch = Channel(ChannelConfig(), 3, np.random.default_rng(1))
    pos = np.array([[0.0, 0.0], [30.0, 0.0], [60.0, 0.0]])
    present = np.ones(3, bool)
    delivered = []
    for f in range(40):
        t = 0.2 * f
        for s in range(3):
            ch.send_payload(t, s, payload, measured_at=t)
        ch.deliver(t + 0.1, pos, present)
        delivered.append(sum(d.new_bytes for d in ch.payload_deliveries()))
        rep = ch.frame_report()
        assert len(ch._bursts) <= 6  # this frame's and the previous frame's bursts at most
        assert rep.dropped_expired_tx.sum() >= 0
    assert ch._vector_sticky  # tails were discarded: the vectorized scheduler stays in use
    assert min(delivered[1:]) > 0
    # A 40,000 KB map per sender at 6 Mbit/s: what arrives is bounded by the capacity of a frame.
    assert max(delivered) <= 2 * 6e6 * 0.2 / 8


@pytest.mark.parametrize("capacity", [6e6, math.inf])
def test_sized_and_packet_traffic_same_seed_same_run(capacity: float) -> None:
    """Mixed packets and payloads through the shortcuts: two identical runs agree exactly."""

    def run() -> list[tuple]:
        ch = Channel(ChannelConfig(capacity_bps=capacity), 3, np.random.default_rng(9))
        rng = np.random.default_rng(2)
        out = []
        for f in range(15):
            t = 0.2 * f
            ch.send(t, 0, [bytes(int(rng.integers(1, 1398))) for _ in range(3)], measured_at=t)
            ch.send_payload(t, 1, _payload(200, rng), measured_at=t)
            pos = rng.uniform(-200.0, 200.0, (3, 2))
            d = ch.deliver(t + 0.1, pos, np.ones(3, bool))
            out.append(tuple((x.src, x.dst, x.arrived_at) for x in d))
            out.append(tuple((x.src, x.dst, x.new_bytes, x.arrived.tobytes()) for x in ch.payload_deliveries()))
            r = ch.frame_report()
            out.append((r.link_tried.tobytes(), r.link_ok.tobytes(), r.packets_delivered.tobytes()))
        return out

    a, b = run(), run()
    assert a == b
    assert any(len(x) for x in a[1::3])  # payload fragments arrived


#: Digests of :mod:`channel_fingerprints`' scenarios, recorded with the channel of main at 190b7bc (before the
#: scheduler rewrite): every delivery, payload head, report counter and random-stream state must stay identical.
FINGERPRINTS = {
    "default-packets": "8b3ca2b05801af5157094581",
    "default-bev": "93814e31aa0f3e5834a19c24",
    "default-mixed": "62c5b6e0ba25cb468b2f3daa",
    "per_sender-mixed": "0beed81f521f0047fc838155",
    "inf-mixed": "67dad9f4045f01a13bee12a5",
    "inf-bev": "a6da08f139b0c2e34d63452a",
    "inf-preamble-mixed": "f0a17c93c4ca840eb3b721ce",
    "3M-preamble-bev": "351aec7c8f168ec7cc289c58",
    "bernoulli-trunc-mixed": "13c5ad26c6bb2739ff944714",
    "ge-nojitter-rand": "8bf78614b723beb4c562c5c5",
    "distance-bursty-mixed": "4db8a4f446df90c8ac227202",
    "qbytes-mixed": "5a8bfb25c70c4cc83736e538",
    "age-latency-bev": "4ff93e4466903526dd585292",
    "prop-packets": "5458cf75198e8b2754cf3f84",
    "radio-packets": "88de4c3e44cc1ee69686d035",
    "radio-bev": "154f1292a7e7f5b52b1619ab",
    "radio-per_sender-mixed": "0bc93e304f595cae71014f62",
    "winner-cpm-mixed": "ff56606e600a9a852f197585",
    "dcc-bg-mixed": "591cdd369789808396cdc00d",
    "dcc-prop-bev": "8c087be523b7e15d3abadfd7",
    "bg-stretch-bev": "6c9b58170c5526f742836e43",
    "bg-fixed-packets": "f440a02e646a14d5e73407e1",
    "radio-inf-bev": "c83302f352632749bcabf964",
    "range-points": "8168c0c943aa9ce65e118242",
    "radio-rand": "7cf5235d4dfd80eff70193f6",
    "short-queue-rand": "3663f1c420f2d54cb6e1b0d5",
    # A loss model under the radio (recorded at 70d2902): the loss model's draws, then the radio's.
    "radio-bernoulli-packets": "0b6267dc865913e58b3ea679",
    "radio-distance-trunc-rand": "855b0c211ab422bbb6e72397",
}


def test_every_scenario_has_a_fingerprint() -> None:
    assert set(FINGERPRINTS) == set(SCENARIOS)


@pytest.mark.parametrize("name", sorted(FINGERPRINTS))
def test_channel_fingerprint_unchanged(name: str) -> None:
    assert run_scenario(name) == FINGERPRINTS[name]


def _random_traffic(seed: int, grid: bool = False, packets: bool = True) -> str:
    """A random channel and random packets and payloads at random times (tight ages: many discards).

    ``grid``: every time and service time on a dyadic grid (capacity 2**23 bit/s, times in 1/64 s), so that
    sums are exact and rows start exactly at the next offer or end exactly at their deadline (the ties).
    ``packets``: whether packets are sent too (without, every queue holds pooled bursts only).
    """
    rng = np.random.default_rng(seed)
    step = GRID_STEP
    cfg = ChannelConfig(**random_timing(rng, grid))
    n = int(rng.integers(2, 6))
    ch = Channel(cfg, n, np.random.default_rng(seed + 100))
    h = hashlib.sha256()
    t = 0.0
    stale = 0.0
    for _ in range(40):
        t += step * int(rng.choice([0, 1, 3, 12])) if grid else float(rng.choice([0.0, 0.01, 0.05, 0.2]))
        if rng.random() < 0.3:
            stale = t  # later offers may share this measurement time
        for s in rng.permutation(n).tolist():
            back = step * int(rng.integers(0, 13)) if grid else float(rng.uniform(0.0, 0.2))
            meas = stale if rng.random() < 0.3 else max(0.0, t - back)
            if rng.random() < 0.5 and packets:
                ch.send(t, s, [bytes(int(rng.integers(1, 1399))) for _ in range(int(rng.integers(1, 6)))], meas)
            if rng.random() < 0.6:
                k = int(rng.integers(1, 200))
                sizes = (
                    np.full(k, int(rng.integers(1, 1399))) if rng.random() < 0.5 else rng.integers(1, 1399, k)
                ).astype(np.int64)
                ch.send_payload(t, s, SizedPayload("bev_features", sizes, np.arange(k), int(sizes.sum()), k), meas)
        if rng.random() < 0.7:
            t += step * int(rng.integers(0, 7)) if grid else float(rng.uniform(0.0, 0.1))
            pos = rng.uniform(0.0, 200.0, (n, 2))
            d = ch.deliver(t, pos, rng.random(n) < 0.9)
            h.update(repr([(x.src, x.dst, x.sent_at, x.arrived_at) for x in d]).encode())
            for p in ch.payload_deliveries():
                h.update(repr((p.src, p.dst, p.pid, p.new_bytes)).encode() + p.head.tobytes())
            r = ch.frame_report()
            for name in (
                "packets_sent", "bytes_sent", "dropped_queue", "dropped_expired_tx", "airtime_s", "packets_delivered",
                "bytes_delivered", "dropped_loss", "dropped_expired", "dropped_out_of_range", "aoi", "link_tried",
                "link_ok",
            ):  # fmt: skip
                h.update(np.asarray(getattr(r, name)).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("seed", range(40))
def test_row_walk_equals_the_array_scheduler(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The row-by-row round robin gives what recomputing the whole rotation after each discard gives."""
    walk = _random_traffic(seed)
    monkeypatch.setattr(scheduler, "_MIN_SVC_REL", math.inf)  # every segment through _serve_arrays
    assert _random_traffic(seed) == walk


@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.parametrize("seed", range(40))
def test_compiled_walk_equals_the_python_walk(seed: int, grid: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled round robin (refpts_env.comm._scheduler_kernels.walk) gives what the Python walk gives,
    ties at the next offer and at the deadline included (``grid``)."""
    pytest.importorskip("numba")
    monkeypatch.setattr(scheduler, "_COMPILED_MIN_ROWS", 0)  # every segment through the kernel
    compiled = _random_traffic(seed, grid)
    monkeypatch.setattr(scheduler, "scheduler_kernels", lambda: None)  # the Python walk of _serve
    assert _random_traffic(seed, grid) == compiled


def test_fast_payload_delivery_has_the_constructors_state() -> None:
    """bursts._collect's PayloadDelivery (one dict update) holds what the dataclass constructor sets."""
    from refpts_env.comm.bursts import PayloadDelivery, _delivery

    pay = _payload(5, np.random.default_rng(0))
    b = Burst(src=2, pid=9, payload=pay, measured_at=0.25, offered_at=0.3, seq=4, n_agents=3, n_keep=5)
    head = np.array([True, False, True])
    ref, fast = PayloadDelivery(2, 1, 9, pay, 0.25, head, 123), _delivery(b, 1, head, 123)
    assert list(vars(fast)) == list(vars(ref))
    assert all(vars(fast)[k] is vars(ref)[k] for k in ("payload", "head"))
    assert (fast.src, fast.dst, fast.pid, fast.measured_at, fast.new_bytes) == (2, 1, 9, 0.25, 123)
    assert fast.arrived.tolist() == ref.arrived.tolist() == [True, False, True, False, False]


@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.parametrize("seed", range(20))
def test_compiled_arrival_equals_the_numpy_arrival(seed: int, grid: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """Payload fragments' arrival compiled (refpts_env.comm._scheduler_kernels.arrive) gives what numpy gives:
    the same latency draws, states, counters, pending arrivals and deliveries."""
    pytest.importorskip("numba")
    compiled = _random_traffic(seed, grid)
    monkeypatch.setattr(bursts, "scheduler_kernels", lambda: None)  # bursts._arrive's numpy branch
    assert _random_traffic(seed, grid) == compiled


@pytest.mark.parametrize("name", sorted(n for n in FINGERPRINTS if "bev" in n or "mixed" in n or "rand" in n))
def test_fingerprints_without_the_compiled_arrival(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The fingerprinted scenarios with sized payloads give the same digest on the numpy arrival."""
    monkeypatch.setattr(bursts, "scheduler_kernels", lambda: None)
    assert run_scenario(name) == FINGERPRINTS[name]


@pytest.mark.parametrize("seed", range(4))
def test_compiled_pairwise_sum_equals_numpy_sum(seed: int) -> None:
    """_scheduler_kernels.pairwise_sum adds a slice in numpy's order: the float ``np.sum`` returns, at every
    length around its block boundaries (8, 128 and their halvings), signed zeros and wide magnitudes included."""
    pytest.importorskip("numba")
    from refpts_env.comm import _scheduler_kernels as kern

    rng = np.random.default_rng(seed)
    lengths = [0, 1, 2, 7, 8, 9, 15, 16, 17, 127, 128, 129, 135, 136, 255, 256, 257, 1000, 1031, 4100]
    for n in lengths + rng.integers(0, 3000, 60).tolist():
        for kind in range(3):
            if kind == 0:
                a = rng.random(n + 5) * 10.0 ** rng.uniform(-12, 6, n + 5)
            elif kind == 1:
                a = rng.normal(0.0, 1.0, n + 5) * 10.0 ** rng.integers(-3, 4, n + 5)
            else:
                a = np.where(rng.random(n + 5) < 0.5, -0.0, 0.0)
            lo = int(rng.integers(0, 5))
            ref = float(0.0 + a[lo : lo + n].copy().sum())
            got = kern.pairwise_sum(a, lo, n)
            assert np.float64(got).tobytes() == np.float64(ref).tobytes(), (n, kind, lo)


@pytest.mark.parametrize("seed", range(20))
def test_compiled_commit_equals_the_python_commit(seed: int) -> None:
    """_scheduler_kernels.commit groups and counts the walked rows as scheduler._commit does: the same groups
    (items in order, rows in schedule order), fragments, starts, ends, dead rows and counters, bit for bit."""
    pytest.importorskip("numba")
    from refpts_env.comm import _scheduler_kernels as kern

    rng = np.random.default_rng(seed)
    n_st, n_items = int(rng.integers(1, 6)), int(rng.integers(1, 7))
    st_of = rng.integers(0, n_st, n_items)
    n = int(rng.integers(1, 300))
    item = np.sort(rng.integers(0, n_items, n))  # rows come item after item, as _rows gathers them
    frag = np.zeros(n, np.int64)
    for ii in range(n_items):
        sel = item == ii
        frag[sel] = np.sort(rng.choice(10 * n, sel.sum(), replace=False))
    air = rng.integers(45, 1443, n).astype(np.float64)
    m = int(rng.integers(1, n + 1))
    # Schedule order: per item its rows in queue order, items interleaved at random (a round robin's order).
    out_r = np.empty(n, np.int64)
    nxt = {ii: iter(np.flatnonzero(item == ii).tolist()) for ii in range(n_items)}
    keys = rng.permutation(np.repeat(np.arange(n_items), np.bincount(item, minlength=n_items)))
    out_r[:] = [next(nxt[int(x)]) for x in keys]
    out_e = np.cumsum(rng.uniform(1e-4, 3e-3, n)) + rng.uniform(0.0, 100.0)
    out_s = out_e - rng.uniform(1e-4, 3e-3, n)
    # Reference: _commit's grouping and counters.
    rows, ss_all, es_all = out_r[:m], out_s[:m], out_e[:m]
    perm = np.argsort(item[rows], kind="stable")
    ref_sent_p, ref_sent_b = np.zeros(n_st, np.int64), np.zeros(n_st, np.int64)
    ref_air, ref_last = np.zeros(n_st), np.full(n_st, -math.inf)
    groups = []
    for ii in np.unique(item[rows]).tolist():
        g = perm[item[rows][perm] == ii]
        rs, ss, es = rows[g], ss_all[g], es_all[g]
        s = int(st_of[ii])
        groups.append((ii, frag[rs].tolist(), ss.tolist(), es.tolist()))
        ref_sent_p[s] += int(rs.size)
        ref_sent_b[s] += int(air[rs].sum())
        ref_air[s] += float((es - ss).sum())
        ref_last[s] = max(ref_last[s], float(es[-1]))
    alive = np.ones(n, bool)
    gi, gb, gf = np.empty(n_items, np.int64), np.empty(n_items + 1, np.int64), np.empty(2 * n_items, np.int64)
    frag_p, start_p, end_p = np.empty(n, np.int64), np.empty(n), np.empty(n)
    sent_p, sent_b = np.zeros(n_st, np.int64), np.zeros(n_st, np.int64)
    airtime, last = np.zeros(n_st), np.full(n_st, -math.inf)
    ng = kern.commit(
        m, out_r, out_s, out_e, item, frag, air, st_of, alive, gi, gb, gf, frag_p, start_p, end_p,
        sent_p, sent_b, airtime, last,
    )  # fmt: skip
    got = [
        (int(gi[g]), frag_p[gb[g] : gb[g + 1]].tolist(), start_p[gb[g] : gb[g + 1]].tolist(),
         end_p[gb[g] : gb[g + 1]].tolist())
        for g in range(ng)
    ]  # fmt: skip
    assert got == groups
    assert gf[: 2 * ng].tolist() == [f for _, fr, _, _ in groups for f in (fr[0], fr[-1])]
    assert alive.tolist() == [i not in set(rows.tolist()) for i in range(n)]
    assert sent_p.tolist() == ref_sent_p.tolist() and sent_b.tolist() == ref_sent_b.tolist()
    assert airtime.tobytes() == ref_air.tobytes() and last.tobytes() == ref_last.tobytes()


def test_new_burst_has_the_constructors_state() -> None:
    """bursts.new_burst (one dict update) holds what the dataclass constructor and __post_init__ set (two of the
    defaults through the class)."""
    from refpts_env.comm.bursts import new_burst

    for n_keep in (0, 1, 5):
        pay = _payload(5, np.random.default_rng(n_keep))
        ref, fast = Burst(2, 9, pay, 0.25, 0.3, 4, 3, n_keep), new_burst(2, 9, pay, 0.25, 0.3, 4, 3, n_keep)
        # pbuf and off stay class defaults (a smaller instance dict); read through the class, they are the same.
        lean = ("pbuf", "off")
        assert list(vars(fast)) == [k for k in vars(ref) if k not in lean]
        for k, v in vars(ref).items():
            w = getattr(fast, k)
            if isinstance(v, tuple):
                assert [(x.dtype, x.shape) for x in w] == [(x.dtype, x.shape) for x in v]
            elif isinstance(v, np.ndarray):
                assert (w.dtype, w.shape, w.flags.f_contiguous, w.tobytes()) == (
                    v.dtype, v.shape, v.flags.f_contiguous, v.tobytes()
                )  # fmt: skip
            else:
                assert w is v or w == v, k


@pytest.mark.parametrize("seed", range(10))
def test_compiled_bisection_equals_the_python_bisection(seed: int) -> None:
    """_scheduler_kernels.largest_at_most finds what scheduler._largest_at_most finds, values at, between and
    beyond the prefix sums included."""
    pytest.importorskip("numba")
    from refpts_env.comm import _scheduler_kernels as kern

    rng = np.random.default_rng(seed)
    p = _payload(int(rng.integers(1, 400)), rng)
    cum = p.prefix_bytes()
    for _ in range(200):
        o = int(rng.choice([0, 44]))
        lo = int(rng.integers(0, p.n_fragments))
        hi = int(rng.integers(lo + 1, p.n_fragments + 1))
        g = cum[lo:hi] + o * np.arange(lo, hi)
        value = float(rng.choice([rng.choice(g), rng.choice(g) + 0.5, rng.choice(g) - 0.5, g[0] - 1.0, g[-1] + 9.0]))
        want = scheduler._largest_at_most(cum, o, value, lo, hi)
        assert kern.largest_at_most(cum, o, value, lo, hi) == want


@pytest.mark.parametrize("seed", range(10))
def test_compiled_frontier_equals_the_numpy_frontier(seed: int) -> None:
    """_scheduler_kernels.frontier finds bursts._decide's numpy frontier and undiscarded fragments: airtimes
    ending exactly at ``now``, none or all ended, discarded ones (-inf) anywhere."""
    pytest.importorskip("numba")
    from refpts_env.comm import _scheduler_kernels as kern

    rng = np.random.default_rng(seed)
    for _ in range(300):
        f = int(rng.integers(1, 60))
        tx_end = np.sort(rng.choice([0.5, 1.0, 1.5, 2.0], f) + rng.choice([0.0, 0.25], f))
        gone = rng.random(f) < rng.choice([0.0, 0.3, 1.0])
        tx_end[gone] = -np.inf
        lo = int(rng.integers(0, f))
        hi = int(rng.integers(lo + 1, f + 1))
        now = float(rng.choice([0.4, 1.0, 1.25, 2.25, 3.0]))
        done = tx_end[lo:hi] <= now
        k = hi if done[-1] else lo + int(np.argmin(done))
        want = (lo + np.flatnonzero(~gone[lo:k])).tolist()
        fidx = np.empty(hi - lo, np.int64)
        got_k, n = kern.frontier(tx_end, gone, lo, hi, now, fidx)
        assert (got_k, fidx[:n].tolist()) == (k, want)


@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.parametrize("seed", range(20))
def test_big_block_hand_over_equals_the_small_block_one(seed: int, grid: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """bursts._collect's big-block passes (whole columns at once when every fragment arrived together) hand over
    what the small-block reduction or kernel hands over: the same heads, bytes, states and counters."""
    small = _random_traffic(seed, grid)
    monkeypatch.setattr(bursts, "_SMALL_BLOCK", 0)  # every block big (and numpy's arrival and frontier)
    assert _random_traffic(seed, grid) == small


@pytest.mark.parametrize("seed", range(10))
def test_compiled_collect_takes_due_pending_arrivals_as_numpy(seed: int) -> None:
    """_scheduler_kernels.collect turns the pending arrivals due by ``now`` (ties at ``now`` included) ARRIVED and
    keeps the others in order, as bursts._collect's numpy code does, then hands over the same counts and heads."""
    pytest.importorskip("numba")
    from refpts_env.comm import _scheduler_kernels as kern

    rng = np.random.default_rng(seed)
    for _ in range(50):
        f, A = int(rng.integers(1, 40)), int(rng.integers(2, 6))
        state = rng.choice(np.array([0, 1, 2, 3, 4], np.int8), (f, A)).astype(np.int8, order="F")
        n_p = int(rng.integers(0, 12))
        pf, pd = rng.integers(0, f, n_p), rng.integers(0, A, n_p)
        pt = rng.choice([0.5, 1.0, 1.5], n_p)
        now = 1.0
        ref = state.copy(order="F")
        due = pt <= now
        ref[pf[due], pd[due]] = bursts.ARRIVED
        present = rng.random(A) < 0.8
        sizes = rng.integers(1, 1399, f)
        hi = int(rng.integers(1, f + 1))
        arrived = ref[:hi] == bursts.ARRIVED
        want_counts = arrived.sum(axis=0)
        got_pf, got_pd, got_pt = pf.copy(), pd.copy(), pt.copy()
        counts, nbytes, sel = np.empty(A, np.int64), np.empty(A, np.int64), np.empty(A, np.int64)
        ret = np.empty((hi, A), bool, order="F")
        dp, db, newest = np.zeros(A, np.int64), np.zeros(A, np.int64), np.full(A, -np.inf)
        total, n_sel, n_pend = kern.collect(
            state, hi, sizes, present, counts, nbytes, ret, sel, dp, db, newest, 0.5, got_pf, got_pd, got_pt, now
        )
        assert (got_pf[:n_pend].tolist(), got_pd[:n_pend].tolist(), got_pt[:n_pend].tolist()) == (
            pf[~due].tolist(), pd[~due].tolist(), pt[~due].tolist()
        )  # fmt: skip
        assert total == int(want_counts.sum())
        if total:
            ref[:hi][arrived] = bursts.RETURNED
            ref[:hi][:, ~present] = np.where(arrived[:, ~present], bursts.DROPPED, ref[:hi][:, ~present])
            assert state.tobytes() == ref.tobytes()
            assert sel[:n_sel].tolist() == np.flatnonzero((want_counts > 0) & present).tolist()
            assert dp.tolist() == np.where(present, want_counts, 0).tolist()
            assert db.tolist() == np.where(present, sizes[:hi] @ arrived, 0).tolist()
        else:
            assert state.tobytes() == ref.tobytes()


@pytest.mark.parametrize("seed", range(10))
def test_compiled_counted_arrival_equals_numpys_arrival_and_bins(seed: int) -> None:
    """_scheduler_kernels.arrive gives numpy's arrival (``te + (latency_s + jitter_s * u)``, ``te + latency_s``,
    ``te + samples``, or none when every fragment is surely in), the loss model's and the radio's losses
    (``sen | (u < p)``), states, late/lost counters, pending list and ``_count_bins``' distance bins: arrivals
    exactly at ``now`` and at the age limit, draws equal to ``p``, receivers outside the bins, gaps."""
    pytest.importorskip("numba")
    from refpts_env.comm import _scheduler_kernels as kern

    rng = np.random.default_rng(seed)
    for _ in range(300):
        F, A = int(rng.integers(1, 40)), int(rng.integers(2, 7))
        R = int(rng.integers(1, A + 1))
        dst = np.sort(rng.choice(A, R, replace=False)).astype(np.int64)
        tx_end = rng.choice([0.25, 0.5, 0.75, 1.0], F) + rng.choice([0.0, 2.0**-6, float(rng.random())], F)
        contiguous = rng.random() < 0.5
        f0 = int(rng.integers(0, F))
        fidx = np.arange(f0, F) if contiguous else np.sort(rng.choice(F, int(rng.integers(1, F + 1)), replace=False))
        n = fidx.size
        lat, js = float(rng.choice([0.0, 2.0**-5, 0.013])), float(rng.choice([0.0, 2.0**-4, 0.003]))
        mode = int(rng.integers(0, 4))
        u = rng.choice([0.0, 0.5, 1.0 - 2.0**-53], n * R) if rng.random() < 0.3 else rng.random(n * R)
        samples = lat + js * u if mode != kern.LAT_SAMPLES else rng.random(n * R) * 0.1
        lat_all = np.full(n * R, lat) if mode == kern.LAT_FIXED else samples
        lost = rng.random((n, R)) < rng.choice([0.0, 0.3, 1.0]) if rng.random() < 0.5 else None
        radio = None
        if rng.random() < 0.5:
            p = rng.choice([0.0, 0.25, 1.0, float(rng.random())], (R, 1))
            radio = (rng.random(R) < 0.2, p, np.where(rng.random((n, R)) < 0.3, p[:, 0][None, :], rng.random((n, R))))
        meas, max_age, now = float(rng.choice([0.0, 0.5])), float(rng.choice([0.5, 0.75, 2.0])), 1.0
        bins = rng.integers(-1, 4, A)  # 3 bins: -1 and 3 outside
        # numpy's branches of bursts._arrive (radio losses as bursts._decide ORs them) and Channel._count_bins
        if radio is not None:
            extra = radio[0][None, :] | (radio[2] < radio[1][:, 0][None, :])
            lost_all = extra if lost is None else lost | extra
        else:
            lost_all = lost
        if mode == kern.LAT_IN_TIME:
            arrive = np.zeros((n, R))
            drop = np.zeros((n, R), bool)
            pending = np.zeros((n, R), bool)
        else:
            arrive = tx_end[fidx][:, None] + lat_all.reshape(n, R)
            drop = arrive - meas > max_age
        lost_cnt = lost_all.sum(axis=0) if lost_all is not None else np.zeros(R, np.int64)
        if lost_all is not None:
            drop |= lost_all
        drop_cnt = drop.sum(axis=0)
        if mode != kern.LAT_IN_TIME:
            pending = ~drop & (arrive > now)
        ref = np.zeros((F, A), np.int8, order="F")
        st = np.full((n, R), bursts.ARRIVED, np.int8)
        st[drop] = bursts.DROPPED
        st[pending] = bursts.PENDING
        ref[fidx[:, None], dst[None, :]] = st
        pf_, pd_ = np.nonzero(pending)
        exp_ref, loss_ref = np.zeros(A, np.int64), np.zeros(A, np.int64)
        exp_ref[dst] += drop_cnt - lost_cnt
        loss_ref[dst] += lost_cnt
        tried_ref, good_ref = np.zeros(3, np.int64), np.zeros(3, np.int64)
        for b, o in zip(bins[dst].tolist(), (n - drop_cnt).tolist(), strict=True):
            if 0 <= b < 3:
                tried_ref[b] += n
                good_ref[b] += o
        state = np.zeros((F, A), np.int8, order="F")
        pf, pd, pt = np.empty(n * R, np.int64), np.empty(n * R, np.int64), np.empty(n * R)
        expired, loss, tried, good = (np.zeros(k, np.int64) for k in (A, A, 3, 3))
        sen, p, ur = bursts._NO_RADIO if radio is None else radio
        m, dropped = kern.arrive(
            tx_end, f0, np.zeros(0, np.int64) if contiguous else fidx, n, lat, js,
            u if mode == kern.LAT_UNIFORM else samples, mode, np.zeros((0, 0), bool) if lost is None else lost,
            lost is not None, sen, p, ur, radio is not None, meas, max_age, now, dst, state, pf, pd, pt, expired,
            loss, bins, tried, good,
        )  # fmt: skip
        assert state.tobytes() == ref.tobytes()
        assert (pf[:m].tolist(), pd[:m].tolist()) == (fidx[pf_].tolist(), dst[pd_].tolist())
        assert pt[:m].tobytes() == arrive[pf_, pd_].tobytes()
        assert dropped == int(drop_cnt.sum())
        assert (expired.tolist(), loss.tolist()) == (exp_ref.tolist(), loss_ref.tolist())
        assert (tried.tolist(), good.tolist()) == (tried_ref.tolist(), good_ref.tolist())


@pytest.mark.parametrize("seed", range(6))
def test_one_duration_loss_probability_equals_the_numpy_broadcast(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Radio._loss_probability of one duration through packet_losses' compiled rows gives the numpy broadcast's
    (R, 1) probabilities and sensing flags bit for bit, for every sender and receiver set of a loaded radio."""
    pytest.importorskip("numba")
    from refpts_env.comm import medium

    rng = np.random.default_rng(seed)
    cfg = loaded_channel(1.0, capacity_bps=6e6)
    A = 4  # highway_world's agents
    ch = Channel(cfg, A, np.random.default_rng(seed))
    radio = ch._radio
    assert radio is not None
    world = highway_world(int(rng.integers(40, 160)), spacing=float(rng.uniform(4.0, 12.0)))
    radio.set_scene(world)
    pos = world.pos[:A, :2] * np.array([[1.0], [1.0 + 3 * rng.random()], [1.0 + 9 * rng.random()], [20.0]])
    radio.prepare(pos, np.ones(A, bool))
    assert radio._cont is not None
    cases = []
    for _ in range(30):
        src = int(rng.integers(0, A))
        others = np.array([d for d in range(A) if d != src])
        dst = np.sort(rng.choice(others, int(rng.integers(1, A)), replace=False))
        air = np.array([float(rng.choice([7e-5, 1.92e-3, float(rng.uniform(1e-5, 5e-3))]))])
        cases.append((src, dst, air))
    got = [radio._loss_probability(s, d, a) for s, d, a in cases]
    monkeypatch.setattr(medium, "radio_kernels", lambda: None)  # the numpy broadcast (the reference)
    radio._link_cache = {}
    for (s, d, a), (sen, p) in zip(cases, got, strict=True):
        sen_ref, p_ref = radio._loss_probability(s, d, a)
        assert sen.tolist() == sen_ref.tolist() and p.shape == p_ref.shape == (d.size, 1)
        assert p.tobytes() == p_ref.tobytes()
    assert any(((p > 0) & (p < 1)).any() for _, p in got)  # collision terms on some sensed links


def test_new_delivery_is_the_dataclass_constructor() -> None:
    args = (2, 0, b"\x01\x02", 0.125, 0.25 + 1e-9, -0.0)
    fast, ref = new_delivery(*args), Delivery(*args)
    assert type(fast) is Delivery and vars(fast) == vars(ref) and list(vars(fast)) == list(vars(ref))
    assert pickle.dumps(fast) == pickle.dumps(ref)
    assert fast.age == ref.age
    with pytest.raises(AttributeError):  # still frozen
        fast.src = 1  # type: ignore[misc]


def test_frame_report_is_the_dataclass_constructor() -> None:
    """``frame_report`` builds its report as a :func:`frozen_record`: every field, in declaration order (the same
    attributes and pickle as ``ChannelReport(...)``)."""
    ch = Channel(ChannelConfig(), 3, np.random.default_rng(0))
    ch.send(0.0, 1, [b"abc"], measured_at=0.0)
    ch.deliver(0.05, np.zeros((3, 2)), np.ones(3, bool))
    rep = ch.frame_report()
    names = [f.name for f in dataclasses.fields(ChannelReport)]
    assert type(rep) is ChannelReport and list(vars(rep)) == names
    ref = ChannelReport(**vars(rep))
    assert pickle.dumps(rep) == pickle.dumps(ref)
    assert frozen_record(ChannelReport, **vars(rep)).delivery_ratio().tobytes() == ref.delivery_ratio().tobytes()
