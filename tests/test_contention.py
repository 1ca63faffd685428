"""Load on the medium: background stations, channel busy ratio, Sepulcre et al.'s collision model, DCC."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from scipy.signal import correlate
from scipy.special import erf

from refpts_env.comm import contention, medium
from refpts_env.comm.background import (
    BackgroundConfig,
    BackgroundStations,
    cam_flows,
    cam_flows_numpy,
    equipped_mask,
    equipped_mask_numpy,
)
from refpts_env.comm.channel import Channel, ChannelConfig, ChannelError
from refpts_env.comm.contention import ContentionConfig, ContentionModel, Interferers, LinkGeometry, cbr_from_load
from refpts_env.comm.dcc import DccConfig, DccState
from refpts_env.comm.medium import Radio
from refpts_env.comm.propagation import LOS, PropagationConfig, mean_rx_dbm, sensing_probability
from refpts_env.config import ConfigError
from refpts_env.kernels import radio_kernels
from refpts_env.types import AgentStates, WorldState

# ------------------------------------------------------------------ a literal port of model80211p.m (the oracle)

FC = 5.89e9


def pl_sh(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``get_PL_SH.m``: WINNER+ B1 as in Sepulcre et al.'s repository."""
    d = np.maximum(np.abs(np.asarray(d, dtype=float)), 3.0)
    dbp = 4 * 1.0 * 1.0 * FC / 3e8
    pl = np.where(
        d < dbp, 22.7 * np.log10(d) + 27 + 20 * np.log10(FC / 1e9), 40 * np.log10(d) + 7.56 + 2.7 * np.log10(FC / 1e9)
    )
    free = 20 * np.log10(d) + 46.4 + 20 * np.log10(FC * 1e-9 / 5)
    return np.maximum(pl, free), np.full(d.shape, 3.0)


STEP = 0.1
X = np.arange(-200.0, 200.0 + STEP / 2, STEP)


def sinr_distribution(pr: float, pi: float, s_pr: float, s_pi: float, noise: float, psen: float) -> np.ndarray:
    """``get_SINRdistribution.m`` (the PDF over SINR = -400 .. 400 dB in 0.1 dB steps)."""
    d_pr = np.exp(-0.5 * ((X - pr) / s_pr) ** 2)
    d_pr[psen > X] = 0
    d_pr = d_pr / d_pr.sum() / STEP
    if pi == -np.inf:
        d_in = np.zeros(X.size)
        d_in[round((noise - X[0]) / STEP)] = 1 / STEP
    else:
        aux = int(np.count_nonzero(noise >= X))
        n_lin = 10 ** (noise / 10)
        xs = X[aux:]
        lin = 10 ** (xs / 10)
        d_in = (
            lin
            / ((lin - n_lin) * s_pi * math.sqrt(2 * math.pi))
            * np.exp(-((10 * np.log10(lin - n_lin) - pi) ** 2) / (2 * s_pi**2))
        )
        d_in = np.concatenate([np.zeros(aux), d_in])
        d_in = d_in / d_in.sum() / STEP
    pdf = correlate(d_pr, d_in, mode="full", method="fft")
    pdf = np.maximum(pdf, 0.0)
    return pdf / pdf.sum() / STEP


SINR_AXIS = np.arange(2 * X[0], 2 * X[-1] + STEP / 2, STEP)


def fer_avg(ebno: np.ndarray, pdf: np.ndarray) -> float:
    """``get_FER.m``."""
    a, b = min(-1.0, ebno[0]), max(36.0, ebno[-1])
    xs = [a, 0, 5, 10, 15, 20, 25, 30, 35, b]
    fs = [1, 1, 1, 0.4, 1.5e-2, 4e-3, 3e-3, 2e-3, 1e-3, 1e-3]
    return float(pdf @ np.interp(ebno, xs, fs) * STEP)


