"""Compiled (numba) kernels of perception: the occlusion test of :mod:`refpts_env.perception.visibility` and the
detection steps of :class:`refpts_env.perception.batch.DetectorBatch`.

Imported lazily through :func:`refpts_env.kernels.perception_kernels`; without numba the numpy code runs (the
kernels' reference). Element by element the kernels do the numpy code's operations in its order, each rounded
once (numba's defaults: no fastmath, no fused multiply-add), with numpy's NaN rules (``fmin``/``fmax`` skip a
NaN, ``maximum``/``minimum`` keep it, a comparison with NaN is false). The transcendental values (arctan2,
hypot, cos, sin, arcsin, exp, the visibility power) are computed by numpy and passed in, and every random draw
stays with the caller, so both paths give the same bits (``tests/test_detect_batch.py`` compares them):

* occlusion: :func:`corners`, :func:`extents` (angular extents, ray angles) and :func:`rays_blocked` (candidate
  pairs, slab tests, visible fractions);
* the batch: :func:`candidates` (local frames, gathering), :func:`wrap_off` (the bearings' wrap),
  :func:`select` (FOV culling, targets), :func:`visible` (probabilities, thresholds), :func:`hits`,
  :func:`true_boxes`, :func:`fp_bases` and :func:`fp_boxes` (the detected and the false-alarm boxes, written in
  place), :func:`wrap_in_place` (``wrap_angle``'s fast path).

The kernels index without bounds checks: their callers pass consistent shapes.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_TWO_PI = 2.0 * np.pi
_INV_TWO_PI = 1.0 / _TWO_PI
# Corner signs (front-left, rear-left, rear-right, front-right) along length and width (visibility._SX, _SY).
_SX = np.array([1.0, -1.0, -1.0, 1.0])
_SY = np.array([1.0, 1.0, -1.0, -1.0])


@njit(cache=True, inline="always", error_model="numpy")
def _fmin(a: float, b: float) -> float:  # pragma: no cover - compiled
    """``np.fmin``: the smaller, a NaN only where both are."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a <= b else b


@njit(cache=True, inline="always", error_model="numpy")
def _fmax(a: float, b: float) -> float:  # pragma: no cover - compiled
    """``np.fmax``: the larger, a NaN only where both are."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a >= b else b


@njit(cache=True, inline="always", error_model="numpy")
def _entry(
    rc: float, rs: float, bx: float, by: float, yc: float, ys: float, hl: float, hw: float
) -> float:  # pragma: no cover - compiled
    """:func:`~refpts_env.perception.visibility.ray_box_entry` of one ray and one box."""
    ox = -(yc * bx + ys * by)
    oy = ys * bx - yc * by
    dx = rc * yc + rs * ys
    dy = rs * yc - rc * ys
    ix = 1.0 / dx
    iy = 1.0 / dy
    tx1 = (-hl - ox) * ix
    tx2 = (hl - ox) * ix
    ty1 = (-hw - oy) * iy
    ty2 = (hw - oy) * iy
    tnear = _fmax(_fmin(tx1, tx2), _fmin(ty1, ty2))
    tfar = _fmin(_fmax(tx1, tx2), _fmax(ty1, ty2))
    if tnear < 0.0:  # np.maximum(tnear, 0.0): a NaN stays NaN
        tnear = 0.0
    if tfar < tnear:
        return np.inf
    return tnear


@njit(cache=True, error_model="numpy")
def corners(
    d: np.ndarray, hl: np.ndarray, hw: np.ndarray, ca: np.ndarray, sa: np.ndarray, along: np.ndarray, across: np.ndarray
) -> None:  # pragma: no cover - compiled
    """The boxes' corners in line-of-sight coordinates (``visibility._extent``): ``along, across`` (B, 4), corner
    signs (front-left, rear-left, rear-right, front-right) along the length and the width."""
    for b in range(d.shape[0]):
        lc = hl[b] * ca[b]
        ws = hw[b] * sa[b]
        ls = hl[b] * sa[b]
        wc = hw[b] * ca[b]
        for k in range(4):
            sx = _SX[k]
            sy = _SY[k]
            along[b, k] = d[b] + lc * sx - ws * sy
            across[b, k] = ls * sx + wc * sy


@njit(cache=True, error_model="numpy")
def extents(
    theta: np.ndarray,
    rel: np.ndarray,
    targets: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    cen: np.ndarray,
    half: np.ndarray,
    ang: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The boxes' angular extents ``lo, hi`` (``theta`` plus the corners' smallest and largest bearing ``rel``,
    (B, 4)), their centres and half widths, and the targets' ray angles ``ang`` (T, K), spread evenly over the
    extent (``visibility._boxes`` and ``_rays_blocked``)."""
    for b in range(theta.shape[0]):
        mn = rel[b, 0]
        mx = rel[b, 0]
        for k in range(1, 4):
            mn = _min(mn, rel[b, k])
            mx = _max(mx, rel[b, k])
        lb = theta[b] + mn
        hb = theta[b] + mx
        lo[b] = lb
        hi[b] = hb
        cen[b] = 0.5 * (lb + hb)
        half[b] = 0.5 * (hb - lb)
    n_k = ang.shape[1]
    for t in range(targets.shape[0]):
        lt = lo[targets[t]]
        wt = hi[targets[t]] - lt
        for k in range(n_k):
            ang[t, k] = lt + wt * ((k + 0.5) / n_k)


