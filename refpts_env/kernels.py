"""Lazy access to the compiled kernels (numba): the codec's (:mod:`refpts_env.comm._kernels`), the radio's
(:mod:`refpts_env.comm._radio_kernels`), the channel scheduler's (:mod:`refpts_env.comm._scheduler_kernels`),
the trust screen's (:mod:`refpts_env.fusion._trust_kernels`) and the tracker's
(:mod:`refpts_env.tracking._kernels`: Kalman filter, dense gate, bookkeeping).

Importing ``refpts_env`` never loads numba: a kernels' module is imported on first use, and without numba
its loader returns None and the numpy implementations (the kernels' references) run.
"""

from __future__ import annotations

import functools
import importlib
from types import ModuleType

import numpy as np


def _compiled(module: str) -> ModuleType | None:
    """The kernels' module, or None where it cannot be imported (numba missing)."""
    try:
        return importlib.import_module(module)
    except ImportError:
        return None


@functools.cache
def codec_kernels() -> ModuleType | None:
    """The compiled codec record kernels, or None without numba."""
    return _compiled("refpts_env.comm._kernels")


@functools.cache
def radio_kernels() -> ModuleType | None:
    """The compiled radio kernels, or None without numba."""
    return _compiled("refpts_env.comm._radio_kernels")


@functools.cache
def scheduler_kernels() -> ModuleType | None:
    """The compiled round-robin walk of the channel's scheduler, or None without numba."""
    return _compiled("refpts_env.comm._scheduler_kernels")


@functools.cache
def trust_kernels() -> ModuleType | None:
    """The compiled clear-view kernel, or None without numba."""
    return _compiled("refpts_env.fusion._trust_kernels")


@functools.cache
def prepare_kernels() -> ModuleType | None:
    """Fusion's compiled screening, checks (a) and (b) and alignment of received points
    (:mod:`refpts_env.fusion._prepare_kernels`), or None without numba."""
    return _compiled("refpts_env.fusion._prepare_kernels")


@functools.cache
def kalman_kernels() -> ModuleType | None:
    """The tracker's compiled kernels (Kalman predict and update, dense gate, bookkeeping), or None without numba."""
    return _compiled("refpts_env.tracking._kernels")


def f64(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous float64 array (the one layout the kernels are compiled for; no copy if it is)."""
    return np.ascontiguousarray(a, dtype=np.float64)
