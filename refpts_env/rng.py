"""Seeded random streams. One ``SeedSequence`` per reset, independent children per consumer.

Streams are derived by *name* (hashed into the spawn key), so adding a consumer
never shifts another's stream, and the same seed reproduces every draw.
"""

from __future__ import annotations

import hashlib

import numpy as np


class SeedStreams:
    """Named, independent random generators spawned from one root seed."""

    def __init__(self, seed: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)

    def generator(self, name: str) -> np.random.Generator:
        """A fresh generator for consumer ``name`` (same name, same stream)."""
        key = int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence(self.seed, spawn_key=(key,))))

    def int_seed(self, name: str) -> int:
        """A 31-bit integer seed for simulators that take one (SUMO ``--seed``, highway-env)."""
        return int(self.generator(name).integers(0, 2**31 - 1))
