"""The compiled settle of a burst (arrival then hand-over in one call) gives what the numpy code gives, bit for bit.

``bursts.deliver_bursts`` hands each small burst to ``_scheduler_kernels.settle`` with numba, and to ``_arrive``
then ``_collect`` without; the kernel is checked against the two kernels it joins (random blocks, pending ties at
``now``, absent receivers, nothing to decide or hand over), and whole channels against the numpy code, also with
the two paths taking turns on the same bursts (pending arrivals left by one path read by the other).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from test_channel_equivalence import _random_traffic

from refpts_env.comm import bursts
from refpts_env.kernels import scheduler_kernels


def _inputs(rng: np.random.Generator) -> dict:
    """One random burst block, arrival and hand-over (the argument names of ``settle``)."""
    f, A = int(rng.integers(1, 30)), int(rng.integers(2, 6))
    hi = int(rng.integers(0, f + 1))
    n = int(rng.integers(0, hi + 1)) if rng.random() < 0.8 else 0
    f0 = int(rng.integers(0, hi - n + 1)) if n else 0
    R = int(rng.integers(1, A)) if n else 0
    dst = np.sort(rng.choice(A, R, replace=False)).astype(np.int64)
    state = rng.choice(np.array([0, 1, 2, 3, 4], np.int8), (f, A)).astype(np.int8, order="F")
    if n:
        state[f0 : f0 + n][:, dst] = bursts.UNDECIDED
    cap = f * A + 6
    n_pend = int(rng.integers(0, 6))
    pf, pd, pt = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
    pf[:n_pend], pd[:n_pend] = rng.integers(0, max(hi, 1), n_pend), rng.integers(0, A, n_pend)
    pt[:n_pend] = rng.choice([0.5, 1.0, 1.5], n_pend)
    mode = int(rng.integers(0, 4))
    has_lost, has_radio = bool(rng.random() < 0.4), bool(rng.random() < 0.4)
    nb = 6
    return dict(
        tx_end=np.sort(rng.choice([0.9, 0.95, 0.97, 0.99], f)), f0=f0, fidx=np.zeros(0, np.int64), n=n,
        lat=0.002, js=0.003, draws=rng.random(n * R) * (0.1 if mode == 2 else 1.0), mode=mode,
        lost=rng.random((n, R)) < 0.3 if has_lost else np.zeros((0, 0), bool), has_lost=has_lost,
        sen=rng.random(R) < 0.2 if has_radio else np.zeros(0, bool),
        p_rad=rng.random((R, 1)) if has_radio else np.zeros((0, 1)),
        u_rad=rng.random((n, R)) if has_radio else np.zeros((0, 0)), has_radio=has_radio, measured_at=0.85,
        max_age=0.2 if rng.random() < 0.5 else 0.12, now=1.0, dst=dst, bstate=state, pf=pf, pd=pd, pt=pt,
        n_pend=n_pend, s=int(rng.integers(0, A)), expired=np.zeros((A, A), np.int64),
        loss=np.zeros((A, A), np.int64), dist_bin=rng.integers(-1, nb + 1, (A, A)),
        tried=np.zeros((A, nb), np.int64), good=np.zeros((A, nb), np.int64),
        n_open=int(np.isin(state[:hi], (bursts.PENDING, bursts.ARRIVED)).sum()) + n_pend, hi=hi,
        sizes=rng.integers(1, 1399, f), present=rng.random(A) < 0.8, ret=np.zeros((hi, A), bool, order="F"),
        work=np.zeros(3 * A, np.int64), deliv_p=np.zeros((A, A), np.int64), deliv_b=np.zeros((A, A), np.int64),
        newest=np.full((A, A), -np.inf),
    )  # fmt: skip


def _copy(kw: dict) -> dict:
    return {k: v.copy(order="K") if isinstance(v, np.ndarray) else v for k, v in kw.items()}


def _reference(kw: dict) -> tuple[int, int, int]:
    """``arrive`` then ``collect``, as ``_arrive_compiled`` then ``_collect`` call them (row views, concatenated
    pending arrivals)."""
    kern = scheduler_kernels()
    s, n_pend, n_open = kw["s"], kw["n_pend"], kw["n_open"]
    if kw["n"]:
        m, dropped = kern.arrive(
            *(kw[k] for k in ("tx_end", "f0", "fidx", "n", "lat", "js", "draws", "mode", "lost", "has_lost", "sen")),
            *(kw[k] for k in ("p_rad", "u_rad", "has_radio", "measured_at", "max_age", "now", "dst", "bstate")),
            kw["pf"][n_pend:], kw["pd"][n_pend:], kw["pt"][n_pend:],
            *(kw[k][s] for k in ("expired", "loss", "dist_bin", "tried", "good")),
        )  # fmt: skip
        n_open += kw["n"] * kw["dst"].size - dropped
        n_pend += m
    if kw["hi"] == 0 or n_open == 0:
        return n_open, n_pend, 0
    A = kw["bstate"].shape[1]
    w = kw["work"]
    total, n_sel, n_pend = kern.collect(
        kw["bstate"], kw["hi"], kw["sizes"], kw["present"], w[:A], w[A : 2 * A], kw["ret"], w[2 * A :],
        kw["deliv_p"][s], kw["deliv_b"][s], kw["newest"][s], kw["measured_at"], kw["pf"][:n_pend],
        kw["pd"][:n_pend], kw["pt"][:n_pend], kw["now"],
    )  # fmt: skip
    return n_open - total, n_pend, n_sel


@pytest.mark.parametrize("seed", range(6))
def test_settle_equals_arrive_then_collect(seed: int) -> None:
    """One call gives the two kernels' states, counters, pending arrivals (in order), heads and hand-overs."""
    pytest.importorskip("numba")
    kern = scheduler_kernels()
    rng = np.random.default_rng(seed)
    for _ in range(200):
        kw = _inputs(rng)
        ref = _copy(kw)
        want = _reference(ref)
        got = kern.settle(**kw)
        assert got == want
        _, n_pend, n_sel = got
        A = kw["bstate"].shape[1]
        for k in ("bstate", "expired", "loss", "tried", "good", "deliv_p", "deliv_b", "newest"):
            assert kw[k].tobytes() == ref[k].tobytes(), k
        for k in ("pf", "pd", "pt"):
            assert kw[k][:n_pend].tobytes() == ref[k][:n_pend].tobytes(), k
        sel = kw["work"][2 * A : 2 * A + n_sel]
        assert sel.tolist() == ref["work"][2 * A : 2 * A + n_sel].tolist()
        assert kw["work"][A:][sel].tolist() == ref["work"][A:][sel].tolist()
        assert kw["ret"][:, sel].tobytes() == ref["ret"][:, sel].tobytes()


@pytest.mark.parametrize(("seed", "grid"), [(s, g) for s in range(8) for g in (False, True)])
def test_paths_taking_turns_equal_numpy(seed: int, grid: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """Deliveries alternating between the compiled and the numpy code (each reading the pending arrivals the other
    left), and a small-block limit that moves bursts off the compiled settle mid-life, give numpy's channel."""
    pytest.importorskip("numba")
    monkeypatch.setattr(bursts, "scheduler_kernels", lambda: None)
    want = _random_traffic(seed, grid)
    turns = itertools.cycle([scheduler_kernels(), None, None])
    monkeypatch.setattr(bursts, "scheduler_kernels", lambda: next(turns))
    monkeypatch.setattr(bursts, "_SMALL_BLOCK", 40)
    assert _random_traffic(seed, grid) == want
