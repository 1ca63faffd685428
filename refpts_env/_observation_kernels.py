"""Compiled (numba) kernels of the observation's object table (:func:`refpts_env.observation.object_table`).

Imported lazily through :func:`refpts_env.kernels.observation_kernels`; without numba the numpy path runs
(the kernels' reference, ``tests/test_glue_equivalence.py`` compares them). Element by element they do the
numpy path's float64 operations in its order, each rounded once (no fastmath, no fused multiply-add); the
cosines, sines and distances (``np.hypot``) come in from numpy. Values are stored into the float32 table
by the same round-to-nearest cast as numpy's assignment.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_FOUR_PI = 2.0 * _TWO_PI


@njit(cache=True, error_model="numpy")
def to_local(
    pos: np.ndarray, x0: float, y0: float, c: float, s: float, x: np.ndarray, y: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``x = c dx + s dy``, ``y = -s dx + c dy`` of ``(dx, dy) = pos[:, :2] - (x0, y0)`` (the table's frame)."""
    ms = -s
    for i in range(pos.shape[0]):
        dx = pos[i, 0] - x0
        dy = pos[i, 1] - y0
        x[i] = c * dx + s * dy
        y[i] = ms * dx + c * dy


@njit(cache=True, error_model="numpy")
def fill_table(
    x: np.ndarray,
    y: np.ndarray,
    d: np.ndarray,
    vel: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
    score: np.ndarray,
    cls: np.ndarray,
    age: np.ndarray,
    has_score: bool,
    has_age: bool,
    range_m: float,
    cv: float,
    sv: float,
    pose_yaw: float,
    table: np.ndarray,
    mask: np.ndarray,
) -> int:  # pragma: no cover - compiled
    """Rows with ``d <= range_m``, nearest first (ties in row order: a stable sort), the first
    ``table.shape[0]`` of them written into ``table`` and flagged in ``mask``; the number of rows written,
    or -1 (``table`` and ``mask`` then untouched) where a kept row's relative yaw needs ``np.mod`` (``b = pi
    - (yaw - pose_yaw)`` outside ``[-2 pi, 4 pi)`` or NaN): the caller then takes the numpy path.

    Columns: x, y, the velocity rotated by ``(cv, sv)``, length, width, the wrapped relative yaw, the
    score (1 without ``has_score``), the class code and the track age (0 without ``has_age``).
    """
    n = d.shape[0]
    keep = np.empty(n, np.int64)
    k = 0
    for i in range(n):
        if d[i] <= range_m:
            # Insertion after every kept row at most as far: the order of a stable argsort.
            j = k
            while j > 0 and d[keep[j - 1]] > d[i]:
                keep[j] = keep[j - 1]
                j -= 1
            keep[j] = i
            k += 1
    m = min(k, table.shape[0])
    for r in range(m):
        b = _PI - (yaw[keep[r]] - pose_yaw)
        if not (b >= -_TWO_PI and b < _FOUR_PI):
            return -1
    for r in range(m):
        i = keep[r]
        table[r, 0] = x[i]
        table[r, 1] = y[i]
        vx, vy = vel[i, 0], vel[i, 1]
        table[r, 2] = cv * vx - sv * vy
        table[r, 3] = sv * vx + cv * vy
        table[r, 4] = size[i, 0]
        table[r, 5] = size[i, 1]
        b = _PI - (yaw[i] - pose_yaw)
        if b < 0.0:
            table[r, 6] = _PI - (b + _TWO_PI)
        elif b >= _TWO_PI:
            table[r, 6] = _PI - (b - _TWO_PI)
        else:
            table[r, 6] = _PI - b
        table[r, 7] = score[i] if has_score else 1.0
        table[r, 8] = cls[i]
        if has_age:
            table[r, 9] = age[i]
        mask[r] = 1
    return m
