"""Compiled (numba) kernels of perception: the occlusion ray test of :mod:`refpts_env.perception.visibility`.

Imported lazily through :func:`refpts_env.kernels.perception_kernels`; without numba the numpy path runs.
Pair by pair and ray by ray the kernels do the numpy path's operations in its order, each rounded once (numba's
defaults: no fastmath, no fused multiply-add), with numpy's NaN rules (``fmin``/``fmax`` skip a NaN,
``maximum`` keeps it, a comparison with NaN is false). The transcendental inputs (the boxes' angular extents,
the rays' and the boxes' cosines and sines) are computed by numpy and passed in, so both paths give the same
bits (``tests/test_speed_equivalence.py`` compares them).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_TWO_PI = 2.0 * np.pi
_INV_TWO_PI = 1.0 / _TWO_PI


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
def rays_blocked(
    x: np.ndarray,
    y: np.ndarray,
    yc: np.ndarray,
    ys: np.ndarray,
    hl: np.ndarray,
    hw: np.ndarray,
    cen: np.ndarray,
    half: np.ndarray,
    near: np.ndarray,
    far: np.ndarray,
    starts: np.ndarray,
    targets: np.ndarray,
    target_group: np.ndarray,
    rc: np.ndarray,
    rs: np.ndarray,
    blocked: np.ndarray,
    own: np.ndarray,
) -> None:  # pragma: no cover - compiled
    """The candidate pairs and ray tests of ``visible_fraction_grouped`` (``_rays_blocked``), target by target.

    Box ``b`` of target ``t``'s scene is a candidate occluder when it is not the target, their angular extents
    overlap (``|wrap(cen[t] - cen[b])| < half[t] + half[b]``) and it can be nearer (``near[b] < far[t]``,
    ``near = dist - rad``, ``far = dist + rad``). ``own[t, k]`` gets ray ``(t, k)``'s entry into the target,
    ``blocked[t, k]`` whether a candidate's entry is nearer (both (T, K), ``blocked`` all False on entry).
    """
    n_k = rc.shape[1]
    for t in range(targets.shape[0]):
        tb = targets[t]
        g = target_group[t]
        bx, by, byc, bys, bhl, bhw = x[tb], y[tb], yc[tb], ys[tb], hl[tb], hw[tb]
        for k in range(n_k):
            own[t, k] = _entry(rc[t, k], rs[t, k], bx, by, byc, bys, bhl, bhw)
        ct, ht, ft = cen[tb], half[tb], far[tb]
        for b in range(starts[g], starts[g + 1]):
            if b == tb:
                continue
            d = ct - cen[b]
            w = d - _TWO_PI * np.rint(d * _INV_TWO_PI)
            if not (abs(w) < ht + half[b] and near[b] < ft):
                continue
            ox, oy, oyc, oys, ohl, ohw = x[b], y[b], yc[b], ys[b], hl[b], hw[b]
            for k in range(n_k):
                if not blocked[t, k] and _entry(rc[t, k], rs[t, k], ox, oy, oyc, oys, ohl, ohw) < own[t, k]:
                    blocked[t, k] = True
