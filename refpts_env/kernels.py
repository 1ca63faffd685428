"""Lazy access to the compiled kernels (numba): the radio's (:mod:`refpts_env.comm._radio_kernels`), the
trust screen's (:mod:`refpts_env.fusion._trust_kernels`) and the Kalman filter's
(:mod:`refpts_env.tracking._kernels`).

Importing ``refpts_env`` never loads numba: a kernels' module is imported on first use, and without numba
its loader returns None and the numpy implementations (the kernels' references) run.
"""

from __future__ import annotations

import functools
from types import ModuleType

import numpy as np


@functools.cache
def radio_kernels() -> ModuleType | None:
    """The compiled radio kernels, or None without numba."""
    try:
        from refpts_env.comm import _radio_kernels
    except ImportError:
        return None
    return _radio_kernels


@functools.cache
def trust_kernels() -> ModuleType | None:
    """The compiled clear-view kernel, or None without numba."""
    try:
        from refpts_env.fusion import _trust_kernels
    except ImportError:
        return None
    return _trust_kernels


@functools.cache
def kalman_kernels() -> ModuleType | None:
    """The compiled Kalman predict and update, or None without numba."""
    try:
        from refpts_env.tracking import _kernels
    except ImportError:
        return None
    return _kernels


def f64(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous float64 array (the one layout the kernels are compiled for; no copy if it is)."""
    return np.ascontiguousarray(a, dtype=np.float64)
