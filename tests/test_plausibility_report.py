"""SenderHistory's reports and prepare's Senders (built with frozen_record) equal their constructors' instances."""

import dataclasses

import numpy as np

from refpts_env.fusion import prepare
from refpts_env.fusion.plausibility import SenderHistory, SenderReport
from refpts_env.types import ObjectSet, Pose


class _Msg:
    """The fields check_world reads of a message."""

    def __init__(self, sender: int, t: float) -> None:
        self.sender, self.measured_at, self.pose = sender, t, Pose(2.0, -3.0, 0.25)


def _same(fast: object, ref: object) -> None:
    assert type(fast) is type(ref)
    assert list(vars(fast)) == list(vars(ref))  # same attribute order: the same pickle
    assert all(vars(fast)[k] is vars(ref)[k] or vars(fast)[k] == vars(ref)[k] for k in vars(ref))


def test_history_reports_equal_constructor() -> None:
    wxy, wv = np.arange(10.0).reshape(5, 2), np.ones((5, 2))
    hist = SenderHistory()
    msgs = [_Msg(1, 0.5), _Msg(2, 0.5)]
    hist.check_world(wxy, wv, np.zeros(5, bool), [2, 3], msgs, [True, False], None, "x")  # type: ignore[arg-type]
    one, two = hist._last[1], hist._last[2]
    _same(one, SenderReport(0.5, one.xy, one.vel, (2.0, -3.0)))
    _same(two, SenderReport(0.5, two.xy, None, (2.0, -3.0)))
    assert one.xy.tobytes() == wxy[:2].tobytes() and two.xy.tobytes() == wxy[2:].tobytes()
    assert dataclasses.replace(one, measured_at=1.0).xy is one.xy


def test_senders_equal_constructor() -> None:
    o = ObjectSet.empty()
    group, has = np.zeros(0, np.int64), np.zeros(1, bool)
    fast = prepare.Senders.record(o, group, [0], has, has, [None])
    _same(fast, prepare.Senders(o, group, [0], has, has, [None]))
