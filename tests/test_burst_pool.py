"""The channel's burst pool (bursts' arrays as views of flat arrays) and the compiled delivery pass over it.

``bursts.deliver_bursts`` settles every burst of a :class:`~refpts_env.comm.bursts.BurstPool` in two compiled calls
(``_scheduler_kernels.frontiers`` then ``settle_pool``) when nothing draws between the bursts. Checked here: whole
channels against the burst-by-burst compiled settle and the numpy code (ties on the dyadic grid), a channel
pickled mid-run (its pool comes back empty, its bursts as copies), the pool's slots (reuse only once a burst is
gone, growth moving the live bursts' contents) and ``frontiers`` against ``_decide``'s numpy frontier and
``_span``'s in-time test on random pools (ties at ``now`` and at the age limit, discarded fragments, no bursts).
"""

from __future__ import annotations

import gc
import pickle

import numpy as np
import pytest
from test_channel_equivalence import _payload, _random_traffic

from refpts_env.comm import bursts
from refpts_env.comm.bursts import BurstPool, new_burst
from refpts_env.comm.channel import Channel
from refpts_env.comm.channel_config import ChannelConfig


@pytest.mark.parametrize(("seed", "grid"), [(s, g) for s in range(16) for g in (False, True)])
def test_pool_pass_equals_burst_by_burst_and_numpy(seed: int, grid: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The pooled pass gives the burst-by-burst compiled settle's and the numpy code's channel, bit for bit."""
    pytest.importorskip("numba")
    calls = []
    real = bursts._settle_pool
    monkeypatch.setattr(bursts, "_settle_pool", lambda *a: calls.append(1) or real(*a))
    pooled = _random_traffic(seed, grid)
    assert calls  # the pooled pass ran
    with monkeypatch.context() as m:
        m.setattr(bursts, "_pool_of", lambda *a: None)
        assert _random_traffic(seed, grid) == pooled
    monkeypatch.setattr(bursts, "scheduler_kernels", lambda: None)
    assert _random_traffic(seed, grid) == pooled


def _run(ch: Channel, rng: np.random.Generator, frames: range) -> list[bytes]:
    out = []
    for f in frames:
        t = 0.05 * f
        for s in range(3):
            ch.send_payload(t, s, _payload(int(rng.integers(1, 90)), rng), measured_at=t - 0.01 * s)
        ch.deliver(t + 0.03, rng.uniform(0.0, 150.0, (3, 2)), np.ones(3, bool))
        out.append(
            repr([(p.src, p.dst, p.pid, p.new_bytes, p.head.tobytes()) for p in ch.payload_deliveries()]).encode()
        )
        r = ch.frame_report()
        out.append(r.bytes_delivered.tobytes() + r.dropped_expired.tobytes() + r.link_ok.tobytes())
    return out


def test_pickled_channel_continues_the_same() -> None:
    """A channel pickled mid-run continues as the original does: its bursts come back as copies (not in the
    fresh pool: settled burst by burst), the new ones go into the pool."""
    ch = Channel(ChannelConfig(capacity_bps=3e6), 3, np.random.default_rng(4))
    rng = np.random.default_rng(5)
    _run(ch, rng, range(6))
    assert ch._bursts and all(ch._burst_pool.holds(b) for b in ch._bursts)
    copy = pickle.loads(pickle.dumps(ch))
    assert copy._burst_pool.n_slots == 0 and not any(copy._burst_pool.holds(b) for b in copy._bursts)
    rng_state = rng.bit_generator.state
    want = _run(ch, rng, range(6, 14))
    rng.bit_generator.state = rng_state
    assert _run(copy, rng, range(6, 14)) == want


def test_slots_are_reused_only_once_their_burst_is_gone() -> None:
    """Slots: a live burst keeps its own, a dead one's is reused; growth (more slots, larger slots) moves the live
    bursts' contents and pending arrivals, re-points their views, and keeps pending arrivals held elsewhere."""
    rng = np.random.default_rng(0)
    pool = BurstPool(3)
    pay = _payload(300, rng)
    live = [new_burst(0, i, pay, 0.0, 0.0, 0, 3, 5 + i, pool) for i in range(8)]
    assert sorted(b.off // pool.slot for b in live) == list(range(8))
    for b in live:
        b.tx_end[:] = rng.random(b.n_keep)
        b.discarded[:] = rng.random(b.n_keep) < 0.5
        b.state[:] = rng.integers(0, 5, b.state.shape)
        m = int(rng.integers(0, b.n_keep))
        for buf, vals in zip(b.pbuf, (rng.integers(0, 9, m), rng.integers(0, 3, m), rng.random(m)), strict=True):
            buf[:m] = vals
        b.pend = tuple(x[:m] for x in b.pbuf)
    live[3].pend = tuple(x.copy() for x in live[3].pend)  # held elsewhere (the numpy path's concatenations)
    gone = live.pop(5).off
    gc.collect()
    again = new_burst(1, 99, pay, 0.0, 0.0, 0, 3, 7, pool)
    assert again.off == gone and not again.discarded.any() and np.isinf(again.tx_end).all() and not again.state.any()
    live.append(again)
    before = [(b.tx_end.copy(), b.discarded.copy(), b.state.copy(), [x.copy() for x in b.pend]) for b in live]
    big = new_burst(2, 100, pay, 0.0, 0.0, 0, 3, 200, pool)  # no free slot, and larger than a slot: both grow
    assert pool.slot >= 200 and pool.n_slots > 9
    for b, (te, d, st, pend) in zip(live, before, strict=True):
        assert pool.holds(b) and b.state.base is pool.state and b.state.flags.f_contiguous
        assert te.tobytes() == b.tx_end.tobytes() and d.tobytes() == b.discarded.tobytes()
        assert st.tobytes() == b.state.tobytes()
        assert [x.tobytes() for x in pend] == [x.tobytes() for x in b.pend]
        assert b.pend[0].base is (None if b is live[3] else pool.pf) or b.pend[0].size == 0
    offs = [b.off for b in [*live, big]]
    assert len(set(offs)) == len(offs) and pool.sizes[big.off : big.off + 200].tolist() == pay.sizes[:200].tolist()


def _frontier_reference(b: bursts.Burst, now: float, lat: float, jit: float, max_age: float) -> tuple[int, int, int]:
    """``_decide``'s numpy frontier and ``_span``'s in-time test: (k, fragments not discarded, in time)."""
    lo, hi = b.resolved, b.cursor
    if hi <= lo:
        return lo, 0, 0
    k = hi if b.tx_end[hi - 1] <= now else lo + int(np.argmin(b.tx_end[lo:hi] <= now))
    frag = lo + np.flatnonzero(~b.discarded[lo:k])
    if frag.size == 0:
        return k, 0, 0
    last = float(b.tx_end[frag[-1]]) + lat + jit
    return k, int(frag.size), int(last <= now and last - b.measured_at <= max_age)


@pytest.mark.parametrize("seed", range(12))
def test_compiled_frontiers_equal_decide_and_span(seed: int) -> None:
    """``frontiers`` finds each burst's frontier, fragments, receivers, out-of-range counts, in-time test and the
    draws needed as ``_decide`` and ``_span`` do, with ties at ``now`` and at the age limit, and no bursts."""
    pytest.importorskip("numba")
    from refpts_env.comm import _scheduler_kernels as kern

    rng = np.random.default_rng(seed)
    A = int(rng.integers(2, 6))
    pool = BurstPool(A)
    step, now, lat, jit = 1.0 / 64, 1.0, 1.0 / 128, 1.0 / 256
    bs = []
    for i in range(int(rng.integers(0, 9))):
        n = int(rng.integers(1, 40))
        b = new_burst(int(rng.integers(0, A)), i, _payload(n, rng), 0.0, 0.0, 0, A, n, pool)
        b.measured_at = now + lat + jit - step * int(rng.integers(0, 4)) - 0.25 * int(rng.integers(0, 2))
        b.cursor = int(rng.integers(0, n + 1))
        b.resolved = int(rng.integers(0, b.cursor + 1))
        # Ends on the grid around now (ties), ascending; discarded ones at -inf.
        b.tx_end[: b.cursor] = np.sort(now - lat - jit + step * rng.integers(-3, 3, b.cursor))
        gone = rng.random(b.cursor) < rng.choice([0.0, 0.3, 1.0])
        b.discarded[: b.cursor] = gone
        b.tx_end[: b.cursor][gone] = -np.inf
        bs.append(b)
    in_all = rng.random((A, A)) < 0.7
    oor_all = ~in_all & (rng.random((A, A)) < 0.5)
    np.fill_diagonal(in_all, False)
    np.fill_diagonal(oor_all, False)
    bi = np.array([(b.off, b.resolved, b.cursor, b.n_keep, b.src, 0, 0) for b in bs], np.int64).reshape(-1, 7)
    meas = np.array([b.measured_at for b in bs], np.float64)
    fr = np.empty((len(bs), 4), np.int64)
    c_oor = np.zeros((A, A), np.int64)
    max_age = 0.25
    total, n_draws = kern.frontiers(
        bi, meas, pool.tx_end, pool.discarded, now, in_all, oor_all, c_oor, lat, jit, max_age,
        np.empty(64, np.int64), fr,
    )  # fmt: skip
    want_oor = np.zeros((A, A), np.int64)
    want_draws = 0
    for i, b in enumerate(bs):
        k, n, in_time = _frontier_reference(b, now, lat, jit, max_age)
        R = int(in_all[b.src].sum())
        spec = int(n > 0 and R > 0)
        assert fr[i].tolist() == [k, n, spec, in_time if spec else 0], i
        if n:
            want_oor[b.src] += n * oor_all[b.src]
        want_draws += n * R if spec and not in_time else 0
    assert total == sum(int(fr[i, 0]) for i in range(len(bs))) and n_draws == want_draws
    assert c_oor.tolist() == want_oor.tolist()


def _queued_channel(seed: int) -> tuple[np.random.Generator, int, Channel]:
    """A channel of 2-4 agents, each with 0-3 pooled bursts of 1-59 fragments queued (nothing sent yet)."""
    rng = np.random.default_rng(seed)
    A = int(rng.integers(2, 5))
    ch = Channel(ChannelConfig(capacity_bps=1e5, queue_limit_s=1e3), A, np.random.default_rng(seed))
    for s in range(A):
        for _ in range(int(rng.integers(0, 4))):
            ch.send_payload(0.0, s, _payload(int(rng.integers(1, 60)), rng), measured_at=0.0)
    return rng, A, ch


@pytest.mark.parametrize("seed", range(12))
def test_compiled_gather_equals_the_python_rows(seed: int) -> None:
    """``scheduler._rows`` over queues of pooled bursts (``_scheduler_kernels.gather``) gathers the rows, values and
    items the Python loop gathers: random queues with discarded fragments (none, some, all), emptied bursts and
    caps of 0 rows to all of them."""
    pytest.importorskip("numba")
    from refpts_env.comm import scheduler

    rng, A, ch = _queued_channel(seed)
    for q in ch._queues:
        for b in q:
            gone = rng.random(b.n_keep) < rng.choice([0.0, 0.2, 1.0])
            b.discarded[b.cursor : b.end] |= gone[b.cursor : b.end]
            b.cursor = int(rng.integers(b.cursor, b.end + 1)) if rng.random() < 0.2 else b.cursor
    stations = tuple(range(A))
    for cap in (None, 0, 1, 3, 17, 10_000):
        got = scheduler._rows_pooled(ch, stations, cap)
        if not any(b.has_waiting for q in ch._queues for b in q) or cap == 0:
            assert got is None  # no row: the Python gathering's own answer
            continue
        want = scheduler._gather(ch, stations, cap)
        assert got is not None
        assert [id(x) for x in got.items] == [id(x) for x in want.items]
        for name in ("st", "air", "off", "meas", "item", "frag"):
            a, b = getattr(got, name), getattr(want, name)
            assert (a.dtype, a.tobytes()) == (b.dtype, b.tobytes()), name
    ch.send(0.0, 0, [b"x" * 10], 0.0)  # a packet queued: the Python gathering
    assert scheduler._rows_pooled(ch, stations, None) is None


@pytest.mark.parametrize("seed", range(12))
def test_compiled_queue_kinds_equal_the_python_table(seed: int) -> None:
    """``scheduler._QueueTable`` over pooled bursts (kinds by ``_scheduler_kernels.queue_kinds``) holds what the
    Python scan gives: random queues with no, some and every waiting fragment discarded, emptied and untouched
    bursts, empty queues; and the kinds depend on the waiting fragments only."""
    pytest.importorskip("numba")
    from refpts_env.comm import scheduler
    from refpts_env.kernels import scheduler_kernels

    rng, A, ch = _queued_channel(seed)
    for q in ch._queues:
        for b in q:
            gone = rng.random(b.n_keep) < rng.choice([0.0, 0.2, 1.0])
            b.discarded[gone] = True  # (before the cursor too: those must not count)
            b.cursor = int(rng.integers(0, b.end + 1)) if rng.random() < 0.5 else b.cursor
    stations = tuple(range(A))
    bursts.burst_pool(ch)  # (what r.pooled implies, even when nothing was sent)
    queued = [b for q in ch._queues for b in q]
    some = [b for b in queued if rng.random() < 0.5]  # the gathered items (the others read as -1)
    empty = np.zeros(0, np.int64)
    kernels = scheduler_kernels()
    got, want = (
        scheduler._QueueTable(ch, stations, scheduler._Rows(some, *[empty] * 6, pooled), kernels)
        for pooled in (True, False)
    )
    assert [id(x) for x in got.entries] == [id(x) for x in want.entries]
    for name in ("item", "meas", "kind", "min_air", "c", "e", "lo", "hi"):
        a, b = getattr(got, name), getattr(want, name)
        assert (a.dtype, a.tobytes()) == (b.dtype, b.tobytes()), name


@pytest.mark.parametrize("seed", range(12))
def test_compiled_link_masks_equal_all_rows(seed: int) -> None:
    """``_Links.masks`` (``_scheduler_kernels.link_masks``) gives ``all_rows``' numpy masks of receivers in and out
    of range: absent receivers, unknown sender positions, NaN and infinite distances, ties at the range (also an
    infinite one) and a single agent."""
    pytest.importorskip("numba")
    from refpts_env import kernels

    rng = np.random.default_rng(seed)
    A = int(rng.integers(1, 7))
    rng_m = [10.0, np.inf][seed % 2]
    ch = Channel(ChannelConfig(comm_range_m=rng_m), A, np.random.default_rng(seed))
    ch._dist = rng.choice([0.0, 5.0, 10.0, 12.0, np.inf, np.nan], (A, A))
    ch._pos_known = rng.random(A) < 0.7
    present = rng.random(A) < 0.8
    links = bursts._Links(ch, present)
    got = links.masks(kernels.scheduler_kernels())
    want = bursts._Links(ch, present).all_rows()[1:3]
    assert [g.tobytes() for g in got] == [w.tobytes() for w in want]
    assert all(g.dtype == w.dtype and g.shape == w.shape for g, w in zip(got, want, strict=True))
    links.all_rows()
    assert all(g is w for g, w in zip(links.masks(kernels.scheduler_kernels()), links.rows[1:3], strict=True))


def test_reused_slot_holds_the_new_payloads_sizes() -> None:
    """A slot reused by a burst of another payload of the same length gets that payload's sizes (a slot's sizes are
    written again only when its payload or length changes), and the same payload again keeps them."""
    rng = np.random.default_rng(3)
    pool = BurstPool(3)
    p1, p2 = _payload(20, rng), _payload(20, rng)
    assert p1.sizes.tolist() != p2.sizes.tolist()
    for pay in (p1, p1, p2, p1, p2, p2):
        b = new_burst(0, 0, pay, 0.0, 0.0, 0, 3, 20, pool)
        assert pool.sizes[b.off : b.off + 20].tolist() == pay.sizes.tolist()
        del b
        gc.collect()
