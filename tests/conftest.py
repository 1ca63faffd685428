"""Shared fixtures and helpers for the environment tests.

libsumo runs one simulation per process, so every env a test creates must be closed,
even when the test fails: create envs through the ``make_env`` fixture.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np
import pytest

from refpts_env.env import RefPtsParallelEnv, parallel_env
from refpts_env.types import ObjectSet

#: (scenario, backend) pairs the env supports: every SUMO scenario, and the two highway-env can express.
SCENARIO_BACKENDS: tuple[tuple[str, str], ...] = (
    ("highway", "sumo"),
    ("merge", "sumo"),
    ("intersection", "sumo"),
    ("occluded_stop", "sumo"),
    ("highway", "highway_env"),
    ("intersection", "highway_env"),
)

#: Background traffic off on both backends (for tests that need an unobstructed road).
NO_TRAFFIC: dict[str, Any] = {"backend.sumo.traffic_scale": 0.0, "backend.highway_env.vehicles_count": 0}


@pytest.fixture
def make_env() -> Iterator[Callable[..., RefPtsParallelEnv]]:
    """``make_env(scenario, **overrides)``: envs made through it are closed after the test."""
    made: list[RefPtsParallelEnv] = []

    def _make(scenario: str = "highway", render_mode: str | None = None, **overrides: Any) -> RefPtsParallelEnv:
        env = parallel_env(scenario, render_mode=render_mode, **overrides)
        made.append(env)
        return env

    yield _make
    for env in reversed(made):
        env.close()


def assert_identical(a: Any, b: Any, path: str = "") -> None:
    """Assert two nested structures (dicts, sequences, numpy arrays, scalars) are equal bit for bit.

    Arrays must agree in type, dtype, shape and bytes; floats bit for bit (so NaN equals
    NaN of the same payload, and 0.0 differs from -0.0); dicts in keys and values.
    """
    where = path or "<root>"
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), f"{where}: {type(a)} vs {type(b)}"
        assert a.dtype == b.dtype, f"{where}: dtype {a.dtype} vs {b.dtype}"
        assert a.shape == b.shape, f"{where}: shape {a.shape} vs {b.shape}"
        assert a.tobytes() == b.tobytes(), f"{where}: arrays differ\n{a}\n{b}"
        return
    assert type(a) is type(b), f"{where}: type {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, Mapping):
        assert list(a.keys()) == list(b.keys()), f"{where}: keys {list(a)} vs {list(b)}"
        for k in a:
            assert_identical(a[k], b[k], f"{path}.{k}" if path else str(k))
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{where}: length {len(a)} vs {len(b)}"
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_identical(x, y, f"{path}[{k}]")
    elif isinstance(a, (float, np.floating)):
        same = (math.isnan(a) and math.isnan(b)) or np.float64(a).tobytes() == np.float64(b).tobytes()
        assert same, f"{where}: {a!r} vs {b!r}"
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"


#: The arrays of an :class:`~refpts_env.types.ObjectSet` (``query`` and ``age`` may be None).
OBJECT_FIELDS: tuple[str, ...] = ("pos", "vel", "size", "yaw", "score", "cls", "query", "gt_id", "source", "age")


def assert_same_objects(a: ObjectSet, b: ObjectSet) -> None:
    """Assert two object sets are equal bit for bit, field by field (signed zeros and NaN payloads included;
    a field None in one must be None in the other)."""
    for f in OBJECT_FIELDS:
        assert_identical(getattr(a, f), getattr(b, f), f)


def keep_all(env: RefPtsParallelEnv) -> dict[str, object]:
    """'Keep lane and speed' for every live agent, in the env's action format (discrete or continuous)."""
    if env.cfg.control.action == "discrete":
        return dict.fromkeys(env.agents, 0)
    return {a: np.zeros(2, np.float32) for a in env.agents}
