"""Contention on an 802.11p channel: channel busy ratio and collision losses, after Sepulcre et al.

The analytical model of M. Sepulcre, M. Gonzalez-Martín, J. Gozalvez, R. Molina-Masegosa and
B. Coll-Perales, "Analytical Models of the Performance of IEEE 802.11p Vehicle to Vehicle
Communications", IEEE T-VT 71(1), 2022 (public code: msepulcre/IEEE802.11p-model, ``model80211p.m``),
evaluated with the *actual* positions, rates and packet durations of the interfering stations instead
of a uniform highway of equal stations:

* channel busy ratio seen by a station (Eq. 34-35): ``u = sum_k lambda_k T_k PSR_k`` over the stations
  ``k`` it can sense (PSR: probability that k's signal is above the sensing threshold, Eq. 13), then
  ``CBR = -0.2481 u^2 + 0.913 u + 0.003844`` (the paper's fit for overlapping transmissions; 0 when
  ``u = 0``, held at its maximum 0.844 beyond ``u = 1.84``);
* per interferer ``k`` of a link ``s -> r`` at distance ``d``: the probability that it starts in the same
  backoff slot although sensed (``p_sim_CT = slot lambda_k DET_ks / (1 - CBR R_PSR(d_ks))``, Eq. 22) or
  while hidden from the sender (``lambda_k T (1 - DET_ks) / (1 - CBR R_PSR(d_ks))``, Eq. 16/18), the
  probability that the receiver is already busy with it (RXB, Eq. 14/16/21) and the probability that it
  corrupts the packet (COL, Eq. 26/28/30-32): its SINR distribution against the desired signal, through
  the FER table, relative to the error without it;
* losses combine over interferers as ``1 - prod(1 - p_k)`` (Eq. 14, 26).

Generalisation (stated): where the paper has one packet duration ``Ttr`` for every station, a hidden
interferer that *starts during* the desired packet uses the desired packet's duration, one that is
*already on air* uses its own. With equal packets this is the paper's model.

The mean powers come from :mod:`refpts_env.comm.propagation` (the channel's path-loss model). The SINR
expectation ``E[FER(SINR)]`` over the two log-normal powers is tabulated once per model on a 1 dB grid
(desired power, interferer minus desired power) with Gauss-Hermite / truncated-normal quadrature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from refpts_env.comm.propagation import (
    LOS,
    PropagationConfig,
    ebno_offset_db,
    fer,
    mean_rx_dbm,
    sensing_probability,
)
from refpts_env.config import check_choice, check_range
from refpts_env.frozen import frozen_record
from refpts_env.kernels import f64, radio_kernels

_CBR_A, _CBR_B, _CBR_C = -0.2481, 0.913, 0.003844  # Sepulcre Eq. 35
_U_MAX = _CBR_B / (-2.0 * _CBR_A)  # where the fit peaks (u = 1.84, CBR = 0.844)
#: Eq. 35's coefficients and peak load, for the compiled busy ratio (:mod:`~refpts_env.comm._radio_kernels`).
CBR_CONSTS = np.array([_CBR_A, _CBR_B, _CBR_C, _U_MAX])
CBR_CONSTS.flags.writeable = False
_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(16)  # E[f(Z)], Z ~ N(0, 1): sum w f(x) / sqrt(2 pi)
_GH_W = _GH_W / _GH_W.sum()
_N_TRUNC = 40  # quadrature nodes over the truncated desired power


@dataclass(frozen=True)
class ContentionConfig:
    """Contention losses and channel busy ratio (see the module docstring).

    Attributes:
        model: ``"none"`` or ``"sepulcre"`` (needs a propagation model).
        slot_s: 802.11 aSlotTime, seconds (13 us for 10 MHz channels).
        max_interferer_m: interferers farther than this from the receiver are ignored (the paper: 1 km).
    """

    model: Literal["none", "sepulcre"] = "none"
    slot_s: float = 13e-6
    max_interferer_m: float = 1000.0

    def __post_init__(self) -> None:
        check_choice("comm.channel.contention.model", self.model, ("none", "sepulcre"))
        check_range("comm.channel.contention.slot_s", self.slot_s, 0.0, 1e-3, lo_open=True)
        check_range("comm.channel.contention.max_interferer_m", self.max_interferer_m, 0.0, 1e5, lo_open=True)


def cbr_from_load(u: np.ndarray | float) -> np.ndarray:
    """Channel busy ratio from the unsaturated load ``u = sum lambda T PSR`` (Sepulcre Eq. 35)."""
    u = np.minimum(np.asarray(u, dtype=np.float64), _U_MAX)
    return np.where(u > 0.0, _CBR_A * u * u + _CBR_B * u + _CBR_C, 0.0)


class ContentionModel:
    """Tabulated parts of the contention model for one propagation model and data rate.

    Args:
        prop: the propagation model (mean powers, sensing threshold, noise, FER).
        capacity_bps: the channel's data rate (Eb/N0 offset).
        cfg: contention settings.
    """

    def __init__(self, prop: PropagationConfig, capacity_bps: float, cfg: ContentionConfig) -> None:
        self.prop = prop
        self.cfg = cfg
        self._off = ebno_offset_db(prop, capacity_bps) - prop.noise_dbm  # Eb/N0 = P + off (no interference)
        self._noise_mw = 10.0 ** (prop.noise_dbm / 10.0)
        self._mu = np.arange(prop.sensing_dbm - 20.0, prop.sensing_dbm + 80.5, 1.0)
        self._delta = np.arange(-60.0, 40.5, 1.0)
        self._tables: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}
        self._r_psr = self._psr_autocorrelation()

    # ---------------------------------------------------------------- tables
    def _psr_autocorrelation(self) -> np.ndarray:
        """Normalised autocorrelation ``R_PSR(delta)`` (1 m steps) of the LOS sensing probability along a line."""
        x = np.arange(-1500.0, 1501.0)
        psr = sensing_probability(self.prop, mean_rx_dbm(self.prop, np.abs(x), LOS), self.prop.sigma(LOS))
        f = np.fft.rfft(psr, 2 * x.size)
        r = np.fft.irfft(f * np.conj(f))[: x.size]
        return np.clip(r / r[0], 0.0, 1.0)

    def r_psr(self, d: np.ndarray) -> np.ndarray:
        """``R_PSR`` at distance(s) ``d`` (m); NaN where ``d`` is NaN (an agent whose position was never seen)."""
        d = np.asarray(d, dtype=np.float64)
        last = self._r_psr.size - 1
        # Clamped before the cast: an infinite or huge distance reads the table's last entry, and NaN (which no
        # integer holds) reads a placeholder that is then overwritten with NaN.
        x = np.rint(np.minimum(d, float(last)))
        nan = np.isnan(x)
        if not nan.any():
            return self._r_psr[x.astype(np.int64)]
        out = self._r_psr[np.where(nan, 0.0, x).astype(np.int64)]
        out[nan] = np.nan
        return out

    def _desired_nodes(self, mu: float, sig: float) -> tuple[np.ndarray, np.ndarray]:
        """Nodes and weights of the desired power, normal truncated below the sensing threshold."""
        psen = self.prop.sensing_dbm
        if sig == 0.0:
            return np.array([mu]), np.array([1.0 if mu >= psen else 0.0])
        lo, hi = max(psen, mu - 6.0 * sig), mu + 6.0 * sig
        if hi <= lo:
            return np.array([psen]), np.array([0.0])
        x = lo + (np.arange(_N_TRUNC) + 0.5) * (hi - lo) / _N_TRUNC
        w = np.exp(-0.5 * ((x - mu) / sig) ** 2)
        return x, w / w.sum()

    def _table(self, sig_d: float, sig_i: float) -> tuple[np.ndarray, np.ndarray]:
        """``(dpro[mu], psinr[mu, delta])`` for desired/interferer shadowing stds ``sig_d``/``sig_i``."""
        key = (float(sig_d), float(sig_i))
        hit = self._tables.get(key)
        if hit is not None:
            return hit
        zi = _GH_X if sig_i > 0 else np.zeros(1)
        wi = _GH_W if sig_i > 0 else np.ones(1)
        dpro = np.ones(self._mu.size)
        psinr = np.ones((self._mu.size, self._delta.size))
        for a, mu in enumerate(self._mu):
            x, w = self._desired_nodes(float(mu), sig_d)
            if w.sum() == 0.0:
                continue  # never sensed: the packet is lost to SEN anyway
            dpro[a] = float(fer(x + self._off) @ w)
            pi = (mu + self._delta)[:, None] + sig_i * zi[None, :]  # (D, I) interferer power, dBm
            inr = 10.0 * np.log10(10.0 ** (pi / 10.0) + self._noise_mw)  # interference + noise, dBm
            ebno = x[None, None, :] - inr[:, :, None] + self._off + self.prop.noise_dbm
            psinr[a] = np.einsum("dij,i,j->d", fer(ebno), wi, w)
        self._tables[key] = (dpro, psinr)
        return dpro, psinr

    def error_without_interference(self, mu_d: np.ndarray, sig_d: float) -> np.ndarray:
        """``deltaPRO_pre``: FER averaged over the sensed desired power (Eq. 24)."""
        dpro, _ = self._table(sig_d, sig_d)
        return np.interp(mu_d, self._mu, dpro, left=1.0, right=dpro[-1])

    def sinr_error(self, mu_d: np.ndarray, mu_i: np.ndarray, sig_d: float, sig_i: float) -> np.ndarray:
        """``E[FER(SINR)]`` with one interferer (Eq. 30), bilinear in the tabulated grid."""
        _, tab = self._table(sig_d, sig_i)
        fa = np.clip(np.asarray(mu_d) - self._mu[0], 0.0, self._mu.size - 1.0)  # the grids step 1 dB
        fb = np.clip(np.asarray(mu_i) - np.asarray(mu_d) - self._delta[0], 0.0, self._delta.size - 1.0)
        a0 = np.minimum(fa.astype(np.int64), self._mu.size - 2)
        b0 = np.minimum(fb.astype(np.int64), self._delta.size - 2)
        ta, tb = fa - a0, fb - b0
        # The four corners by flat index into the C-ordered table (one 1-D take each: the same values).
        flat = tab.reshape(-1)
        nd = tab.shape[1]
        base = a0 * nd + b0
        v00, v01 = flat.take(base), flat.take(base + 1)
        v10, v11 = flat.take(base + nd), flat.take(base + (nd + 1))
        return (1 - ta) * ((1 - tb) * v00 + tb * v01) + ta * ((1 - tb) * v10 + tb * v11)

    # ---------------------------------------------------------------- links
    def link_losses(self, link: LinkGeometry, itf: Interferers) -> LinkContention:
        """Per-link RXB and COL coefficients against the interferers (see the module docstring).

        The (L, K) arithmetic is compiled when numba is installed (:mod:`~refpts_env.comm._radio_kernels`:
        the same floats), else :meth:`_coefficients_numpy`.

        Args:
            link: the desired links (L of them).
            itf: the interferers, with their powers at each link's receiver and sender.
        """
        dpro = self.error_without_interference(link.mu, link.sigma)
        # (L, K) arrays over links x interferers.
        det_r = sensing_probability(self.prop, itf.mu_r, itf.sig_r) if itf.det_r is None else itf.det_r
        det_s = sensing_probability(self.prop, itf.mu_s, itf.sig_s) if itf.det_s is None else itf.det_s
        rp = self.r_psr(itf.d_s)
        kernels = radio_kernels()
        if kernels is None:
            fixed, hidden, p_rxb = self._coefficients_numpy(link, itf, dpro, det_r, det_s, rp)
        else:
            _, tab = self._table(link.sigma, itf.sigma)
            shape = np.shape(itf.d_r)
            fixed, hidden, p_rxb = np.empty(shape), np.empty(shape), np.empty(shape)
            kernels.contention_coefficients(
                f64(link.d), f64(link.mu), f64(link.cbr), f64(dpro), f64(itf.d_r), f64(itf.mu_r),
                f64(det_r), f64(det_s), f64(rp), f64(itf.near), f64(itf.rate), f64(itf.airtime),
                float(self.cfg.slot_s), tab, float(self._mu[0]), float(self._delta[0]), fixed, hidden, p_rxb,
            )  # fmt: skip
        return LinkContention(rxb=1.0 - np.exp(np.log1p(-p_rxb).sum(axis=1)), fixed=fixed, per_second=hidden)

    def link_losses_by_agent(
        self,
        link: LinkGeometry,
        src: np.ndarray,
        dst: np.ndarray,
        rate: np.ndarray,
        airtime: np.ndarray,
        sigma: float,
        dd: np.ndarray,
        mu: np.ndarray,
        sg: np.ndarray,
        psr: np.ndarray,
        max_interferer_m: float,
    ) -> LinkContention:
        """:meth:`link_losses` of the links ``src[l] -> dst[l]`` against interferers given per agent (the same floats).

        Without numba this builds the per-link :class:`Interferers` (rows of the per-agent arrays) and calls
        :meth:`link_losses`; the compiled path reads the per-agent arrays directly.

        Args:
            link: the desired links (L of them).
            src, dst: (L,) each link's sender and receiver (agent indices; every agent a sender of some link).
            rate, airtime: (K,) the interferers' packet rates (1/s) and durations (s).
            sigma: shadowing std of the interferer-receiver paths for the SINR table, dB.
            dd, mu, sg, psr: (A, K) distance (m), mean power (dBm), shadowing std (dB) and sensing probability
                of each interferer at each agent.
            max_interferer_m: interferers farther than this from the receiver are ignored.
        """
        kernels = radio_kernels()
        if kernels is None:
            d_r = dd[dst]
            itf = Interferers(
                rate=rate,
                airtime=airtime,
                d_r=d_r,
                d_s=dd[src],
                mu_r=mu[dst],
                mu_s=mu[src],
                sig_r=sg[dst],
                sig_s=sg[src],
                sigma=sigma,
                near=(d_r <= max_interferer_m).astype(np.float64),
                det_r=psr[dst],  # sensing probabilities are elementwise: per agent, then per link
                det_s=psr[src],
            )
            return self.link_losses(link, itf)
        # The kernel interpolates error_without_interference's table itself (np.interp's arithmetic) and reads
        # r_psr's (per agent, then per link's sender).
        dpro_grid, _ = self._table(link.sigma, link.sigma)
        _, tab = self._table(link.sigma, sigma)
        src, dst, rate = np.ascontiguousarray(src, dtype=np.int64), np.ascontiguousarray(dst, dtype=np.int64), f64(rate)
        shape = (src.shape[0], rate.shape[0])
        fixed, hidden, neg_p_rxb = np.empty(shape), np.empty(shape), np.empty(shape)
        kernels.contention_by_agent(
            src, dst,
            f64(link.d), f64(link.mu), f64(link.cbr), self._mu, dpro_grid, f64(dd), f64(mu), f64(psr), self._r_psr,
            float(max_interferer_m), rate, f64(airtime), float(self.cfg.slot_s), tab, float(self._mu[0]),
            float(self._delta[0]), fixed, hidden, neg_p_rxb,
        )  # fmt: skip
        rxb = 1.0 - exp_log1p_sum(neg_p_rxb)
        return frozen_record(LinkContention, rxb=rxb, fixed=fixed, per_second=hidden)  # (LinkContention(...))

    def _coefficients_numpy(
        self,
        link: LinkGeometry,
        itf: Interferers,
        dpro: np.ndarray,
        det_r: np.ndarray,
        det_s: np.ndarray,
        rp: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(L, K) collision coefficients ``fixed`` and ``per_second`` and the clipped RXB probabilities, in numpy
        (no numba; the kernel's reference)."""
        denom = np.maximum(1.0 - link.cbr[:, None] * rp, 0.05)
        lam = itf.rate[None, :]
        closer = itf.d_r < link.d[:, None]
        p_sim_ct = self.cfg.slot_s * lam * det_s / denom
        p_rxb = np.where(closer, p_sim_ct * det_r, 0.0) + itf.airtime[None, :] * lam * det_r * (1.0 - det_s) / denom
        psinr = self.sinr_error(link.mu[:, None], itf.mu_r, link.sigma, itf.sigma)
        d1 = dpro[:, None]
        p_int = np.where(d1 < 1.0, (psinr - d1) / np.maximum(1.0 - d1, 1e-12), 0.0)
        p_int = np.clip(p_int, 0.0, 1.0) * itf.near
        hidden = p_int * lam * (1.0 - det_s) / denom
        fixed = np.where(closer, 0.0, p_int * p_sim_ct) + hidden * itf.airtime[None, :] * (1.0 - det_r)
        return fixed, hidden, np.clip(p_rxb * itf.near, 0.0, 0.999999)


