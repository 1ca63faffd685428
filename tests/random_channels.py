"""Random channel settings shared by the channel's equivalence tests (a test-helper module, not a test)."""

from __future__ import annotations

from typing import Any

import numpy as np

#: The dyadic grid's time step (1/64 s): sums of its multiples are exact.
GRID_STEP = 1.0 / 64


def random_timing(rng: np.random.Generator, grid: bool) -> dict[str, Any]:
    """Random capacity, medium, ages, latency, jitter, preamble and queue limit for a ``ChannelConfig``.

    Args:
        rng: the draws, taken in the order of the returned keys (callers' seeded streams rely on it).
        grid: capacity 2**23 bit/s and times on the 1/64 s grid, so that ties are exact.

    Returns:
        The keyword arguments, in draw order.
    """
    step = GRID_STEP
    return {
        "capacity_bps": 2.0**23 if grid else float(rng.choice([1e6, 3e6, 6e6])),
        "medium": str(rng.choice(["shared", "per_sender"], p=[0.8, 0.2])),
        "max_age_s": step * int(rng.integers(2, 20)) if grid else float(rng.uniform(0.03, 0.3)),
        "latency_s": float(rng.choice([0.0, step / 2])) if grid else float(rng.uniform(0.0, 0.02)),
        "jitter": str(rng.choice(["none", "uniform", "truncnormal"])),
        "phy_preamble_s": float(rng.choice([0.0, 2.0**-14 if grid else 4e-5])),
        "queue_limit_s": float(rng.uniform(0.02, 0.4)),
    }
