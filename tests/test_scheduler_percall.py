"""The scheduler's per-call shortcuts against what they replace (same integers, same rows)."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.comm.bursts import new_burst
from refpts_env.comm.payloads import SizedPayload
from refpts_env.comm.scheduler import _backlog


class _Pkt:
    """A queued packet as _backlog reads it (its on-air size only)."""

    def __init__(self, air_bytes: int) -> None:
        self.air_bytes = air_bytes


def _payload(n: int, rng: np.random.Generator) -> SizedPayload:
    sizes = rng.integers(1, 1399, n).astype(np.int64)
    return SizedPayload("bev_features", sizes, np.arange(n, dtype=np.int64), int(sizes.sum()), n)


@pytest.mark.parametrize("seed", range(30))
def test_backlog_equals_the_waiting_air_sum(seed: int) -> None:
    """_backlog gives waiting_air summed over the bursts (packets' sizes added), and marks as clean exactly the
    bursts with fragments waiting and none of them discarded: empty, exhausted, all-discarded and partly
    discarded bursts included."""
    rng = np.random.default_rng(seed)
    o = int(rng.integers(0, 60))
    queue: list[object] = []
    for _ in range(int(rng.integers(0, 6))):
        if rng.random() < 0.25:
            queue.append(_Pkt(int(rng.integers(1, 1500))))
            continue
        n = int(rng.integers(1, 40))
        b = new_burst(0, 0, _payload(n, rng), 0.0, 0.0, 0, 3, int(rng.integers(1, n + 1)))
        b.cursor = int(rng.integers(0, b.n_keep + 1))
        b.end = int(rng.integers(b.cursor, b.n_keep + 1)) if rng.random() < 0.8 else b.cursor
        mode = rng.integers(0, 3)
        if mode == 1:  # some waiting ones discarded
            b.discarded[:] = rng.random(b.n_keep) < 0.3
        elif mode == 2:  # every waiting one discarded
            b.discarded[b.cursor : b.end] = True
        queue.append(b)
    ref = sum(it.air_bytes if isinstance(it, _Pkt) else it.waiting_air(o) for it in queue)
    ref_clean = {
        id(it)
        for it in queue
        if not isinstance(it, _Pkt) and it.cursor < it.end and not it.discarded[it.cursor : it.end].any()
    }
    backlog, clean = _backlog(queue, o)
    assert type(backlog) is int and backlog == ref
    assert clean == ref_clean
