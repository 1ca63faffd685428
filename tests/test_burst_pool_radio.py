"""The pooled delivery pass with the radio on (``bursts._pool_radio``: the radio's terms and draws taken ahead).

Random radio worlds (3GPP propagation, with and without background CAMs and contention, far receivers: sensing
misses and losses; tight ages: deadlines; the dyadic grid: ties; every jitter) run with the pooled pass, burst by
burst (``bursts._POOL_RADIO`` off: the reference) and without numba, giving the same channel bit for bit, random
streams included (the burst-by-burst run goes through the per-burst compiled ``settle``, the numpy one through
``_arrive`` and ``_collect``). Also checked: a Generator's successive ``random`` calls are one batched call's values
(what the pass relies on).
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from channel_fingerprints import _world
from random_channels import GRID_STEP, random_timing

from refpts_env.comm import bursts
from refpts_env.comm.background import BackgroundConfig
from refpts_env.comm.channel import Channel, ChannelConfig
from refpts_env.comm.contention import ContentionConfig
from refpts_env.comm.payloads import SizedPayload
from refpts_env.comm.propagation import PropagationConfig

_A = 4


def _config(rng: np.random.Generator, grid: bool) -> ChannelConfig:
    """A random radio channel (``grid``: capacity and times on a dyadic grid, so that ties are exact)."""
    loaded = rng.random() < 0.5
    return ChannelConfig(
        penetration=float(rng.choice([0.3, 1.0])),
        propagation=PropagationConfig(model="3gpp"),
        background=BackgroundConfig(model="cam" if loaded else "none"),
        contention=ContentionConfig(model="sepulcre" if loaded else "none"),
        comm_range_m=float(rng.choice([150.0, 400.0, 2000.0])),
        **random_timing(rng, grid),
    )


def _radio_traffic(seed: int, grid: bool) -> str:
    """Digest of a random radio channel fed random payloads (and some packets) at random times."""
    rng = np.random.default_rng(seed)
    step = GRID_STEP
    ch = Channel(_config(rng, grid), _A, np.random.default_rng(seed + 100))
    h = hashlib.sha256()
    t = 0.0
    for _ in range(30):
        t += step * int(rng.choice([0, 1, 3, 12])) if grid else float(rng.choice([0.0, 0.01, 0.05, 0.2]))
        present = rng.random(_A) < 0.9
        world = _world(t, int(rng.integers(0, 40)), rng, present)
        ch.set_scene(world)
        for s in rng.permutation(_A).tolist():
            meas = max(0.0, t - (step * int(rng.integers(0, 13)) if grid else float(rng.uniform(0.0, 0.2))))
            if rng.random() < 0.2:
                ch.send(t, s, [bytes(int(rng.integers(1, 1399)))], meas)
            if rng.random() < 0.7:
                k = int(rng.integers(1, 120))
                sizes = rng.integers(1, 1399, k).astype(np.int64)
                ch.send_payload(t, s, SizedPayload("bev_features", sizes, np.arange(k), int(sizes.sum()), k), meas)
        if rng.random() < 0.8:
            t += step * int(rng.integers(0, 7)) if grid else float(rng.uniform(0.0, 0.1))
            # Spread out to 1.2 km: far receivers miss the sender or lose most fragments.
            pos = world.pos[:_A, :2] * rng.choice([1.0, 5.0, 15.0])
            d = ch.deliver(t, pos, present)
            h.update(repr([(x.src, x.dst, x.sent_at, x.arrived_at) for x in d]).encode())
            for p in ch.payload_deliveries():
                h.update(repr((p.src, p.dst, p.pid, p.new_bytes, p.measured_at)).encode() + p.head.tobytes())
            r = ch.frame_report()
            for name in ("bytes_delivered", "dropped_loss", "dropped_expired", "dropped_out_of_range", "link_ok"):
                h.update(np.asarray(getattr(r, name)).tobytes())
            h.update(r.link_tried.tobytes() + r.aoi.tobytes())
    h.update(repr(ch._rng.bit_generator.state).encode())
    return h.hexdigest()


@pytest.mark.parametrize(("seed", "grid"), [(s, g) for s in range(12) for g in (False, True)])
def test_pooled_radio_pass_equals_burst_by_burst_and_numpy(
    seed: int, grid: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the radio on, the pooled pass gives the burst-by-burst channel and the numpy one, bit for bit."""
    pytest.importorskip("numba")
    calls = []
    real = bursts._pool_radio
    monkeypatch.setattr(bursts, "_pool_radio", lambda *a: calls.append(1) or real(*a))
    pooled = _radio_traffic(seed, grid)
    assert calls  # the pooled pass ran with the radio's terms
    calls.clear()
    with monkeypatch.context() as m:
        m.setattr(bursts, "_POOL_RADIO", False)
        assert _radio_traffic(seed, grid) == pooled
        assert not calls
    monkeypatch.setattr(bursts, "scheduler_kernels", lambda: None)
    assert _radio_traffic(seed, grid) == pooled


def test_the_worlds_lose_and_miss() -> None:
    """The random worlds above reach the cases the radio terms decide: losses, and none lost elsewhere."""
    pytest.importorskip("numba")
    lost = tried = 0
    for seed in range(12):
        rng = np.random.default_rng(seed)
        ch = Channel(_config(rng, False), _A, np.random.default_rng(1))
        pay = SizedPayload("bev_features", np.full(40, 900, np.int64), np.arange(40), 36_000, 40)
        for f in range(6):
            t = 0.1 * f
            world = _world(t, 10, rng, np.ones(_A, bool))
            ch.set_scene(world)
            for s in range(_A):
                ch.send_payload(t, s, pay, t)
            ch.deliver(t + 0.09, world.pos[:_A, :2] * 12.0, np.ones(_A, bool))
            r = ch.frame_report()
            lost += int(np.asarray(r.dropped_loss).sum())
            tried += int(np.asarray(r.link_tried).sum())
    assert 0 < lost < tried


@pytest.mark.parametrize("seed", range(4))
def test_generator_random_calls_batch(seed: int) -> None:
    """``random((n, R))`` then ``random(m)`` ... give ``random(n R + m + ...)``'s values, bit for bit (empty
    calls included): the stream ``_pool_radio`` draws in one call."""
    sizes = np.random.default_rng(seed).integers(0, 50, 9).tolist()
    g, h = np.random.default_rng(seed), np.random.default_rng(seed)
    parts = [g.random((n, 3)).ravel() if i % 2 else g.random(n) for i, n in enumerate(sizes)]
    want = h.random(sum(n * 3 if i % 2 else n for i, n in enumerate(sizes)))
    assert np.concatenate(parts).tobytes() == want.tobytes()
    assert g.bit_generator.state == h.bit_generator.state
