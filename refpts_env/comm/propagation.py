"""Radio propagation for V2V links: path loss, shadowing, buildings and blocking vehicles, packet errors.

Two published models, selected by :attr:`PropagationConfig.model`:

* ``"3gpp"``: 3GPP TR 37.885 (V15.3.0) Table 6.2.1-1, as implemented by ns-3's
  ``ThreeGppV2vHighwayPropagationLossModel`` / ``ThreeGppV2vUrbanPropagationLossModel``
  (``d`` in m, ``fc`` in GHz):

  - highway LOS ``32.4 + 20 log10 d + 20 log10 fc``; urban LOS ``38.77 + 16.7 log10 d + 18.2 log10 fc``;
  - NLOS (a building in between) ``36.85 + 30 log10 d + 18.9 log10 fc``;
  - NLOSv (a vehicle in between): LOS plus ``max(0, X)``, X log-normal with mean ``mu_a`` and std
    ``sigma_a`` in dB: ``mu_a = 9 + max(0, 15 log10 d - 41)``, ``sigma_a = 4.5`` when both antennas are
    below the blocker, ``mu_a = 5 + ...``, ``sigma_a = 4`` when only one is, none when both are above;
  - log-normal shadowing, std 3 dB (LOS, NLOSv) and 4 dB (NLOS), decorrelation distance 10 m (LOS) and
    13 m (NLOSv, NLOS) (TR 37.885 Table 6.2.3-1 via ns-3).

* ``"winner_b1"``: WINNER+ B1 (urban micro-cell LOS) with the parameters of Sepulcre et al.'s
  802.11p model (``get_PL_SH.m`` of the public repository msepulcre/IEEE802.11p-model): fc 5.89 GHz,
  antennas 1.5 m, environment height 0.5 m, breakpoint ``4 h'_t h'_r fc / c`` = 78.5 m, before it
  ``22.7 log10 d + 27 + 20 log10 fc``, after it ``40 log10 d + 7.56 - 17.3 log10 h'_t - 17.3 log10 h'_r
  + 2.7 log10 fc``, never below free space ``20 log10 d + 46.4 + 20 log10(fc / 5)``, 3 dB shadowing.
  No NLOS variant: buildings and vehicles are ignored.

Packet errors follow Sepulcre et al. (IEEE T-VT 71(1), 2022, "Analytical Models of the Performance of
IEEE 802.11p Vehicle to Vehicle Communications"): a packet received below the sensing threshold
(-85 dBm) is lost ("SEN"); one above it is lost with the frame error rate of its Eb/N0 = SNR +
10 log10(B / R) ("PRO"), from the look-up table of Goubet et al. (IEEE T-VT 64(9), 2015, Fig. 14, L = 1)
that the repository interpolates linearly. Noise -95 dBm (10 MHz, noise figure 9 dB), 23 dBm transmit
power, no antenna gain: the repository's values.

Shadowing of a link is one Gauss-Markov process per unordered pair of stations: when the pair's
relative position moves by ``delta`` metres, ``S' = rho S + sqrt(1 - rho^2) N(0, 1)`` with ``rho =
exp(-delta / d_corr)`` (ns-3's rule); a change of condition (LOS / NLOSv / NLOS) redraws it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.special import ndtr

from refpts_env.config import check_choice, check_range
from refpts_env.kernels import f64, radio_kernels

#: Link conditions.
LOS, NLOSV, NLOS = 0, 1, 2
#: The FER look-up table (Eb/N0 in dB -> frame error rate) of Goubet et al., as in Sepulcre's ``get_FER.m``.
FER_EBNO_DB = np.array([0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0])
FER_TABLE = np.array([1.0, 1.0, 0.4, 1.5e-2, 4e-3, 3e-3, 2e-3, 1e-3])
_MIN_D = 3.0  # metres: the models are not defined closer (Sepulcre clamps at 3 m)


@dataclass(frozen=True)
class PropagationConfig:
    """Path loss, shadowing and packet-error model of every V2V link (see the module docstring).

    Attributes:
        model: ``"none"`` (the channel's hard ``comm_range_m`` and ``loss`` model only), ``"3gpp"``
            (TR 37.885) or ``"winner_b1"`` (WINNER+ B1 as in Sepulcre et al.).
        environment: 3GPP LOS formula, ``"highway"`` or ``"urban"``.
        carrier_ghz: carrier frequency, GHz (ITS-G5 control channel 5.9).
        tx_power_dbm: transmit power, dBm (23: TR 37.885's V2V value and Sepulcre's default).
        antenna_gain_dbi: antenna gain at each end, dBi.
        sensing_dbm: carrier-sense / reception threshold, dBm (-85).
        noise_dbm: noise power in the channel, dBm (-95: 10 MHz with a 9 dB noise figure).
        bandwidth_hz: channel bandwidth, Hz.
        phy_rate_bps: data rate for Eb/N0; None = the channel's ``capacity_bps`` (6 Mb/s if that is infinite).
        shadowing: draw log-normal shadowing per link.
        sigma_los_db: shadowing std, LOS and NLOSv, dB.
        sigma_nlos_db: shadowing std, NLOS, dB.
        decorrelation_los_m: shadowing decorrelation distance, LOS, m.
        decorrelation_nlos_m: shadowing decorrelation distance, NLOSv and NLOS, m.
        buildings: a building (``WorldState.occluders``) between the stations makes the link NLOS.
        vehicle_blockage: a vehicle box between the stations makes the link NLOSv.
        min_antenna_height_m: antennas sit on the roof (the vehicle's height), at least this high, m.
    """

    model: Literal["none", "3gpp", "winner_b1"] = "none"
    environment: Literal["highway", "urban"] = "highway"
    carrier_ghz: float = 5.9
    tx_power_dbm: float = 23.0
    antenna_gain_dbi: float = 0.0
    sensing_dbm: float = -85.0
    noise_dbm: float = -95.0
    bandwidth_hz: float = 10e6
    phy_rate_bps: float | None = None
    shadowing: bool = True
    sigma_los_db: float = 3.0
    sigma_nlos_db: float = 4.0
    decorrelation_los_m: float = 10.0
    decorrelation_nlos_m: float = 13.0
    buildings: bool = True
    vehicle_blockage: bool = True
    min_antenna_height_m: float = 1.0

    def __post_init__(self) -> None:
        p = "comm.channel.propagation."
        check_choice(p + "model", self.model, ("none", "3gpp", "winner_b1"))
        check_choice(p + "environment", self.environment, ("highway", "urban"))
        check_range(p + "carrier_ghz", self.carrier_ghz, 0.5, 100.0)
        check_range(p + "tx_power_dbm", self.tx_power_dbm, -30.0, 50.0)
        check_range(p + "antenna_gain_dbi", self.antenna_gain_dbi, -20.0, 30.0)
        check_range(p + "sensing_dbm", self.sensing_dbm, -150.0, 0.0)
        check_range(p + "noise_dbm", self.noise_dbm, -200.0, 0.0)
        check_range(p + "bandwidth_hz", self.bandwidth_hz, 0.0, 1e10, lo_open=True)
        if self.phy_rate_bps is not None:
            check_range(p + "phy_rate_bps", self.phy_rate_bps, 0.0, 1e10, lo_open=True)
        for name in ("sigma_los_db", "sigma_nlos_db"):
            check_range(p + name, getattr(self, name), 0.0, 30.0)
        for name in ("decorrelation_los_m", "decorrelation_nlos_m"):
            check_range(p + name, getattr(self, name), 0.0, 1e4, lo_open=True)
        check_range(p + "min_antenna_height_m", self.min_antenna_height_m, 0.0, 20.0)

    @property
    def enabled(self) -> bool:
        """Whether links are modelled (``model != "none"``)."""
        return self.model != "none"

    def rate(self, capacity_bps: float) -> float:
        """The data rate used for Eb/N0, bit/s."""
        if self.phy_rate_bps is not None:
            return self.phy_rate_bps
        return capacity_bps if math.isfinite(capacity_bps) else 6e6

    def sigma(self, cond: np.ndarray) -> np.ndarray:
        """Shadowing std (dB) per condition; 0 without shadowing."""
        if not self.shadowing:
            return np.zeros(np.shape(cond))
        return np.where(np.asarray(cond) == NLOS, self.sigma_nlos_db, self.sigma_los_db)

    def decorrelation(self, cond: np.ndarray) -> np.ndarray:
        """Decorrelation distance (m) per condition."""
        return np.where(np.asarray(cond) == LOS, self.decorrelation_los_m, self.decorrelation_nlos_m)


# ------------------------------------------------------------------------------------------ path loss


def path_loss_db(cfg: PropagationConfig, d: np.ndarray, cond: np.ndarray | int = LOS) -> np.ndarray:
    """Mean path loss (dB) at distance(s) ``d`` (m) for the condition(s) ``cond`` (NLOSv: the LOS value)."""
    d = np.maximum(np.asarray(d, dtype=np.float64), _MIN_D)
    lg = np.log10(d)
    fc = cfg.carrier_ghz
    if cfg.model == "winner_b1":
        return _winner_b1(lg, fc)
    los = _los_db(cfg, lg)
    nlos = 36.85 + 30.0 * lg + 18.9 * math.log10(fc)
    return np.where(np.asarray(cond) == NLOS, nlos, los)


def los_path_loss_db(cfg: PropagationConfig, d: np.ndarray) -> np.ndarray:
    """``path_loss_db(cfg, d, LOS)`` (the same values) without the NLOS branch, for paths known to be LOS."""
    lg = np.log10(np.maximum(np.asarray(d, dtype=np.float64), _MIN_D))
    if cfg.model == "winner_b1":
        return _winner_b1(lg, cfg.carrier_ghz)
    return _los_db(cfg, lg)


def distance_log10(d: np.ndarray) -> np.ndarray:
    """``log10(max(d, 3 m))``: the logarithm the path-loss and blockage formulas take of a distance (m)."""
    return np.log10(np.maximum(np.asarray(d, dtype=np.float64), _MIN_D))


def _los_db(cfg: PropagationConfig, lg: np.ndarray) -> np.ndarray:
    fc = cfg.carrier_ghz
    if cfg.environment == "highway":
        return 32.4 + 20.0 * lg + 20.0 * math.log10(fc)
    return 38.77 + 16.7 * lg + 18.2 * math.log10(fc)


def _winner_b1(lg: np.ndarray, fc: float) -> np.ndarray:
    h = 1.5 - 0.5  # effective antenna heights (antenna 1.5 m, environment 0.5 m)
    d_bp = 4.0 * h * h * fc * 1e9 / 3e8
    near = 22.7 * lg + 27.0 + 20.0 * math.log10(fc)
    far = 40.0 * lg + 7.56 - 2 * 17.3 * math.log10(h) + 2.7 * math.log10(fc)
    pl = np.where(lg < math.log10(d_bp), near, far)
    free = 20.0 * lg + 46.4 + 20.0 * math.log10(fc / 5.0)
    return np.maximum(pl, free)


def blockage_params(d: np.ndarray, h_tx: np.ndarray, h_rx: np.ndarray, h_blk: np.ndarray) -> tuple[np.ndarray, ...]:
    """NLOSv extra loss parameters (TR 37.885 6.2.1, ns-3 ``GetAdditionalNlosvLoss``).

    Returns:
        ``(mu_a, sigma_a, active)``: mean and std (dB) of the log-normal extra loss, and whether
        there is any (both antennas above the blocker: none).
    """
    d = np.maximum(np.asarray(d, dtype=np.float64), _MIN_D)
    lo, hi = np.minimum(h_tx, h_rx), np.maximum(h_tx, h_rx)
    extra = np.maximum(0.0, 15.0 * np.log10(d) - 41.0)
    below = hi < h_blk  # both antennas below the blocker
    mu = np.where(below, 9.0, 5.0) + extra
    sigma = np.where(below, 4.5, 4.0)
    return mu, sigma, ~(lo > h_blk)


def lognormal_db(mu: np.ndarray, sigma: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``max(0, X)`` for X log-normal with mean ``mu`` and std ``sigma`` (dB), from standard normals ``z``."""
    m = np.maximum(mu, 1e-9)
    s2 = np.log(sigma * sigma / (m * m) + 1.0)
    return np.maximum(0.0, np.exp(np.log(m) - 0.5 * s2 + np.sqrt(s2) * z))


# ------------------------------------------------------------------------------------------ errors


def fer(ebno_db: np.ndarray | float) -> np.ndarray:
    """Frame error rate at Eb/N0 (dB): Goubet et al.'s table, linear interpolation, 1 below 0 dB."""
    return np.interp(np.asarray(ebno_db, dtype=np.float64), FER_EBNO_DB, FER_TABLE, left=1.0, right=1e-3)


def ebno_offset_db(cfg: PropagationConfig, capacity_bps: float) -> float:
    """``10 log10(B / R)``: Eb/N0 = SNR + this."""
    return 10.0 * math.log10(cfg.bandwidth_hz / cfg.rate(capacity_bps))


def mean_rx_dbm(cfg: PropagationConfig, d: np.ndarray, cond: np.ndarray | int = LOS) -> np.ndarray:
    """Mean received power (dBm) without shadowing or blockage."""
    return cfg.tx_power_dbm + 2.0 * cfg.antenna_gain_dbi - path_loss_db(cfg, d, cond)


def sensing_probability(cfg: PropagationConfig, mean_dbm: np.ndarray, sigma_db: np.ndarray) -> np.ndarray:
    """P(received power >= sensing threshold) under log-normal shadowing (Sepulcre's PSR, Eq. 13)."""
    mean_dbm = np.asarray(mean_dbm, dtype=np.float64)
    sigma_db = np.asarray(sigma_db, dtype=np.float64)
    if sigma_db.ndim == 0 and mean_dbm.ndim:  # one std for all: the same quotients, without the broadcast
        s = float(sigma_db)
        if s > 0:
            return ndtr((mean_dbm - cfg.sensing_dbm) / s)
        return (mean_dbm >= cfg.sensing_dbm).astype(np.float64)
    if sigma_db.shape != mean_dbm.shape:
        sigma_db = np.broadcast_to(sigma_db, mean_dbm.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (mean_dbm - cfg.sensing_dbm) / sigma_db
    return np.where(sigma_db > 0, ndtr(z), (mean_dbm >= cfg.sensing_dbm).astype(np.float64))


def pdr_closed_form(
    cfg: PropagationConfig, d: np.ndarray | float, capacity_bps: float, cond: int = LOS, step_db: float = 0.01
) -> np.ndarray:
    """Packet delivery ratio without interference: ``int_{P >= Psen} N(P; mu(d), sigma) (1 - FER(P)) dP``.

    Args:
        cfg: the propagation model (``cond`` LOS or NLOS; NLOSv's random extra loss is not integrated).
        d: distance(s), m.
        capacity_bps: the channel's data rate (for Eb/N0 unless ``phy_rate_bps`` is set).
        cond: link condition.
        step_db: integration step, dB.
    """
    mu = np.atleast_1d(mean_rx_dbm(cfg, np.asarray(d, dtype=np.float64), cond))
    sig = float(cfg.sigma(np.array(cond)))
    off = ebno_offset_db(cfg, capacity_bps) - cfg.noise_dbm
    if sig == 0.0:
        out = np.where(mu >= cfg.sensing_dbm, 1.0 - fer(mu + off), 0.0)
    else:
        x = np.arange(-8.0 * sig, 8.0 * sig + step_db / 2, step_db)
        w = np.exp(-0.5 * (x / sig) ** 2)
        w /= w.sum()
        p = mu[:, None] + x[None, :]
        ok = (p >= cfg.sensing_dbm) * (1.0 - fer(p + off))
        out = ok @ w
    return out.reshape(np.shape(d))


# ------------------------------------------------------------------------------------------ geometry


def segments_cross(a0: np.ndarray, a1: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """(L,) whether each segment ``a0[l] -> a1[l]`` properly crosses any of the (E, 4) segments ``seg``.

    Compiled when numba is installed (:mod:`~refpts_env.comm._radio_kernels`: the same booleans, each
    link stopping at its first crossing), else :func:`segments_cross_numpy`.
    """
    n = a0.shape[0]
    if n == 0 or seg.shape[0] == 0:
        return np.zeros(n, bool)
    kernels = radio_kernels()
    if kernels is None:
        return segments_cross_numpy(a0, a1, seg)
    out = np.empty(n, bool)
    kernels.cross_any(f64(a0), f64(a1), f64(seg), out)
    return out


def segments_cross_numpy(a0: np.ndarray, a1: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """:func:`segments_cross` in numpy (no numba; the kernel's reference)."""
    n = a0.shape[0]
    if n == 0 or seg.shape[0] == 0:
        return np.zeros(n, bool)
    p, r = a0[:, None, :], (a1 - a0)[:, None, :]
    q, s = seg[None, :, 0:2], (seg[:, 2:4] - seg[:, 0:2])[None, :, :]
    rxs = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / rxs
        u = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / rxs
    hit = (np.abs(rxs) > 1e-12) & (t > 0.0) & (t < 1.0) & (u >= 0.0) & (u <= 1.0)
    return hit.any(axis=1)


def segments_hit_boxes(
    a0: np.ndarray, a1: np.ndarray, centre: np.ndarray, yaw: np.ndarray, half: np.ndarray, exclude: np.ndarray
) -> np.ndarray:
    """(L, B) whether segment ``l`` passes through box ``b`` (slab test), except the boxes ``exclude`` names.

    Compiled when numba is installed (:mod:`~refpts_env.comm._radio_kernels`: the same booleans), else
    :func:`segments_hit_boxes_numpy`.

    Args:
        a0, a1: (L, 2) segment ends.
        centre, yaw, half: (B, 2) box centres, (B,) headings, (B, 2) half length / width.
        exclude: (L, X) int, per segment the boxes not to test (a link's own end vehicles); -1: none.
    """
    kernels = radio_kernels()
    if kernels is None:
        return segments_hit_boxes_numpy(a0, a1, centre, yaw, half, exclude)
    out = np.empty((a0.shape[0], centre.shape[0]), bool)
    yaw = np.asarray(yaw, dtype=np.float64)
    ex = np.ascontiguousarray(exclude, dtype=np.int64)
    kernels.hit_boxes(f64(a0), f64(a1), f64(centre), np.cos(yaw), np.sin(yaw), f64(half), ex, out)
    return out


def segments_blocking(
    a0: np.ndarray,
    a1: np.ndarray,
    centre: np.ndarray,
    yaw: np.ndarray,
    half: np.ndarray,
    exclude: np.ndarray,
    height: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per segment: whether it passes through any box, and the tallest box it passes through.

    Compiled when numba is installed (:mod:`~refpts_env.comm._radio_kernels`: the same booleans and heights),
    else :func:`segments_blocking_numpy`.

    Args:
        a0, a1, centre, yaw, half, exclude: as :func:`segments_hit_boxes` (at least one box).
        height: (B,) box heights, m.

    Returns:
        ``(hit, h_blk)``: (L,) bool, ``segments_hit_boxes(...).any(axis=1)``, and (L,) the largest ``height``
        of the boxes hit (0.0 where none is).
    """
    kernels = radio_kernels()
    if kernels is None or centre.shape[0] == 0:
        return segments_blocking_numpy(a0, a1, centre, yaw, half, exclude, height)
    n = a0.shape[0]
    hit, h_blk = np.empty(n, bool), np.empty(n)
    yaw = np.asarray(yaw, dtype=np.float64)
    ex = np.ascontiguousarray(exclude, dtype=np.int64)
    kernels.blocking(f64(a0), f64(a1), f64(centre), np.cos(yaw), np.sin(yaw), f64(half), ex, f64(height), hit, h_blk)
    return hit, h_blk


def segments_blocking_numpy(
    a0: np.ndarray,
    a1: np.ndarray,
    centre: np.ndarray,
    yaw: np.ndarray,
    half: np.ndarray,
    exclude: np.ndarray,
    height: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`segments_blocking` in numpy (no numba; the kernel's reference)."""
    hit = segments_hit_boxes_numpy(a0, a1, centre, yaw, half, exclude)
    return hit.any(axis=1), np.where(hit, np.asarray(height)[None, :], 0.0).max(axis=1)


def segments_hit_boxes_numpy(
    a0: np.ndarray, a1: np.ndarray, centre: np.ndarray, yaw: np.ndarray, half: np.ndarray, exclude: np.ndarray
) -> np.ndarray:
    """:func:`segments_hit_boxes` in numpy (no numba; the kernel's reference)."""
    n_l, n_b = a0.shape[0], centre.shape[0]
    skip = np.zeros((n_l, n_b), bool)
    for col in np.asarray(exclude).reshape(n_l, -1).T:
        has = col >= 0
        skip[has.nonzero()[0], col[has]] = True
    c, s = np.cos(yaw)[None, :], np.sin(yaw)[None, :]
    d0 = a0[:, None, :] - centre[None, :, :]
    d1 = a1[:, None, :] - centre[None, :, :]
    x0, y0 = c * d0[..., 0] + s * d0[..., 1], -s * d0[..., 0] + c * d0[..., 1]
    x1, y1 = c * d1[..., 0] + s * d1[..., 1], -s * d1[..., 0] + c * d1[..., 1]
    dx, dy = x1 - x0, y1 - y0
    hl, hw = half[None, :, 0], half[None, :, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx1, tx2 = (-hl - x0) / dx, (hl - x0) / dx
        ty1, ty2 = (-hw - y0) / dy, (hw - y0) / dy
    tmin = np.fmax(np.fmax(np.fmin(tx1, tx2), np.fmin(ty1, ty2)), 0.0)
    tmax = np.fmin(np.fmin(np.fmax(tx1, tx2), np.fmax(ty1, ty2)), 1.0)
    return (tmin <= tmax) & ~skip


__all__ = [
    "LOS",
    "NLOS",
    "NLOSV",
    "PropagationConfig",
    "blockage_params",
    "distance_log10",
    "ebno_offset_db",
    "fer",
    "lognormal_db",
    "los_path_loss_db",
    "mean_rx_dbm",
    "path_loss_db",
    "pdr_closed_form",
    "segments_blocking",
    "segments_cross",
    "segments_hit_boxes",
    "sensing_probability",
]
