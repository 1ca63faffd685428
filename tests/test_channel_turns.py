"""The shared medium's round-robin pick among stations ready at once (``channel._next_in_turn``)."""

from __future__ import annotations

import numpy as np

from refpts_env.comm.channel import _next_in_turn


def test_next_in_turn_picks_as_min_with_the_round_robin_key() -> None:
    """The station after the last served, in round-robin order, among those ready at the earliest start: what
    ``min((s for r, s in ready if r == start), key=lambda s: (s - last - 1) % A)`` picks (ties in start, the
    last served itself, one station, every station)."""
    rng = np.random.default_rng(11)
    for _ in range(3000):
        n = int(rng.integers(1, 9))
        stations = sorted(rng.choice(n, int(rng.integers(1, n + 1)), replace=False).tolist())
        times = rng.choice([0.1, 0.2, 0.25], len(stations)).tolist()
        ready = list(zip(times, stations, strict=True))
        start = min(ready)[0]
        last = int(rng.integers(-1, n))
        want = min((s for r, s in ready if r == start), key=lambda s: (s - last - 1) % n)
        assert _next_in_turn(ready, start, last, n) == want
