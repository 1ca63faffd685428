"""Lazy access to the compiled kernels (numba), one loader per module:

* :mod:`refpts_env._geometry_kernels`: angle wrapping and the planar frame transforms;
* :mod:`refpts_env._observation_kernels`: the observation's object table;
  :mod:`refpts_env.metrics._kernels`: the lead's time to collision and the detection metrics' greedy match;
* :mod:`refpts_env.perception._kernels`: the batched detection's steps and the occlusion rays;
* :mod:`refpts_env.comm._kernels`: the codec's records; :mod:`refpts_env.comm._radio_kernels`: the radio's
  geometry and contention; :mod:`refpts_env.comm._scheduler_kernels`: the channel scheduler's walk and sized
  payloads' fragments;
* :mod:`refpts_env.fusion._prepare_kernels`: the received points' screening, check (a), check (b)'s speed test,
  alignment and the ego's own detections' checks and delay compensation;
  :mod:`refpts_env.fusion._trust_kernels`: the trust screen (the claims' transform, clear view, near-detection
  tests, box edges, the evidence counts, the kept rows and the groups' senders);
  :mod:`refpts_env.fusion._neighbor_kernels`: small radius queries; :mod:`refpts_env.fusion._association_kernels`:
  the association's common cases (the pair gate with its matching, check (b)'s motion pairs, lone pairs, stars,
  tiny blocks, the hard rest's dense matrix); :mod:`refpts_env.fusion._candidate_kernels`: the clustering, the
  merge of matched pairs and the candidates;
* :mod:`refpts_env.tracking._kernels`: the tracker's Kalman filter, dense gate, packed state and report;
* :mod:`refpts_env.backends.sumo._kernels`: the SUMO readout's heading conversion and box centres.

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
def geometry_kernels() -> ModuleType | None:
    """The compiled angle wrapping, or None without numba."""
    return _compiled("refpts_env._geometry_kernels")


@functools.cache
def observation_kernels() -> ModuleType | None:
    """The compiled object table of the observation, or None without numba."""
    return _compiled("refpts_env._observation_kernels")


@functools.cache
def metrics_kernels() -> ModuleType | None:
    """The compiled time to collision and greedy match of the metrics, or None without numba."""
    return _compiled("refpts_env.metrics._kernels")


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
    """The compiled kernels of the trust screen, or None without numba."""
    return _compiled("refpts_env.fusion._trust_kernels")


@functools.cache
def candidate_kernels() -> ModuleType | None:
    """The compiled aggregation of the fusion's candidates, or None without numba."""
    return _compiled("refpts_env.fusion._candidate_kernels")


@functools.cache
def association_kernels() -> ModuleType | None:
    """The compiled lone-pairs case of the fusion's association, or None without numba."""
    return _compiled("refpts_env.fusion._association_kernels")


@functools.cache
def neighbor_kernels() -> ModuleType | None:
    """The compiled small radius queries of the fusion, or None without numba."""
    return _compiled("refpts_env.fusion._neighbor_kernels")


@functools.cache
def prepare_kernels() -> ModuleType | None:
    """Fusion's compiled screening, checks (a) and (b) and alignment of received points
    (:mod:`refpts_env.fusion._prepare_kernels`), or None without numba."""
    return _compiled("refpts_env.fusion._prepare_kernels")


@functools.cache
def kalman_kernels() -> ModuleType | None:
    """The tracker's compiled kernels (Kalman predict and update, dense gate, bookkeeping), or None without numba."""
    return _compiled("refpts_env.tracking._kernels")


@functools.cache
def perception_kernels() -> ModuleType | None:
    """The compiled occlusion ray test and detection steps of perception, or None without numba."""
    return _compiled("refpts_env.perception._kernels")


@functools.cache
def sumo_kernels() -> ModuleType | None:
    """The SUMO readout's compiled arithmetic (compass to yaw, box centres, velocities), or None without numba."""
    return _compiled("refpts_env.backends.sumo._kernels")


def f64(a: np.ndarray) -> np.ndarray:
    """``a`` as a C-contiguous float64 array (the one layout the kernels are compiled for; no copy if it is)."""
    return np.ascontiguousarray(a, dtype=np.float64)
