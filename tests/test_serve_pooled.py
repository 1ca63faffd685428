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


def _bursts(ch: object) -> list[object]:
    """The queued bursts, to read their ends after serving (:func:`_state` sees only the ones still queued)."""
    return [b for q in ch._queues for b in q]


def _ends(bursts: list[object]) -> list[bytes]:
    """Every burst's ends (served fragments' included)."""
    return [b.tx_end.tobytes() for b in bursts]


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
    bursts = _bursts(ch), _bursts(twin)
    scheduler.advance_vector(ch, t)
    monkeypatch.setattr(scheduler, "_SERVE_POOLED", False)
    scheduler.advance_vector(twin, t)
    assert _state(ch) == _state(twin)
    assert _ends(bursts[0]) == _ends(bursts[1])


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
    bursts = _bursts(ch), _bursts(twin)
    scheduler.advance_vector(ch, t)
    monkeypatch.setattr(scheduler, "_SERVE_POOLED", False)
    scheduler.advance_vector(twin, t)
    assert _state(ch) == _state(twin)
    assert _ends(bursts[0]) == _ends(bursts[1])


def _differs_by_association(ch: object, stretch: np.ndarray) -> bool:
    """Whether some queued row's ``air * per_byte * stretch`` (``_serve``'s order) rounds otherwise than ``air *
    (per_byte * stretch)``: only then can a test tell the two associations apart."""
    o, per_byte = ch.cfg.overhead_bytes, 8.0 / ch.cfg.capacity_bps
    for s, q in enumerate(ch._queues):
        for b in q:
            air = (b.payload.sizes[b.cursor : b.end] + o).astype(np.float64)
            if np.any(air * per_byte * stretch[s] != air * (per_byte * stretch[s])):
                return True
    return False


@pytest.mark.parametrize("seed", range(12))
def test_pooled_serve_rounds_stretched_service_times_as_serve(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """The one-call kernel's (``prepare_serve``) service times ``air * per_byte * stretch[st] + pre`` carry the bits of
    ``_serve``'s numpy ones, association included: every queued row is served (nothing ages out, ``t`` far ahead) from
    a medium freed by one row (ends of the rows' own magnitude, whose sums keep a service time's last bits), and every
    burst's ends are compared, served ones too (``_state`` sees only what stays queued), with the segment walk's
    (``_SERVE_POOLED`` off) and the Python walk's (no kernels)."""
    pytest.importorskip("numba")
    monkeypatch.setattr(scheduler, "_COMPILED_MIN_ROWS", 0)
    rng, A, ch = _queued_channel(seed)
    stretch = 1.0 + rng.random(A)
    ch._stretch = lambda: stretch
    ch.cfg = dataclasses.replace(ch.cfg, max_age_s=100.0)
    if not _differs_by_association(ch, stretch):
        pytest.skip("no queued row tells the associations apart")
    kernels = scheduler.scheduler_kernels()
    codes = []
    real = kernels.prepare_serve
    monkeypatch.setattr(kernels, "prepare_serve", lambda *a: codes.append((out := real(*a))[0]) or out)
    twins = copy.deepcopy(ch), copy.deepcopy(ch)
    bursts = [_bursts(c) for c in (ch, *twins)]
    t = 100.0
    scheduler.advance_vector(ch, t)
    assert kernels.PS_SERVED in codes  # the one-call kernel served rows
    with monkeypatch.context() as m:
        m.setattr(scheduler, "_SERVE_POOLED", False)  # segment by segment: _serve's numpy service times
        scheduler.advance_vector(twins[0], t)
    monkeypatch.setattr(scheduler, "scheduler_kernels", lambda: None)  # the Python walk
    scheduler.advance_vector(twins[1], t)
    assert _ends(bursts[0]) == _ends(bursts[1]) == _ends(bursts[2])
    assert _state(ch) == _state(twins[0]) == _state(twins[1])


def _aged_channel(seed: int, stretch: np.ndarray | None = None, max_age: float = 100.0) -> tuple[int, object]:
    """:func:`_queued_channel`'s channel with ``max_age_s`` 100 s (nothing ages out but what a test sets), or
    ``max_age``, and the CSMA ``stretch`` if given."""
    _, A, ch = _queued_channel(seed)
    ch.cfg = dataclasses.replace(ch.cfg, max_age_s=max_age)
    if stretch is not None:
        ch._stretch = lambda: stretch
    return A, ch


def _apart_stretch(air: float, per_byte: float, rng: np.random.Generator) -> float:
    """A stretch ``x`` whose ``air * (per_byte * x)`` (``_drop_hopeless``' association) rounds otherwise than
    ``air * per_byte * x``."""
    while True:
        x = 1.0 + float(rng.random())
        if air * (per_byte * x) != air * per_byte * x:
            return x


@pytest.mark.parametrize("stretched", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_a_burst_exactly_on_the_hopeless_threshold_is_kept(
    seed: int, stretched: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``scheduler._rows``' drop of hopeless bursts, compiled (``prepare_pooled``) and in Python: a burst measured
    exactly at the latest time that still arrives in time (``measured_at == base + air * k`` of
    ``scheduler._drop_hopeless``) is kept by both; one measured a step earlier is dropped by both. Stretched: a CSMA
    stretch on which ``air * (per_byte * stretch)`` and ``air * per_byte * stretch`` round apart, and ``max_age_s``
    making ``base`` 0.0 (the threshold keeps all the product's bits), pin the kernel's association."""
    pytest.importorskip("numba")
    A, ch = _aged_channel(seed)
    if not any(ch._queues):
        pytest.skip("this seed queues no burst")
    stations, t = tuple(range(A)), 0.3
    start0 = scheduler._rows(copy.deepcopy(ch), stations, 0.0, t)[1]  # (a copy's bursts are not pooled: Python)
    b = next(x for q in ch._queues for x in q)
    cfg = ch.cfg
    air = float(b.min_size + cfg.overhead_bytes)
    stretch, max_age = None, cfg.max_age_s
    if stretched:  # (the medium's start does not depend on either: nothing is served, only dropped)
        stretch = np.ones(A)
        stretch[b.src] = _apart_stretch(air, 8.0 / cfg.capacity_bps, np.random.default_rng(seed))
        max_age = start0 + cfg.latency_s + cfg.phy_preamble_s
    k = 8.0 / cfg.capacity_bps * (ch._stretch() if stretch is None else stretch).tolist()[b.src]
    base = start0 + cfg.latency_s + cfg.phy_preamble_s - max_age
    assert not stretched or base == 0.0
    threshold = base + air * k
    calls = []
    real = scheduler._rows_prepared
    monkeypatch.setattr(scheduler, "_rows_prepared", lambda *a: calls.append(1) or real(*a))
    for measured, kept in ((threshold, True), (float(np.nextafter(threshold, -np.inf)), False)):
        _, pooled = _aged_channel(seed, stretch, max_age)
        first = next(x for q in pooled._queues for x in q)
        first.measured_at = measured
        twin = copy.deepcopy(pooled)
        n = len(calls)
        scheduler._rows(pooled, stations, 0.0, t)
        assert len(calls) == n + 1  # the compiled pass ran on the pooled channel
        scheduler._rows(twin, stations, 0.0, t)
        assert len(calls) == n + 1  # and the Python pass on its copy
        assert _state(pooled) == _state(twin)
        assert bool(first.discarded[first.cursor : first.end].any()) is not kept
        if not stretched:  # (stretched, the bursts measured at 0.0 are all too old)
            assert int(pooled._c_expired_tx.sum()) == (0 if kept else b.end - b.cursor)
