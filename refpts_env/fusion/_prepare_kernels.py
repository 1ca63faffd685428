"""Compiled (numba) kernels of fusion's steps 1-2 (:func:`refpts_env.fusion.prepare.prepare_senders`).

Imported lazily through :func:`refpts_env.kernels.prepare_kernels`; without numba the numpy path runs and is
the reference. Row by row the kernels do the numpy path's operations, each rounded once (no fastmath, no
fused multiply-add): :func:`screen` the invalid rows (:func:`~refpts_env.fusion.prepare.valid_rows`), check
(a) (:func:`~refpts_env.fusion.plausibility.range_violation`), the world-frame rows and the speed test of
check (b) (:meth:`~refpts_env.fusion.plausibility.SenderHistory.check`; the rest of check (b) is in
:mod:`~refpts_env.fusion._association_kernels`, with the matching it calls); :func:`align` the ego-frame
transform (:func:`~refpts_env.fusion.align.align_points`) and the self filter. The trigonometry comes in
computed by numpy. :func:`own_lag` brings the ego's own detections to the present
(:func:`~refpts_env.fusion.refpts.own_to_present`); :func:`own_rows` checks them and does that in one call.
Where the numpy path would call ``hypot`` (a norm within a relative 1e-9 of its limit) or ``np.mod`` (a heading
sum outside the range of ``wrap_angle``'s direct formula) the kernels say so and the caller runs the numpy path instead.
``tests/test_speed_equivalence.py`` compares both paths bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_TWO_PI = 2.0 * np.pi
#: ``fin``'s layout: parameters (n_classes, check_range, check_motion (0/1), the range's and the speed
#: limit's bounds of :func:`~refpts_env.fusion.plausibility.norm_bounds`, ego x, y, yaw, z, now, ego
#: velocity x, y, uses_velocity, uses_size, compensate_delay, self_filter (0/1), the self box's half length
#: and half width), then per message its pose x, y, yaw, z and ``measured_at``, then the angles of ``cs``
#: and ``sn``.
PAR = 20
#: ``ints``: per message its Fields bits (1: velocities, 2: sizes), then its rows, then its sender.
_VEL, _SIZE = 1, 2


@njit(cache=True, error_model="numpy")
def screen(
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray,
    cls: np.ndarray,
    fin: np.ndarray,
    cs: np.ndarray,
    sn: np.ndarray,
    ints: np.ndarray,
    keep: np.ndarray,
    sid: np.ndarray,
    wxy: np.ndarray,
    wv: np.ndarray,
    bad: np.ndarray,
    counts: np.ndarray,
) -> tuple:  # pragma: no cover - compiled
    """Rows that are valid and pass check (a); their world-frame positions and velocities and speed test.

    Args:
        pos, vel, size, yaw, score, cls: the messages' points, message by message (sender frames).
        fin, ints: parameters and messages (see :data:`PAR`); cs, sn: cos and sin of the senders' yaws
            (the first G entries).
        keep, sid, wxy, wv, bad: (N,), (N,), (N, 2), (N, 2), (N,) set in their first ``k`` rows: the input
            rows kept, their message, world-frame positions and velocities (with check b, else unset) and
            speed test (rows with velocities); counts: (G,) kept rows per message. (Filled here: arrays
            passed in cost less than arrays returned.)

    Returns:
        ``(k, n_invalid, n_range, near)``; ``near``: some norm needs ``hypot`` (use numpy).
    """
    n_msg = ints.shape[0] // 3
    n_classes = fin[0]
    check_range = fin[1] != 0.0
    check_motion = fin[2] != 0.0
    r_hi, r_lo, v_hi, v_lo = fin[3], fin[4], fin[5], fin[6]
    counts[:] = 0
    n_invalid = 0
    n_range = 0
    near = False
    i = 0
    k = 0
    for g in range(n_msg):
        mx, my, c, s = fin[PAR + 5 * g], fin[PAR + 5 * g + 1], cs[g], sn[g]
        has_vel = (ints[g] & _VEL) != 0
        for _ in range(ints[n_msg + g]):
            ok = (
                np.isfinite(pos[i, 0])
                and np.isfinite(pos[i, 1])
                and np.isfinite(pos[i, 2])
                and np.isfinite(vel[i, 0])
                and np.isfinite(vel[i, 1])
                and np.isfinite(size[i, 0])
                and np.isfinite(size[i, 1])
                and np.isfinite(size[i, 2])
                and np.isfinite(yaw[i])
                and np.isfinite(score[i])
                and score[i] >= 0.0
                and score[i] <= 1.0
                and cls[i] >= 0
                and cls[i] < n_classes
            )
            if not ok:
                n_invalid += 1
                i += 1
                continue
            x, y = pos[i, 0], pos[i, 1]
            if check_range:
                n2 = x * x + y * y
                if n2 > r_hi:
                    n_range += 1
                    i += 1
                    continue
                if n2 >= r_lo:
                    near = True
            keep[k] = i
            sid[k] = g
            bad[k] = False
            if check_motion:
                # world_rows: pose + R(yaw) p, R(yaw) v, with numpy's order of operations.
                wxy[k, 0] = mx + c * x - s * y
                wxy[k, 1] = my + s * x + c * y
                vx, vy = vel[i, 0], vel[i, 1]
                wvx = c * vx - s * vy
                wvy = s * vx + c * vy
                wv[k, 0] = wvx
                wv[k, 1] = wvy
                if has_vel:
                    v2 = wvx * wvx + wvy * wvy
                    if v2 > v_hi:
                        bad[k] = True
                    elif v2 >= v_lo:
                        near = True
            counts[g] += 1
            k += 1
            i += 1
    return k, n_invalid, n_range, near


@njit(cache=True, error_model="numpy")
def align(
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray,
    cls: np.ndarray,
    gt_id: np.ndarray,
    age: np.ndarray,
    rows: np.ndarray,
    sid: np.ndarray,
    drop: np.ndarray,
    fin: np.ndarray,
    cs: np.ndarray,
    sn: np.ndarray,
    ints: np.ndarray,
    default_size: np.ndarray,
    o_orig: np.ndarray,
    o_sid: np.ndarray,
    o_pos: np.ndarray,
    o_vel: np.ndarray,
    o_size: np.ndarray,
    o_yaw: np.ndarray,
    o_age: np.ndarray,
    o_src: np.ndarray,
    o_score: np.ndarray,
    o_cls: np.ndarray,
    o_gt: np.ndarray,
    counts: np.ndarray,
) -> tuple:  # pragma: no cover - compiled
    """The kept rows in the ego frame (``align_points``), less those the self filter rejects.

    Args:
        pos, vel, size, yaw, score, cls, gt_id, age: the messages' points (sender frames, all rows).
        rows: (K,) the rows in play, ascending; sid: (K,) their message; drop: (K,) rows rejected by
            check (b) (skipped).
        fin, ints: parameters and messages (see :data:`PAR`); cs, sn: (2 G + 1,) cos and sin of the
            senders' yaws, of the heading offsets ``yaw - ego yaw`` and of minus the ego's yaw.
        default_size: (C, 3) class-default sizes.
        o_orig, ..., o_gt: (K, ...) set in their first ``m`` rows: the input row and message of each row
            left and its ego-frame attributes (``source`` its sender); counts: (G,) rows per message.

    Returns:
        ``(m, n_self, wrap)``: ``n_self`` rows the self filter rejected; ``wrap``: some heading needs
        ``np.mod`` (use numpy).
    """
    k_in = rows.shape[0]
    n_msg = ints.shape[0] // 3
    ex, ey, eyaw, ez, now = fin[7], fin[8], fin[9], fin[10], fin[11]
    uses_vel = fin[14] != 0.0
    uses_size = fin[15] != 0.0
    compensate = fin[16] != 0.0
    self_filter = fin[17] != 0.0
    hl, hw = fin[18], fin[19]
    # relative_transform's rot2(-ego.yaw) = [[a, b], [c, d]]; rotate_xy(ego_vel, -ego.yaw) for the self filter.
    ca, sa = cs[2 * n_msg], sn[2 * n_msg]
    ra, rb, rc, rd = ca, -sa, sa, ca
    vlx = ca * fin[12] - sa * fin[13]
    vly = sa * fin[12] + ca * fin[13]
    counts[:] = 0
    n_self = 0
    wrap = False
    m = 0
    for j in range(k_in):
        if drop[j]:
            continue
        i = rows[j]
        g = sid[j]
        t = PAR + 5 * g
        dx, dy = fin[t] - ex, fin[t + 1] - ey
        t0 = ra * dx + rb * dy
        t1 = rc * dx + rd * dy
        cd, sd = cs[n_msg + g], sn[n_msg + g]
        r00, r01, r10, r11 = cd, -sd, sd, cd
        px, py = pos[i, 0], pos[i, 1]
        x = px * r00 + py * r01 + t0
        y = px * r10 + py * r11 + t1
        a_in = age[i]
        lag = (now - fin[t + 4]) + (a_in if (a_in > 0.0 or a_in != a_in) else 0.0)  # np.maximum(age, 0.0)
        vx = 0.0
        vy = 0.0
        if uses_vel and (ints[g] & _VEL) != 0:
            sx, sy = vel[i, 0], vel[i, 1]
            vx = sx * r00 + sy * r01
            vy = sx * r10 + sy * r11
            if compensate:
                x = x + vx * lag
                y = y + vy * lag
                lag = 0.0
        if self_filter:
            mm = lag if (lag > 0.0 or lag != lag) else 0.0
            bx = -mm * vlx
            by = -mm * vly
            if abs(x - bx) < hl and abs(y - by) < hw:
                n_self += 1
                continue
        o_pos[m, 0] = x
        o_pos[m, 1] = y
        o_pos[m, 2] = pos[i, 2] + (fin[t + 3] - ez)
        o_vel[m, 0] = vx
        o_vel[m, 1] = vy
        if uses_size and (ints[g] & _SIZE) != 0:
            o_size[m, 0] = size[i, 0]
            o_size[m, 1] = size[i, 1]
            o_size[m, 2] = size[i, 2]
            b = np.pi - (yaw[i] + (fin[t + 2] - eyaw))
            if b < 0.0:
                if b < -_TWO_PI:
                    wrap = True
                b = b + _TWO_PI
            elif b >= _TWO_PI:
                if b >= 2.0 * _TWO_PI:
                    wrap = True
                b = b - _TWO_PI
            elif b != b:
                wrap = True
            o_yaw[m] = np.pi - b
        else:
            c = cls[i]
            o_size[m, 0] = default_size[c, 0]
            o_size[m, 1] = default_size[c, 1]
            o_size[m, 2] = default_size[c, 2]
            o_yaw[m] = 0.0
        o_age[m] = lag
        o_src[m] = ints[2 * n_msg + g]
        o_score[m] = score[i]
        o_cls[m] = cls[i]
        o_gt[m] = gt_id[i]
        o_orig[m] = i
        o_sid[m] = g
        counts[g] += 1
        m += 1
    return m, n_self, wrap


@njit(cache=True, error_model="numpy")
def valid_rows(
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray,
    cls: np.ndarray,
    n_classes: int,
) -> tuple:  # pragma: no cover - compiled
    """:func:`~refpts_env.fusion.prepare.valid_rows`' row test in one pass: ``(status, ok)``.

    ``status`` 1: some row fails, ``ok`` is the numpy path's mask; 0: every row passes and no value
    exceeds 1e290 in magnitude, so the numpy path's sums cannot overflow and it answers None; 2: every
    row passes but huge values (the numpy path decides).
    """
    n = pos.shape[0]
    ok = np.ones(n, np.bool_)
    all_ok = True
    big = 0.0
    for i in range(n):
        good = True
        for c in range(3):
            v = pos[i, c]
            w = size[i, c]
            if not (np.isfinite(v) and np.isfinite(w)):
                good = False
            else:
                big = max(big, abs(v), abs(w))
        for c in range(2):
            v = vel[i, c]
            if not np.isfinite(v):
                good = False
            else:
                big = max(big, abs(v))
        v = yaw[i]
        if not np.isfinite(v):
            good = False
        else:
            big = max(big, abs(v))
        s = score[i]
        if not (np.isfinite(s) and s >= 0.0 and s <= 1.0 and cls[i] >= 0 and cls[i] < n_classes):
            good = False
        if not good:
            ok[i] = False
            all_ok = False
    if not all_ok:
        return 1, ok
    return (0 if big <= 1e290 else 2), ok


@njit(cache=True, error_model="numpy")
def norm_exceeds(x: np.ndarray, y: np.ndarray, hi: float, lo: float) -> tuple:  # pragma: no cover - compiled
    """:func:`~refpts_env.fusion.plausibility.norm_exceeds` by the squared norm: ``(out, near)``; ``near``: some
    element lies between the bounds (``hypot`` decides: use numpy)."""
    n = x.shape[0]
    out = np.zeros(n, np.bool_)
    near = False
    for i in range(n):
        n2 = x[i] * x[i] + y[i] * y[i]
        if n2 > hi:
            out[i] = True
        elif n2 >= lo:
            near = True
    return out, near


@njit(cache=True, error_model="numpy")
def own_lag(
    pos: np.ndarray, vel: np.ndarray, age: np.ndarray, has_vel: np.ndarray
) -> tuple:  # pragma: no cover - compiled
    """The ego's own detections brought to the present (``RefPtsFusion.fuse``'s delay step) in one pass:
    ``(status, pos, age)``.

    ``status`` 0: no row with a velocity lags (``age > 0``), nothing changes (``pos`` and ``age`` are the inputs:
    nothing allocated); 1: ``pos`` and ``age`` are the numpy path's ``pos[:, :2] + vel * lag``, ``pos[:, 2]`` and
    ``age - lag`` with ``lag = where(has_vel, maximum(age, 0), 0)``; 2: a row with a velocity has an age of -0.0
    (``np.maximum``'s sign of zero: the numpy path decides).
    """
    n = pos.shape[0]
    todo = False
    for i in range(n):
        if has_vel[i] and age[i] > 0.0:
            todo = True
    if not todo:
        return 0, pos, age
    out_pos = np.empty((n, 3))
    out_age = np.empty(n)
    for i in range(n):
        a = age[i]
        lag = 0.0
        if has_vel[i]:
            if a > 0.0:
                lag = a
            elif a == 0.0 and np.signbit(a):
                return 2, out_pos, out_age
        out_pos[i, 0] = pos[i, 0] + vel[i, 0] * lag
        out_pos[i, 1] = pos[i, 1] + vel[i, 1] * lag
        out_pos[i, 2] = pos[i, 2]
        out_age[i] = a - lag
    return 1, out_pos, out_age


@njit(cache=True, error_model="numpy")
def own_rows(
    pos: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray,
    cls: np.ndarray,
    age: np.ndarray,
    has_vel: np.ndarray,
    n_classes: int,
) -> tuple:  # pragma: no cover - compiled
    """:func:`valid_rows` of the ego's detections, then where it answers 0 (every row valid) :func:`own_lag`, in
    one call: ``(status, ok, lag, pos, age)``; ``status`` and ``ok`` are :func:`valid_rows`' answer, ``lag``,
    ``pos`` and ``age`` :func:`own_lag`'s (``lag`` 2 and the inputs where ``status`` is not 0)."""
    status, ok = valid_rows(pos, vel, size, yaw, score, cls, n_classes)
    if status != 0:
        return status, ok, 2, pos, age
    lag, out_pos, out_age = own_lag(pos, vel, age, has_vel)
    return status, ok, lag, out_pos, out_age


@njit(cache=True, error_model="numpy")
def in_region(
    theta: np.ndarray, rng: np.ndarray, range_m: float, mount: float, half_fov: float, out: np.ndarray
) -> bool:  # pragma: no cover - compiled
    """:meth:`~refpts_env.fusion.align.VisibleRegion.contains_ranged`'s test after numpy's bearings ``theta``
    (``arctan2(y, x)``): ``out = (rng <= range_m) & (|wrap_angle(theta - mount)| <= half_fov)``.

    ``wrap_angle``'s direct formula (``pi - b`` shifted by ``2 pi``, ``b = pi - (theta - mount)``), exact where
    every ``b`` lies in ``[-2 pi, 4 pi)``; False (``out`` unspecified) where some does not or is NaN: the
    caller then takes the numpy path (``np.mod``).
    """
    n = theta.shape[0]
    for i in range(n):
        b = np.pi - (theta[i] - mount)
        if not (b >= -_TWO_PI and b < 2.0 * _TWO_PI):
            return False
    for i in range(n):
        b = np.pi - (theta[i] - mount)
        if b < 0.0:
            w = np.pi - (b + _TWO_PI)
        elif b >= _TWO_PI:
            w = np.pi - (b - _TWO_PI)
        else:
            w = np.pi - b
        out[i] = rng[i] <= range_m and abs(w) <= half_fov
    return True