@dataclass(frozen=True, eq=False)
class LinkGeometry:
    """Desired links for :meth:`ContentionModel.link_losses` (L of them).

    Attributes:
        d: (L,) sender-receiver distance, m.
        mu: (L,) mean received power of the desired signal, dBm.
        sigma: shadowing std of the desired links (one value), dB.
        cbr: (L,) channel busy ratio around each link's sender.
    """

    d: np.ndarray
    mu: np.ndarray
    sigma: float
    cbr: np.ndarray


@dataclass(frozen=True, eq=False)
class Interferers:
    """Interfering stations against L links (K of them).

    Attributes:
        rate: (K,) packets per second.
        airtime: (K,) seconds per packet.
        d_r, d_s: (L, K) distance to each link's receiver / sender, m.
        mu_r, mu_s: (L, K) mean power at each link's receiver / sender, dBm.
        sig_r, sig_s: (L, K) shadowing std of those paths, dB.
        sigma: shadowing std of the interferer-receiver paths used for the SINR table (one value), dB.
        near: (L, K) 1.0 where the interferer counts (within ``max_interferer_m`` of the receiver), else 0.0.
        det_r, det_s: (L, K) sensing probabilities of ``mu_r``/``sig_r`` and ``mu_s``/``sig_s``, if already
            known (computed from them when None).
    """

    rate: np.ndarray
    airtime: np.ndarray
    d_r: np.ndarray
    d_s: np.ndarray
    mu_r: np.ndarray
    mu_s: np.ndarray
    sig_r: np.ndarray
    sig_s: np.ndarray
    sigma: float
    near: np.ndarray
    det_r: np.ndarray | None = None
    det_s: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class LinkContention:
    """Contention losses of L links.

    Attributes:
        rxb: (L,) probability that the receiver is busy with an interferer (``deltaRXB_pre``).
        fixed: (L, K) per-interferer collision probability not depending on the desired packet's duration.
        per_second: (L, K) collision probability per second of desired airtime (hidden interferers).
    """

    rxb: np.ndarray
    fixed: np.ndarray
    per_second: np.ndarray

    def collision(self, airtime: np.ndarray, links: np.ndarray | None = None) -> np.ndarray:
        """(L, U) ``deltaCOL_pre`` of the links (all, or those indexed by ``links``) for desired packets of the
        (U,) durations ``airtime`` (seconds)."""
        fixed = self.fixed if links is None else self.fixed[links]
        per_s = self.per_second if links is None else self.per_second[links]
        return collision_probability(fixed, per_s, airtime)