def reference(beta: float, lam: float, pt: float, b: int, rd: float, dists: list[float]) -> dict[str, np.ndarray]:
    """``model80211p.m``: deltaRXB_pre, deltaCOL_pre and the CBR for a uniform highway."""
    psen, noise, bw, sigma = -85.0, -95.0, 10e6, 13e-6
    ttr = 40e-6 + (b + 30) * 8 / rd
    d_aux = np.arange(-1500, 1501)
    pl, sd = pl_sh(d_aux)
    psr = 0.5 * (1 + erf((pt - pl - psen) / (sd * math.sqrt(2))))
    cbr_u = beta * lam * ttr * psr.sum()
    cbr = -0.2481 * cbr_u**2 + 0.913 * cbr_u + 0.003844
    off = 10 * math.log10(bw / rd)
    lint = round(1000 * beta) / beta
    d_int_rx = np.arange(-lint, lint + 1e-9, 1 / beta)
    d_int_rx = np.delete(d_int_rx, (d_int_rx.size - 1) // 2)
    r_psr = np.correlate(psr, psr, mode="full")[2 * 1500 :]
    r_psr = r_psr / r_psr.max()
    rxb, col = [], []
    for d in dists:
        pl_tr, sd_tr = pl_sh(np.array([d]))
        dpro = fer_avg(SINR_AXIS + off, sinr_distribution(pt - pl_tr[0], -np.inf, sd_tr[0], sd_tr[0], noise, psen))
        p_rxb, p_col = [], []
        for di in d_int_rx:
            pl_ir, sd_ir = pl_sh(np.array([di]))
            pl_it, sd_it = pl_sh(np.array([di + d]))
            pdf = sinr_distribution(pt - pl_tr[0], pt - pl_ir[0], sd_tr[0], sd_ir[0], noise, psen)
            p_int = (fer_avg(SINR_AXIS + off, pdf) - dpro) / (1 - dpro)
            det_r = 0.5 * (1 + erf((pt - pl_ir[0] - psen) / (math.sqrt(2) * sd_ir[0])))
            det_t = 0.5 * (1 + erf((pt - pl_it[0] - psen) / (math.sqrt(2) * sd_it[0])))
            den = 1 - cbr * r_psr[round(abs(di + d))]
            sim_ct = sigma * lam * det_t / den
            rxb_ct = sim_ct * det_r if abs(di) < abs(d) else 0.0
            rxb_ht = ttr * lam * det_r * (1 - det_t) / den
            col_ct = p_int * sim_ct if abs(di) >= abs(d) else 0.0
            sim_ht = ttr * lam * (1 - det_t) / den
            col_ht = p_int * sim_ht * (2 - det_r)
            p_rxb.append(rxb_ct + rxb_ht)
            p_col.append(col_ct + col_ht)
        rxb.append(1 - np.prod(1 - np.array(p_rxb)))
        col.append(1 - np.prod(1 - np.array(p_col)))
    return {"rxb": np.array(rxb), "col": np.array(col), "cbr": np.array(cbr), "ttr": np.array(ttr)}


def ours(
    beta: float, lam: float, pt: float, b: int, rd: float, dists: list[float], cbr: float
) -> tuple[np.ndarray, ...]:
    prop = PropagationConfig(model="winner_b1", carrier_ghz=FC / 1e9, tx_power_dbm=pt)
    model = ContentionModel(prop, rd, ContentionConfig(model="sepulcre"))
    ttr = 40e-6 + (b + 30) * 8 / rd
    lint = round(1000 * beta) / beta
    xi = np.arange(-lint, lint + 1e-9, 1 / beta)
    xi = np.delete(xi, (xi.size - 1) // 2)
    d = np.asarray(dists)
    d_r = np.abs(xi)[None, :].repeat(d.size, 0)
    d_s = np.abs(xi[None, :] + d[:, None])
    itf = Interferers(
        rate=np.full(xi.size, lam),
        airtime=np.full(xi.size, ttr),
        d_r=d_r,
        d_s=d_s,
        mu_r=mean_rx_dbm(prop, d_r),
        mu_s=mean_rx_dbm(prop, d_s),
        sig_r=np.full(d_r.shape, 3.0),
        sig_s=np.full(d_r.shape, 3.0),
        sigma=3.0,
        near=np.ones(d_r.shape),
    )
    link = LinkGeometry(d=d, mu=mean_rx_dbm(prop, d), sigma=3.0, cbr=np.full(d.size, cbr))
    res = model.link_losses(link, itf)
    return res.rxb, res.collision(np.array([ttr]))[:, 0]


@pytest.mark.parametrize(("beta", "lam", "size"), [(0.06, 10.0, 190), (0.12, 10.0, 500)])
def test_collision_model_matches_sepulcre_reference(beta: float, lam: float, size: int) -> None:
    dists = [50.0, 150.0, 300.0]
    ref = reference(beta, lam, 23.0, size, 6e6, dists)
    rxb, col = ours(beta, lam, 23.0, size, 6e6, dists, float(ref["cbr"]))
    assert ref["col"].max() > 0.1 and ref["rxb"].max() > 0.05  # the regime where contention matters
    np.testing.assert_allclose(col, ref["col"], rtol=0.01, atol=5e-4)
    np.testing.assert_allclose(rxb, ref["rxb"], rtol=0.01, atol=5e-4)


def test_cbr_formula() -> None:
    # Eq. 35 of the paper at u = 0.5, held at its peak beyond u = 1.84, 0 without load.
    assert float(cbr_from_load(0.5)) == pytest.approx(-0.2481 * 0.25 + 0.913 * 0.5 + 0.003844)
    assert float(cbr_from_load(5.0)) == pytest.approx(float(cbr_from_load(0.913 / (2 * 0.2481))))
    assert float(cbr_from_load(0.0)) == 0.0


# ------------------------------------------------------------------ the channel under background load


def highway_world(n_bg: int, spacing: float = 10.0, speed: float = 25.0, t: float = 0.0) -> WorldState:
    """Agents 0-3 in the middle of a straight road of ``n_bg`` background cars ``spacing`` apart."""
    n = 4 + n_bg
    x = np.concatenate([[0.0, 20.0, 40.0, 60.0], (np.arange(n_bg) - n_bg / 2) * spacing + 5.0]) + speed * t
    y = np.concatenate([np.zeros(4), np.where(np.arange(n_bg) % 2, 3.5, -3.5)])
    return WorldState(
        time=t,
        ids=np.arange(n),
        cls=np.zeros(n, np.int16),
        pos=np.column_stack([x, y, np.full(n, 0.8)]),
        yaw=np.zeros(n),
        vel=np.column_stack([np.full(n, speed), np.zeros(n)]),
        size=np.tile([4.6, 1.9, 1.6], (n, 1)),
        is_agent=np.arange(n) < 4,
        agent_rows=np.arange(4),
        agents=AgentStates(*[np.zeros(4)] * 12),
    )


def loaded(pen: float, **kw: object) -> ChannelConfig:
    base: dict[str, object] = {
        "penetration": pen,
        "background": BackgroundConfig(model="cam"),
        "propagation": PropagationConfig(model="3gpp"),
        "contention": ContentionConfig(model="sepulcre"),
        "comm_range_m": 2000.0,
        "max_age_s": 0.5,
        "queue_limit_s": 1.0,
    }
    base.update(kw)
    return ChannelConfig(**base)  # type: ignore[arg-type]


def test_channel_busy_ratio_rises_with_penetration() -> None:
    world = highway_world(200)
    cbr = []
    for pen in (0.0, 0.1, 0.3, 0.6, 1.0):
        r = Radio(loaded(pen), 4, np.random.default_rng(0))
        r.set_scene(world)
        cbr.append(float(r.cbr_bg[0]))
    assert cbr[0] == 0.0
    assert all(b > a for a, b in itertools.pairwise(cbr)), cbr
    # The unsaturated load is the sum of rate x airtime x sensing probability (Eq. 34), then Eq. 35.
    r = Radio(loaded(1.0), 4, np.random.default_rng(0))
    r.set_scene(world)
    f = r.flows
    cfg = loaded(1.0)
    d = np.hypot(f.xy[:, 0] - world.pos[0, 0], f.xy[:, 1] - world.pos[0, 1])
    from refpts_env.comm.propagation import sensing_probability

    psr = sensing_probability(cfg.propagation, mean_rx_dbm(cfg.propagation, d), 3.0)
    u = float((f.rate * cfg.airtime(f.payload) * psr).sum())
    assert cbr[-1] == pytest.approx(float(cbr_from_load(u)))
    assert 0.15 < cbr[-1] < 0.85


def test_cam_rate_follows_dynamics_and_penetration_is_stable() -> None:
    bs = BackgroundStations(BackgroundConfig(model="cam"), 1.0, key=7)
    fast = bs.flows(highway_world(10, speed=30.0))  # 4 m in 0.133 s -> checked every 100 ms: a CAM every 200 ms
    assert np.allclose(fast.rate, 5.0)
    slow = BackgroundStations(BackgroundConfig(model="cam"), 1.0, key=7).flows(highway_world(10, speed=0.0))
    assert np.allclose(slow.rate, 1.0)  # standing: T_GenCamMax = 1 s
    # Size: HF-only CAMs, the LF container every 500 ms (2 of 5 at 5 Hz... 1 of 2.5), security, certificate share.
    cfg = BackgroundConfig()
    want = (
        cfg.cam_hf_bytes
        + (cfg.cam_lf_bytes - cfg.cam_hf_bytes) * 0.4
        + cfg.security_bytes
        + cfg.certificate_bytes * 0.2
    )
    assert np.allclose(fast.payload, want)
    ids = np.arange(100_000)
    eq = equipped_mask(ids, key=3, penetration=0.3)
    assert abs(eq.mean() - 0.3) < 0.005
    assert np.array_equal(eq, equipped_mask(ids, key=3, penetration=0.3))
    assert np.all(equipped_mask(ids, 3, 0.3) <= equipped_mask(ids, 3, 0.6))  # more stations, same old ones


def link_pdr(pen: float, frames: int = 25, seed: int = 0) -> float:
    """Delivery ratio of agent 0's packets to agent 3 (60 m) with background CAMs around."""
    world = highway_world(300, spacing=6.0)
    ch = Channel(loaded(pen, capacity_bps=6e6), 4, np.random.default_rng(seed))
    pos = world.pos[:4, :2]
    for f in range(frames):
        t = 0.2 * f
        ch.set_scene(world)
        ch.send(t, 0, [bytes([k]) * 1000 for k in range(20)], measured_at=t)
        ch.deliver(t + 0.15, pos, np.ones(4, bool))
    rep = ch.frame_report()
    tried = rep.packets_delivered[0, 3] + rep.dropped_loss[0, 3] + rep.dropped_expired[0, 3]
    return float(rep.packets_delivered[0, 3] / tried)


def test_contention_loss_grows_with_load() -> None:
    prop = PropagationConfig(model="3gpp")
    model = ContentionModel(prop, 6e6, ContentionConfig(model="sepulcre"))
    col = []
    for beta in (0.02, 0.06, 0.12):
        xi = np.arange(-1000.0, 1000.1, 1 / beta)
        xi = xi[np.abs(xi) > 1]
        d = np.array([100.0])
        d_r, d_s = np.abs(xi)[None, :], np.abs(xi + 100.0)[None, :]
        itf = Interferers(
            rate=np.full(xi.size, 10.0),
            airtime=np.full(xi.size, 4e-4),
            d_r=d_r,
            d_s=d_s,
            mu_r=mean_rx_dbm(prop, d_r),
            mu_s=mean_rx_dbm(prop, d_s),
            sig_r=np.full(d_r.shape, 3.0),
            sig_s=np.full(d_r.shape, 3.0),
            sigma=3.0,
            near=np.ones(d_r.shape),
        )
        res = model.link_losses(LinkGeometry(d=d, mu=mean_rx_dbm(prop, d), sigma=0.0, cbr=np.array([0.2])), itf)
        col.append(float(res.collision(np.array([1e-3]))[0, 0] + res.rxb[0]))
    assert col[0] < col[1] < col[2], col
    # End to end: the agents' own packets get through less often as more background cars are stations.
    pdr = [link_pdr(p) for p in (0.0, 0.5, 1.0)]
    assert pdr[0] > pdr[1] > pdr[2], pdr
    assert pdr[0] > 0.98


def test_background_stretches_the_agents_airtime() -> None:
    """CSMA defers to background traffic: a burst takes 1 / (1 - CBR_bg) times its airtime."""
    world = highway_world(300, spacing=6.0)
    ch = Channel(
        loaded(1.0, contention=ContentionConfig(), propagation=PropagationConfig()), 4, np.random.default_rng(0)
    )
    ch.set_scene(world)
    cbr = float(ch._radio.cbr_bg[0])  # type: ignore[union-attr]
    assert 0.2 < cbr < 0.9
    ch.send(0.0, 0, [b"x" * 1000] * 10, measured_at=0.0)
    ch.deliver(1.0, world.pos[:4, :2], np.ones(4, bool))
    rep = ch.frame_report()
    assert rep.airtime_s[0] == pytest.approx(10 * (1044 * 8 / 6e6) / (1 - cbr))


def test_dcc_state_table_and_gaps() -> None:
    st = DccState(DccConfig(enabled=True), 1)
    states = []
    for cbr in (0.1, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.1, 0.1):
        st.update(np.array([cbr]))
        states.append(int(st.state[0]))
    assert states == [0, 1, 2, 3, 4, 4, 4, 3, 2]  # one state per update towards the smoothed CBR's
    assert st.t_off(0) == 0.4
    with pytest.raises(ConfigError, match="t_off_s"):
        DccConfig(t_off_s=(0.1, 0.2))
    # In the channel: Relaxed (T_off 100 ms) from the start; packets of one station 100 ms apart.
    cfg = ChannelConfig(dcc=DccConfig(enabled=True), jitter="none", max_age_s=5.0, queue_limit_s=5.0)
    ch = Channel(cfg, 2, np.random.default_rng(0))
    ch.send(0.0, 0, [b"a" * 100] * 5, measured_at=0.0)
    got = ch.deliver(1.0, np.array([[0.0, 0.0], [10.0, 0.0]]), np.ones(2, bool))
    starts = np.array([d.sent_at for d in got])
    air = (100 + 44) * 8 / 6e6
    assert np.allclose(np.diff(starts), air + 0.1)


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("model_name", ["3gpp", "winner_b1"])
def test_contention_kernel_gives_the_numpy_coefficients(model_name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled (link, interferer) arithmetic equals the numpy reference bit for bit: powers off both
    ends of the SINR grid and on its nodes, interferers closer and farther than the sender (ties included),
    ignored ones, links that always fail (``dpro = 1``) and an infinite interferer power."""
    prop = PropagationConfig(model=model_name)
    model = ContentionModel(prop, 6e6, ContentionConfig(model="sepulcre"))
    rng = np.random.default_rng(23)
    for sigma in (0.0, 3.0):
        n_l, n_k = 9, 60
        d = rng.choice([5.0, 60.0, 250.0, 900.0, 3000.0], n_l)
        d_r = np.where(rng.random((n_l, n_k)) < 0.2, d[:, None], rng.uniform(1.0, 1500.0, (n_l, n_k)))
        d_s = rng.uniform(1.0, 1500.0, (n_l, n_k))
        mu_r = mean_rx_dbm(prop, d_r)
        mu_r[0, :5] = [np.inf, -np.inf, 500.0, -500.0, float(model._mu[3] + model._delta[7])]
        mu_l = mean_rx_dbm(prop, d)
        mu_l[1], mu_l[2] = -300.0, float(model._mu[5])  # never sensed (dpro 1); on a grid node
        itf = Interferers(
            rate=rng.uniform(1.0, 20.0, n_k),
            airtime=rng.uniform(1e-4, 1e-3, n_k),
            d_r=d_r,
            d_s=d_s,
            mu_r=mu_r,
            mu_s=mean_rx_dbm(prop, d_s),
            sig_r=np.full(d_r.shape, 3.0),
            sig_s=np.full(d_r.shape, 3.0),
            sigma=3.0,
            near=(rng.random((n_l, n_k)) < 0.8).astype(np.float64),
        )
        link = LinkGeometry(d=d, mu=mu_l, sigma=sigma, cbr=rng.uniform(0.0, 0.9, n_l))
        got = model.link_losses(link, itf)
        monkeypatch.setattr(contention, "radio_kernels", lambda: None)
        want = model.link_losses(link, itf)
        monkeypatch.undo()
        for name in ("rxb", "fixed", "per_second"):
            a, b = getattr(got, name), getattr(want, name)
            assert a.tobytes() == b.tobytes(), name
        assert (want.fixed > 0).sum() > 50 and (want.rxb > 0).all()  # the coefficients are not trivially zero


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # NaN / inf inputs in the numpy reference
def test_cam_kernel_gives_the_numpy_rates_and_sizes() -> None:
    """The compiled CAM interval, rate and size equal the numpy ones bit for bit: standing, slow and fast
    vehicles, thresholds met exactly (4 m, 0.5 m/s, 4 degrees in 0.1 s steps), zero, infinite and NaN
    dynamics, and an empty set of stations."""
    rng = np.random.default_rng(41)
    heading = math.radians(4.0)
    # Intervals a hair above a 0.1 s step (within the 1e-9 allowance: rounded down to the step).
    hair = [4.0 / (0.1 * k + 1e-11) for k in range(1, 10)]
    edges_v = [0.0, 4.0, 10.0, 13.333333333333334, 20.0, 40.0, 40.000000001, 1e9, np.inf, np.nan, *hair]
    edges_a = [0.0, 0.5, 1.0, 5.0, 2.5, np.inf, np.nan]
    edges_w = [0.0, heading, heading / 0.3, 10 * heading, np.inf, np.nan]
    for cfg in (
        BackgroundConfig(model="cam"),
        BackgroundConfig(model="cam", lf_interval_s=0.3, certificate_interval_s=0.2),
    ):
        for n in (0, 1, 7, 300):
            v = np.where(rng.random(n) < 0.4, rng.choice(edges_v, n), rng.uniform(0.0, 45.0, n))
            a = np.where(rng.random(n) < 0.4, rng.choice(edges_a, n), rng.exponential(0.5, n))
            w = np.where(rng.random(n) < 0.4, rng.choice(edges_w, n), rng.exponential(0.1, n))
            got, want = cam_flows(cfg, v, a, w), cam_flows_numpy(cfg, v, a, w)
            for g, x in zip(got, want, strict=True):
                assert g.dtype == x.dtype and g.shape == (n,) and g.tobytes() == x.tobytes()
    assert len(np.unique(want[0][np.isfinite(want[0])])) == 10  # every interval 0.1 .. 1.0 s occurs


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("model_name", ["3gpp", "winner_b1"])
def test_per_agent_contention_kernel_gives_the_per_link_coefficients(
    model_name: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The compiled per-agent reading of the interferers equals the per-link numpy reference bit for bit:
    interferers exactly at the sender-receiver distance and at ``max_interferer_m``, beyond it, powers off
    the SINR grid (infinite ones included), links that always fail, every directed link of A agents, with each
    link's own CBR and with its sender's."""
    prop = PropagationConfig(model=model_name)
    model = ContentionModel(prop, 6e6, ContentionConfig(model="sepulcre"))
    rng = np.random.default_rng(29)
    max_m, n_pos = 1000.0, 0
    for sigma, n_a, n_k in ((0.0, 4, 60), (3.0, 5, 101), (0.0, 2, 1)):
        iu = np.triu_indices(n_a, 1)
        src, dst = np.concatenate([iu[0], iu[1]]), np.concatenate([iu[1], iu[0]])
        d = rng.choice([5.0, 60.0, 250.0, 900.0], src.size)
        dd = rng.uniform(1.0, 1500.0, (n_a, n_k))
        dd[:, : min(3, n_k)] = max_m  # at the threshold: still counted
        dd[dst[0], -1] = d[0]  # as far as the sender: not closer
        mu = mean_rx_dbm(prop, dd)
        mu[0, 0] = np.inf
        if n_k > 2:
            mu[1, 1], mu[1, 2] = -np.inf, float(model._mu[3] + model._delta[7])
        sg = np.full(dd.shape, 3.0)
        psr = sensing_probability(prop, mu, 3.0)
        mu_l = mean_rx_dbm(prop, d)
        mu_l[0] = -300.0  # never sensed (dpro 1)
        rate, air = rng.uniform(1.0, 20.0, n_k), rng.uniform(1e-4, 1e-3, n_k)
        cbr_agent = rng.choice([0.0, -0.0, 0.3, 0.9], n_a) * rng.choice([1.0, rng.random()])
        # Each link its own CBR, or its sender's (the radio's case: the kernel reuses a sender's terms).
        for cbr in (rng.uniform(0.0, 0.9, src.size), cbr_agent[src]):
            link = LinkGeometry(d=d, mu=mu_l, sigma=sigma, cbr=cbr)
            got = model.link_losses_by_agent(link, src, dst, rate, air, 3.0, dd, mu, sg, psr, max_m)
            monkeypatch.setattr(contention, "radio_kernels", lambda: None)
            want = model.link_losses_by_agent(link, src, dst, rate, air, 3.0, dd, mu, sg, psr, max_m)
            monkeypatch.undo()
            for name in ("rxb", "fixed", "per_second"):
                a, b = getattr(got, name), getattr(want, name)
                assert a.shape == b.shape and a.tobytes() == b.tobytes(), name
            n_pos += int((want.fixed > 0).sum()) + int((want.rxb > 0).sum())
    assert n_pos > 50  # the coefficients are not trivially zero


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_per_agent_contention_kernel_reads_r_psr_as_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """The kernel's own reading of the R_PSR table (sender-interferer distances) equals ``r_psr``'s: halves
    (rounded to even), the table's last metre and beyond it, infinity, zeros of both signs."""
    prop = PropagationConfig(model="3gpp")
    model = ContentionModel(prop, 6e6, ContentionConfig(model="sepulcre"))
    last = model._r_psr.size - 1
    edges = [0.0, -0.0, 0.5, 1.5, 2.5, 7.49999, 7.5, 60.5, last - 0.5, last, last + 0.4, last + 3.0, 1e9, np.inf]
    rng = np.random.default_rng(31)
    src, dst = np.array([0, 1, 0, 2, 1, 2]), np.array([1, 0, 2, 0, 2, 1])
    dd = np.array([rng.permutation(edges) for _ in range(3)])
    mu = mean_rx_dbm(prop, np.maximum(dd, 1.0))
    psr = sensing_probability(prop, mu, 3.0)
    d = np.array([5.0, 5.0, 80.0, 80.0, 300.0, 300.0])
    link = LinkGeometry(d=d, mu=mean_rx_dbm(prop, d), sigma=0.0, cbr=np.array([0.2, 0.9, 0.5, 0.5, 0.0, 0.7]))
    rate, air = rng.uniform(1.0, 20.0, len(edges)), rng.uniform(1e-4, 1e-3, len(edges))
    args = (link, src, dst, rate, air, 3.0, dd, mu, np.full(dd.shape, 3.0), psr, 1e12)
    got = model.link_losses_by_agent(*args)
    monkeypatch.setattr(contention, "radio_kernels", lambda: None)
    want = model.link_losses_by_agent(*args)
    for name in ("rxb", "fixed", "per_second"):
        assert getattr(got, name).tobytes() == getattr(want, name).tobytes(), name
    assert (want.fixed > 0).sum() > 10


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_collision_rows_kernel_gives_the_numpy_probabilities() -> None:
    """The compiled gather, sum and clip of the per-packet collision probability equal the numpy ones bit for
    bit: loads below 0 and above the 0.999999 cap, exactly at them, NaN coefficients, repeated and empty rows."""
    rng = np.random.default_rng(37)
    seen_nan = seen_pos = 0
    for n_l, n_k, n_m in ((12, 101, 12), (3, 1, 7), (5, 20, 0), (4, 40, 30)):
        fixed = rng.choice([0.0, 1e-4, 0.3, 0.999999, 1.5, -0.2], (n_l, n_k), p=[0.3, 0.3, 0.2, 0.05, 0.1, 0.05])
        per_s = rng.choice([0.0, 2.0, 50.0, 5e3], (n_l, n_k))
        fixed[0, 0] = np.nan
        rows = rng.integers(0, n_l, n_m)
        rows[: min(2, n_m)] = 0  # the NaN row
        air = rng.choice([0.0, 1e-4, 2e-3, 0.0003], n_m)
        got = contention.collision_probability_rows(fixed, per_s, rows, air)
        want = contention.collision_probability_rows_numpy(fixed, per_s, rows, air)
        assert got.shape == want.shape == (n_m,) and got.tobytes() == want.tobytes()
        seen_nan += int(np.isnan(want).sum())
        seen_pos += int((want > 0).sum())
    assert seen_nan > 0 and seen_pos > 10  # NaN rows and real collisions both occur


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_interp_kernel_gives_numpys_interp() -> None:
    """The compiled ``np.interp`` of one value equals numpy's on the FER and SINR grids: on the nodes, between
    them, at and beyond both ends, infinities and NaN."""
    from refpts_env.comm import _radio_kernels as rk
    from refpts_env.comm.propagation import FER_EBNO_DB, FER_TABLE

    rng = np.random.default_rng(43)
    model = ContentionModel(PropagationConfig(model="3gpp"), 6e6, ContentionConfig(model="sepulcre"))
    dpro, _ = model._table(0.0, 0.0)
    for xp, fp, left, right in ((FER_EBNO_DB, FER_TABLE, 1.0, 1e-3), (model._mu, dpro, 1.0, float(dpro[-1]))):
        x = np.concatenate(
            [
                xp,
                np.nextafter(xp, np.inf),
                np.nextafter(xp, -np.inf),
                rng.uniform(xp[0] - 10.0, xp[-1] + 10.0, 500),
                [np.inf, -np.inf, np.nan, -0.0, 0.0, 1e300, -1e300],
            ]
        )
        want = np.interp(x, xp, fp, left=left, right=right)
        got = np.array([rk._interp(float(v), xp, fp, left, right) for v in x])
        assert got.tobytes() == want.tobytes()


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("variant", ["highway", "urban-buildings", "no-shadowing", "no-contention"])
@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # NaN positions in the numpy reference
def test_compiled_prepare_gives_the_numpy_link_state(variant: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """``Radio.prepare`` with its per-pair arithmetic compiled leaves the state the numpy path leaves, bit for
    bit, frame after frame (shadowing carried over): vehicles crossing the links (tall, low and equal to the
    antennas), agents absent from the world and never placed, conditions changing, buildings (NLOS), NLOSv
    extra loss, and the same draws; then the packets' losses (:meth:`Radio.packet_losses`) on both paths."""
    from refpts_env.comm.propagation import LOS, NLOS, NLOSV

    prop: dict[str, object] = {"model": "3gpp"}
    kw: dict[str, object] = {}
    if variant == "urban-buildings":
        prop.update(environment="urban", antenna_gain_dbi=2.0)
    if variant == "no-shadowing":
        prop.update(shadowing=False, min_antenna_height_m=1.6)
    if variant == "no-contention":
        kw["contention"] = ContentionConfig(model="none")
    cfg = loaded(1.0, propagation=PropagationConfig(**prop), **kw)  # type: ignore[arg-type]
    n_a = 5
    radios = [Radio(cfg, n_a, np.random.default_rng(3)) for _ in range(2)]
    rng = np.random.default_rng(47)
    block = (
        (np.array([[-20.0, 30.0], [-10.0, -40.0], [30.0, 30.0], [30.0, -10.0]]),)
        if variant == "urban-buildings"
        else ()
    )
    seen = set()
    for frame in range(25):
        n_bg = int(rng.integers(1, 30))
        n = n_a + n_bg
        spread = 60.0 if frame % 3 else 900.0  # beyond 542 m the NLOSv extra loss grows with distance
        ag = rng.uniform(-spread, spread, (n_a, 2)) if frame % 6 else rng.integers(-2, 3, (n_a, 2)) * 20.0
        bg = np.concatenate([(ag[rng.integers(0, n_a, n_bg)] + ag[rng.integers(0, n_a, n_bg)]) / 2, ag[:0]])
        bg[: n_bg // 2] = rng.uniform(-80.0, 80.0, (n_bg // 2, 2))
        rows = np.arange(n_a)
        if frame % 4 == 1:
            rows[int(rng.integers(0, n_a))] = -1  # an agent absent from the world
        h = rng.choice([1.0, 1.6, 1.6, 3.5, 0.5], n)
        world = WorldState(
            time=0.1 * frame,
            ids=np.arange(n),
            cls=np.zeros(n, np.int16),
            pos=np.column_stack([np.concatenate([ag, bg]), np.full(n, 0.8)]),
            yaw=rng.uniform(-math.pi, math.pi, n),
            vel=rng.normal(0.0, 10.0, (n, 2)),
            size=np.column_stack([rng.uniform(3.0, 12.0, n), rng.uniform(1.5, 3.0, n), h]),
            is_agent=np.arange(n) < n_a,
            agent_rows=rows,
            agents=AgentStates(*[np.zeros(n_a)] * 12),
            occluders=block,
        )
        pos = ag.copy()
        if frame < 3 and variant == "no-contention":  # (with contention a NaN position fails in r_psr)
            pos[n_a - 1] = np.nan  # never placed yet
        present = rows >= 0
        m = int(rng.integers(0, 30))
        p_src = rng.integers(0, n_a, m)
        p_dst = (p_src + rng.integers(1, n_a, m)) % n_a
        p_air = rng.choice([0.0, 1e-4, 3e-4, 2e-3, 0.05], m)
        states = []
        for k, r in enumerate(radios):
            if k == 1:
                monkeypatch.setattr(medium, "radio_kernels", lambda: None)
            r.set_scene(world)
            r.prepare(pos, present)
            losses = r.packet_losses(p_src, p_dst, p_air)  # every packet's loss probability at once
            monkeypatch.undo()
            cont = r._cont
            states.append(
                [r.power, r.sensed, r._p_pro, r._z, r._rel, r._cond_prev, r._rng.random(1), *losses]
                + ([] if cont is None else [cont.rxb, cont.fixed, cont.per_second])
            )
        for g, w in zip(*states, strict=True):
            assert g.dtype == w.dtype and g.shape == w.shape and g.tobytes() == w.tobytes()
        seen.update(int(c) for c in states[1][5])
    assert {LOS, NLOSV} <= seen and (variant != "urban-buildings" or NLOS in seen)


def _blockage_both(
    pos: np.ndarray,
    rows: np.ndarray,
    cond0: np.ndarray,
    centre: np.ndarray,
    yaw: np.ndarray,
    half: np.ndarray,
    height: np.ndarray,
    moved: np.ndarray,
) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...], bool, np.ndarray]:
    """The compiled per-pair blockage of every agent pair of ``pos`` (boxes ``centre``, ``yaw``, ``half`` sizes,
    ``height``) and the numpy reference's: ``(got, want, kernel's any_ext, reference's mu_a)``."""
    from refpts_env.comm import _radio_kernels as rk
    from refpts_env.comm.propagation import blockage_params, distance_log10, segments_blocking_numpy

    n = cond0.size
    ii, jj = np.triu_indices(pos.shape[0], 1)
    with np.errstate(invalid="ignore", over="ignore"):
        d = np.hypot(*(pos[jj] - pos[ii]).T)
        lg = distance_log10(d)
    consts = np.array([1.2, 10.0, 13.0])
    out = np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty(n), np.empty(n, bool)
    # The boxes as a world holds them: (N, 3) centres (z unused) and sizes (length, width, height).
    box_pos = np.column_stack([centre, np.full(centre.shape[0], 0.5)])
    box_size = np.column_stack([2.0 * half, height])
    half = 0.5 * box_size[:, :2]
    with np.errstate(invalid="ignore"):
        cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
    any_ext = rk.pair_blockage(pos, ii, jj, rows, cond0, box_pos, cos_yaw, sin_yaw, box_size, lg, moved, consts, *out)
    own = np.column_stack([rows[ii], rows[jj]])
    with np.errstate(invalid="ignore", over="ignore"):
        hit, h_blk = segments_blocking_numpy(pos[ii], pos[jj], centre, yaw, half, own, height)
        h = np.where(rows >= 0, np.maximum(height[rows], 1.2), 1.2)
        mu_a, sig_a, active = blockage_params(d, h[ii], h[jj], h_blk)
        cond = np.where(hit & (cond0 == 0), 1, cond0)
        m = np.maximum(mu_a, 1e-9)
        want = (
            cond,
            -np.where(np.isfinite(moved), moved, 0.0) / np.where(cond == 0, 10.0, 13.0),
            m,
            sig_a * sig_a / (m * m) + 1.0,
            (cond == 1) & active,
        )
    return out, want, bool(any_ext), mu_a


def _assert_same(got: tuple[np.ndarray, ...], want: tuple[np.ndarray, ...]) -> None:
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.tobytes() == w.tobytes()


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_pair_blockage_kernel_gives_the_numpy_parameters() -> None:
    """The compiled per-pair blockage (vehicles hit, condition, correlation exponent, NLOSv extra-loss inputs)
    equals the numpy reference on many pairs: near and far (the extra loss grows beyond 542 m), antennas
    above, at and below the blockers, unplaced pairs (NaN moved), buildings' NLOS kept."""
    rng = np.random.default_rng(53)
    n_a, n_b = 40, 60
    pos = rng.uniform(-1200.0, 1200.0, (n_a, 2))
    n_p = n_a * (n_a - 1) // 2
    centre = (pos[rng.integers(0, n_a, n_b)] + pos[rng.integers(0, n_a, n_b)]) / 2
    yaw = rng.uniform(-math.pi, math.pi, n_b)
    half = np.column_stack([rng.uniform(2.0, 40.0, n_b), rng.uniform(1.0, 20.0, n_b)])
    height = rng.choice([1.0, 1.6, 3.5, 0.5], n_b)
    rows = np.where(rng.random(n_a) < 0.2, -1, rng.permutation(n_b)[:n_a])
    cond0 = np.where(rng.random(n_p) < 0.2, 2, 0)
    moved = np.where(rng.random(n_p) < 0.1, np.nan, rng.uniform(0.0, 30.0, n_p))
    got, want, any_ext, mu_a = _blockage_both(pos, rows, cond0, centre, yaw, half, height, moved)
    _assert_same(got, want)
    assert any_ext == bool(want[4].any()) and int(want[4].sum()) > 100 and (mu_a > 9.0).sum() > 100


def _boxes_around(rng: np.random.Generator, pos: np.ndarray, n_b: int) -> tuple[np.ndarray, ...]:
    """``n_b`` boxes (centres, headings, half sizes) around the segments between agents at ``pos``: centres pushed
    off a segment's point by about the box's reach (|l/2| + |w/2|), hits and misses on both sides of the skip's
    bound, and a third with an agent just inside a corner (the centre up to |l/2| |cos| + |w/2| |sin| away along
    an axis, the most a rotated box reaches: hit however far the centre)."""
    n_a = pos.shape[0]
    half = np.column_stack([rng.uniform(0.5, 12.0, n_b), rng.uniform(0.2, 4.0, n_b)])
    yaw = rng.choice([0.0, math.pi / 2, math.pi / 4, -math.pi], n_b)
    yaw = np.where(rng.random(n_b) < 0.6, rng.uniform(-math.pi, math.pi, n_b), yaw)
    a, b = rng.integers(0, n_a, n_b), rng.integers(0, n_a, n_b)
    t = np.where(rng.random(n_b) < 0.5, rng.integers(0, 2, n_b), rng.uniform(-0.3, 1.3, n_b))
    ang = rng.uniform(-math.pi, math.pi, n_b)
    off = (half[:, 0] + half[:, 1]) * rng.uniform(0.3, 1.6, n_b) + rng.uniform(-1.5, 1.5, n_b)
    centre = pos[a] + t[:, None] * (pos[b] - pos[a]) + off[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    tip = rng.permutation(n_b)[: n_b // 3]
    sx, sy = rng.choice([-1.0, 1.0], (2, tip.size))
    lx, ly = sx * (half[tip, 0] - 0.01), sy * (half[tip, 1] - 0.01)  # the agent in the box's frame
    c, s = np.cos(yaw[tip]), np.sin(yaw[tip])
    centre[tip] = pos[a[tip]] - np.column_stack([c * lx - s * ly, s * lx + c * ly])
    return centre, yaw, half


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_pair_blockage_skips_only_boxes_the_slab_test_misses() -> None:
    """Boxes the kernel skips without the slab test (beyond their reach of a pair's bounding box) are ones the
    test misses: the kernel equals the numpy reference (which tests every box) with few boxes per pair (each hit
    decides a condition), boxes around that reach (:func:`_boxes_around`), zero-length and axis-parallel
    segments, and degenerate inputs where nothing is skipped: NaN, infinite or huge (beyond 1e9 m) positions and
    centres, NaN and infinite headings, NaN, infinite, zero and negative sizes."""
    rng = np.random.default_rng(701)
    n_a, n_b = 8, 12
    n_p = n_a * (n_a - 1) // 2
    n_hit = 0
    for trial in range(300):
        pos = rng.uniform(-60.0, 60.0, (n_a, 2))
        pos[1] = pos[0]  # a zero-length pair
        pos[3, 1] = pos[2, 1]  # an axis-parallel one
        centre, yaw, half = _boxes_around(rng, pos, n_b)
        if trial % 3 == 2:  # degenerate boxes and agents (the skip's bounds keep the test for them)
            k = rng.permutation(n_b)
            centre[k[0]], yaw[k[1]], half[k[2]] = rng.choice([np.nan, np.inf, -np.inf, 2e9]), np.nan, [np.nan, 1.0]
            yaw[k[3]] = rng.choice([np.inf, 1e300])
            half[k[4]] = rng.choice([np.inf, 0.0, -3.0, 2e9])
            pos[rng.integers(4, n_a)] = rng.choice([np.nan, np.inf, 3e9, -3e9], 2)
        rows = np.where(rng.random(n_a) < 0.3, -1, rng.permutation(n_b)[:n_a])
        cond0 = np.where(rng.random(n_p) < 0.1, 2, 0)
        moved = rng.uniform(0.0, 30.0, n_p)
        height = rng.choice([1.0, 1.6, 3.5], n_b)
        got, want, any_ext, _ = _blockage_both(pos, rows, cond0, centre, yaw, half, height, moved)
        _assert_same(got, want)
        assert any_ext == bool(want[4].any())
        n_hit += int((got[0] == 1).sum())
    assert 0.1 < n_hit / (300 * n_p) < 0.9  # both outcomes common


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_busy_ratio_and_stretch_give_the_numpy_values(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled busy ratio (sensed agents' airtime over the window plus the background load, Eq. 35, capped
    at 1), background load, flow airtimes and CSMA stretch equal the numpy ones bit for bit: 1 to 12 agents,
    idle and saturated loads, loads at and beyond the fit's peak, nothing sensed, an absent agent."""
    from refpts_env.comm import medium
    from refpts_env.comm.contention import _U_MAX

    rng = np.random.default_rng(59)
    for trial in range(60):
        n = int(rng.integers(1, 13))
        r = Radio(loaded(1.0), n, np.random.default_rng(0))
        r.sensed = rng.random((n, n)) < (0.0 if trial % 9 == 0 else 0.7)
        r._u_bg = rng.choice([0.0, 0.05, 0.4, 1.2, _U_MAX, 2.5], n) * rng.choice([1.0, rng.random()])
        in_range = rng.random((n, n)) < 0.8
        air = rng.choice([0.0, 1e-3, 0.02, 0.3], n) * rng.random(n)
        window = float(rng.choice([0.1, 0.05, 1e-3]))
        got = r.busy_ratio(air, window, in_range.copy())
        monkeypatch.setattr(medium, "radio_kernels", lambda: None)
        want = r.busy_ratio(air, window, in_range.copy())
        monkeypatch.undo()
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()
    n_pos = 0
    for n_bg, spacing in ((0, 10.0), (10, 30.0), (60, 10.0), (200, 5.0), (400, 2.0)):
        states = []
        for k in range(2):
            if k:
                monkeypatch.setattr(medium, "radio_kernels", lambda: None)
            r = Radio(loaded(1.0), 4, np.random.default_rng(0))
            world = highway_world(n_bg, spacing)
            if n_bg == 60:
                world = dataclasses.replace(world, agent_rows=np.array([0, -1, 2, 3]))  # an agent absent
            r.set_scene(world)
            monkeypatch.undo()
            states.append((r.cbr_bg, r.stretch, r._u_bg, r._flow_airtime()))
        for g, w in zip(*states, strict=True):
            assert g.tobytes() == w.tobytes()
        n_pos += int((states[1][0] > 0).sum())
    assert n_pos >= 12
    from refpts_env.comm import _radio_kernels as rk

    for cfg in (loaded(1.0), loaded(1.0, capacity_bps=27e6, phy_preamble_s=4e-5, overhead_bytes=61)):
        payload, rate = rng.uniform(1.0, 1500.0, 300), rng.uniform(0.0, 20.0, 300)
        air, load = np.empty(300), np.empty(300)
        rk.flow_airtime(payload, rate, float(cfg.overhead_bytes), cfg.capacity_bps, cfg.phy_preamble_s, air, load)
        want = cfg.airtime(payload)
        assert air.tobytes() == want.tobytes() and load.tobytes() == (rate * want).tobytes()


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_compiled_equipped_mask_gives_the_numpy_mask() -> None:
    """The compiled station draw equals the numpy hash bit for bit: ids at the 64-bit edges, negative ones, keys
    up to 2**63 - 1, penetrations 0, 1 and between, an empty and a 2-D set of ids."""
    from refpts_env.comm.background import equipped_mask_numpy

    rng = np.random.default_rng(67)
    edge = np.array([0, 1, -1, 2**63 - 1, -(2**63), 2**31, -(2**31) - 7], np.int64)
    for _ in range(40):
        ids = np.concatenate([edge, rng.integers(-(2**62), 2**62, int(rng.integers(0, 300)))])
        key = int(rng.choice([0, 2**63 - 1, int(rng.integers(0, 2**63))]))
        pen = float(rng.choice([0.0, 1.0, 0.5, rng.random()]))
        want = equipped_mask_numpy(ids, key, pen)
        got = equipped_mask(ids, key, pen)
        assert got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()
    assert equipped_mask(np.zeros(0, np.int64), 5, 0.5).shape == (0,)
    grid = rng.integers(0, 10**9, (7, 9))
    assert equipped_mask(grid, 9, 0.4).tobytes() == equipped_mask_numpy(grid, 9, 0.4).tobytes()
    assert 0.3 < equipped_mask(np.arange(20000), 3, 0.4).mean() < 0.5


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
def test_all_los_paths_share_read_only_conditions_while_the_shape_holds() -> None:
    """The compiled paths to the flows reuse their (all LOS) conditions and sigmas between frames with as many
    stations (read-only, the values numpy's path gives) and build new ones when the count changes."""
    r = Radio(loaded(1.0), 4, np.random.default_rng(0))
    r.set_scene(highway_world(30, 10.0))
    first = r._paths
    r.set_scene(highway_world(30, 10.0, t=0.2))
    again = r._paths
    assert again[2] is first[2] and again[4] is first[4]
    assert not again[2].flags.writeable and not again[4].flags.writeable
    assert again[2].tobytes() == np.full((4, 30), LOS).tobytes()
    assert again[4].tobytes() == np.full((4, 30), r.prop.sigma(np.array(LOS))).tobytes()
    r.set_scene(highway_world(31, 10.0))
    assert r._paths[2].shape == (4, 31) and r._paths[4].shape == (4, 31)


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # NaN headings in the reference
def test_station_rates_rotate_only_the_headings_that_changed() -> None:
    """The yaw rate of vehicles whose heading did not change is the reference's ``|angle(exp(0j))| / dt``
    (+0.0), and the others' are computed as before: the same bits for unchanged, turning, wrapping, signed-zero
    and NaN headings, also with an infinite time step."""
    rng = np.random.default_rng(61)
    for trial in range(30):
        n = int(rng.integers(1, 120))
        ids = rng.permutation(1000)[:n]
        yaw0 = rng.uniform(-math.pi, math.pi, n)
        yaw1 = np.where(rng.random(n) < 0.8, yaw0, yaw0 + rng.normal(0.0, 0.5, n))
        edge = rng.random(n) < 0.1
        yaw1[edge] = rng.choice([np.pi, -np.pi, 3.2, -0.0, 0.0, np.nan], int(edge.sum()))
        yaw0[edge & (rng.random(n) < 0.5)] = 0.0
        sp0, sp1 = rng.uniform(0.0, 40.0, n), rng.uniform(0.0, 40.0, n)
        dt = 0.1 if trial % 10 else np.inf
        bs = BackgroundStations(BackgroundConfig(model="cam"), 1.0, key=7)
        bs._prev = (1.0, ids, sp0, yaw0)
        acc, yrate = bs._rates(1.0 + dt, ids.copy(), sp1, yaw1)
        dt = (1.0 + dt) - 1.0  # the step _rates sees
        want_acc = np.abs(sp1 - sp0) / dt
        want_yrate = np.abs(np.angle(np.exp(1j * (yaw1 - yaw0)))) / dt
        assert acc.tobytes() == want_acc.tobytes() and yrate.tobytes() == want_yrate.tobytes()


@pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize(("penetration", "churn"), [(1.0, False), (0.6, False), (1.0, True)])
@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")  # NaN dynamics in the numpy reference
@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning")
def test_compiled_station_flows_give_the_numpy_flows(
    penetration: float, churn: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Background stations' flows with the compiled gathers, rates and CAM sizes equal the numpy path's frame
    after frame: vehicles keeping their heading or turning, standing, NaN velocities, vehicles entering and
    leaving, a repeated time and a long gap; with ``churn`` other stations than last frame's most frames
    (entering, leaving, coming back, reordered; NaN and signed-zero headings: the compiled matching by id)."""
    from refpts_env.comm import background

    rng = np.random.default_rng(73 if churn else 71)
    stations = [BackgroundStations(BackgroundConfig(model="cam"), penetration, key=11) for _ in range(2)]
    n, ids, t = 40, np.arange(40) + 100, 0.0
    pos, yaw = rng.uniform(-300.0, 300.0, (n, 2)), rng.uniform(-math.pi, math.pi, n)
    vel = rng.normal(0.0, 15.0, (n, 2))
    for frame in range(30):
        t += 0.1 if frame % 11 else (0.0 if frame % 2 else 5.0)
        if frame % 9 == 4 or (churn and frame % 3 == 1):  # a vehicle leaves, another enters
            ids = np.concatenate([ids[1:], [ids.max() + 1]])
        if churn and frame % 4 == 2:  # reordered, one coming back (last seen two frames ago) or a new one
            ids = rng.permutation(ids)
            ids[0] = ids.min() - 1 if frame % 8 == 2 else ids.max() + 1
        turn = rng.random(n) < 0.2
        yaw = np.where(turn, yaw + rng.normal(0.0, 0.2, n), yaw)
        if churn and frame % 5 == 3:
            yaw[:3] = [np.nan, -0.0, 0.0]
        vel = vel + rng.normal(0.0, 0.5, (n, 2)) * (rng.random((n, 1)) < 0.5)
        vel[rng.random(n) < 0.05] = np.nan if frame % 5 == 0 else 0.0
        pos = pos + 0.1 * np.nan_to_num(vel)
        k = n + 2
        world = WorldState(
            time=t,
            ids=np.concatenate([ids, [1, 2]]),
            cls=np.zeros(k, np.int16),
            pos=np.column_stack([np.concatenate([pos, [[0.0, 0.0], [5.0, 0.0]]]), np.full(k, 0.8)]),
            yaw=np.concatenate([yaw, [0.0, 0.0]]),
            vel=np.concatenate([vel, [[20.0, 0.0], [20.0, 0.0]]]),
            size=np.tile([4.6, 1.9, 1.6], (k, 1)) * rng.uniform(0.8, 1.2, (k, 1)),
            is_agent=np.arange(k) >= n,
            agent_rows=np.array([n, n + 1]),
            agents=AgentStates(*[np.zeros(2)] * 12),
        )
        got = []
        for j, bs in enumerate(stations):
            if j:
                monkeypatch.setattr(background, "radio_kernels", lambda: None)
            f = bs.flows(world)
            monkeypatch.undo()
            got.append([f.xy, f.height, f.rate, f.payload, np.array(f.n_stations), *bs._prev[1:]])
        for a, b in zip(*got, strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _late_agent_run(hide_kernels: bool, monkeypatch: pytest.MonkeyPatch) -> tuple[list[list[tuple]], object]:
    """Agent 3 absent (position never seen) for three frames, then present; agents 0 and 3 send each frame."""
    from refpts_env.comm import background, medium, propagation
    from refpts_env.comm import channel as channel_mod

    if hide_kernels:
        for mod in (background, channel_mod, contention, medium, propagation):
            monkeypatch.setattr(mod, "radio_kernels", lambda: None)
    world = highway_world(300, spacing=6.0)
    ch = Channel(loaded(1.0, capacity_bps=6e6), 4, np.random.default_rng(0))
    pos = world.pos[:4, :2]
    frames = []
    for f in range(6):
        t = 0.2 * f
        ch.set_scene(world)
        ch.send(t, 0, [b"x" * 300] * 3, measured_at=t)
        ch.send(t, 3, [b"y" * 300] * 3, measured_at=t)
        got = ch.deliver(t + 0.15, pos, np.array([True, True, True, f >= 3]))
        frames.append([(d.src, d.dst, d.sent_at, d.arrived_at, d.packet) for d in got])
    monkeypatch.undo()
    return frames, ch.frame_report()


def test_agent_never_seen_yet_on_the_loaded_radio(monkeypatch: pytest.MonkeyPatch) -> None:
    """An agent absent from the start (no position yet) neither crashes the radio's contention (it used to: an
    IndexError from the NaN distances) nor receives or reaches anyone until it appears; then it does, and the
    compiled and numpy paths agree bit for bit."""
    frames, rep = _late_agent_run(False, monkeypatch)
    for f, got in enumerate(frames):
        pairs = {(s, d) for s, d, *_ in got}
        if f < 3:
            assert pairs <= {(0, 1), (0, 2)} and (0, 1) in pairs  # 3 is not reached and reaches nobody
        else:
            assert {(0, 3), (3, 0)} <= pairs  # once seen, it receives and is received
    assert rep.dropped_out_of_range[3].sum() >= 3 * 3 * 2  # its unseen frames' packets: placed in range of no one
    if radio_kernels() is not None:
        frames_np, rep_np = _late_agent_run(True, monkeypatch)
        assert frames_np == frames
        assert rep_np.packets_delivered.tobytes() == rep.packets_delivered.tobytes()


@pytest.mark.parametrize("compiled", [True, False])
def test_a_world_of_other_agents_is_refused_by_the_radio(compiled: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """A world whose agent rows are not the channel's agents raises a typed error naming both counts.

    The compiled scene kernels read the agent rows unchecked: a 4-agent world given to a 5-agent radio
    used to read and write out of bounds (a segmentation fault) instead of raising.
    """
    if not compiled:
        monkeypatch.setattr("refpts_env.comm.medium.radio_kernels", lambda: None)
    world = highway_world(30)  # 4 agents
    ch = Channel(loaded(1.0), 5, np.random.default_rng(0))
    with pytest.raises(ChannelError, match="the world has 4 agent rows, the radio 5 agents"):
        ch.set_scene(world)
    r = Radio(loaded(1.0), 3, np.random.default_rng(0))
    with pytest.raises(ChannelError, match="the world has 4 agent rows, the radio 3 agents"):
        r.set_scene(world)
    ok = Channel(loaded(1.0), 4, np.random.default_rng(0))
    ok.set_scene(world)  # the matching world is taken
    assert ok._radio is not None and ok._radio.cbr_bg.shape == (4,)


def test_same_positions_is_the_elementwise_test_or_equal_bytes() -> None:
    """The scene's paths are reused at the delivery's positions when they compare equal (numpy's ``==``, so
    -0.0 equals 0.0) or have the same bytes (NaN rows of never-seen agents: the same values either way), and
    never across shapes or other positions."""
    same = medium._same_positions
    a = np.array([[1.0, 2.0], [3.0, -4.0]])
    assert same(a, a.copy())
    assert same(np.array([[0.0, 1.0]]), np.array([[-0.0, 1.0]]))  # equal, other bytes
    nan = np.array([[np.nan, np.nan], [3.0, 4.0]])
    assert same(nan, nan.copy())  # equal bytes (numpy's == is False on NaN)
    assert not same(nan, np.array([[np.nan, np.nan], [3.0, 4.5]]))
    assert not same(a, a[:1]) and not same(a, a.reshape(1, 4))
    assert not same(a, a + np.array([[0.0, 0.0], [0.0, 1e-12]]))
    assert same(a[:0], a[:0])


@pytest.mark.parametrize("moved", [False, True])
def test_contention_links_reuse_the_scene_paths_bit_for_bit(moved: bool) -> None:
    """The delivery's contention coefficients are the same bits whether the scene's paths are reused (agents at
    the scene's positions) or recomputed (paths dropped), with the agents where the scene put them or moved."""
    states = []
    for reuse in (True, False):
        r = Radio(loaded(1.0), 4, np.random.default_rng(5))
        world = highway_world(40, 9.0)
        r.set_scene(world)
        pos = world.pos[:4, :2].copy() + (1.5 if moved else 0.0)
        if not reuse:
            r._paths = None
        r.prepare(pos, np.ones(4, bool))
        c = r._cont
        assert c is not None
        states.append([c.rxb, c.fixed, c.per_second, r.power, r._p_pro])
    for g, w in zip(*states, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape and g.tobytes() == w.tobytes()


@pytest.mark.parametrize("penetration", [0.0, 0.6, 1.0])
def test_equipped_rows_answer_any_and_all_as_the_mask(penetration: float) -> None:
    """The equipped rows' any/all flags are the mask's ``any()`` and ``all()`` (also with no background vehicle),
    kept while the vehicles and rows hold and rebuilt when they change; no equipped station gives no flow."""
    bs = BackgroundStations(BackgroundConfig(model="cam"), penetration, key=5)
    for n in (0, 1, 7, 60):
        ids, bg = np.arange(n, dtype=np.int64) * 3 + 1, np.arange(n) + 2
        eq, rows_of, any_eq, all_eq, rows = bs._equipped_rows(ids, bg)
        assert rows_of is bg and eq.tobytes() == equipped_mask_numpy(ids, 5, penetration).tobytes()
        assert any_eq is bool(eq.any()) and all_eq is bool(eq.all())
        assert rows.tobytes() == bg[eq].tobytes()
        assert bs._equipped_rows(ids.copy(), bg) is bs._eq_rows  # the same vehicles: kept
    bs = BackgroundStations(BackgroundConfig(model="cam"), penetration, key=5)
    f = bs.flows(highway_world(12))
    assert (f.rate.size == 0) is (penetration == 0.0)
