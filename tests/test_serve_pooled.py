"""The channel's queue service in one compiled call (``scheduler._serve_pooled``, ``_scheduler_kernels.serve_pooled``).

When every queued item is a burst of the channel's pool, a server's rows are walked, discarded and committed in one
kernel call writing into the pool. Checked here: whole channels of payload traffic (tight ages: many discards, equal
and mixed fragment sizes, ties on the dyadic grid) against the segment-by-segment compiled walk and the Python walk,
bit for bit, and the kernel's own results on random queues (discards of one fragment to whole queues, no rows).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
from test_burst_pool import _queued_channel
from test_channel_equivalence import _random_traffic

from refpts_env.comm import scheduler


@pytest.mark.parametrize(("seed", "grid"), [(s, g) for s in range(24) for g in (False, True)])
def test_pooled_serve_equals_the_segment_walk_and_the_python_walk(
    seed: int, grid: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Payload-only traffic served by the one-call kernel gives the channel the segment walk and the Python walk
    give (every segment through the kernels: ``_COMPILED_MIN_ROWS`` 0)."""
    pytest.importorskip("numba")
    calls = []
    real = scheduler._step_prepared
    monkeypatch.setattr(scheduler, "_step_prepared", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(scheduler, "_COMPILED_MIN_ROWS", 0)
    fused = _random_traffic(seed, grid, packets=False)
    assert calls  # the one-call path (prepare_serve) ran
    with monkeypatch.context() as m:
        m.setattr(scheduler, "_SERVE_POOLED", False)  # segment by segment: walk, walk_discarding, commit
        assert _random_traffic(seed, grid, packets=False) == fused
    monkeypatch.setattr(scheduler, "scheduler_kernels", lambda: None)  # the Python walk
    assert _random_traffic(seed, grid, packets=False) == fused


def _state(ch: object) -> tuple:
    """Everything serving may change: queues, the bursts' cursors and arrays, the medium, the counters."""
    qs = tuple(tuple((b.cursor, b.end, b.tx_end.tobytes(), b.discarded.tobytes()) for b in q) for q in ch._queues)
    names = ("_busy_until", "_last_served", "_last_end", "_c_sent_p", "_c_sent_b", "_c_airtime", "_c_expired_tx")
    return qs, tuple(getattr(ch, n).tobytes() for n in names)


@pytest.mark.parametrize("seed", range(16))
def test_pooled_serve_equals_the_segment_walk_on_random_queues(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """One ``advance_vector`` over random queues of pooled bursts (random sizes, measurement times shared or not, ages
    from none to all too old, discarded fragments) leaves the state the Python gathering and segment walk leave (a
    deep copy's bursts hold copies, not pool views)."""
    pytest.importorskip("numba")
    rng, _, ch = _queued_channel(seed)
    for q in ch._queues:
        for b in q:
            b.measured_at = float(rng.choice([0.0, -0.5]))
            b.discarded[b.cursor : b.end] |= rng.random(b.end - b.cursor) < rng.choice([0.0, 0.1])
    ch.cfg = dataclasses.replace(ch.cfg, max_age_s=float(rng.choice([0.05, 0.5, 2.0, 100.0])))
    t = float(rng.choice([0.0, 0.01, 0.3, 5.0]))
    twin = copy.deepcopy(ch)
    scheduler.advance_vector(ch, t)
    monkeypatch.setattr(scheduler, "_SERVE_POOLED", False)
    scheduler.advance_vector(twin, t)
    assert _state(ch) == _state(twin)


@pytest.mark.parametrize("seed", range(8))
def test_pooled_serve_with_airtime_stretch_equals_the_segment_walk(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """As above with a random CSMA stretch per station (``Channel._stretch``): the one-call kernel's service times
    ``air * per_byte * stretch + pre`` round as ``_serve``'s numpy ones do (every serve in it: ``_COMPILED_MIN_ROWS``
    0)."""
    pytest.importorskip("numba")
    monkeypatch.setattr(scheduler, "_COMPILED_MIN_ROWS", 0)
    rng, A, ch = _queued_channel(seed)
    stretch = 1.0 + rng.random(A) * rng.choice([1.0, 1e-9])
    ch._stretch = lambda: stretch
    cap = float(rng.choice([3e6, 6e6]))  # (many rows served by t)
    ch.cfg = dataclasses.replace(ch.cfg, max_age_s=float(rng.choice([0.05, 0.5, 100.0])), capacity_bps=cap)
    t = float(rng.choice([0.01, 0.3, 5.0]))
    twin = copy.deepcopy(ch)
    scheduler.advance_vector(ch, t)
    monkeypatch.setattr(scheduler, "_SERVE_POOLED", False)
    scheduler.advance_vector(twin, t)
    assert _state(ch) == _state(twin)


def _aged_channel(seed: int) -> tuple[int, object]:
    """:func:`_queued_channel`'s channel with ``max_age_s`` 100 s (nothing ages out but what a test sets)."""
    _, A, ch = _queued_channel(seed)
    ch.cfg = dataclasses.replace(ch.cfg, max_age_s=100.0)
    return A, ch


@pytest.mark.parametrize("seed", range(8))
def test_a_burst_exactly_on_the_hopeless_threshold_is_kept(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """``scheduler._rows``' drop of hopeless bursts, compiled (``prepare_pooled``) and in Python: a burst measured
    exactly at the latest time that still arrives in time (``measured_at == base + air * k`` of
    ``scheduler._drop_hopeless``) is kept by both; one measured a step earlier is dropped by both."""
    pytest.importorskip("numba")
    A, ch = _aged_channel(seed)
    if not any(ch._queues):
        pytest.skip("this seed queues no burst")
    stations, t = tuple(range(A)), 0.3
    start0 = scheduler._rows(copy.deepcopy(ch), stations, 0.0, t)[1]  # (a copy's bursts are not pooled: Python)
    b = next(x for q in ch._queues for x in q)
    cfg = ch.cfg
    k = 8.0 / cfg.capacity_bps * ch._stretch().tolist()[b.src]
    base = start0 + cfg.latency_s + cfg.phy_preamble_s - cfg.max_age_s
    threshold = base + float(b.min_size + cfg.overhead_bytes) * k
    calls = []
    real = scheduler._rows_prepared
    monkeypatch.setattr(scheduler, "_rows_prepared", lambda *a: calls.append(1) or real(*a))
    for measured, kept in ((threshold, True), (float(np.nextafter(threshold, -np.inf)), False)):
        _, pooled = _aged_channel(seed)
        next(x for q in pooled._queues for x in q).measured_at = measured
        twin = copy.deepcopy(pooled)
        n = len(calls)
        scheduler._rows(pooled, stations, 0.0, t)
        assert len(calls) == n + 1  # the compiled pass ran on the pooled channel
        scheduler._rows(twin, stations, 0.0, t)
        assert len(calls) == n + 1  # and the Python pass on its copy
        assert _state(pooled) == _state(twin)
        assert int(pooled._c_expired_tx.sum()) == (0 if kept else b.end - b.cursor)
