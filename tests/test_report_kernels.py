"""The channel report's kernels (per-agent sums, busy ratio without a radio, feedback) vs their list/numpy paths."""

from __future__ import annotations

import pickle
import types

import numpy as np
import pytest

from refpts_env.comm import report
from refpts_env.comm.channel import decayed_feedback, sensed_busy_ratio
from refpts_env.comm.report import ChannelReport, summary_columns
from refpts_env.kernels import radio_kernels
from refpts_env.metrics.comm import COMM_TOTALS, CommMetrics

needs_numba = pytest.mark.skipif(radio_kernels() is None, reason="numba not installed: only the list path runs")


def _report(rng: np.random.Generator, a: int, p_finite: float, big: bool = False) -> ChannelReport:
    """A report of ``a`` agents with random int64 counts (``big``: near 2**52) and an AoI with inf, NaN, 0."""

    def counts(*shape: int) -> np.ndarray:
        hi = 2**52 if big else 5
        return (rng.integers(0, hi, shape) * (rng.random(shape) < 0.6)).astype(np.int64)

    aoi = rng.random((a, a)) * 10.0 ** rng.integers(-3, 3, (a, a)).astype(float)
    aoi[rng.random((a, a)) >= p_finite] = np.inf
    aoi[rng.random((a, a)) < 0.05] = np.nan
    aoi[rng.random((a, a)) < 0.05] = 0.0
    aoi[rng.random((a, a)) < 0.03] = -np.inf
    return ChannelReport(
        t_start=0.0,
        t_end=0.2,
        packets_offered=counts(a),
        bytes_offered=counts(a),
        packets_sent=counts(a),
        bytes_sent=counts(a),
        dropped_queue=counts(a),
        dropped_expired_tx=counts(a),
        packets_delivered=counts(a, a),
        bytes_delivered=counts(a, a),
        dropped_loss=counts(a, a),
        dropped_expired=counts(a, a),
        dropped_out_of_range=counts(a, a),
        aoi=aoi,
    )


def _same(got: object, want: object) -> None:
    assert pickle.dumps(got) == pickle.dumps(want)  # the same types, ints and float bits (NaN, -0.0 included)


@needs_numba
@pytest.mark.parametrize("a", [0, 1, 2, 4, 7, 8, 9, 13])
def test_report_sums_kernel_equals_the_list_path(a: int) -> None:
    rng = np.random.default_rng(100 + a)
    kernels = radio_kernels()
    for trial in range(40):
        rep = _report(rng, a, float(rng.choice([0.0, 0.5, 0.9, 1.0])), big=trial % 5 == 0)
        got = summary_columns(rep.count_arrays(), rep.aoi, kernels)
        want = summary_columns(rep.count_arrays(), rep.aoi, None)
        _same(got, want)
        assert all(type(v) is int for row in got[0] for v in row)
        assert [len(row) for row in got[0]] == [len(report.SUMMARY_COLUMNS)] * a


@needs_numba
def test_report_sums_edge_cases() -> None:
    """All-inf and all-NaN AoI, a column of exactly 7 and 8 finite entries, ties of equal values."""
    rng = np.random.default_rng(7)
    kernels = radio_kernels()
    for aoi in (np.full((9, 9), np.inf), np.full((9, 9), np.nan), np.full((9, 9), 0.1)):
        rep = _report(rng, 9, 1.0)
        aoi = aoi.copy()
        aoi[:1, 3] = np.inf  # column 3: 8 finite
        aoi[:2, 4] = np.nan  # column 4: 7 finite (when the rest are finite)
        args = (rep.count_arrays(), aoi)
        _same(summary_columns(*args, kernels), summary_columns(*args, None))


@needs_numba
def test_agent_summaries_equal_with_and_without_the_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    reps = [_report(rng, a, 0.8) for a in (0, 1, 4, 9)]
    got = [r.agent_summaries() for r in reps]
    monkeypatch.setattr(report, "radio_kernels", lambda: None)
    _same(got, [r.agent_summaries() for r in reps])
    _same(got, [[r.agent_summary(i) for i in range(len(r.packets_offered))] for r in reps])


