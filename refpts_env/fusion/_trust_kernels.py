"""Compiled (numba) kernels of the trust screen (:mod:`refpts_env.fusion.trust`).

* :func:`blocked`: the ego's clear-view test (:meth:`~refpts_env.fusion.trust.EgoView.visible`). Point by
  point it does the numpy path's operations (the side rays' offsets, :func:`~refpts_env.fusion.trust.
  ray_hits`' crossing test, :func:`~refpts_env.fusion.trust.near_matrix`'s gate for the edges of an own
  detection near the point), stopping at the first blocking edge; edges out of reach of a point's rays (by
  distance or by box, with the crossing test's error bound) are skipped.
* :func:`near_any` and :func:`near_along_any`: the dense "an own detection near this point" tests (a circle,
  and the sender's line-of-sight ellipse), stopping at the first detection inside.
* :func:`evidence` and :func:`evidence_counts`: the three dense tests of the trust evidence in one call, and
  with them the contradicted points and each sender's counts (as ``np.bincount`` counts them).
* :func:`box_edges` (:func:`fill_box_edges` into given buffers): the own detections' box edges that block the
  rays, from the yaw's cosine and sine (computed in numpy: no kernel evaluates a transcendental function).
* The screen's stages, one call each: :func:`group_sources` (each group's sender), :func:`evidence_rows` (the
  points, the claims in the ego frame and the lines of sight, for one ``np.hypot``), :func:`screen_evidence`
  (the clear view's range test, the edges, :func:`evidence_counts` and the claims' own counts) and
  :func:`screen_keep` (the drops by standing and the rows kept); :func:`screen_all_around` runs the first two
  and the ``np.hypot`` between them in one call where the region is a full circle.

Imported lazily through :func:`refpts_env.kernels.trust_kernels`; without numba the numpy path runs. Each
operation is rounded once, as in numpy (no fastmath, no fused multiply-add): the same booleans and
coordinates (``tests/test_fusion_fastpaths.py`` and ``tests/test_trust_screen_kernels.py`` compare them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_EPS = 1e-9


@njit(cache=True, error_model="numpy")
def blocked(
    p: np.ndarray,
    rng: np.ndarray,
    half_width: float,
    a: np.ndarray,
    b: np.ndarray,
    owner: np.ndarray,
    own_xy: np.ndarray,
    gate: float,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """``out[i]``: a ray from the origin to point ``p[i]`` or to either side of it (``half_width`` across,
    ``rng[i]`` its range) crosses an edge ``a[k] -> b[k]`` whose owner (an own detection, -1: the map)
    is not within ``gate`` of the point."""
    g2 = gate * gate
    n_k = a.shape[0]
    # Edges no ray can cross, skipped (the bounds of trust._edge_bounds, which hit_pairs prunes by): an edge
    # every point of which is farther from the origin than the ray's target plus the crossing test's error
    # bound is never reported crossed. The three rays of point i end within rng[i] + half_width of the origin.
    reach = np.empty(p.shape[0])
    t_max = 0.0
    for i in range(p.shape[0]):
        reach[i] = (rng[i] + half_width) * (1.0 + 1e-9) + 1e-9
        t_max = max(t_max, reach[i])
    # And edges outside the box of point i's rays: a reported crossing puts a point of the edge within the
    # error bound of a point of a ray (trust._edge_bounds), so an edge whose box, widened by twice that bound,
    # misses the box of the origin and the rays' three targets is never reported crossed. (NaN or infinite
    # bounds compare False: such an edge is never skipped.)
    low = np.empty(n_k)
    box = np.empty((n_k, 4))  # the edges' widened boxes: x low, x high, y low, y high
    for k in range(n_k):
        la = np.sqrt(a[k, 0] * a[k, 0] + a[k, 1] * a[k, 1])
        lb = np.sqrt(b[k, 0] * b[k, 0] + b[k, 1] * b[k, 1])
        ex, ey = b[k, 0] - a[k, 0], b[k, 1] - a[k, 1]
        ld = np.sqrt(ex * ex + ey * ey)
        err = 1e-6 * (max(la, lb) + 1.0) * (t_max + 1.0) * (ld + 1.0) + 1e-9
        lo = min(la, lb) - 0.5 * ld - 1e-9 * (la + lb + ld) - 1e-12 - err
        low[k] = lo if np.isfinite(lo) else -np.inf  # (a bound that is not finite prunes nothing)
        w = 2.0 * err + 1e-9
        box[k, 0], box[k, 1] = min(a[k, 0], b[k, 0]) - w, max(a[k, 0], b[k, 0]) + w
        box[k, 2], box[k, 3] = min(a[k, 1], b[k, 1]) - w, max(a[k, 1], b[k, 1]) + w
    for i in range(p.shape[0]):
        px, py = p[i, 0], p[i, 1]
        den_r = rng[i] if rng[i] >= _EPS else _EPS  # np.maximum(rng, eps) (rng is finite here)
        sx, sy = -py / den_r * half_width, px / den_r * half_width
        x1, y1, x2, y2 = px + sx, py + sy, px - sx, py - sy  # (the side rays' targets, as computed below)
        x_lo, x_hi = min(0.0, px, x1, x2), max(0.0, px, x1, x2)
        y_lo, y_hi = min(0.0, py, y1, y2), max(0.0, py, y1, y2)
        hit = False
        r_i = reach[i]
        for k in range(n_k):
            if low[k] > r_i:
                continue
            if box[k, 0] > x_hi or box[k, 1] < x_lo or box[k, 2] > y_hi or box[k, 3] < y_lo:
                continue
            ax, ay = a[k, 0], a[k, 1]
            dx, dy = b[k, 0] - ax, b[k, 1] - ay
            num_t = ax * dy - ay * dx
            crosses = False
            for side in range(3):
                if side == 0:
                    tx, ty = px, py
                elif side == 1:
                    tx, ty = px + sx, py + sy
                else:
                    tx, ty = px - sx, py - sy
                den = tx * dy - ty * dx
                t = num_t / den
                u = (ax * ty - ay * tx) / den
                if abs(den) > _EPS and t > _EPS and t < 1.0 - 1e-6 and u >= 0.0 and u <= 1.0:
                    crosses = True
                    break
            if not crosses:
                continue
            o = owner[k]
            if o >= 0:
                ex, ey = px - own_xy[o, 0], py - own_xy[o, 1]
                if ex * ex + ey * ey < g2:  # the edge belongs to the point's own detection
                    continue
            hit = True
            break
        out[i] = hit


@njit(cache=True, error_model="numpy")
def near_any(xy: np.ndarray, own_xy: np.ndarray, g2: float, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """``out[i]``: some own detection lies strictly within ``sqrt(g2)`` of point ``xy[i]``
    (:func:`~refpts_env.fusion.trust.near_matrix`'s ``dx ** 2 + dy ** 2 < g * g``, any over the detections)."""
    n = own_xy.shape[0]
    for i in range(xy.shape[0]):
        x, y = xy[i, 0], xy[i, 1]
        hit = False
        for j in range(n):
            dx = x - own_xy[j, 0]
            dy = y - own_xy[j, 1]
            if dx * dx + dy * dy < g2:
                hit = True
                break
        out[i] = hit


@njit(cache=True, error_model="numpy")
def near_along_any(
    xy: np.ndarray,
    own_xy: np.ndarray,
    los: np.ndarray,
    r: np.ndarray,
    gate: float,
    range_tol: float,
    cross_tol: float,
    out: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """``out[i]``: some own detection lies inside point ``i``'s ellipse: :func:`~refpts_env.fusion.trust._near_along`
    with the line of sight ``los[i]`` (point minus its sender) and its length ``r[i]`` (``np.hypot``, given):
    unit direction ``los / max(r, 1e-9)`` (``(1, 0)`` where ``r`` is 0 or not finite, then 0), semi-axes
    ``gate + range_tol r`` along it and ``gate + cross_tol r`` across, ``(along / a) ** 2 + (across / c) ** 2 < 1``,
    any over the detections."""
    n = own_xy.shape[0]
    for i in range(xy.shape[0]):
        ri = r[i] if np.isfinite(r[i]) else 0.0
        den = ri if ri >= 1e-9 else 1e-9  # np.maximum(r, 1e-9) (r is finite here)
        if ri > 0:
            u, v = los[i, 0] / den, los[i, 1] / den
        else:
            u, v = 1.0, 0.0
        ai, ci = gate + range_tol * ri, gate + cross_tol * ri
        # A detection farther than the larger semi-axis (by a margin far above rounding) is outside the ellipse,
        # skipped before the divisions: with (u, v) a unit vector, or (1, 0), along^2 + across^2 is the squared
        # distance within a few ulps. (Not for 0 < r < 1e-9, where (u, v) is shorter; NaN compares False.)
        semi = max(abs(ai), abs(ci))
        lim = 1.01 * semi * semi if ri == 0.0 or ri >= 1e-9 else np.inf
        x, y = xy[i, 0], xy[i, 1]
        hit = False
        for j in range(n):
            ex = own_xy[j, 0] - x
            ey = own_xy[j, 1] - y
            if ex * ex + ey * ey > lim:
                continue
            q = (ex * u + ey * v) / ai
            w = (ex * v - ey * u) / ci
            if q * q + w * w < 1.0:
                hit = True
                break
        out[i] = hit


@njit(cache=True, error_model="numpy")
def box_edges(
    pos: np.ndarray, cos: np.ndarray, sin: np.ndarray, size: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """(4N, 2) starts and ends of the boxes' edges (centres ``pos[:, :2]``, length and width ``size[:, :2]``),
    box by box, corner k to corner k + 1 (mod 4): :func:`~refpts_env.geometry.box_corners`' corners
    (``x = (px + c lx) - s ly``, ``y = (py + s lx) + c ly`` for ``lx`` in ``(hl, -hl, -hl, hl)``, ``ly`` in
    ``(hw, hw, -hw, -hw)``), given the yaw's cosine and sine."""
    n = pos.shape[0]
    starts, ends = np.empty((n * 4, 2)), np.empty((n * 4, 2))
    fill_box_edges(pos, cos, sin, size, starts, ends)
    return starts, ends


@njit(cache=True, error_model="numpy")
def fill_box_edges(
    pos: np.ndarray, cos: np.ndarray, sin: np.ndarray, size: np.ndarray, starts: np.ndarray, ends: np.ndarray
) -> None:  # pragma: no cover - compiled
    """:func:`box_edges` written into the first 4N rows of ``starts`` and ``ends``."""
    for i in range(pos.shape[0]):
        px, py, c, s = pos[i, 0], pos[i, 1], cos[i], sin[i]
        hl, hw = 0.5 * size[i, 0], 0.5 * size[i, 1]
        for k in range(4):
            lx = hl if k == 0 or k == 3 else -hl
            ly = hw if k < 2 else -hw
            starts[4 * i + k, 0] = (px + c * lx) - s * ly
            starts[4 * i + k, 1] = (py + s * lx) + c * ly
        for k in range(4):  # corner k + 1 (mod 4) of the box: the start of its next edge
            nxt = 4 * i + (k + 1 if k < 3 else 0)
            ends[4 * i + k, 0], ends[4 * i + k, 1] = starts[nxt, 0], starts[nxt, 1]


@njit(cache=True, error_model="numpy")
def evidence(
    pts: np.ndarray,
    rng: np.ndarray,
    ok: np.ndarray,
    half_width: float,
    a: np.ndarray,
    b: np.ndarray,
    owner: np.ndarray,
    view_xy: np.ndarray,
    gate: float,
    g2: float,
    m: int,
    own_xy: np.ndarray,
    los: np.ndarray,
    r: np.ndarray,
    along_gate: float,
    range_tol: float,
    cross_tol: float,
    vis: np.ndarray,
    seen: np.ndarray,
    near: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The trust evidence's three dense tests in one call, each by its own kernel: ``vis``, the clear view
    (``ok`` without the points :func:`blocked` reports, the view's ``gate``; no edges: ``a`` empty), ``seen``,
    :func:`near_any` of every point (``g2``: the view's gate squared), and ``near``, :func:`near_along_any` of the
    first ``m`` points (the senders' points; the rest are the senders' claimed positions) with the screen's
    ``along_gate``."""
    vis[:] = ok
    n_ok = 0
    for i in range(ok.shape[0]):
        n_ok += ok[i]
    if n_ok and a.shape[0]:
        idx = np.empty(n_ok, np.int64)
        k = 0
        for i in range(ok.shape[0]):
            if ok[i]:
                idx[k] = i
                k += 1
        p = np.empty((n_ok, 2))
        rr = np.empty(n_ok)
        for q in range(n_ok):
            p[q, 0], p[q, 1], rr[q] = pts[idx[q], 0], pts[idx[q], 1], rng[idx[q]]
        out = np.empty(n_ok, np.bool_)
        blocked(p, rr, half_width, a, b, owner, view_xy, gate, out)
        for q in range(n_ok):
            if out[q]:
                vis[idx[q]] = False
    near_any(pts, view_xy, g2, seen)
    near_along_any(pts[:m], own_xy, los, r, along_gate, range_tol, cross_tol, near)


@njit(cache=True, error_model="numpy")
def evidence_counts(
    pts: np.ndarray,
    rng: np.ndarray,
    ok: np.ndarray,
    half_width: float,
    a: np.ndarray,
    b: np.ndarray,
    owner: np.ndarray,
    view_xy: np.ndarray,
    gate: float,
    g2: float,
    m: int,
    own_xy: np.ndarray,
    los: np.ndarray,
    r: np.ndarray,
    along_gate: float,
    range_tol: float,
    cross_tol: float,
    vis: np.ndarray,
    seen: np.ndarray,
    near: np.ndarray,
    src: np.ndarray,
    contra: np.ndarray,
    counts: np.ndarray,
) -> bool:  # pragma: no cover - compiled
    """:func:`evidence`, then what the screen makes of the senders' points: ``contra``, the points the ego
    contradicts (``vis & ~seen & ~near`` of the first ``m``), and ``counts`` (2, G), zeros on entry, per sender
    ``src`` the points confirmed (``near``) and contradicted, as ``np.bincount`` counts them (in floats).
    False (``contra`` and ``counts`` unwritten): a negative sender (the numpy path counts, or raises)."""
    evidence(pts, rng, ok, half_width, a, b, owner, view_xy, gate, g2, m, own_xy, los, r, along_gate, range_tol,
             cross_tol, vis, seen, near)  # fmt: skip
    for i in range(m):
        if src[i] < 0:
            return False
    for i in range(m):
        c = vis[i] and not seen[i] and not near[i]
        contra[i] = c
        if near[i]:
            counts[0, src[i]] += 1.0
        if c:
            counts[1, src[i]] += 1.0
    return True


@njit(cache=True, error_model="numpy")
def evidence_rows(
    pos: np.ndarray,
    claimed: np.ndarray,
    to_local: bool,
    x0: float,
    y0: float,
    c: float,
    s: float,
    src: np.ndarray,
    ids: np.ndarray,
    buf: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """The rows the trust evidence measures, in one (2M + S, 2) buffer ``buf`` for one ``np.hypot``: the
    senders' points ``pos[:, :2]`` (M), their claimed positions (S, sender ``ids[k]``; ``claimed`` in the ego
    frame, or with ``to_local`` in the world frame, brought into the ego frame, pose ``(x0, y0)``, yaw's
    cosine ``c`` and sine ``s``, by :func:`~refpts_env.geometry.world_to_local_xy`'s operations), then each
    point's line of sight, the point minus its sender's claimed position (:func:`~refpts_env.fusion.trust.
    _origins`' gather, then ``xy - origin``; NaN where the sender claimed none).

    Returns:
        The largest sender id of the points and claims (-1: none), or -2 (``buf`` partly written) where a
        sender id is negative or repeated (the numpy path decides).
    """
    m, n_s = pos.shape[0], claimed.shape[0]
    top = -1
    for i in range(m):
        if src[i] < 0:
            return -2
        top = max(top, src[i])
    for k in range(n_s):
        if ids[k] < 0:
            return -2
        top = max(top, ids[k])
    at = np.full(top + 1, -1, np.int64)  # sender id -> its row of the claims
    for k in range(n_s):
        if at[ids[k]] >= 0:
            return -2
        at[ids[k]] = k
    ms = -s
    for k in range(n_s):
        if to_local:
            dx, dy = claimed[k, 0] - x0, claimed[k, 1] - y0
            buf[m + k, 0], buf[m + k, 1] = c * dx + s * dy, ms * dx + c * dy
        else:
            buf[m + k, 0], buf[m + k, 1] = claimed[k, 0], claimed[k, 1]
    for i in range(m):
        x, y = pos[i, 0], pos[i, 1]
        buf[i, 0], buf[i, 1] = x, y
        k = at[src[i]]
        ox, oy = (buf[m + k, 0], buf[m + k, 1]) if k >= 0 else (np.nan, np.nan)
        buf[m + n_s + i, 0], buf[m + n_s + i, 1] = x - ox, y - oy
    return top


@njit(cache=True, error_model="numpy")
def screen_evidence(
    buf: np.ndarray,
    h: np.ndarray,
    m: int,
    ok: np.ndarray,
    range_mode: int,
    range_m: float,
    certain_m: float,
    half_width: float,
    a: np.ndarray,
    b: np.ndarray,
    owner: np.ndarray,
    build: bool,
    box_pos: np.ndarray,
    box_cos: np.ndarray,
    box_sin: np.ndarray,
    box_size: np.ndarray,
    view_xy: np.ndarray,
    gate: float,
    own_xy: np.ndarray,
    along_gate: float,
    range_tol: float,
    cross_tol: float,
    src: np.ndarray,
    ids: np.ndarray,
    fresh: np.ndarray,
    contra: np.ndarray,
    counts: np.ndarray,
) -> bool:  # pragma: no cover - compiled
    """The trust evidence of one frame from :func:`evidence_rows`' buffer ``buf`` and its ``np.hypot`` ``h``:
    the clear view (``range_mode`` 0: ``ok`` as given; 1: computed here as a full-circle region's
    ``rng <= range_m``, then ``rng < certain_m`` and ``rng > 0.5``; 2: ``ok``, the region's test, then those two
    range tests), :func:`evidence_counts` of the M points and S claims, then each
    sender's claimed position where the ego has a clear view and its claim is ``fresh``: confirmed if seen,
    else contradicted (``counts[0 | 1, ids[k]]``).

    ``a``, ``b``, ``owner`` (starts, ends, owners) are the blocking segments; with ``build`` they are buffers
    (4N rows) that are filled here from the own boxes (``box_*``: centres, yaw's cosine and sine, sizes) where a
    ray test needs them. ``gate``: the view's gate; ``along_gate``, ``range_tol``, ``cross_tol``: the ellipses'.
    (Flat arguments: the dispatcher types a tuple far slower than an array.)

    Returns:
        Whether the edges were built (then they are the view's segments).
    """
    ms = buf.shape[0] - m
    pts, rng = buf[:ms], h[:ms]
    if range_mode == 1:
        for i in range(ms):
            ok[i] = rng[i] <= range_m and rng[i] < certain_m and rng[i] > 0.5
    elif range_mode == 2:  # (EgoView._ranged's "inside & (rng < certain) & (rng > 0.5)")
        for i in range(ms):
            ok[i] = ok[i] and rng[i] < certain_m and rng[i] > 0.5
    built = False
    if build:
        n_ok = 0
        for i in range(ms):
            n_ok += ok[i]
        if n_ok:
            fill_box_edges(box_pos, box_cos, box_sin, box_size, a, b)
            for k in range(owner.shape[0]):
                owner[k] = k // 4
            built = True
        else:  # no ray to test: no edges (the view builds them when asked)
            a, b, owner = a[:0], b[:0], owner[:0]
    vis, seen, near = np.empty(ms, np.bool_), np.empty(ms, np.bool_), np.empty(m, np.bool_)
    evidence_counts(
        pts, rng, ok, half_width, a, b, owner, view_xy, gate, gate * gate, m, own_xy, buf[ms:], h[ms:], along_gate,
        range_tol, cross_tol, vis, seen, near, src, contra, counts,
    )  # fmt: skip
    for k in range(ids.shape[0]):  # the sender itself: where the ego should see it, does it?
        if vis[m + k] and fresh[k]:
            counts[0 if seen[m + k] else 1, ids[k]] += 1.0
    return built


@njit(cache=True, error_model="numpy")
def screen_all_around(
    pos: np.ndarray,
    claimed: np.ndarray,
    to_local: bool,
    x0: float,
    y0: float,
    c: float,
    s: float,
    range_m: float,
    certain_m: float,
    half_width: float,
    a: np.ndarray,
    b: np.ndarray,
    owner: np.ndarray,
    build: bool,
    box_pos: np.ndarray,
    box_cos: np.ndarray,
    box_sin: np.ndarray,
    box_size: np.ndarray,
    view_xy: np.ndarray,
    gate: float,
    own_xy: np.ndarray,
    along_gate: float,
    range_tol: float,
    cross_tol: float,
    src: np.ndarray,
    ids: np.ndarray,
    fresh: np.ndarray,
    contra: np.ndarray,
) -> tuple[int, bool, np.ndarray]:  # pragma: no cover - compiled
    """:func:`evidence_rows`, the ``np.hypot`` of its rows and :func:`screen_evidence` of a full-circle region
    (``range_mode`` 1) in one call (the arguments are theirs): ``(top, built, counts)``, ``counts`` the
    ``(2, max(top, 0) + 1)`` sums; ``top`` < -1 where :func:`evidence_rows` declines (nothing else done)."""
    m = pos.shape[0]
    ms = m + claimed.shape[0]
    buf = np.empty((ms + m, 2))
    top = evidence_rows(pos, claimed, to_local, x0, y0, c, s, src, ids, buf)
    if top < -1:
        return top, False, np.zeros((2, 0))
    h = np.empty(ms + m)
    for i in range(ms + m):  # (the ranges and lengths of sight: numpy's np.hypot of the two columns)
        h[i] = np.hypot(buf[i, 0], buf[i, 1])
    counts = np.zeros((2, max(top, 0) + 1))
    built = screen_evidence(
        buf, h, m, np.empty(ms, np.bool_), 1, range_m, certain_m, half_width, a, b, owner, build, box_pos, box_cos,
        box_sin, box_size, view_xy, gate, own_xy, along_gate, range_tol, cross_tol, src, ids, fresh, contra, counts,
    )  # fmt: skip
    return top, built, counts


@njit(cache=True, error_model="numpy")
def screen_keep(
    drop: np.ndarray, contra: np.ndarray, group: np.ndarray, standing: np.ndarray, keep: np.ndarray, counts: np.ndarray
) -> tuple[int, int]:  # pragma: no cover - compiled
    """The rows the screen keeps: not dropped by the sender checks (``drop``), nor by their sender's standing
    (``standing[group[i]]``: 1 quarantined, every row dropped; 2 on probation, the rows the ego contradicts,
    ``contra``, dropped; 0 neither). Writes the kept rows, ascending, into ``keep`` and each group's count of
    them into ``counts`` (``np.bincount``'s).

    Returns:
        ``(n, n_los)``: how many rows are kept and how many the standing dropped (of those the sender checks
        kept), or ``(-1, 0)`` where a group is not an index of ``standing`` (the numpy path decides).
    """
    n_g = standing.shape[0]
    for i in range(group.shape[0]):
        if group[i] < 0 or group[i] >= n_g:
            return -1, 0
    counts[:] = 0
    n = 0
    n_los = 0
    for i in range(drop.shape[0]):
        if drop[i]:
            continue
        g = group[i]
        if standing[g] == 1 or (standing[g] == 2 and contra[i]):
            n_los += 1
            continue
        keep[n] = i
        counts[g] += 1
        n += 1
    return n, n_los


@njit(cache=True, error_model="numpy")
def group_sources(src: np.ndarray, group: np.ndarray, sizes: np.ndarray, out: np.ndarray) -> int:
    """:func:`~refpts_env.fusion.trust._group_sources`: ``out[k]``, the sender ``src`` of group k's first row
    (the rows come group by group, ``sizes`` of them), then whether every row's sender is its group's.

    Returns:
        0: they are (``out`` holds the groups' senders); 1: some row names another sender; 2: a first row or
        a group is not an index of the rows or groups (the numpy path decides, or raises).
    """
    m, n_g = src.shape[0], sizes.shape[0]
    if group.shape[0] != m:
        return 2
    start = 0
    for k in range(n_g):
        if start < 0 or start >= m:
            return 2
        out[k] = src[start]
        start += sizes[k]
    for i in range(m):
        g = group[i]
        if g < 0 or g >= n_g:
            return 2
    for i in range(m):
        if out[group[i]] != src[i]:
            return 1
    return 0


@njit(cache=True, error_model="numpy")
def sender_verdicts(flat: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """The F2MD sender checks of :meth:`~refpts_env.fusion.trust.MisbehaviourScreen._sender_checks` for all
    senders at once. ``flat``: the limits (``max_range``, ``max_age``, ``v_max``, ``pos_tol``, the heading change
    ``limit`` in radians), the ego's position ``(ex, ey)``, then per sender ``(x, y, yaw, t, x0, y0, yaw0, t0)``:
    the claimed pose and time, the reference pose and time (NaN where none). ``out[k, 0]``: farther than
    ``max_range`` from the ego; ``out[k, 1]``: with a reference at most ``max_age`` old (``0 < t - t0 <= max_age``),
    moved more than ``v_max dt + pos_tol`` or turned (``wrap_angle``'s ``pi - (pi - d) % 2 pi``, Python's float
    ``%``) more than ``limit``."""
    max_range, max_age, v_max, pos_tol, limit, ex, ey = flat[0], flat[1], flat[2], flat[3], flat[4], flat[5], flat[6]
    two_pi = 2.0 * np.pi
    for k in range(out.shape[0]):
        r = 7 + 8 * k
        x, y, yaw, t = flat[r], flat[r + 1], flat[r + 2], flat[r + 3]
        out[k, 0] = np.hypot(x - ex, y - ey) > max_range
        dt = t - flat[r + 7]
        jump = False
        if dt > 0.0 and dt <= max_age:
            moved = np.hypot(x - flat[r + 4], y - flat[r + 5]) > v_max * dt + pos_tol
            turn = abs(np.pi - (np.pi - (yaw - flat[r + 6])) % two_pi)
            jump = moved or turn > limit
        out[k, 1] = jump
