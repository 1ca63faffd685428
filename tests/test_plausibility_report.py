"""SenderHistory's reports (built without the frozen dataclass's __init__) are ordinary SenderReports."""

import dataclasses

import numpy as np
import pytest

from refpts_env.fusion.plausibility import SenderReport, _report


@pytest.mark.parametrize("vel", [None, np.ones((3, 2))])
def test_report_equals_constructor(vel: np.ndarray | None) -> None:
    xy = np.arange(6.0).reshape(3, 2)
    fast = _report(1.5, xy, vel, (2.0, -3.0))
    ref = SenderReport(1.5, xy, vel, (2.0, -3.0))
    assert type(fast) is SenderReport
    assert all(getattr(fast, f.name) is getattr(ref, f.name) for f in dataclasses.fields(SenderReport))
    assert list(vars(fast)) == [f.name for f in dataclasses.fields(SenderReport)]  # same field order
    assert dataclasses.replace(fast, measured_at=2.0).xy is xy
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.measured_at = 3.0  # type: ignore[misc]
