"""Compiled (numba) kernel of :func:`refpts_env.geometry.wrap_angle`'s common case.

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
