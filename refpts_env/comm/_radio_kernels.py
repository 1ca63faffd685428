"""Compiled (numba) kernels of the radio: link geometry (segments against vehicle boxes and building
edges, the agents' offsets and PDR distance bins), the per-pair link budget of ``Radio.prepare``
(blockage, shadowing step, power, frame errors), the agent-to-flow paths' mean power, the busy ratio and
CSMA stretch, the per-(link, interferer) coefficients of the contention model and the packets' loss terms,
the background stations' CAM flows (their equipped draw, dynamics and matching by id between frames),
and the channel report's per-agent sums (:meth:`refpts_env.comm.report.ChannelReport.agent_summaries`).

Imported lazily by :mod:`refpts_env.comm.propagation` and :mod:`refpts_env.comm.contention` (importing
``refpts_env`` does not load numba); without numba the numpy functions there run instead. Each kernel
does, element by element, the operations the numpy version does on whole arrays (the same products,
sums, quotients, comparisons and table reads, in the same order; numba's default, no fastmath, rounds
each once and fuses no multiply-add), so both give the same booleans and the same floats, bit for bit
(``tests/test_propagation.py`` and ``tests/test_contention.py`` compare them, degenerate inputs
included). No kernel evaluates a transcendental function: those stay in numpy, whose loops may differ
from the C library's on some CPUs. Divisions by zero give ``inf`` or NaN as in numpy
(``error_model="numpy"``); ``np.fmin``/``np.fmax``, ``np.maximum`` and ``np.clip`` are written out with
their NaN rules.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _fmin(a: float, b: float) -> float:  # pragma: no cover - compiled
    if a != a:
        return b
    if b != b:
        return a
    return a if a < b else b


@njit(cache=True, inline="always")
def _fmax(a: float, b: float) -> float:  # pragma: no cover - compiled
    if a != a:
        return b
    if b != b:
        return a
    return a if a > b else b


@njit(cache=True, error_model="numpy")
def _slab(
    a0: np.ndarray,
    a1: np.ndarray,
    l: int,  # noqa: E741
    centre: np.ndarray,
    cos_yaw: np.ndarray,
    sin_yaw: np.ndarray,
    half: np.ndarray,
    b: int,
) -> bool:  # pragma: no cover - compiled
    """Segment ``a0[l] -> a1[l]`` passes through box ``b``: the slab test in the box's frame (shared by
    :func:`hit_boxes` and :func:`blocking`)."""
    return _slab_xy(a0[l, 0], a0[l, 1], a1[l, 0], a1[l, 1], centre, cos_yaw, sin_yaw, half, b)


@njit(cache=True, error_model="numpy")
def _slab_xy(
    ax: float,
    ay: float,
    bx: float,
    by: float,
    centre: np.ndarray,
    cos_yaw: np.ndarray,
    sin_yaw: np.ndarray,
    half: np.ndarray,
    b: int,
) -> bool:  # pragma: no cover - compiled
    """Segment ``(ax, ay) -> (bx, by)`` passes through box ``b`` (:func:`_slab` of given ends)."""
    return _slab_box(
        ax, ay, bx, by, centre[b, 0], centre[b, 1], cos_yaw[b], sin_yaw[b], half[b, 0], half[b, 1]
    )  # fmt: skip


@njit(cache=True, inline="always")
def _slab_box(
    ax: float,
    ay: float,
    bx: float,
    by: float,
    cx: float,
    cy: float,
    c: float,
    s: float,
    hl: float,
    hw: float,
) -> bool:  # pragma: no cover - compiled
    """:func:`_slab_xy` of a box given by its centre, the cos and sin of its heading and its half sizes."""
    d0x, d0y = ax - cx, ay - cy
    d1x, d1y = bx - cx, by - cy
    x0, y0 = c * d0x + s * d0y, -s * d0x + c * d0y
    x1, y1 = c * d1x + s * d1y, -s * d1x + c * d1y
    dx, dy = x1 - x0, y1 - y0
    tx1, tx2 = (-hl - x0) / dx, (hl - x0) / dx
    ty1, ty2 = (-hw - y0) / dy, (hw - y0) / dy
    tmin = _fmax(_fmax(_fmin(tx1, tx2), _fmin(ty1, ty2)), 0.0)
    tmax = _fmin(_fmin(_fmax(tx1, tx2), _fmax(ty1, ty2)), 1.0)
    return tmin <= tmax


@njit(cache=True, error_model="numpy")
def hit_boxes(
    a0: np.ndarray,
    a1: np.ndarray,
    centre: np.ndarray,
    cos_yaw: np.ndarray,
    sin_yaw: np.ndarray,
    half: np.ndarray,
    exclude: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """``out[l, b]``: segment ``a0[l] -> a1[l]`` passes through box ``b`` (slab test), unless ``b`` is in
    ``exclude[l]`` (box indices, -1: none); see :func:`refpts_env.comm.propagation.segments_hit_boxes`."""
    n_l, n_b = out.shape
    n_x = exclude.shape[1]
    for l in range(n_l):  # noqa: E741
        for b in range(n_b):
            skip = False
            for k in range(n_x):
                if exclude[l, k] == b:
                    skip = True
            if skip:
                out[l, b] = False
                continue
            out[l, b] = _slab(a0, a1, l, centre, cos_yaw, sin_yaw, half, b)


@njit(cache=True, error_model="numpy")
def cross_any(a0: np.ndarray, a1: np.ndarray, seg: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover
    """``out[l]``: segment ``a0[l] -> a1[l]`` properly crosses one of the (E, 4) segments ``seg``; see
    :func:`refpts_env.comm.propagation.segments_cross`."""
    n_l, n_e = a0.shape[0], seg.shape[0]
    for l in range(n_l):  # noqa: E741
        px, py = a0[l, 0], a0[l, 1]
        rx, ry = a1[l, 0] - a0[l, 0], a1[l, 1] - a0[l, 1]
        hit = False
        for e in range(n_e):
            sx, sy = seg[e, 2] - seg[e, 0], seg[e, 3] - seg[e, 1]
            rxs = rx * sy - ry * sx
            qx, qy = seg[e, 0] - px, seg[e, 1] - py
            t = (qx * sy - qy * sx) / rxs
            u = (qx * ry - qy * rx) / rxs
            if abs(rxs) > 1e-12 and t > 0.0 and t < 1.0 and u >= 0.0 and u <= 1.0:
                hit = True
                break
        out[l] = hit


@njit(cache=True, inline="always")
def _maximum(a: float, b: float) -> float:  # pragma: no cover - compiled
    """``np.maximum``: NaN if either is NaN."""
    if a != a:
        return a
    if b != b:
        return b
    return a if a >= b else b


@njit(cache=True, inline="always")
def _clip(x: float, lo: float, hi: float) -> float:  # pragma: no cover - compiled
    """``np.clip`` of a float: NaN stays NaN."""
    if x != x:
        return x
    t = x if x > lo else lo
    return t if t < hi else hi


@njit(cache=True, error_model="numpy")
def _grid_row(mu_d: float, mu0: float, n_mu: int) -> tuple[int, float]:  # pragma: no cover - compiled
    """The SINR table's row ``a0`` and weight ``ta`` of a desired power ``mu_d`` (1 dB grid from ``mu0``)."""
    fa = _clip(mu_d - mu0, 0.0, n_mu - 1.0)
    if fa != fa:
        raise ValueError("NaN desired power in the SINR table")
    a0 = min(np.int64(fa), n_mu - 2)
    return a0, fa - a0


