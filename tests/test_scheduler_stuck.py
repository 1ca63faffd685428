"""A discard that leaves its own row waiting ends the queue service with ``scheduler.SchedulerError``.

Every walk of ``refpts_env.comm.scheduler`` (the Python walk, the array walk, the compiled segment walk and the
one-call pooled serve) comes back to a row whose discard did not take it out of the queue; instead of looping forever
each raises an error naming the station's queue. Built here by discards that do nothing (the Python ``_discard``, and
``_scheduler_kernels._discard_pooled`` under the pure-Python bodies of the pooled kernels, as numba compiles them),
each under a deadline so that a regression fails instead of hanging the suite.
"""

from __future__ import annotations

import dataclasses
import faulthandler
import signal
from collections.abc import Iterator

import pytest
from test_burst_pool import _queued_channel

from refpts_env.comm import scheduler

#: Seconds a test may run before the deadline fails it.
_DEADLINE_S = 30.0


@pytest.fixture
def deadline() -> Iterator[None]:
    """Fail a test still running after ``_DEADLINE_S`` (a hang in compiled code, where no Python signal handler
    runs, ends the process after twice as long, with the stacks)."""

    def _expire(*_: object) -> None:
        raise TimeoutError(f"the queue service did not end within {_DEADLINE_S} s")

    previous = signal.signal(signal.SIGALRM, _expire)
    signal.setitimer(signal.ITIMER_REAL, _DEADLINE_S)
    faulthandler.dump_traceback_later(2 * _DEADLINE_S, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def _late_channel(seed: int) -> object:
    """:func:`_queued_channel`'s channel with ``max_age_s`` 0.3 s: a few rows go on air, then the walk reaches rows
    to discard."""
    _, _, ch = _queued_channel(seed)
    if not any(ch._queues):
        pytest.skip("this seed queues no burst")
    ch.cfg = dataclasses.replace(ch.cfg, max_age_s=0.3)
    return ch


def _serve_stuck(ch: object) -> None:
    """Serve ``ch`` and expect the error of a discard that left its row waiting."""
    with pytest.raises(scheduler.SchedulerError, match=r"station \d+'s queue: discarding row \d+ left it waiting"):
        scheduler.advance_vector(ch, 5.0)


def _no_discard(*_: object) -> None:
    """A discard that discards nothing."""


@pytest.mark.parametrize("seed", [0, 1, 2, 4])
@pytest.mark.parametrize("walk", ["python", "arrays", "segments"])
def test_a_discard_leaving_its_row_raises_in_the_walks(
    seed: int, walk: str, deadline: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The Python walk of ``_serve`` (no kernels: the numba-less path), its array walk (``_serve_arrays``) and the
    compiled segment walk (``_serve_compiled``, ``_SERVE_POOLED`` off) raise instead of looping."""
    ch = _late_channel(seed)
    monkeypatch.setattr(scheduler, "_discard", _no_discard)
    if walk == "segments":
        pytest.importorskip("numba")
        monkeypatch.setattr(scheduler, "_SERVE_POOLED", False)
        monkeypatch.setattr(scheduler, "_COMPILED_MIN_ROWS", 0)
    else:
        monkeypatch.setattr(scheduler, "scheduler_kernels", lambda: None)
        if walk == "arrays":
            monkeypatch.setattr(scheduler, "_MIN_SVC_REL", float("inf"))  # no service time is long enough
    _serve_stuck(ch)


@pytest.mark.parametrize("seed", [0, 1, 2, 4])
@pytest.mark.parametrize("one_call", [True, False])
def test_a_discard_leaving_its_row_raises_in_the_pooled_serve(
    seed: int, one_call: bool, deadline: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``serve_pooled`` (through ``prepare_serve``, or through ``_serve_pooled`` when the rows go to ``_serve``
    first) reports its stuck discard and the caller raises: the kernels' Python bodies (``py_func``) with
    ``_discard_pooled`` doing nothing."""
    pytest.importorskip("numba")
    kernels = scheduler.scheduler_kernels()
    ch = _late_channel(seed)
    monkeypatch.setattr(kernels, "_discard_pooled", _no_discard)
    monkeypatch.setattr(kernels, "serve_pooled", kernels.serve_pooled.py_func)
    monkeypatch.setattr(kernels, "prepare_serve", kernels.prepare_serve.py_func)
    monkeypatch.setattr(scheduler, "_COMPILED_MIN_ROWS", 0)
    if not one_call:  # prepare_serve hands the rows back (its min_rows too high: PS_ROWS); _serve takes _serve_pooled
        real = kernels.prepare_serve
        monkeypatch.setattr(kernels, "prepare_serve", lambda *a: real(*a[:23], 10**9, *a[24:]))
    _serve_stuck(ch)