@needs_numba
@pytest.mark.parametrize("a", [0, 1, 2, 4, 9])
def test_sensed_busy_ratio_kernel_equals_numpy(a: int) -> None:
    """Random distances with NaN (unknown positions), ties at the range, zero/inf airtime, odd windows.

    No NaN airtime (the channel's is a sum of finite durations): with it and an inf elsewhere two NaNs of
    other signs meet in one sum, whose result the compiler's free choice of operand order decides.
    """
    rng = np.random.default_rng(200 + a)
    kernels = radio_kernels()
    for trial in range(40):
        dist = rng.choice([0.0, 100.0, 299.0, 300.0, 301.0, np.nan], (a, a)) + (trial % 2) * rng.random((a, a))
        airtime = rng.choice([0.0, 1e-3, 0.02, 0.5, np.inf], a) * rng.random(a)
        for window in (0.1, 1e-9, 0.0, -1.0, np.inf, np.nan):
            got = sensed_busy_ratio(dist, 300.0, airtime, window, kernels)
            with np.errstate(invalid="ignore"):  # (0 * inf, inf / inf)
                want = sensed_busy_ratio(dist, 300.0, airtime, window, None)
            assert got.dtype == want.dtype and got.shape == want.shape == (a,)
            assert got.tobytes() == want.tobytes(), (trial, window)


@needs_numba
@pytest.mark.parametrize("a", [0, 1, 3, 8])
def test_decayed_feedback_kernel_equals_numpy(a: int) -> None:
    rng = np.random.default_rng(300 + a)
    kernels = radio_kernels()
    for trial in range(40):
        rep = _report(rng, a, 1.0, big=trial % 4 == 0)
        fb = rng.random((4, a)) * 10.0 ** rng.integers(-2, 17, (4, a)).astype(float)
        for decay in (0.5, 0.0, 0.9, 0, 1e-300):
            got = decayed_feedback(decay, fb, rep, kernels)
            want = decayed_feedback(decay, fb, rep, None)
            assert got.dtype == want.dtype and got.shape == want.shape == (4, a)
            assert got.tobytes() == want.tobytes(), (trial, decay)


def test_comm_metrics_pdr_sums_equal_each_egos_own() -> None:
    """CommMetrics sums the link tables once per frame for every ego: the same PDR entries as each ego's rows."""
    rng = np.random.default_rng(9)
    a, nb = 4, 3
    m = object.__new__(CommMetrics)
    m.egos, m.names = [0, 2, 3], ["e0", "e1", "e2", "e3"]
    m._tot = {i: dict.fromkeys((*COMM_TOTALS, "frames"), 0) for i in m.egos}
    m._cbr, m._pdr, m._edges, m._full = dict.fromkeys(m.egos, 0.0), None, (), False
    tried = {i: np.zeros(nb, np.int64) for i in m.egos}
    ok = {i: np.zeros(nb, np.int64) for i in m.egos}
    edges = (0.0, 50.0, 100.0, 200.0)
    for frame in range(30):
        t = rng.integers(0, 3, (a, nb)) * (rng.random((a, nb)) < 0.5)
        rep = types.SimpleNamespace(link_tried=t, link_ok=np.minimum(t, rng.integers(0, 3, (a, nb))))
        rep.pdr_bin_edges_m = edges
        if frame % 7 == 3:  # a frame without a report
            rep = None
        comm = [{"packets_delivered": 1, "packets_lost": frame % 2, "channel_busy_ratio": 0.25} for _ in range(a)]
        m.observe(
            types.SimpleNamespace(pipeline="full", channel=rep, agents=[types.SimpleNamespace(comm=c) for c in comm])
        )
        if rep is not None:
            for i in m.egos:
                tried[i] = rep.link_tried[i] + tried[i]
                ok[i] = rep.link_ok[i] + ok[i]
    out = m.summary()
    for i in m.egos:
        name = m.names[i]
        want = {
            f"comm_pdr_{edges[b]:g}_{edges[b + 1]:g}": float(ok[i][b] / tried[i][b]) for b in np.flatnonzero(tried[i])
        }
        got = {k: v for k, v in out[name].items() if k.startswith("comm_pdr_")}
        assert pickle.dumps(got) == pickle.dumps(want)
        assert got
