"""Compiled (numba) kernels of :func:`refpts_env.geometry.wrap_angle`'s common case and the frame transforms.

Imported lazily through :func:`refpts_env.kernels.geometry_kernels`; without numba the numpy path runs.
Element by element it does the numpy path's operations, each rounded once (no fastmath): ``b = pi - a``,
then ``pi - (b + 2 pi)``, ``pi - b`` or ``pi - (b - 2 pi)`` (``tests/test_types_geometry.py`` compares them).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_FOUR_PI = 2.0 * _TWO_PI


@njit(cache=True, error_model="numpy")
def wrap(a: np.ndarray, out: np.ndarray) -> bool:  # pragma: no cover - compiled
    """``out = pi - (pi - a) mod 2 pi`` where every ``b = pi - a`` lies in ``[-2 pi, 4 pi)``; False (``out``
    unspecified) where some does not (or is NaN): the caller then takes ``np.mod``."""
    n = a.shape[0]
    for i in range(n):
        b = _PI - a[i]
        if not (b >= -_TWO_PI and b < _FOUR_PI):
            return False
        out[i] = b
    for i in range(n):
        b = out[i]
        if b < 0.0:
            out[i] = _PI - (b + _TWO_PI)
        elif b >= _TWO_PI:
            out[i] = _PI - (b - _TWO_PI)
        else:
            out[i] = _PI - b
    return True


@njit(cache=True, error_model="numpy")
def to_local(xy: np.ndarray, x0: float, y0: float, c: float, s: float) -> np.ndarray:  # pragma: no cover - compiled
    """(N, 2) ``(c dx + s dy, -s dx + c dy)`` of ``(dx, dy) = xy[:, :2] - (x0, y0)``: world_to_local_xy's operations."""
    n = xy.shape[0]
    out = np.empty((n, 2))
    ms = -s
    for i in range(n):
        dx = xy[i, 0] - x0
        dy = xy[i, 1] - y0
        out[i, 0] = c * dx + s * dy
        out[i, 1] = ms * dx + c * dy
    return out


@njit(cache=True, error_model="numpy")
def to_world(xy: np.ndarray, x0: float, y0: float, c: float, s: float) -> np.ndarray:  # pragma: no cover - compiled
    """(N, 2) ``((x0 + c x) - s y, (y0 + s x) + c y)``: local_to_world_xy's operations (``x0 = y0 = 0``
    after the rotation alone would add zeros: rotate_xy has its own kernel)."""
    n = xy.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        x, y = xy[i, 0], xy[i, 1]
        out[i, 0] = (x0 + c * x) - s * y
        out[i, 1] = (y0 + s * x) + c * y
    return out


@njit(cache=True, error_model="numpy")
def rotate(v: np.ndarray, c: float, s: float) -> np.ndarray:  # pragma: no cover - compiled
    """(N, 2) ``(c x - s y, s x + c y)``: rotate_xy's operations."""
    n = v.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        x, y = v[i, 0], v[i, 1]
        out[i, 0] = c * x - s * y
        out[i, 1] = s * x + c * y
    return out


@njit(cache=True, error_model="numpy")
def objects_to_world(
    pos: np.ndarray,
    vel: np.ndarray,
    yaw: np.ndarray,
    x0: float,
    y0: float,
    z0: float,
    c: float,
    s: float,
    yaw0: float,
    out_pos: np.ndarray,
    out_vel: np.ndarray,
    out_yaw: np.ndarray,
) -> bool:  # pragma: no cover - compiled
    """objects_to_world's three transforms in one pass: :func:`to_world` of the positions (the height plus
    ``z0``), :func:`rotate` of the velocities and :func:`wrap` of ``yaw + yaw0``; False (outputs unspecified)
    where a wrapped yaw needs ``np.mod`` (see :func:`wrap`): the caller then takes the separate transforms."""
    n = pos.shape[0]
    for i in range(n):
        b = _PI - (yaw[i] + yaw0)
        if not (b >= -_TWO_PI and b < _FOUR_PI):
            return False
        if b < 0.0:
            out_yaw[i] = _PI - (b + _TWO_PI)
        elif b >= _TWO_PI:
            out_yaw[i] = _PI - (b - _TWO_PI)
        else:
            out_yaw[i] = _PI - b
    for i in range(n):
        x, y = pos[i, 0], pos[i, 1]
        out_pos[i, 0] = (x0 + c * x) - s * y
        out_pos[i, 1] = (y0 + s * x) + c * y
        out_pos[i, 2] = pos[i, 2] + z0
        vx, vy = vel[i, 0], vel[i, 1]
        out_vel[i, 0] = c * vx - s * vy
        out_vel[i, 1] = s * vx + c * vy
    return True