@njit(cache=True, error_model="numpy")
def _cell(
    lam: float,
    ds: float,
    dr: float,
    closer: bool,
    near: float,
    denom: float,
    slot: float,
    air: float,
    mu_i: float,
    mu_d: float,
    delta0: float,
    d1: float,
    tab: np.ndarray,
    a0: int,
    ta: float,
) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """One (link, interferer) cell of :func:`contention_coefficients`: ``(fixed, hidden, p_rxb)``."""
    p_sim_ct = slot * lam * ds / denom
    return _cell_from(
        lam, air * lam, 1.0 - ds, dr, closer, near, denom, p_sim_ct, air, mu_i, mu_d, delta0, d1,
        _maximum(1.0 - d1, 1e-12), tab, a0, ta,
    )  # fmt: skip


@njit(cache=True, error_model="numpy")
def _cell_from(
    lam: float,
    air_lam: float,
    ds1: float,
    dr: float,
    closer: bool,
    near: float,
    denom: float,
    p_sim_ct: float,
    air: float,
    mu_i: float,
    mu_d: float,
    delta0: float,
    d1: float,
    guard: float,
    tab: np.ndarray,
    a0: int,
    ta: float,
) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """:func:`_cell` given its parts that do not depend on both ends of the link: ``air * lam``, ``1 - ds``,
    ``p_sim_ct = slot * lam * ds / denom`` and ``max(1 - d1, 1e-12)`` (the same operations, computed once where
    they repeat)."""
    n_d = tab.shape[1]
    rxb = (p_sim_ct * dr if closer else 0.0) + air_lam * dr * ds1 / denom
    fb = _clip(mu_i - mu_d - delta0, 0.0, n_d - 1.0)
    if fb != fb:
        raise ValueError("NaN interferer power in the SINR table")
    b0 = min(np.int64(fb), n_d - 2)
    tb = fb - b0
    psinr = (1 - ta) * ((1 - tb) * tab[a0, b0] + tb * tab[a0, b0 + 1]) + ta * (
        (1 - tb) * tab[a0 + 1, b0] + tb * tab[a0 + 1, b0 + 1]
    )
    p_int = (psinr - d1) / guard if d1 < 1.0 else 0.0
    p_int = _clip(p_int, 0.0, 1.0) * near
    hid = p_int * lam * ds1 / denom
    fixed = (0.0 if closer else p_int * p_sim_ct) + hid * air * (1.0 - dr)
    return fixed, hid, _clip(rxb * near, 0.0, 0.999999)


