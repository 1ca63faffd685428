"""infos.fusion_counts against FusionStats.as_dict: the same keys, order and values."""

from __future__ import annotations

from dataclasses import dataclass

from refpts_env.fusion.result import FusionStats
from refpts_env.infos import fusion_counts


@dataclass
class _Doubled(FusionStats):
    """A subclass whose counter is a property over the instance value (getattr and the instance dict differ)."""

    @property  # type: ignore[override]
    def n_matched(self) -> int:  # type: ignore[override]
        return 2 * self.__dict__.get("n_matched", 0)

    @n_matched.setter
    def n_matched(self, v: int) -> None:
        self.__dict__["n_matched"] = v


def _same(stats: FusionStats) -> None:
    got, want = fusion_counts(stats), stats.as_dict()
    assert list(got.items()) == list(want.items())
    assert all(type(got[k]) is type(want[k]) for k in want)


def test_fusion_counts_equal_as_dict() -> None:
    _same(FusionStats())
    s = FusionStats(n_own=3, n_received=7, n_rejected_los=2)
    s.n_merged += 4
    s.n_rejected_range = 1
    _same(s)
    s.extra = 5  # type: ignore[attr-defined]  # an attribute beyond the counters stays out
    _same(s)
    t = FusionStats(n_own=1)
    del t.n_added  # the class default then shows through getattr
    _same(t)
    _same(_Doubled(n_matched=3))