def collision_probability(
    fixed: np.ndarray, per_second: np.ndarray, airtime: np.ndarray, per_row: bool = False
) -> np.ndarray:
    """(L, U) ``deltaCOL_pre`` from the (L, K) coefficients of some links (rows of :class:`LinkContention`).

    With ``per_row``, ``airtime`` is (L,), one duration per link: the (L,) result is each row's entry of
    the (L, U) one, bit for bit (the same operations per element; each row's sum over the K
    interferers in the same order).
    """
    if per_row:
        p = fixed + per_second * np.asarray(airtime)[:, None]
    else:
        p = fixed[:, :, None] + per_second[:, :, None] * np.asarray(airtime)[None, None, :]
    return 1.0 - np.exp(np.log1p(-np.clip(p, 0.0, 0.999999)).sum(axis=1))


def collision_probability_rows(
    fixed: np.ndarray, per_second: np.ndarray, rows: np.ndarray, airtime: np.ndarray
) -> np.ndarray:
    """``collision_probability(fixed[rows], per_second[rows], airtime, per_row=True)``: (M,) the collision
    probability of M packets, packet ``m`` on link ``rows[m]`` with duration ``airtime[m]`` (the same bits).

    The gather, the sum and the clip are compiled when numba is installed (:mod:`~refpts_env.comm._radio_kernels`;
    ``log1p`` and ``exp`` stay in numpy), else :func:`collision_probability_rows_numpy`.
    """
    kernels = radio_kernels()
    if kernels is None:
        return collision_probability_rows_numpy(fixed, per_second, rows, airtime)
    q = np.empty((np.shape(rows)[0], np.shape(fixed)[1]))
    kernels.neg_clipped_collision(
        f64(fixed), f64(per_second), np.ascontiguousarray(rows, dtype=np.int64), f64(airtime), q
    )
    return 1.0 - exp_log1p_sum(q)


