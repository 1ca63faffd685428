"""Tests of the V2V channel (refpts_env.comm.channel) and its loss models (refpts_env.comm.loss)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from refpts_env.comm.channel import Channel, ChannelConfig, ChannelError, Delivery
from refpts_env.comm.loss import LossConfig, expected_loss, ge_loss_rate, ge_stationary_bad, logistic_pdr
from refpts_env.config import ConfigError, build
from refpts_env.kernels import radio_kernels

INF = math.inf


def ideal(**kw: object) -> ChannelConfig:
    """No airtime, no jitter, no loss, generous ages: isolate one effect at a time."""
    base: dict[str, object] = {"capacity_bps": INF, "jitter": "none", "latency_s": 0.001, "max_age_s": 10.0}
    base.update(kw)
    return ChannelConfig(**base)  # type: ignore[arg-type]


def line(n: int, spacing: float = 10.0) -> np.ndarray:
    return np.stack([np.arange(n) * spacing, np.zeros(n)], axis=1)


def blast(ch: Channel, src: int, n: int, pos: np.ndarray, size: int = 100) -> list[Delivery]:
    """Offer n distinct packets at t=0 (one frame), then collect everything at t=5."""
    pkts = [i.to_bytes(4, "little") * (size // 4) for i in range(n)]
    ch.send(0.0, src, pkts, measured_at=0.0)
    return ch.deliver(5.0, pos, np.ones(len(pos), bool))


def z_tol(p: float, n: int, k: float = 4.0, var_factor: float = 1.0) -> float:
    """k standard errors of a proportion p estimated from n (possibly correlated) trials."""
    return k * math.sqrt(max(p * (1 - p), 1e-12) * var_factor / n)


# ---------------------------------------------------------------------------------------------- loss


def test_bernoulli_delivery_ratio_matches_p() -> None:
    p = 0.23
    cfg = ideal(loss=LossConfig(model="bernoulli", p_loss=p))
    ch = Channel(cfg, 5, np.random.default_rng(1))
    n = 4000
    got = blast(ch, 0, n, line(5))
    trials = 4 * n
    rep = ch.frame_report()
    assert rep.dropped_loss.sum() + len(got) == trials
    measured = 1 - len(got) / trials
    assert abs(measured - p) < z_tol(p, trials)
    assert abs(rep.total_delivery_ratio() - (1 - p)) < z_tol(p, trials)
    # Every receiver sees the same rate (independent per receiver).
    per_rx = rep.delivery_ratio()[0, 1:]
    assert np.all(np.abs(per_rx - (1 - p)) < z_tol(p, n))


def ge_var_factor(cfg: LossConfig) -> float:
    """Var(mean loss) * n / (p(1-p)) for a stationary Gilbert-Elliott loss sequence."""
    pb = ge_stationary_bad(cfg.p_gb, cfg.p_bg)
    p = ge_loss_rate(cfg)
    lam = 1 - cfg.p_gb - cfg.p_bg
    # cov(X_0, X_k) = (e_B - e_G)^2 pi_B pi_G lam^k
    extra = 2 * (cfg.loss_bad - cfg.loss_good) ** 2 * pb * (1 - pb) * lam / (1 - lam)
    return 1 + extra / (p * (1 - p))


def loss_sequence(cfg: LossConfig, n: int, seed: int, n_rx: int = 1) -> np.ndarray:
    """(n_rx, n) loss indicators; with no airtime packets resolve in offer order, so per link in send order."""
    ch = Channel(ideal(loss=cfg), n_rx + 1, np.random.default_rng(seed))
    got = blast(ch, 0, n, line(n_rx + 1), size=4)
    lost = np.ones((n_rx, n), bool)
    for d in got:
        lost[d.dst - 1, int.from_bytes(d.packet, "little")] = False
    return lost


def test_gilbert_elliott_stationary_loss_and_burst_length() -> None:
    cfg = LossConfig(model="gilbert_elliott", p_gb=0.05, p_bg=0.25, loss_good=0.0, loss_bad=1.0)
    n = 30000
    lost = loss_sequence(cfg, n, seed=3)[0]
    pb = 0.05 / 0.30
    assert ge_stationary_bad(cfg.p_gb, cfg.p_bg) == pytest.approx(pb)
    assert abs(lost.mean() - pb) < z_tol(pb, n, var_factor=ge_var_factor(cfg))
    # Loss bursts are the bad sojourns: geometric, mean 1 / p_bg = 4 packets, sd sqrt(1-p)/p.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], lost.astype(np.int8), [0]])))
    bursts = edges[1::2] - edges[::2]
    mean_len = 1 / cfg.p_bg
    se = math.sqrt(1 - cfg.p_bg) / cfg.p_bg / math.sqrt(bursts.size)
    assert abs(bursts.mean() - mean_len) < 4 * se
    # Bursty, not i.i.d.: an i.i.d. loss at the same rate would give mean burst 1 / (1 - pb) = 1.2.
    assert bursts.mean() > 3.0


def test_gilbert_elliott_general_rate_and_per_link_independence() -> None:
    cfg = LossConfig(model="gilbert_elliott", p_gb=0.1, p_bg=0.3, loss_good=0.05, loss_bad=0.8)
    n = 10000
    lost = loss_sequence(cfg, n, seed=4, n_rx=2)
    p = ge_loss_rate(cfg)
    assert p == pytest.approx(0.75 * 0.05 + 0.25 * 0.8)
    tol = z_tol(p, n, var_factor=ge_var_factor(cfg))
    assert abs(lost[0].mean() - p) < tol and abs(lost[1].mean() - p) < tol
    # Each link has its own chain: joint loss ~ p^2 (a shared chain would give far more).
    both = (lost[0] & lost[1]).mean()
    assert abs(both - p * p) < z_tol(p * p, n, var_factor=ge_var_factor(cfg) * 2)


def test_distance_pdr_matches_curve() -> None:
    cfg = LossConfig(model="distance", d50_m=120.0, width_m=25.0)
    dists = np.array([0.0, 40.0, 90.0, 120.0, 170.0])
    pos = np.stack([dists, np.zeros(5)], axis=1)  # sender 0 at the origin, receivers at dists[1:]
    ch = Channel(ideal(loss=cfg, comm_range_m=1000.0), 5, np.random.default_rng(5))
    n = 3000
    blast(ch, 0, n, pos, size=4)
    ratio = ch.frame_report().delivery_ratio()[0, 1:]
    want = logistic_pdr(dists[1:], 120.0, 25.0)
    for r, w in zip(ratio, want, strict=True):
        assert abs(r - w) < z_tol(w, n)
    assert want[2] == pytest.approx(0.5)


def test_distance_default_resembles_urban_measurements() -> None:
    cfg = LossConfig(model="distance")
    # >= 90 % only within about 45-70 m (DESIGN.md channel facts).
    assert 1 - expected_loss(cfg, 45.0) >= 0.9
    assert 1 - expected_loss(cfg, 70.0) < 0.9
    bursty = LossConfig(model="distance", bursty=True)
    assert 1 - expected_loss(bursty, 45.0) == pytest.approx((1 - expected_loss(cfg, 45.0)) * (1 - ge_loss_rate(bursty)))


# ------------------------------------------------------------------------------------ latency, airtime


def test_airtime_and_fixed_latency_exact() -> None:
    cfg = ChannelConfig(jitter="none", latency_s=0.004)
    assert cfg.airtime(1394) == pytest.approx((1394 + 44) * 8 / 6e6)
    assert 1.9e-3 < cfg.airtime(1394) < 1.95e-3
    ch = Channel(cfg, 2, np.random.default_rng(0))
    ch.send(0.0, 0, [b"x" * 1394, b"y" * 500], measured_at=0.0)
    got = ch.deliver(0.1, line(2), np.ones(2, bool))
    assert [d.packet[:1] for d in got] == [b"x", b"y"]
    a0 = (1394 + 44) * 8 / 6e6
    a1 = (500 + 44) * 8 / 6e6
    assert got[0].sent_at == 0.0 and got[0].arrived_at == pytest.approx(a0 + 0.004, abs=1e-12)
    # The second waits for the first: serialized airtime.
    assert got[1].sent_at == pytest.approx(a0, abs=1e-12)
    assert got[1].arrived_at == pytest.approx(a0 + a1 + 0.004, abs=1e-12)


@pytest.mark.parametrize("jitter", ["uniform", "truncnormal"])
def test_latency_distribution_matches_config(jitter: str) -> None:
    base, js = 0.005, 0.004
    cfg = ideal(latency_s=base, jitter=jitter, jitter_s=js)
    ch = Channel(cfg, 5, np.random.default_rng(6))
    lat = np.array([d.arrived_at - d.sent_at for d in blast(ch, 0, 2000, line(5))])
    n = lat.size
    assert n == 8000
    assert lat.min() >= base and lat.max() <= base + cfg.jitter_max() + 1e-15
    assert lat.min() - base < js * 0.01  # the lower bound is reached
    sd = js / math.sqrt(12) if jitter == "uniform" else lat.std()
    assert abs(lat.mean() - (base + cfg.jitter_mean())) < 4 * sd / math.sqrt(n)
    if jitter == "uniform":
        assert cfg.jitter_mean() == pytest.approx(js / 2)
        assert base + js - lat.max() < js * 0.01
    else:
        assert cfg.jitter_mean() == pytest.approx(js * math.sqrt(2 / math.pi), rel=1e-3)


# ------------------------------------------------------------------------------------ capacity, queue


def run_saturated(medium: str, frames: int = 10) -> tuple[ChannelConfig, Channel, list[Delivery], float]:
    # 6 Mb/s; a deep buffer so backlog carries over frames and only age/staleness limits it.
    cfg = ChannelConfig(medium=medium, jitter="none", latency_s=0.002, queue_limit_s=0.3)
    A = 5  # senders 0-3, agent 4 only listens
    ch = Channel(cfg, A, np.random.default_rng(9))
    pos, present = line(A), np.ones(A, bool)
    heard: list[Delivery] = []
    dt = 0.2
    for k in range(frames):
        t = k * dt
        heard += [d for d in ch.deliver(t, pos, present) if d.dst == 4]
        for s in range(4):  # 200 x 1044 B x 8 / 0.2 s = 8.4 Mb/s offered per sender, 33 Mb/s in all
            ch.send(t, s, [bytes([s, k, i % 256]) * 333 + b"!" for i in range(200)], measured_at=t)
    t_end = frames * dt
    heard += [d for d in ch.deliver(t_end + 1.0, pos, present) if d.dst == 4]
    return cfg, ch, heard, t_end


def test_shared_capacity_never_exceeded_under_heavy_load() -> None:
    cfg, ch, heard, t_end = run_saturated("shared")
    rep = ch.frame_report()
    assert (rep.dropped_queue + rep.dropped_expired_tx).sum() > 1000  # overload really happened
    assert rep.packets_sent.sum() == len(heard)  # listener hears every transmission (no loss configured)
    air = np.array([(len(d.packet) + cfg.overhead_bytes) * 8 / cfg.capacity_bps for d in heard])
    start = np.array([d.sent_at for d in heard])
    order = np.argsort(start)
    start, air = start[order], air[order]
    end = start + air
    assert np.all(start[1:] >= end[:-1] - 1e-12)  # never two packets on air at once
    # Any window of T seconds: on-air bits of packets inside it <= C * T.
    bits = air * cfg.capacity_bps
    for T in (0.01, 0.05, 0.2):
        for a in start[::7]:
            inside = (start >= a) & (end <= a + T + 1e-12)
            assert bits[inside].sum() <= cfg.capacity_bps * T * (1 + 1e-9)
    # Total on-air bytes over the run <= C * elapsed, and the medium is nearly saturated.
    elapsed = end.max()
    assert rep.bytes_sent.sum() * 8 <= cfg.capacity_bps * elapsed * (1 + 1e-9)
    assert rep.bytes_sent.sum() * 8 > 0.9 * cfg.capacity_bps * t_end
    # Contending stations share the airtime fairly (round robin), none starves.
    share = rep.bytes_sent[:4] / rep.bytes_sent[:4].sum()
    assert np.all(np.abs(share - 0.25) < 0.01)
    assert (rep.dropped_queue + rep.dropped_expired_tx)[:4].sum() + rep.packets_sent.sum() == rep.packets_offered.sum()


def test_per_sender_capacity_bounds_each_sender_not_the_sum() -> None:
    cfg, ch, heard, t_end = run_saturated("per_sender")
    rep = ch.frame_report()
    for s in range(4):
        mine = [d for d in heard if d.src == s]
        start = np.sort([d.sent_at for d in mine])
        air = (len(mine[0].packet) + cfg.overhead_bytes) * 8 / cfg.capacity_bps
        assert np.all(np.diff(start) >= air - 1e-12)
        assert rep.bytes_sent[s] * 8 <= cfg.capacity_bps * (start.max() + air) * (1 + 1e-9)
    # Four transmitters together carry well over one medium's capacity.
    assert rep.bytes_sent.sum() * 8 > 3.5 * cfg.capacity_bps * t_end


def test_queue_drops_stalest_first() -> None:
    air = 0.01
    cap = 1044 * 8 / air  # a 1000 B packet takes exactly 10 ms
    cfg = ideal(capacity_bps=cap, queue_limit_s=0.035, medium="per_sender")
    ch = Channel(cfg, 2, np.random.default_rng(0))

    def pk(tag: str) -> bytes:
        return tag.encode().ljust(1000, b".")

    ch.send(0.000, 0, [pk("A")], measured_at=0.000)  # goes on air at once
    ch.send(0.001, 0, [pk("B0"), pk("B1"), pk("B2")], measured_at=0.001)  # 30 ms waiting: fits
    assert ch.backlog_s(0) == pytest.approx(0.03)
    # 50 ms: drop two of the stalest message B, from its tail (B2, B1): its head holds the best objects.
    ch.send(0.002, 0, [pk("C0"), pk("C1")], measured_at=0.002)
    assert ch.backlog_s(0) == pytest.approx(0.03)
    # Staleness is by measurement time, not offer order: an old measurement offered last goes first.
    ch.send(0.003, 0, [pk("D")], measured_at=-0.5)
    got = ch.deliver(1.0, line(2), np.ones(2, bool))
    tags = [d.packet.rstrip(b".").decode() for d in got]
    assert tags == ["A", "B0", "C0", "C1"]
    assert ch.frame_report().dropped_queue[0] == 3


def test_expired_packets_dropped_at_sender_and_receiver() -> None:
    air = 0.01
    cfg = ideal(capacity_bps=1044 * 8 / air, max_age_s=0.05, latency_s=0.002, queue_limit_s=1.0)
    ch = Channel(cfg, 2, np.random.default_rng(0))
    ch.send(0.0, 0, [bytes([i]) * 1000 for i in range(10)], measured_at=0.0)
    got = ch.deliver(1.0, line(2), np.ones(2, bool))
    # Packet i ends at 0.01 (i+1); arrival 0.01 (i+1) + 0.002 <= 0.05 only for i <= 3.
    assert [d.packet[0] for d in got] == [0, 1, 2, 3]
    rep = ch.frame_report()
    assert rep.dropped_expired_tx[0] == 6 and rep.packets_sent[0] == 4  # expired ones used no airtime
    assert rep.as_dict()["dropped_expired"] == 6

    # Receiver side: jitter pushes about half past max_age.
    cfg = ideal(latency_s=0.0, jitter="uniform", jitter_s=0.1, max_age_s=0.05)
    ch = Channel(cfg, 2, np.random.default_rng(1))
    got = blast(ch, 0, 2000, line(2), size=4)
    rep = ch.frame_report()
    assert all(d.age <= 0.05 for d in got)
    assert rep.dropped_expired[0, 1] + len(got) == 2000
    assert abs(len(got) / 2000 - 0.5) < z_tol(0.5, 2000)


def test_out_of_range_and_absent_receivers_get_nothing() -> None:
    pos = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 300.0], [400.0, 0.0], [1.0, 1.0]])
    present = np.array([True, True, True, True, False])
    ch = Channel(ideal(comm_range_m=300.0), 5, np.random.default_rng(0))
    ch.send(0.0, 0, [b"a", b"b"], measured_at=0.0)
    got = ch.deliver(1.0, pos, present)
    assert sorted({d.dst for d in got}) == [1, 2]  # exactly at range counts as in range
    rep = ch.frame_report()
    assert rep.dropped_out_of_range[0].tolist() == [0, 0, 0, 2, 0]
    assert rep.packets_delivered[0].tolist() == [0, 2, 2, 0, 0]
    assert np.isinf(rep.aoi[0, 3]) and np.isinf(rep.aoi[0, 4])


# ------------------------------------------------------------------------------- reports, determinism


def test_report_counts_reset_and_aoi() -> None:
    ch = Channel(ChannelConfig(jitter="none", latency_s=0.002), 3, np.random.default_rng(0))
    pos, pres = line(3), np.ones(3, bool)
    ch.send(0.0, 1, [b"z" * 1000], measured_at=-0.05)
    ch.deliver(0.2, pos, pres)
    rep = ch.frame_report()
    assert rep.packets_offered.tolist() == [0, 1, 0] and rep.bytes_offered[1] == 1000
    assert rep.bytes_sent[1] == 1044
    assert rep.bytes_delivered[1].tolist() == [1000, 0, 1000]
    assert rep.aoi[1, 0] == pytest.approx(0.25) and rep.aoi[1, 2] == pytest.approx(0.25)
    assert np.isinf(rep.aoi[0, 1])
    d = rep.as_dict()
    assert d["bytes_delivered"] == 2000 and d["packets_sent"] == 1 and d["delivery_ratio"] == 1.0
    ch.deliver(0.4, pos, pres)
    rep2 = ch.frame_report()
    assert rep2.packets_offered.sum() == 0 and rep2.packets_delivered.sum() == 0
    assert rep2.t_start == 0.2 and rep2.t_end == 0.4
    assert rep2.aoi[1, 0] == pytest.approx(0.45)  # AoI keeps growing without new deliveries
    assert math.isnan(rep2.total_delivery_ratio())


def trace(seed: int) -> list[tuple[int, int, bytes, float, float]]:
    cfg = ChannelConfig(
        jitter="truncnormal",
        loss=LossConfig(model="distance", bursty=True, d50_m=60.0, width_m=15.0),
    )
    A = 4
    ch = Channel(cfg, A, np.random.default_rng(seed))
    rng = np.random.default_rng(123)  # motion, identical across seeds
    pos = rng.uniform(0, 80, (A, 2))
    out = []
    for k in range(15):
        t = 0.2 * k
        out += [(d.src, d.dst, d.packet, d.sent_at, d.arrived_at) for d in ch.deliver(t, pos, np.ones(A, bool))]
        for s in range(A):
            ch.send(t, s, [bytes([s, k, i]) * 100 for i in range(8)], measured_at=t)
        pos = pos + rng.normal(0, 2, (A, 2))
    return out


def test_same_seed_identical_different_seed_differs() -> None:
    a, b, c = trace(11), trace(11), trace(12)
    assert len(a) > 100
    assert a == b
    assert a != c


# --------------------------------------------------------------------------------------- bad input


def test_bad_config_names_field() -> None:
    with pytest.raises(ConfigError, match="capacity_bps"):
        ChannelConfig(capacity_bps=-1.0)
    with pytest.raises(ConfigError, match="medium"):
        ChannelConfig(medium="csma")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="p_bg"):
        LossConfig(p_bg=0.0)
    with pytest.raises(ConfigError, match="max_age_s"):
        build(ChannelConfig, {"max_age_s": 0})
    with pytest.raises(ConfigError, match="model"):
        build(ChannelConfig, {"loss": {"model": "rayleigh"}})
    with pytest.raises(ConfigError, match="capacity"):
        build(ChannelConfig, {"capacity": 6e6})
    with pytest.raises(ConfigError, match="unknown key"):  # the fusion deadline is comm.fusion_deadline_s now
        build(ChannelConfig, {"fusion_deadline_s": 0.05})
    cfg = build(ChannelConfig, {"capacity_bps": 27e6, "medium": "per_sender", "loss": {"model": "bernoulli"}})
    assert cfg.loss.model == "bernoulli" and cfg.medium == "per_sender"


def test_bad_calls_raise_channel_error() -> None:
    ch = Channel(ChannelConfig(), 3, np.random.default_rng(0))
    ch.send(1.0, 0, [b"a"], measured_at=1.0)
    with pytest.raises(ChannelError, match="backwards"):
        ch.send(0.5, 0, [b"a"], measured_at=0.5)
    with pytest.raises(ChannelError, match="1398"):
        ch.send(1.0, 0, [b"a" * 1399], measured_at=1.0)
    with pytest.raises(ChannelError, match="src"):
        ch.send(1.0, 3, [b"a"], measured_at=1.0)
    with pytest.raises(ChannelError, match="measured_at"):
        ch.send(1.0, 0, [b"a"], measured_at=2.0)
    with pytest.raises(ChannelError, match="sequence"):
        ch.send(1.0, 0, b"abc", measured_at=1.0)  # type: ignore[arg-type]
    with pytest.raises(ChannelError, match="positions"):
        ch.deliver(1.0, np.zeros((2, 2)), np.ones(3, bool))
    with pytest.raises(ChannelError, match="present"):
        ch.deliver(1.0, np.zeros((3, 2)), np.ones(3))


def test_recent_delivery_ratio_and_agent_summary() -> None:
    cfg = ideal(loss=LossConfig(model="bernoulli", p_loss=0.3), feedback_decay=0.5)
    ch = Channel(cfg, 3, np.random.default_rng(2))
    assert ch.recent_delivery_ratio(0) == 1.0  # nothing tried yet
    pos, pres = line(3), np.ones(3, bool)
    ch.send(0.0, 0, [bytes([i]) for i in range(200)], measured_at=0.0)
    got = ch.deliver(0.1, pos, pres)
    rep = ch.frame_report()
    assert ch.recent_delivery_ratio(0) == pytest.approx(len(got) / 400)
    s0, s1 = rep.agent_summary(0), rep.agent_summary(1)
    assert s0["packets_sent"] == 200 and s0["bytes_sent"] == 200 * 45
    assert s0["packets_delivered"] == len(got) and s0["packets_lost"] == 400 - len(got)
    assert s0["delivery_ratio"] == pytest.approx(len(got) / 400)
    assert s1["packets_received"] == sum(d.dst == 1 for d in got) and s1["packets_sent"] == 0
    # Decay: the previous window keeps weight feedback_decay = 0.5.
    ch.send(0.2, 0, [bytes([i]) for i in range(200)], measured_at=0.2)
    got2 = ch.deliver(0.3, pos, pres)
    ch.frame_report()
    assert ch.recent_delivery_ratio(0) == pytest.approx((0.5 * len(got) + len(got2)) / (0.5 * 400 + 400))
    # Queue drops count against the sender: 10 offered, only what fits the backlog is sent.
    ch3 = Channel(ideal(capacity_bps=1044 * 8 / 0.01, queue_limit_s=0.035), 2, np.random.default_rng(0))
    ch3.send(0.0, 0, [b"x" * 1000] * 10, measured_at=0.0)
    ch3.deliver(1.0, line(2), np.ones(2, bool))
    ch3.frame_report()
    assert ch3.recent_delivery_ratio(0) == pytest.approx(4 / 10)  # 1 on air at once + 3 waiting


def test_absent_receiver_gets_nothing_decided_earlier() -> None:
    """Issue 15.5: a packet's fate is decided when its airtime ends; if its receiver is absent when it would
    arrive, it must not be returned (nor counted as delivered)."""
    cfg = ideal(latency_s=0.01)
    ch = Channel(cfg, 3, np.random.default_rng(0))
    pos, everyone = line(3), np.ones(3, bool)
    ch.send(0.0, 0, [b"hello"], measured_at=0.0)
    assert ch.deliver(0.005, pos, everyone) == []  # airtime over, decided for 1 and 2, still in flight
    gone = np.array([True, False, True])
    got = ch.deliver(0.02, pos, gone)
    assert [d.dst for d in got] == [2]
    rep = ch.frame_report()
    assert rep.packets_delivered[0].tolist() == [0, 0, 1]
    assert ch.pending == 0
    # The same for a sized payload's fragments.
    from refpts_env.comm.payloads import GridTiling, dense_payload

    ch = Channel(cfg, 3, np.random.default_rng(0))
    ch.send_payload(0.0, 0, dense_payload(GridTiling(4, 4, 1.0), 10, 0), measured_at=0.0)
    ch.deliver(0.005, pos, everyone)
    assert ch.payload_deliveries() == []
    ch.deliver(0.02, pos, gone)
    assert [(d.dst, int(d.arrived.sum())) for d in ch.payload_deliveries()] == [(2, 16)]
    assert ch.frame_report().packets_delivered[0].tolist() == [0, 0, 16]
    assert ch.pending == 0


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # inf - inf in the numpy reference
def test_compiled_link_geometry_gives_the_numpy_distances_and_bins(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled agent offsets, PDR bins and known flags equal numpy's: distances exactly on the bin edges,
    beyond the last, unknown (NaN) and infinite positions, bins ending at infinity."""
    import refpts_env.comm.channel as channel_mod

    rng = np.random.default_rng(67)
    for trial in range(40):
        n = int(rng.integers(1, 9))
        edges = (0.0, 50.0, 100.0, 200.0, 300.0, 500.0, 1000.0) if trial % 3 else (0.0, 10.0, 25.0, np.inf)
        cfg = ChannelConfig(pdr_bin_edges_m=edges)
        pos = rng.choice([0.0, 30.0, 50.0, 100.0, 150.0, 1000.0], (n, 2)) * rng.choice([1.0, -1.0], (n, 2))
        pos[rng.random((n, 2)) < 0.3] = rng.uniform(-2000.0, 2000.0)
        pos[rng.random((n, 2)) < 0.08] = rng.choice([np.nan, np.inf, -np.inf])
        got = []
        for k in range(2):
            if k:
                monkeypatch.setattr(channel_mod, "radio_kernels", lambda: None)
            ch = Channel(cfg, n, np.random.default_rng(0))
            ch._last_pos = pos.copy()
            ch._link_geometry()
            monkeypatch.undo()
            got.append((ch._dist, ch._dist_bin, ch._pos_known))
        for a, b in zip(*got, strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_deliver_rejects_non_finite_positions_of_present_agents_only(bad: float) -> None:
    """A non-finite x or y of a present agent is rejected (with everyone present and with some absent); the same
    value in an absent agent's row or in the height column is accepted."""
    for cols in (2, 3):
        for xy in (0, 1):
            pos = np.zeros((4, cols))
            pos[:, 0] = [0.0, 10.0, 20.0, 30.0]
            pos[2, xy] = bad
            for present in (np.ones(4, bool), np.array([True, False, True, True])):
                with pytest.raises(ChannelError, match="positions of present agents must be finite"):
                    Channel(ideal(), 4, np.random.default_rng(0)).deliver(0.0, pos, present)
            ok = Channel(ideal(), 4, np.random.default_rng(0))
            assert ok.deliver(0.0, pos, np.array([True, True, False, True])) == []
        if cols == 3:
            pos = np.zeros((4, 3))
            pos[1, 2] = bad
            assert Channel(ideal(), 4, np.random.default_rng(0)).deliver(0.0, pos, np.ones(4, bool)) == []
    with pytest.raises(ChannelError, match="positions of present agents must be finite"):
        Channel(ideal(), 1, np.random.default_rng(0)).deliver(0.0, np.full((1, 2), bad), np.ones(1, bool))
    assert Channel(ideal(), 1, np.random.default_rng(0)).deliver(0.0, np.full((1, 2), bad), np.zeros(1, bool)) == []