@njit(cache=True, error_model="numpy")
def rays_blocked(
    x: np.ndarray,
    y: np.ndarray,
    yc: np.ndarray,
    ys: np.ndarray,
    hl: np.ndarray,
    hw: np.ndarray,
    cen: np.ndarray,
    half: np.ndarray,
    dist: np.ndarray,
    rad: np.ndarray,
    starts: np.ndarray,
    targets: np.ndarray,
    target_group: np.ndarray,
    rc: np.ndarray,
    rs: np.ndarray,
    blocked: np.ndarray,
    own: np.ndarray,
    vis: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The candidate pairs and ray tests of ``visible_fraction_grouped`` (``_rays_blocked``), target by target.

    Box ``b`` of target ``t``'s scene is a candidate occluder when it is not the target, their angular extents
    overlap (``|wrap(cen[t] - cen[b])| < half[t] + half[b]``) and it can be nearer (``dist[b] - rad[b] <
    dist[t] + rad[t]``). ``own[t, k]`` gets ray ``(t, k)``'s entry into the target, ``blocked[t, k]`` whether a
    candidate's entry is nearer (both (T, K), ``blocked`` all False on entry), ``vis[t]`` the share of its rays
    not blocked (``1 - n_blocked * (1 / K)``).
    """
    n_k = rc.shape[1]
    inv_k = 1.0 / n_k
    for t in range(targets.shape[0]):
        tb = targets[t]
        g = target_group[t]
        bx, by, byc, bys, bhl, bhw = x[tb], y[tb], yc[tb], ys[tb], hl[tb], hw[tb]
        for k in range(n_k):
            own[t, k] = _entry(rc[t, k], rs[t, k], bx, by, byc, bys, bhl, bhw)
        ct, ht, ft = cen[tb], half[tb], dist[tb] + rad[tb]
        for b in range(starts[g], starts[g + 1]):
            if b == tb:
                continue
            d = ct - cen[b]
            w = d - _TWO_PI * np.rint(d * _INV_TWO_PI)
            if not (abs(w) < ht + half[b] and dist[b] - rad[b] < ft):
                continue
            ox, oy, oyc, oys, ohl, ohw = x[b], y[b], yc[b], ys[b], hl[b], hw[b]
            for k in range(n_k):
                if not blocked[t, k] and _entry(rc[t, k], rs[t, k], ox, oy, oyc, oys, ohl, ohw) < own[t, k]:
                    blocked[t, k] = True
        n = 0
        for k in range(n_k):
            if blocked[t, k]:
                n += 1
        vis[t] = 1.0 - n * inv_k


@njit(cache=True, inline="always", error_model="numpy")
def _max(a: float, b: float) -> float:  # pragma: no cover - compiled
    """``np.maximum``: the larger, NaN if either is NaN (``a`` where equal)."""
    if a >= b or a != a:
        return a
    return b


@njit(cache=True, inline="always", error_model="numpy")
def _min(a: float, b: float) -> float:  # pragma: no cover - compiled
    """``np.minimum``: the smaller, NaN if either is NaN (``a`` where equal)."""
    if a <= b or a != a:
        return a
    return b


@njit(cache=True, error_model="numpy")
def true_boxes(
    h_ag: np.ndarray,
    h: np.ndarray,
    obj: np.ndarray,
    nd: np.ndarray,
    lx: np.ndarray,
    ly: np.ndarray,
    par: np.ndarray,
    c_a: np.ndarray,
    s_a: np.ndarray,
    yaw_r: np.ndarray,
    wpos: np.ndarray,
    wvel: np.ndarray,
    wsize: np.ndarray,
    wyaw: np.ndarray,
    wcls: np.ndarray,
    wids: np.ndarray,
    nz: np.ndarray,
    cu: np.ndarray,
    veh: np.ndarray,
    score_in: np.ndarray,
    src: np.ndarray,
    latency: np.ndarray,
    f_starts: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    cls: np.ndarray,
    gid: np.ndarray,
    score: np.ndarray,
    source: np.ndarray,
    age: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The boxes of the detected candidates ``h`` (rows ``obj[h]`` at ``nd[h]``) of ``DetectorBatch._true_boxes``
    (``Detector._measure`` and ``_confuse``), each written at its place in the agents' outputs (detection ``i`` of
    agent ``j`` at ``i + f_starts[j]``: after the earlier agents' false alarms).

    ``par`` (A, 12): each agent's ``rbf, noisy, rs0, rs1, rs2, cs0, cs1, vs0, vs1, ssf, yaw_std, cc``;
    ``cu`` (K, 2) the class confusion draws, or a (0, 2) array when no agent confuses classes; ``score_in`` the
    scores, ``src`` and ``latency`` each agent's id and latency (the source and age of its detections).
    """
    nv = veh.shape[0]
    has_cu = cu.shape[0] > 0
    for i in range(h_ag.shape[0]):
        j = h_ag[i]
        r = obj[h[i]]
        o = i + f_starts[j]
        rbf = par[j, 0]
        lxr = lx[j, r]
        lyr = ly[j, r]
        x = lxr * rbf
        y = lyr * rbf
        z = wpos[r, 2]
        c = c_a[j]
        s = s_a[j]
        w0 = wvel[r, 0]
        w1 = wvel[r, 1]
        vx = c * w0 + s * w1
        vy = (-s) * w0 + c * w1
        s0 = wsize[r, 0]
        s1 = wsize[r, 1]
        s2 = wsize[r, 2]
        ya = wyaw[r] - yaw_r[j]
        if par[j, 1] > 0.0:
            d = nd[h[i]]
            inv = 1.0 / _max(d, 1e-9)
            ux = lxr * inv
            uy = lyr * inv
            sr = par[j, 2] + (par[j, 3] + par[j, 4] * d) * d
            sc = par[j, 5] + par[j, 6] * d
            er = sr * nz[i, 0]
            ec = sc * nz[i, 1]
            x = x + ux * er - uy * ec
            y = y + uy * er + ux * ec
            z = z + sc * nz[i, 2]
            sv = par[j, 7] + par[j, 8] * d
            vx = vx + sv * nz[i, 3]
            vy = vy + sv * nz[i, 4]
            ssf = par[j, 9]
            s0 = _max(s0 * (1.0 + ssf * nz[i, 5]), 0.05)
            s1 = _max(s1 * (1.0 + ssf * nz[i, 6]), 0.05)
            s2 = _max(s2 * (1.0 + ssf * nz[i, 7]), 0.05)
            ya = ya + par[j, 10] * nz[i, 8]
        cl = wcls[r]
        if has_cu and cu[i, 0] < par[j, 11]:
            off = 1 + int(cu[i, 1] * (nv - 1))
            at = 0  # np.argmax of no match: 0 (car)
            for q in range(nv):
                if veh[q] == cl:
                    at = q
                    break
            cl = veh[(at + off) % nv]
        pos[o, 0] = x
        pos[o, 1] = y
        pos[o, 2] = z
        vel[o, 0] = vx
        vel[o, 1] = vy
        size[o, 0] = s0
        size[o, 1] = s1
        size[o, 2] = s2
        yaw[o] = ya
        cls[o] = cl
        gid[o] = wids[r]
        score[o] = score_in[i]
        source[o] = src[j]
        age[o] = latency[j]


@njit(cache=True, error_model="numpy")
def fp_bases(
    f_ag: np.ndarray,
    u: np.ndarray,
    par: np.ndarray,
    ag_starts: np.ndarray,
    obj: np.ndarray,
    nd: np.ndarray,
    rows: np.ndarray,
    wyaw: np.ndarray,
    yaw_r: np.ndarray,
    th: np.ndarray,
    base: np.ndarray,
    byaw: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """Each false alarm's bearing ``th`` and, for ``near_traffic`` agents, its base vehicle ``base`` (one of the
    agent's candidates within range, ascending, then the agent itself) and the base's relative heading ``byaw``
    (``DetectorBatch._plausible``). ``par`` (A, 8): ``mount, fp_half, r2lo, r2d, r2hi, range, near_traffic,
    full`` (then ``mount_c, mount_s, cos_half``, unused here); ``base`` is -1 for other agents."""
    for i in range(f_ag.shape[0]):
        j = f_ag[i]
        th[i] = par[j, 0] + par[j, 1] * (2.0 * u[i, 1] - 1.0)
        base[i] = -1
        byaw[i] = 0.0
        if par[j, 6] > 0.0:
            rng = par[j, 5]
            a, b = ag_starts[j], ag_starts[j + 1]
            nb = 1
            for m in range(a, b):
                if nd[m] <= rng:
                    nb += 1
            k = int(u[i, 3] * nb)
            if k < 0 or k >= nb:
                raise IndexError("false-alarm base index out of range")
            bi = rows[j]
            if k < nb - 1:
                n = 0
                for m in range(a, b):
                    if nd[m] <= rng:
                        if n == k:
                            bi = obj[m]
                            break
                        n += 1
            base[i] = bi
            byaw[i] = wyaw[bi] - yaw_r[j]


@njit(cache=True, error_model="numpy")
def fp_boxes(
    f_ag: np.ndarray,
    u: np.ndarray,
    g: np.ndarray,
    par: np.ndarray,
    cth: np.ndarray,
    sth: np.ndarray,
    base: np.ndarray,
    byaw: np.ndarray,
    cb: np.ndarray,
    sb: np.ndarray,
    lx: np.ndarray,
    ly: np.ndarray,
    c_a: np.ndarray,
    s_a: np.ndarray,
    rows: np.ndarray,
    wpos: np.ndarray,
    wsize: np.ndarray,
    wvel: np.ndarray,
    size_mean: np.ndarray,
    size_std: np.ndarray,
    fp_cls: np.ndarray,
    truck_prob: float,
    along_m: float,
    lane_m: float,
    score_in: np.ndarray,
    src: np.ndarray,
    latency: np.ndarray,
    h_starts: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    cls: np.ndarray,
    gid: np.ndarray,
    score: np.ndarray,
    source: np.ndarray,
    age: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The false-alarm boxes of ``DetectorBatch._plausible`` from their draws and the numpy cosines and sines
    (``cth, sth`` of the bearings, ``cb, sb`` of the bases' headings), false alarm ``i`` of agent ``j`` written
    at ``i + h_starts[j + 1]`` (after the agent's detections). ``par`` as :func:`fp_bases`."""
    for i in range(f_ag.shape[0]):
        j = f_ag[i]
        o = i + h_starts[j + 1]
        rad = np.sqrt(par[j, 2] + par[j, 3] * u[i, 0])
        x = rad * cth[i]
        y = rad * sth[i]
        ya = np.pi * (2.0 * u[i, 2] - 1.0)
        vx = 0.0
        vy = 0.0
        if par[j, 6] > 0.0:
            b = base[i]
            along = along_m * (2.0 * u[i, 4] - 1.0)
            lat = lane_m * np.floor(3.0 * u[i, 5] - 1.0) + 0.3 * g[i, 2]
            tx = lx[j, b] + cb[i] * along - sb[i] * lat
            ty = ly[j, b] + sb[i] * along + cb[i] * lat
            d2 = tx * tx + ty * ty
            ok = d2 <= par[j, 4] and d2 >= par[j, 2]
            if ok and not par[j, 7] > 0.0:
                ok = tx * par[j, 8] + ty * par[j, 9] >= np.sqrt(d2) * par[j, 10]
            if ok:
                x = tx
                y = ty
                ya = byaw[i]
                c = c_a[j]
                s = s_a[j]
                w0 = wvel[b, 0]
                w1 = wvel[b, 1]
                vx = c * w0 + s * w1
                vy = (-s) * w0 + c * w1
        ti = 1 if u[i, 6] < truck_prob else 0
        s0 = _min(_max(size_mean[ti, 0] + size_std[ti, 0] * g[i, 0], 0.5), 18.0)
        s1 = _max(size_mean[ti, 1] + size_std[ti, 1] * g[i, 1], 0.5)
        s2 = _max(size_mean[ti, 2] + size_std[ti, 2] * g[i, 2], 0.5)
        pos[o, 0] = x
        pos[o, 1] = y
        pos[o, 2] = (wpos[rows[j], 2] - 0.5 * wsize[rows[j], 2]) + 0.5 * s2  # on the agent's ground
        vel[o, 0] = vx
        vel[o, 1] = vy
        size[o, 0] = s0
        size[o, 1] = s1
        size[o, 2] = s2
        yaw[o] = ya
        cls[o] = fp_cls[ti]
        gid[o] = -1
        score[o] = score_in[i]
        source[o] = src[j]
        age[o] = latency[j]


@njit(cache=True, error_model="numpy")
def wrap_in_place(a: np.ndarray) -> bool:  # pragma: no cover - compiled
    """:func:`refpts_env.geometry.wrap_angle`'s fast path in place, where it applies to every entry.

    Returns False (``a`` untouched) where some ``pi - a`` lies outside ``[-2 pi, 4 pi)``: the caller then
    takes ``wrap_angle`` (its ``np.mod`` path). The same arithmetic as :func:`refpts_env._geometry_kernels.wrap`
    (into another array), kept here rather than called across modules: numba's cache of a kernel does not
    follow a change to a kernel of another module that it calls."""
    n = a.shape[0]
    for i in range(n):
        b = np.pi - a[i]
        if not (b >= -_TWO_PI and b < 2.0 * _TWO_PI):
            return False
    for i in range(n):
        b = np.pi - a[i]
        if b < 0.0:
            b = b + _TWO_PI
        elif b >= _TWO_PI:
            b = b - _TWO_PI
        a[i] = np.pi - b
    return True


@njit(cache=True, error_model="numpy")
def candidates(
    wpos: np.ndarray,
    wvel: np.ndarray,
    rows: np.ndarray,
    c_a: np.ndarray,
    s_a: np.ndarray,
    lat: np.ndarray,
    gather2: np.ndarray,
    rad: np.ndarray,
    lx: np.ndarray,
    ly: np.ndarray,
    ag: np.ndarray,
    obj: np.ndarray,
    nd: np.ndarray,
    lxc: np.ndarray,
    lyc: np.ndarray,
    q: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """Every object in every agent's frame and the agents' candidates (``DetectorBatch._run``, as
    ``Detector._local`` and ``_candidates``): ``lx, ly`` (A, N); the candidates (within the gather radius, the
    agent excluded), agent after agent, rows ascending, into ``ag, obj, nd`` (distance) and ``lxc, lyc`` (their
    ``lx, ly``), and where ``rad`` (N,) (half box diagonals) is not empty ``q = min(rad / max(nd, 1e-9), 1)``,
    the sine of the box's angular radius. Returns the number of candidates."""
    n = wpos.shape[0]
    m = 0
    with_q = rad.shape[0] > 0
    for j in range(rows.shape[0]):
        r = rows[j]
        px = wpos[r, 0]
        py = wpos[r, 1]
        c = c_a[j]
        s = s_a[j]
        la = lat[j]
        g2 = gather2[j]
        for i in range(n):
            if la <= 0.0:
                x = wpos[i, 0]
                y = wpos[i, 1]
            else:
                x = wpos[i, 0] - wvel[i, 0] * la
                y = wpos[i, 1] - wvel[i, 1] * la
            dx = x - px
            dy = y - py
            u = c * dx + s * dy
            v = (-s) * dx + c * dy
            lx[j, i] = u
            ly[j, i] = v
            d2 = u * u + v * v
            if d2 <= g2 and i != r:
                d = np.sqrt(d2)
                ag[m] = j
                obj[m] = i
                nd[m] = d
                lxc[m] = u
                lyc[m] = v
                if with_q:
                    q[m] = _min(rad[i] / _max(d, 1e-9), 1.0)
                m += 1
    return m


@njit(cache=True, error_model="numpy")
def select(
    ag: np.ndarray,
    obj: np.ndarray,
    nd: np.ndarray,
    off: np.ndarray,
    asn: np.ndarray,
    par: np.ndarray,
    n_a: int,
    m_starts: np.ndarray,
    tgt: np.ndarray,
    t_starts: np.ndarray,
    t_ag: np.ndarray,
    t_nd: np.ndarray,
    t_arg: np.ndarray,
    lxc: np.ndarray,
    lyc: np.ndarray,
    wyaw: np.ndarray,
    yaw_r: np.ndarray,
    wsize: np.ndarray,
    bxy: np.ndarray,
    byaw: np.ndarray,
    blen: np.ndarray,
    bwid: np.ndarray,
) -> tuple[int, int]:  # pragma: no cover - compiled
    """The field-of-view culling of occluders and the targets (in range and view) of ``DetectorBatch._run``.

    Compacts the kept candidates ``ag, obj, nd`` in place (an occluding agent with a limited field of view
    keeps those with ``off <= half_fov + asn``, the angular radius ``asn``), writes the targets' indices into
    them to ``tgt``, their agents, distances and range fall-off exponents ``(nd - p50) / p_scale`` to ``t_ag``,
    ``t_nd``, ``t_arg``, each agent's first kept candidate and target to ``m_starts``, ``t_starts`` (A + 1), and
    the kept candidates' boxes in their agent's frame for the occlusion test (``bxy`` from ``lxc, lyc``, ``byaw``
    the heading relative to the agent, ``blen, bwid``). ``off`` holds the wrapped bearings off the mount
    direction (their absolute value is taken here).
    ``off`` and ``asn`` are empty where every agent sees all round, resp. none culls. ``par`` (A, 7):
    ``full, occ, half_fov, range, min_range, p50, p_scale``. Returns the numbers of kept candidates and of
    targets.
    """
    has_off = off.shape[0] > 0
    has_asn = asn.shape[0] > 0
    k = 0
    t = 0
    j0 = 0
    m_starts[0] = 0
    t_starts[0] = 0
    for m in range(ag.shape[0]):
        j = ag[m]
        while j0 < j:
            j0 += 1
            m_starts[j0] = k
            t_starts[j0] = t
        full = par[j, 0] > 0.0
        o = abs(off[m]) if has_off else 0.0
        if has_asn and not full and par[j, 1] > 0.0 and not o <= par[j, 2] + asn[m]:
            continue
        d = nd[m]
        r = obj[m]
        ag[k] = j
        obj[k] = r
        nd[k] = d
        bxy[k, 0] = lxc[m]
        bxy[k, 1] = lyc[m]
        byaw[k] = wyaw[r] - yaw_r[j]
        blen[k] = wsize[r, 0]
        bwid[k] = wsize[r, 1]
        if d <= par[j, 3] and d >= par[j, 4] and (full or o <= par[j, 2]):
            tgt[t] = k
            t_ag[t] = j
            t_nd[t] = d
            t_arg[t] = (d - par[j, 5]) / par[j, 6]
            t += 1
        k += 1
    while j0 < n_a:
        j0 += 1
        m_starts[j0] = k
        t_starts[j0] = t
    return k, t


@njit(cache=True, error_model="numpy")
def visible(
    t_ag: np.ndarray,
    tgt: np.ndarray,
    e: np.ndarray,
    vis: np.ndarray,
    w: np.ndarray,
    par: np.ndarray,
    p: np.ndarray,
    ok: np.ndarray,
    vt: np.ndarray,
    p_vis: np.ndarray,
    v_starts: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """The targets' detection probabilities ``p = p0 / (1 + e)`` (times ``w = vis ** exponent`` where the agent
    has one) and which are visible enough to be detected (``ok``), as ``DetectorBatch._run``; the visible ones
    compacted into ``vt`` (their candidate indices) and ``p_vis``, each agent's first in ``v_starts`` (A + 1).
    ``par`` (A, 4): ``p0, thr, occ, has_exponent``. Returns the number of visible targets."""
    n_a = v_starts.shape[0] - 1
    k = 0
    j0 = 0
    v_starts[0] = 0
    for i in range(t_ag.shape[0]):
        j = t_ag[i]
        while j0 < j:
            j0 += 1
            v_starts[j0] = k
        pi = par[j, 0] / (1.0 + e[i])
        if par[j, 3] > 0.0:
            pi = pi * w[i]
        p[i] = pi
        v = vis[i]
        o = (v > 0.0 and v >= par[j, 1]) or par[j, 2] <= 0.0
        ok[i] = o
        if o:
            vt[k] = tgt[i]
            p_vis[k] = pi
            k += 1
    while j0 < n_a:
        j0 += 1
        v_starts[j0] = k
    return k


@njit(cache=True, error_model="numpy")
def hits(
    u: np.ndarray,
    p_vis: np.ndarray,
    vt: np.ndarray,
    v_starts: np.ndarray,
    h: np.ndarray,
    h_ag: np.ndarray,
    h_starts: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """The detected targets (``u < p_vis``), agent after agent: their candidate indices ``h``, agents ``h_ag``
    and each agent's first in ``h_starts`` (A + 1). Returns their number."""
    n_a = v_starts.shape[0] - 1
    k = 0
    for j in range(n_a):
        h_starts[j] = k
        for i in range(v_starts[j], v_starts[j + 1]):
            if u[i] < p_vis[i]:
                h[k] = vt[i]
                h_ag[k] = j
                k += 1
    h_starts[n_a] = k
    return k


@njit(cache=True, error_model="numpy")
def wrap_off(a: np.ndarray, ag: np.ndarray, mount: np.ndarray) -> bool:  # pragma: no cover - compiled
    """``a - mount[ag]`` wrapped in place by :func:`wrap_in_place` (the candidates' bearings off their agent's
    mount direction); False (``a`` untouched) where the wrap's fast path does not apply."""
    n = a.shape[0]
    for i in range(n):
        b = np.pi - (a[i] - mount[ag[i]])
        if not (b >= -_TWO_PI and b < 2.0 * _TWO_PI):
            return False
    for i in range(n):
        a[i] = a[i] - mount[ag[i]]
    return wrap_in_place(a)