@njit(cache=True, error_model="numpy")
def contention_coefficients(
    link_d: np.ndarray,
    link_mu: np.ndarray,
    cbr: np.ndarray,
    dpro: np.ndarray,
    d_r: np.ndarray,
    mu_r: np.ndarray,
    det_r: np.ndarray,
    det_s: np.ndarray,
    rp: np.ndarray,
    near: np.ndarray,
    rate: np.ndarray,
    airtime: np.ndarray,
    slot: float,
    tab: np.ndarray,
    mu0: float,
    delta0: float,
    fixed: np.ndarray,
    hidden: np.ndarray,
    p_rxb: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The (L, K) ``fixed``, ``hidden`` (per second) and clipped ``p_rxb`` of
    :meth:`refpts_env.comm.contention.ContentionModel.link_losses`, with its ``sinr_error`` read from the
    (M, D) table ``tab`` (1 dB grids from ``mu0`` and ``delta0``).

    Raises:
        ValueError: a NaN grid coordinate (numpy's table read fails on it too).
    """
    n_l, n_k = d_r.shape
    n_mu = tab.shape[0]
    for l in range(n_l):  # noqa: E741
        mu_d, d1 = link_mu[l], dpro[l]
        a0, ta = _grid_row(mu_d, mu0, n_mu)
        for k in range(n_k):
            lam = rate[k]
            denom = _maximum(1.0 - cbr[l] * rp[l, k], 0.05)
            fixed[l, k], hidden[l, k], p_rxb[l, k] = _cell(
                lam, det_s[l, k], det_r[l, k], d_r[l, k] < link_d[l], near[l, k], denom, slot, airtime[k],
                mu_r[l, k], mu_d, delta0, d1, tab, a0, ta,
            )  # fmt: skip


@njit(cache=True, error_model="numpy")
def blocking(
    a0: np.ndarray,
    a1: np.ndarray,
    centre: np.ndarray,
    cos_yaw: np.ndarray,
    sin_yaw: np.ndarray,
    half: np.ndarray,
    exclude: np.ndarray,
    height: np.ndarray,
    hit_any: np.ndarray,
    h_blk: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per segment ``l``: whether it passes through any box (:func:`hit_boxes`'s test, ``exclude`` skipped) and
    the tallest such box's ``height`` (0.0 if none; NaN propagates as in ``np.max``); see
    :func:`refpts_env.comm.propagation.segments_blocking`. Needs at least one box."""
    n_l, n_b = a0.shape[0], centre.shape[0]
    n_x = exclude.shape[1]
    for l in range(n_l):  # noqa: E741
        any_hit = False
        m = 0.0
        for b in range(n_b):
            hit = True
            for k in range(n_x):
                if exclude[l, k] == b:
                    hit = False
            if hit:
                hit = _slab(a0, a1, l, centre, cos_yaw, sin_yaw, half, b)
            v = height[b] if hit else 0.0
            any_hit = any_hit or hit
            m = v if b == 0 else _maximum(m, v)
        hit_any[l] = any_hit
        h_blk[l] = m


@njit(cache=True, inline="always")
def _minimum(a: float, b: float) -> float:  # pragma: no cover - compiled
    """``np.minimum``: NaN if either is NaN."""
    if a != a:
        return a
    if b != b:
        return b
    return a if a <= b else b


@njit(cache=True, error_model="numpy")
def cam_flows(
    v: np.ndarray,
    a: np.ndarray,
    w: np.ndarray,
    consts: np.ndarray,
    rate: np.ndarray,
    cam: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per station: the EN 302 637-2 interval from speed ``v``, |acceleration| ``a`` and |yaw rate| ``w``, its
    CAM rate ``1 / T`` and mean CAM size; see :func:`refpts_env.comm.background.cam_flows`. ``consts``:
    position, speed and heading thresholds, T_GenCamMax, T_CheckCamGen, the LF and certificate intervals, HF
    bytes, LF minus HF bytes, security bytes, certificate bytes."""
    for k in range(v.shape[0]):
        rate[k], cam[k] = _cam_one(v[k], a[k], w[k], consts)


@njit(cache=True, inline="always")
def _cam_one(v: float, a: float, w: float, consts: np.ndarray) -> tuple[float, float]:  # pragma: no cover
    """One station's CAM rate and mean size (:func:`cam_flows`)."""
    pos_m, speed_mps, heading, max_s, check_s = consts[0], consts[1], consts[2], consts[3], consts[4]
    lf_s, cert_s, hf, lf_extra, sec, cert_b = consts[5], consts[6], consts[7], consts[8], consts[9], consts[10]
    t = _minimum(_minimum(pos_m / v, speed_mps / a), heading / w)
    t = np.ceil(_minimum(t, max_s) / check_s - 1e-9) * check_s
    t = _clip(t, check_s, max_s)
    lf = _minimum(1.0, t / lf_s)
    cert = _minimum(1.0, t / cert_s)
    return 1.0 / t, hf + lf_extra * lf + sec + cert_b * cert


@njit(cache=True, error_model="numpy")
def station_motion(
    vel: np.ndarray,
    yaw_w: np.ndarray,
    rows: np.ndarray,
    prev_yaw: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    yaw: np.ndarray,
    d: np.ndarray,
    turned: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """The stations' (world ``rows``) velocity components and heading, the heading change ``d`` since the
    previous frame and the indices of the changed ones (``d != 0``, in order; returns how many):
    :meth:`refpts_env.comm.background.BackgroundStations.flows`' gathers."""
    m = 0
    for k in range(rows.shape[0]):
        r = rows[k]
        vx[k], vy[k] = vel[r, 0], vel[r, 1]
        y = yaw_w[r]
        yaw[k] = y
        dk = y - prev_yaw[k]
        d[k] = dk
        if dk != 0.0:
            turned[m] = k
            m += 1
    return m


@njit(cache=True, error_model="numpy")
def station_cams(
    speed: np.ndarray,
    prev_speed: np.ndarray,
    dt: float,
    turned: np.ndarray,
    rot: np.ndarray,
    consts: np.ndarray,
    pos: np.ndarray,
    size: np.ndarray,
    rows: np.ndarray,
    acc: np.ndarray,
    yrate: np.ndarray,
    rate: np.ndarray,
    cam: np.ndarray,
    xy: np.ndarray,
    height: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Every station equipped, the same ones as last frame: ``|acceleration| = |speed - prev_speed| / dt``, then
    :func:`station_turned_cams`."""
    for k in range(speed.shape[0]):
        acc[k] = abs(speed[k] - prev_speed[k]) / dt
    station_turned_cams(speed, dt, turned, rot, consts, pos, size, rows, acc, yrate, rate, cam, xy, height)


@njit(cache=True, error_model="numpy")
def station_turned_cams(
    speed: np.ndarray,
    dt: float,
    turned: np.ndarray,
    rot: np.ndarray,
    consts: np.ndarray,
    pos: np.ndarray,
    size: np.ndarray,
    rows: np.ndarray,
    acc: np.ndarray,
    yrate: np.ndarray,
    rate: np.ndarray,
    cam: np.ndarray,
    xy: np.ndarray,
    height: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Every station equipped, its |acceleration| ``acc`` known: the yaw rate ``|rot| / dt`` of the ``turned``
    ones (``rot``: their ``angle(exp(1j d))``, from numpy) and +0.0 of the others, their CAM rate and size
    (:func:`cam_flows`) and their positions and heights (``pos[rows, :2]``, ``size[rows, 2]``)."""
    for k in range(speed.shape[0]):
        yrate[k] = 0.0
    for t in range(turned.shape[0]):
        yrate[turned[t]] = abs(rot[t]) / dt
    station_cams_of(speed, acc, yrate, consts, pos, size, rows, rate, cam, xy, height)


@njit(cache=True, error_model="numpy")
def station_match(
    ids: np.ndarray,
    prev_ids: np.ndarray,
    j: np.ndarray,
    speed: np.ndarray,
    prev_speed: np.ndarray,
    yaw: np.ndarray,
    prev_yaw: np.ndarray,
    dt: float,
    acc: np.ndarray,
    d: np.ndarray,
    turned: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """Stations matched to last frame's by id (``j[k]``: the candidate row of station ``k``, a match where
    ``prev_ids[j[k]] == ids[k]``): ``|acceleration| = |speed - prev_speed| / dt`` of the matched ones, 0 of new
    ones; the matched ones whose heading changed (``d != 0``), in order, into ``turned`` and their changes into
    ``d`` (returns how many): ``BackgroundStations._rates``' arithmetic for other stations than last frame's."""
    m = 0
    for k in range(ids.shape[0]):
        jk = j[k]
        if prev_ids[jk] == ids[k]:
            acc[k] = abs(speed[k] - prev_speed[jk]) / dt
            dk = yaw[k] - prev_yaw[jk]
            if dk != 0.0:
                d[m] = dk
                turned[m] = k
                m += 1
        else:
            acc[k] = 0.0
    return m


_MIX = (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB))


@njit(cache=True, error_model="numpy")
def equipped(ids: np.ndarray, key: np.uint64, penetration: float, out: np.ndarray) -> None:  # pragma: no cover
    """:func:`refpts_env.comm.background.equipped_mask_numpy` per id (the same 64-bit integer steps, wrapping)."""
    m1, m2, m3 = _MIX
    for k in range(ids.shape[0]):
        z = (np.uint64(ids[k]) * m1) ^ key
        z = (z ^ (z >> np.uint64(30))) * m2
        z = (z ^ (z >> np.uint64(27))) * m3
        z ^= z >> np.uint64(31)
        out[k] = np.float64(z >> np.uint64(11)) * (1.0 / 2.0**53) < penetration


@njit(cache=True, error_model="numpy")
def station_cams_of(
    speed: np.ndarray,
    acc: np.ndarray,
    yrate: np.ndarray,
    consts: np.ndarray,
    pos: np.ndarray,
    size: np.ndarray,
    rows: np.ndarray,
    rate: np.ndarray,
    cam: np.ndarray,
    xy: np.ndarray,
    height: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Every station equipped: its CAM rate and size from speed, |acceleration| and |yaw rate|
    (:func:`cam_flows`) and its position and height (``pos[rows, :2]``, ``size[rows, 2]``)."""
    for k in range(speed.shape[0]):
        rate[k], cam[k] = _cam_one(speed[k], acc[k], yrate[k], consts)
        r = rows[k]
        xy[k, 0], xy[k, 1] = pos[r, 0], pos[r, 1]
        height[k] = size[r, 2]


@njit(cache=True, inline="always")
def _r_psr_at(d: float, table: np.ndarray) -> float:  # pragma: no cover - compiled
    """``ContentionModel.r_psr`` of one distance: the table at ``rint(min(d, last))``, NaN at NaN."""
    if d != d:
        return np.nan
    last = table.shape[0] - 1
    return table[int(np.rint(d if d < last else float(last)))]


@njit(cache=True, error_model="numpy")
def contention_by_agent(
    src: np.ndarray,
    dst: np.ndarray,
    link_d: np.ndarray,
    link_mu: np.ndarray,
    cbr: np.ndarray,
    mu_grid: np.ndarray,
    dpro_grid: np.ndarray,
    dd: np.ndarray,
    mu_a: np.ndarray,
    psr: np.ndarray,
    r_table: np.ndarray,
    max_m: float,
    rate: np.ndarray,
    airtime: np.ndarray,
    slot: float,
    tab: np.ndarray,
    mu0: float,
    delta0: float,
    fixed: np.ndarray,
    hidden: np.ndarray,
    neg_p_rxb: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """:func:`contention_coefficients` (``-p_rxb``: the argument of ``log1p``) of the links ``src[l] -> dst[l]``
    with each interferer's values read from
    per-agent (A, K) arrays (distance ``dd``, mean power ``mu_a``, sensing probability ``psr``; ``R_PSR`` of
    the distance read from its table ``r_table`` as :meth:`~refpts_env.comm.contention.ContentionModel.r_psr`
    reads it) instead of per-link copies; ``near`` is ``dd <= max_m`` at the receiver; each link's
    error without interference is ``np.interp(link_mu, mu_grid, dpro_grid, 1, dpro_grid[-1])``. See
    :meth:`refpts_env.comm.contention.ContentionModel.link_losses_by_agent`.

    Raises:
        ValueError: a NaN grid coordinate (numpy's table read fails on it too).
    """
    n_l, n_k = fixed.shape
    n_mu = tab.shape[0]
    n_a = psr.shape[0]
    # The sender's terms (denominator, p_sim_ct, 1 - DET_ks) depend on the sender and its link's CBR only: one
    # row per sender, recomputed when a link of it has another CBR.
    den, psc, ds1 = np.empty((n_a, n_k)), np.empty((n_a, n_k)), np.empty((n_a, n_k))
    row_cbr, have = np.empty(n_a), np.zeros(n_a, np.bool_)
    air_lam = np.empty(n_k)
    for k in range(n_k):
        air_lam[k] = airtime[k] * rate[k]
    for l in range(n_l):  # noqa: E741
        s, r = src[l], dst[l]
        c = cbr[l]
        if not (have[s] and row_cbr[s] == c):  # (equal CBRs give equal terms: 1 - (+-0) is 1)
            for k in range(n_k):
                dn = _maximum(1.0 - c * _r_psr_at(dd[s, k], r_table), 0.05)
                den[s, k] = dn
                psc[s, k] = slot * rate[k] * psr[s, k] / dn
                ds1[s, k] = 1.0 - psr[s, k]
            have[s], row_cbr[s] = True, c
        mu_d = link_mu[l]
        d1 = _interp(mu_d, mu_grid, dpro_grid, 1.0, dpro_grid[dpro_grid.shape[0] - 1])
        guard = _maximum(1.0 - d1, 1e-12)
        a0, ta = _grid_row(mu_d, mu0, n_mu)
        for k in range(n_k):
            d_r = dd[r, k]
            fixed[l, k], hidden[l, k], p = _cell_from(
                rate[k], air_lam[k], ds1[s, k], psr[r, k], d_r < link_d[l], 1.0 if d_r <= max_m else 0.0,
                den[s, k], psc[s, k], airtime[k], mu_a[r, k], mu_d, delta0, d1, guard, tab, a0, ta,
            )  # fmt: skip
            neg_p_rxb[l, k] = -p


@njit(cache=True, error_model="numpy")
def neg_clipped_collision(
    fixed: np.ndarray, per_second: np.ndarray, rows: np.ndarray, airtime: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``out[m, k] = -clip(fixed[rows[m], k] + per_second[rows[m], k] * airtime[m], 0, 0.999999)``: the argument of
    ``log1p`` in :func:`refpts_env.comm.contention.collision_probability_rows`."""
    n_k = fixed.shape[1]
    for m in range(rows.shape[0]):
        r, a = rows[m], airtime[m]
        for k in range(n_k):
            out[m, k] = -_clip(fixed[r, k] + per_second[r, k] * a, 0.0, 0.999999)


@njit(cache=True, inline="always")
def _interp(x: float, xp: np.ndarray, fp: np.ndarray, left: float, right: float) -> float:  # pragma: no cover
    """``np.interp`` of one value (numpy's C loop: the same search and the same slope) for finite tables, ``xp``
    strictly increasing and of at least two points (numpy's retry of a NaN slope cannot occur then)."""
    if x != x:
        return x
    n = xp.shape[0]
    if x > xp[n - 1]:
        return right
    if x < xp[0]:
        return left
    lo, hi = 0, n  # the last j with xp[j] <= x (numpy's bisection finds the same one)
    while lo < hi:
        mid = lo + ((hi - lo) >> 1)
        if x >= xp[mid]:
            lo = mid + 1
        else:
            hi = mid
    j = lo - 1
    if j == n - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + fp[j]


_FAR_M = 1e9  # coordinates and sizes below this (m): the slab test's rounding stays far below a metre
_MIN_K2 = 0.81  # cos^2 + sin^2 of a heading at least this: the box's rotation does not shrink it below 0.9


@njit(cache=True, inline="always")
def _small(x: float) -> bool:  # pragma: no cover - compiled
    """``|x| < _FAR_M`` (False for NaN and infinities)."""
    return abs(x) < _FAR_M


@njit(cache=True, error_model="numpy")
def _box_reach(
    box_pos: np.ndarray, cos_yaw: np.ndarray, sin_yaw: np.ndarray, box_size: np.ndarray
) -> np.ndarray:  # pragma: no cover - compiled
    """Per box, a distance along x and along y from its centre beyond which no segment passes the slab test
    (:func:`_slab_box`): ``(|l/2| + |w/2|) / 0.9 + 1 m``. The test maps an offset ``d`` to ``k R d`` with ``k^2 =
    cos^2 + sin^2`` (1 for a heading's) and ``R`` a rotation, so a point it places in the box is within
    ``(|l/2| + |w/2|) / k`` of the centre along each axis; the metre dwarfs the test's rounding at coordinates
    below ``_FAR_M``. NaN (never skipped: the test decides) for a box with a centre, size or heading outside
    those bounds (not finite included)."""
    n_b = box_pos.shape[0]
    out = np.empty(n_b)
    for b in range(n_b):
        c, s = cos_yaw[b], sin_yaw[b]
        k2 = c * c + s * s
        hl, hw = 0.5 * box_size[b, 0], 0.5 * box_size[b, 1]
        ok = _small(box_pos[b, 0]) and _small(box_pos[b, 1]) and _small(hl) and _small(hw)
        ok = ok and k2 >= _MIN_K2 and k2 <= 4.0
        out[b] = (abs(hl) + abs(hw)) / 0.9 + 1.0 if ok else np.nan
    return out


@njit(cache=True, error_model="numpy")
def pair_blockage(
    pos: np.ndarray,
    ii: np.ndarray,
    jj: np.ndarray,
    rows: np.ndarray,
    cond0: np.ndarray,
    box_pos: np.ndarray,
    cos_yaw: np.ndarray,
    sin_yaw: np.ndarray,
    box_size: np.ndarray,
    lg: np.ndarray,
    moved: np.ndarray,
    consts: np.ndarray,
    cond: np.ndarray,
    x: np.ndarray,
    m: np.ndarray,
    q: np.ndarray,
    ext: np.ndarray,
) -> bool:  # pragma: no cover - compiled
    """Per agent pair ``ii[p] - jj[p]`` (positions ``pos``, vehicle rows ``rows``, -1: none): the vehicles
    blocking it (:func:`blocking`'s test on the boxes centred at ``box_pos[:, :2]``, half sizes
    ``0.5 * box_size[:, :2]``, heights ``box_size[:, 2]``; the pair's own vehicles skipped), its condition
    (``cond0``, NLOSv where LOS and blocked), the exponent ``-moved / d_corr`` of its shadowing correlation
    (0 moved where not finite), the NLOSv extra loss's ``m = max(mu_a, 1e-9)`` and ``q = sigma_a^2 / m^2 + 1``
    (TR 37.885 from ``lg = log10(max(d, 3))`` and the antenna heights) and whether it applies (``ext``); the
    operations of :meth:`refpts_env.comm.medium.Radio.prepare`'s numpy path. ``consts``: minimum antenna height, LOS and
    NLOS decorrelation distances. Returns whether any pair has the extra loss. Needs at least one box."""
    min_h, dec_los, dec_nlos = consts[0], consts[1], consts[2]
    n_b = box_pos.shape[0]
    height = box_size[:, 2]
    reach = _box_reach(box_pos, cos_yaw, sin_yaw, box_size)
    any_ext = False
    for p in range(ii.shape[0]):
        i, j = ii[p], jj[p]
        ri, rj = rows[i], rows[j]
        ax, ay, bx, by = pos[i, 0], pos[i, 1], pos[j, 0], pos[j, 1]
        # The segment's bounding box; NaN (no box skipped) where an end is beyond _FAR_M or not finite.
        ok = _small(ax) and _small(ay) and _small(bx) and _small(by)
        lo_x, hi_x = (_minimum(ax, bx), _maximum(ax, bx)) if ok else (np.nan, np.nan)
        lo_y, hi_y = (_minimum(ay, by), _maximum(ay, by)) if ok else (np.nan, np.nan)
        hit = False
        m_blk = 0.0
        for b in range(n_b):
            hl, hw = 0.5 * box_size[b, 0], 0.5 * box_size[b, 1]  # (numpy's 0.5 * size[:, :2])
            cx, cy = box_pos[b, 0], box_pos[b, 1]
            r = reach[b]
            # A box farther than its reach from the segment's bounding box cannot pass the slab test: skipped.
            away = cx + r < lo_x or cx - r > hi_x or cy + r < lo_y or cy - r > hi_y
            h = b != ri and b != rj and not away and _slab_box(ax, ay, bx, by, cx, cy, cos_yaw[b], sin_yaw[b], hl, hw)
            v = height[b] if h else 0.0
            hit = hit or h
            m_blk = v if b == 0 else _maximum(m_blk, v)
        h_i = _maximum(height[ri], min_h) if ri >= 0 else min_h
        h_j = _maximum(height[rj], min_h) if rj >= 0 else min_h
        lo, hi = _minimum(h_i, h_j), _maximum(h_i, h_j)
        extra = _maximum(0.0, 15.0 * lg[p] - 41.0)
        below = hi < m_blk
        mu_a = (9.0 if below else 5.0) + extra
        sig_a = 4.5 if below else 4.0
        active = not (lo > m_blk)
        c = cond0[p]
        if hit and c == 0:
            c = 1
        cond[p] = c
        mv = moved[p] if np.isfinite(moved[p]) else 0.0
        x[p] = -mv / (dec_los if c == 0 else dec_nlos)
        mm = _maximum(mu_a, 1e-9)
        m[p] = mm
        q[p] = sig_a * sig_a / (mm * mm) + 1.0
        e = c == 1 and active
        ext[p] = e
        any_ext = any_ext or e
    return any_ext


@njit(cache=True, error_model="numpy")
def blockage_exponents(
    x: np.ndarray, lm: np.ndarray, s2: np.ndarray, z: np.ndarray, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """The two exponents of :meth:`refpts_env.comm.medium.Radio.prepare` per pair: ``out[0] = x`` (the shadowing
    correlation's) and ``out[1] = lm - 0.5 s2 + sqrt(s2) z`` (:func:`refpts_env.comm.propagation.lognormal_db`'s,
    ``lm = log(m)``, ``s2 = log(q)`` from :func:`pair_blockage`; numpy's operations in order, ``sqrt`` correctly
    rounded in both)."""
    for p in range(x.shape[0]):
        out[0, p] = x[p]
        out[1, p] = (lm[p] - 0.5 * s2[p]) + np.sqrt(s2[p]) * z[p]


@njit(cache=True, error_model="numpy")
def pair_power(
    ii: np.ndarray,
    jj: np.ndarray,
    ex: np.ndarray,
    moved: np.ndarray,
    cond: np.ndarray,
    cond_prev: np.ndarray,
    z_prev: np.ndarray,
    z_new: np.ndarray,
    lg: np.ndarray,
    ext: np.ndarray,
    e_blk: np.ndarray,
    consts: np.ndarray,
    fer_x: np.ndarray,
    fer_y: np.ndarray,
    d: np.ndarray,
    z: np.ndarray,
    power: np.ndarray,
    sensed: np.ndarray,
    p_pro: np.ndarray,
    mu_link: np.ndarray,
    link_d: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per agent pair: the shadowing's Gauss-Markov step (``rho = exp(-moved / d_corr)`` as ``ex``, 0 where
    not finite or the condition changed), the mean power (TR 37.885 LOS or NLOS from ``lg``) minus shadowing
    and the NLOSv extra loss ``max(0, e_blk)`` where ``ext``; then the (A, A) received power (-inf off the
    pairs), sensed links, their frame error rate (``np.interp`` of ``fer_x``, ``fer_y``; 1 where not sensed)
    and each directed link's desired power (-300 where not finite; links ``ii -> jj`` then ``jj -> ii``) and
    distance (the pair's ``d``); the
    operations of :meth:`refpts_env.comm.medium.Radio.prepare`'s numpy path. ``consts``: tx power plus antenna
    gains, the LOS and NLOS path-loss intercept, slope and carrier terms, shadowing stds (LOS, NLOS), sensing
    threshold, Eb/N0 offset."""
    tx2g, los_a, los_b, los_c = consts[0], consts[1], consts[2], consts[3]
    nlos_a, nlos_b, nlos_c, sig_los, sig_nlos = consts[4], consts[5], consts[6], consts[7], consts[8]
    sens, off = consts[9], consts[10]
    n_a = power.shape[0]
    n_p = ii.shape[0]
    for a in range(n_a):
        for b in range(n_a):
            power[a, b] = -np.inf
    for p in range(n_p):
        c = cond[p]
        rho = ex[p] if np.isfinite(moved[p]) else 0.0
        if c != cond_prev[p]:
            rho = 0.0
        zz = rho * z_prev[p] + np.sqrt(1.0 - rho * rho) * z_new[p]
        z[p] = zz
        if c == 2:
            loss = (tx2g - ((nlos_a + nlos_b * lg[p]) + nlos_c)) - sig_nlos * zz
        else:
            loss = (tx2g - ((los_a + los_b * lg[p]) + los_c)) - sig_los * zz
        blk = _maximum(0.0, e_blk[p]) if ext[p] else 0.0
        pw = loss - blk
        power[ii[p], jj[p]] = pw
        power[jj[p], ii[p]] = pw
        mu = pw if np.isfinite(pw) else -300.0
        mu_link[p] = mu
        mu_link[p + n_p] = mu
        link_d[p] = link_d[p + n_p] = d[p]
    for a in range(n_a):
        for b in range(n_a):
            s = power[a, b] >= sens
            sensed[a, b] = s
            p_pro[a, b] = _interp(power[a, b] + off, fer_x, fer_y, 1.0, 1e-3) if s else 1.0


@njit(cache=True, inline="always")
def _cbr(u: float, consts: np.ndarray) -> float:  # pragma: no cover - compiled
    """Sepulcre's Eq. 35 of one load (:func:`refpts_env.comm.contention.cbr_from_load`); ``consts``: the fit's
    a, b, c and the load where it peaks."""
    u = _minimum(u, consts[3])
    return consts[0] * u * u + consts[1] * u + consts[2] if u > 0.0 else 0.0


@njit(cache=True, error_model="numpy")
def cbr_stretch(
    u: np.ndarray,
    ok: np.ndarray,
    consts: np.ndarray,
    max_cbr: float,
    u_bg: np.ndarray,
    cbr: np.ndarray,
    stretch: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per agent: the background load ``u_bg`` (``u`` where ``ok``, else 0), its busy ratio and the CSMA stretch
    ``1 / (1 - min(cbr, max_cbr))`` (:meth:`refpts_env.comm.medium.Radio.set_scene`)."""
    for a in range(u.shape[0]):
        ua = u[a] if ok[a] else 0.0
        u_bg[a] = ua
        c = _cbr(ua, consts)
        cbr[a] = c
        stretch[a] = 1.0 / (1.0 - _minimum(c, max_cbr))


@njit(cache=True, error_model="numpy")
def agent_xy(pos: np.ndarray, rows: np.ndarray, xy: np.ndarray, ok: np.ndarray) -> None:  # pragma: no cover
    """Each agent's world position ``pos[rows[a], :2]`` (0, 0 and not ``ok`` where absent, ``rows[a] < 0``)."""
    for a in range(rows.shape[0]):
        r = rows[a]
        ok[a] = r >= 0
        if r >= 0:
            xy[a, 0], xy[a, 1] = pos[r, 0], pos[r, 1]
        else:
            xy[a, 0], xy[a, 1] = 0.0, 0.0


@njit(cache=True, error_model="numpy")
def flow_airtime(
    payload: np.ndarray,
    rate: np.ndarray,
    overhead: float,
    capacity: float,
    preamble: float,
    air: np.ndarray,
    load: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Each flow's packet airtime ``(payload + overhead) * 8 / capacity + preamble`` (``ChannelConfig.airtime``)
    and its load term ``rate * airtime`` (:func:`refpts_env.comm.contention.unsaturated_load`)."""
    for k in range(payload.shape[0]):
        a = (payload[k] + overhead) * 8.0 / capacity + preamble
        air[k] = a
        load[k] = rate[k] * a


@njit(cache=True, error_model="numpy")
def busy_ratio(
    sensed: np.ndarray,
    in_range: np.ndarray,
    airtime: np.ndarray,
    window: float,
    u_bg: np.ndarray,
    consts: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per agent ``c``: ``min(cbr(u_bg[c] + sum_r sensed[r, c] in_range[r, c] airtime[r] / window), 1)`` over the
    other agents ``r`` in row order (numpy's sum over the first axis), as
    :meth:`refpts_env.comm.medium.Radio.busy_ratio`."""
    n = sensed.shape[0]
    for c in range(n):
        s = 0.0
        for r in range(n):
            v = (1.0 if sensed[r, c] and in_range[r, c] and r != c else 0.0) * (airtime[r] / window)
            s = v if r == 0 else s + v
        out[c] = _minimum(_cbr(u_bg[c] + s, consts), 1.0)


@njit(cache=True, inline="always")
def _packet_row(
    m: int,
    s: int,
    d: int,
    a: float,
    sensed: np.ndarray,
    p_pro: np.ndarray,
    link_index: np.ndarray,
    rxb: np.ndarray,
    fixed: np.ndarray,
    per_second: np.ndarray,
    sen: np.ndarray,
    keep: np.ndarray,
    q: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Row ``m`` of :func:`packet_rows`: sender ``s``, receiver ``d``, duration ``a``."""
    sen[m] = not sensed[s, d]
    li = link_index[s, d]
    keep[m] = (1.0 - p_pro[s, d]) * (1.0 - rxb[li])
    for k in range(fixed.shape[1]):
        q[m, k] = -_clip(fixed[li, k] + per_second[li, k] * a, 0.0, 0.999999)


@njit(cache=True, error_model="numpy")
def packet_rows(
    src: np.ndarray,
    dst: np.ndarray,
    airtime: np.ndarray,
    sensed: np.ndarray,
    p_pro: np.ndarray,
    link_index: np.ndarray,
    rxb: np.ndarray,
    fixed: np.ndarray,
    per_second: np.ndarray,
    sen: np.ndarray,
    keep: np.ndarray,
    q: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per packet row ``m`` (sender ``src[m]``, receiver ``dst[m]``, duration ``airtime[m]``): not sensed, the
    probability ``(1 - p_pro) (1 - rxb)`` that neither frame errors nor a busy receiver lose it, and the
    :func:`neg_clipped_collision` row of its link; see :meth:`refpts_env.comm.medium.Radio.packet_losses`."""
    for m in range(src.shape[0]):
        _packet_row(m, src[m], dst[m], airtime[m], sensed, p_pro, link_index, rxb, fixed, per_second, sen, keep, q)


@njit(cache=True, error_model="numpy")
def sender_rows(
    src: int,
    dst: np.ndarray,
    airtime: float,
    sensed: np.ndarray,
    p_pro: np.ndarray,
    link_index: np.ndarray,
    rxb: np.ndarray,
    fixed: np.ndarray,
    per_second: np.ndarray,
    sen: np.ndarray,
    keep: np.ndarray,
    q: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """:func:`packet_rows` of one sender's packets of one duration to the receivers ``dst`` (row ``m``: ``dst[m]``)."""
    for m in range(dst.shape[0]):
        _packet_row(m, src, dst[m], airtime, sensed, p_pro, link_index, rxb, fixed, per_second, sen, keep, q)


@njit(cache=True, error_model="numpy")
def loss_rows(keep: np.ndarray, e: np.ndarray) -> None:  # pragma: no cover - compiled
    """In place, ``e[m] = 1 - keep[m] (1 - col)`` with ``col = 1 - e[m]`` (``e``: ``exp`` of the row's log1p sum):
    the loss probability of :meth:`refpts_env.comm.medium.Radio.packet_losses`, numpy's operations in order."""
    for m in range(e.shape[0]):
        col = 1.0 - e[m]
        k = keep[m]
        # Both factors NaN: numpy's product is its first operand's NaN (x86 keeps the first source); the compiled
        # product may swap them (it commutes), so that case is spelled out: the same NaN bits.
        e[m] = 1.0 - (k if k != k else k * (1.0 - col))


@njit(cache=True, error_model="numpy")
def offsets(xy: np.ndarray, other: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> None:  # pragma: no cover
    """``dx[a, k], dy[a, k] = xy[a] - other[k]``: the arguments of ``np.hypot`` for the distances from the agents
    to the flows (:meth:`refpts_env.comm.medium.Radio._flow_psr`)."""
    for a in range(xy.shape[0]):
        for k in range(other.shape[0]):
            dx[a, k] = xy[a, 0] - other[k, 0]
            dy[a, k] = xy[a, 1] - other[k, 1]


@njit(cache=True, error_model="numpy")
def los_sensing(
    lg: np.ndarray, consts: np.ndarray, sigma: float, mu: np.ndarray, z: np.ndarray
) -> None:  # pragma: no cover - compiled
    """LOS mean power ``mu = tx - ((a + b lg) + c)`` (TR 37.885 from ``lg = log10(max(d, 3))``) and the sensing
    probability's argument ``z = (mu - sensing) / sigma`` (``ndtr`` of it stays in numpy), elementwise over
    (A, K); ``consts`` as :func:`pair_power`'s."""
    tx2g, los_a, los_b, los_c, sens = consts[0], consts[1], consts[2], consts[3], consts[9]
    for a in range(lg.shape[0]):
        for k in range(lg.shape[1]):
            m = tx2g - ((los_a + los_b * lg[a, k]) + los_c)
            mu[a, k] = m
            z[a, k] = (m - sens) / sigma


@njit(cache=True, error_model="numpy")
def agent_offsets(pos: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> None:  # pragma: no cover - compiled
    """``dx[i, j], dy[i, j] = pos[j] - pos[i]``: the arguments of ``np.hypot`` for the agents' distances
    (:meth:`refpts_env.comm.channel.Channel._link_geometry`)."""
    n = pos.shape[0]
    for i in range(n):
        for j in range(n):
            dx[i, j] = pos[j, 0] - pos[i, 0]
            dy[i, j] = pos[j, 1] - pos[i, 1]


@njit(cache=True, error_model="numpy")
def distance_bins(
    dist: np.ndarray, edges: np.ndarray, pos: np.ndarray, bins: np.ndarray, known: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``bins = np.searchsorted(edges, dist, side="right") - 1`` (strictly ascending, NaN-free edges; a NaN
    distance sorts after every edge) and ``known = np.isfinite(pos).all(axis=1)``."""
    n_e = edges.shape[0]
    for i in range(dist.shape[0]):
        for j in range(dist.shape[1]):
            x = dist[i, j]
            c = n_e
            if x == x:
                c = 0
                while c < n_e and edges[c] <= x:
                    c += 1
            bins[i, j] = c - 1
    for a in range(pos.shape[0]):
        known[a] = np.isfinite(pos[a, 0]) and np.isfinite(pos[a, 1])


@njit(cache=True, error_model="numpy")
def pair_offsets(
    pos: np.ndarray,
    ii: np.ndarray,
    jj: np.ndarray,
    rel_prev: np.ndarray,
    rel: np.ndarray,
    rx: np.ndarray,
    ry: np.ndarray,
    mx: np.ndarray,
    my: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Per agent pair: ``rel = pos[jj] - pos[ii]`` (and its components ``rx``, ``ry``) and its change since
    ``rel_prev`` (``mx``, ``my``): the arguments of ``np.hypot`` in :meth:`refpts_env.comm.medium.Radio.prepare`."""
    for p in range(ii.shape[0]):
        i, j = ii[p], jj[p]
        x, y = pos[j, 0] - pos[i, 0], pos[j, 1] - pos[i, 1]
        rel[p, 0], rel[p, 1] = x, y
        rx[p], ry[p] = x, y
        mx[p], my[p] = x - rel_prev[p, 0], y - rel_prev[p, 1]


@njit(cache=True)
def report_sums(
    packets_offered: np.ndarray,
    bytes_offered: np.ndarray,
    packets_sent: np.ndarray,
    bytes_sent: np.ndarray,
    dropped_queue: np.ndarray,
    dropped_expired_tx: np.ndarray,
    packets_delivered: np.ndarray,
    bytes_delivered: np.ndarray,
    dropped_loss: np.ndarray,
    dropped_expired: np.ndarray,
    dropped_out_of_range: np.ndarray,
    aoi: np.ndarray,
    counts: np.ndarray,
    aoi_mean: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """Per agent ``i`` of a channel report (int64 counts): ``counts[i]`` the 13 integers of
    :func:`refpts_env.comm.report.summary_columns`'s row (``SUMMARY_COLUMNS`` order) and ``aoi_mean[i]`` the
    mean of the finite entries of AoI column ``i`` summed in row order (inf if none; NaN, for numpy's pairwise
    mean to fill in, past 7 of them); returns how many columns have more than 7."""
    n = packets_offered.shape[0]
    n_long = 0
    for i in range(n):
        d = lost = exp = 0
        bd = oor = rxp = rxb = 0
        for j in range(n):
            d += packets_delivered[i, j]
            bd += bytes_delivered[i, j]
            lost += dropped_loss[i, j]
            exp += dropped_expired[i, j]
            oor += dropped_out_of_range[i, j]
            rxp += packets_delivered[j, i]
            rxb += bytes_delivered[j, i]
        c = counts[i]
        c[0], c[1], c[2], c[3] = packets_offered[i], bytes_offered[i], packets_sent[i], bytes_sent[i]
        c[4], c[5], c[6], c[7] = d, bd, lost, dropped_queue[i]
        c[8], c[9], c[10], c[11] = exp + dropped_expired_tx[i], oor, rxp, rxb
        c[12] = d + lost + exp
        acc = 0.0
        k = 0
        for j in range(n):
            x = aoi[j, i]
            if np.isfinite(x):
                acc += x  # (from 0.0, as the list path adds)
                k += 1
        aoi_mean[i] = np.inf if k == 0 else (acc / k if k <= 7 else np.nan)
        n_long += k > 7
    return n_long


@njit(cache=True, error_model="numpy")
def sensed_busy_ratio(
    dist: np.ndarray, range_m: float, airtime: np.ndarray, window: float, out: np.ndarray
) -> None:  # pragma: no cover - compiled
    """Per agent ``c`` without a radio: ``min(sum_r [dist[r, c] <= range_m, r != c] airtime[r] / window, 1)``
    over the agents ``r`` in row order (numpy's sum over the first axis), as ``Channel._busy_ratio``."""
    n = dist.shape[0]
    for c in range(n):
        s = 0.0
        for r in range(n):
            v = (1.0 if dist[r, c] <= range_m and r != c else 0.0) * (airtime[r] / window)
            s = v if r == 0 else s + v
        out[c] = _minimum(s, 1.0)


@njit(cache=True)
def decayed_feedback(
    decay: float,
    fb: np.ndarray,
    packets_offered: np.ndarray,
    packets_sent: np.ndarray,
    packets_delivered: np.ndarray,
    dropped_loss: np.ndarray,
    dropped_expired: np.ndarray,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """``out = decay * fb + [offered, sent, delivered, tried]`` per sender (``Channel.frame_report``'s feedback):
    delivered and tried the int64 row sums (any grouping: the same integers), each converted to float64 as
    numpy converts them, one product and one sum per element."""
    n = packets_offered.shape[0]
    for i in range(n):
        d = 0
        t = 0
        for j in range(n):
            d += packets_delivered[i, j]
            t += dropped_loss[i, j] + dropped_expired[i, j]
        out[0, i] = decay * fb[0, i] + np.float64(packets_offered[i])
        out[1, i] = decay * fb[1, i] + np.float64(packets_sent[i])
        out[2, i] = decay * fb[2, i] + np.float64(d)
        out[3, i] = decay * fb[3, i] + np.float64(d + t)
