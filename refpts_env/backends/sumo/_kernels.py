"""Compiled (numba) kernels of :func:`refpts_env.backends.sumo.readout.read_boxes`'s arithmetic.

Imported lazily through :func:`refpts_env.kernels.sumo_kernels`; without numba the numpy code runs. Element by
element they do the numpy code's operations in its order, each rounded once (no fastmath, so no fused
multiply-add): :func:`compass_to_yaw` is ``wrap_angle(np.radians(90 - ang))`` (numpy's ``radians`` is the
product with the double ``pi / 180``; the wrap is :mod:`refpts_env._geometry_kernels`' ``wrap``), and
:func:`centre_and_velocity` the box centre and velocity from the front bumper, yaw's cosine and sine
(computed in numpy: transcendental) and the speed. ``tests/test_backend_sumo.py`` compares them.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from refpts_env._geometry_kernels import wrap

_DEG2RAD = math.pi / 180.0


@njit(cache=True, error_model="numpy")
def compass_to_yaw(ang: np.ndarray, out: np.ndarray) -> bool:  # pragma: no cover - compiled
    """``out = wrap_angle(radians(90 - ang))`` where every ``b = pi - radians(90 - ang)`` lies in
    ``[-2 pi, 4 pi)`` (any finite compass angle within +-630 degrees); False (``out`` unspecified) where some
    does not (or is NaN): the caller then takes the numpy path."""
    for i in range(ang.shape[0]):
        out[i] = (90.0 - ang[i]) * _DEG2RAD
    return wrap(out, out)  # reads each element before it writes it


@njit(cache=True, error_model="numpy")
def centre_and_velocity(
    xyz: np.ndarray, size: np.ndarray, c: np.ndarray, s: np.ndarray, spd: np.ndarray, pos: np.ndarray, vel: np.ndarray
) -> None:  # pragma: no cover - compiled
    """``pos = xyz - (0.5 length c, 0.5 length s, -0.5 height)`` and ``vel = (spd c, spd s)`` row by row."""
    for i in range(xyz.shape[0]):
        half = 0.5 * size[i, 0]
        pos[i, 0] = xyz[i, 0] - half * c[i]
        pos[i, 1] = xyz[i, 1] - half * s[i]
        pos[i, 2] = xyz[i, 2] + 0.5 * size[i, 2]
        vel[i, 0] = spd[i] * c[i]
        vel[i, 1] = spd[i] * s[i]
