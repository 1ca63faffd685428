"""The radio's compiled per-packet loss rows (``Radio.packet_losses``, ``Radio._loss_probability``) against their
numpy paths, bit for bit, on arbitrary link states: NaN and out-of-range coefficients, unsensed links, empty rows."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.comm import medium
from refpts_env.comm.contention import LinkContention
from refpts_env.comm.medium import Radio
from refpts_env.kernels import radio_kernels

pytestmark = pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the numpy path runs")


def _radio(rng: np.random.Generator, n_a: int, n_k: int, nan_heavy: bool) -> Radio:
    """A radio with only the state its loss rows read: sensing, frame errors, link index and contention (NaN on a
    few links, or, ``nan_heavy``, on most: NaN factors of either sign meeting in one product)."""
    r = object.__new__(Radio)
    i, j = np.triu_indices(n_a, 1)
    src, dst = np.concatenate([i, j]), np.concatenate([j, i])
    r._link_index = np.full((n_a, n_a), -1)
    r._link_index[src, dst] = np.arange(src.size)
    r.sensed = rng.random((n_a, n_a)) < 0.8
    r._p_pro = np.where(r.sensed, rng.choice([0.0, 1e-3, 0.4, 1.0], (n_a, n_a)), 1.0)
    n_l = src.size
    fixed = rng.choice(
        [0.0, -0.0, 1e-5, 1e-3, 0.999999, 1.5, -0.2], (n_l, n_k), p=[0.4, 0.1, 0.3, 0.17, 0.01, 0.01, 0.01]
    )
    per_s = rng.choice([0.0, 0.2, 5.0, 500.0], (n_l, n_k), p=[0.4, 0.3, 0.25, 0.05])
    rxb = rng.choice([0.0, 0.01, 0.5, 0.999999], n_l)
    # NaN on a few links only (one poisons its row's sum): a coefficient, an infinite rate, a busy receiver.
    fixed[0, -1], per_s[1, 0], rxb[2 % n_l] = np.nan, np.inf, np.nan
    fixed[n_l - 1, n_k // 2], rxb[n_l - 1] = -np.nan, np.nan  # both factors of the last product NaN, signs apart
    if nan_heavy:
        nan = rng.random((3, n_l, n_k)) < 0.05
        fixed[nan[0]], per_s[nan[1]] = np.nan, np.inf
        fixed[nan[2]] = -np.nan
        rxb[rng.random(n_l) < 0.3] = np.nan
    r._cont = LinkContention(rxb=rxb, fixed=fixed, per_second=per_s)
    r._lp_cache, r._link_cache = {}, {}
    return r


def _same(got: tuple[np.ndarray, np.ndarray], want: tuple[np.ndarray, np.ndarray]) -> None:
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape and g.tobytes() == w.tobytes()


@pytest.mark.parametrize("nan_heavy", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_compiled_loss_rows_give_the_numpy_rows(seed: int, nan_heavy: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """``packet_losses`` (M rows) and the one-duration ``_loss_probability`` (R receivers) compiled equal numpy's:
    the same sensing flags and loss probabilities, NaN where a coefficient is, no rows at all included."""
    rng = np.random.default_rng(seed)
    n_a, n_k = int(rng.integers(2, 6)), int(rng.integers(1, 130))
    r = _radio(rng, n_a, n_k, nan_heavy)
    cases = []
    for m in (0, 1, 5, 40):
        src = rng.integers(0, n_a, m)
        dst = (src + rng.integers(1, n_a, m)) % n_a
        cases.append((src, dst, rng.choice([0.0, 1e-4, 2e-3, 0.05, 1e9], m, p=[0.2, 0.3, 0.3, 0.1, 0.1])))
    sends = []
    for s in range(n_a):
        others = np.array([d for d in range(n_a) if d != s], dtype=np.int64)
        for n_r in (0, 1, others.size):
            sends.append((s, np.sort(rng.choice(others, n_r, replace=False)), np.array([rng.choice([0.0, 3e-4, 1.0])])))
    got_rows = [r.packet_losses(*c) for c in cases]
    got_sends = [r._loss_probability(*c) for c in sends]
    monkeypatch.setattr(medium, "radio_kernels", lambda: None)
    for c, g in zip(cases, got_rows, strict=True):
        _same(g, r.packet_losses(*c))
    r._link_cache = {}
    for c, g in zip(sends, got_sends, strict=True):
        _same(g, r._loss_probability(*c))
    flat = np.concatenate([g[1].ravel() for g in got_rows + got_sends])
    assert np.isnan(flat).any() and (nan_heavy or ((flat > 0) & (flat < 1)).any())  # NaN and real losses both occur


@pytest.mark.parametrize("n", [0, 1, 7, 300])
def test_blockage_exponents_kernel_gives_the_numpy_exponents(n: int) -> None:
    """The compiled exponents of ``Radio.prepare`` (the correlation's, copied, and lognormal_db's
    ``log(m) - 0.5 s2 + sqrt(s2) z``) equal numpy's expressions bit for bit: zero, huge, infinite and NaN logs."""
    from refpts_env.comm import _radio_kernels as rk

    rng = np.random.default_rng(n)
    x = rng.choice([0.0, -0.0, -1e-3, -30.0, -np.inf, np.nan], n)
    lm = rng.choice([-20.7, 0.0, 1.6, 2.3, 700.0, np.inf, np.nan], n)
    s2 = rng.choice([0.0, 1e-12, 0.05, 0.69, 3.0, np.inf, np.nan], n)
    z = rng.normal(0.0, 1.0, n)
    out = np.empty((2, n))
    rk.blockage_exponents(x, lm, s2, z, out)
    want = lm - 0.5 * s2 + np.sqrt(s2) * z
    assert out[0].tobytes() == x.tobytes() and out[1].tobytes() == want.tobytes()