def collision_probability_rows_numpy(
    fixed: np.ndarray, per_second: np.ndarray, rows: np.ndarray, airtime: np.ndarray
) -> np.ndarray:
    """:func:`collision_probability_rows` in numpy (no numba; the kernel's reference)."""
    return collision_probability(fixed[rows], per_second[rows], airtime, per_row=True)


def exp_log1p_sum(x: np.ndarray) -> np.ndarray:
    """``np.exp(np.log1p(x).sum(axis=1))`` of an (M, K) array, in place (overwrites ``x``; the same ufuncs and
    reduce, so the same bits): the product over a row's interferers of ``1 + x``."""
    s = np.add.reduce(np.log1p(x, out=x), axis=1)  # (ndarray.sum is this reduce)
    return np.exp(s, out=s)


def unsaturated_load(rate: np.ndarray, airtime: np.ndarray, psr: np.ndarray) -> np.ndarray:
    """``u`` of Eq. 34 at each of R receivers: ``sum_k rate_k airtime_k psr[r, k]``."""
    return psr @ (np.asarray(rate) * np.asarray(airtime))


__all__ = [
    "CBR_CONSTS",
    "ContentionConfig",
    "ContentionModel",
    "Interferers",
    "LinkContention",
    "LinkGeometry",
    "cbr_from_load",
    "collision_probability",
    "collision_probability_rows",
    "collision_probability_rows_numpy",
    "exp_log1p_sum",
    "unsaturated_load",
]
