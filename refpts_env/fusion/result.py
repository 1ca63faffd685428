"""What one fusion call returns: the fused points with per-row flags, and the frame's counts."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, fields

import numpy as np

from refpts_env.frozen import frozen_record
from refpts_env.types import ObjectSet


@dataclass
class FusionStats:
    """Per-frame counts. Rejections count sender points; ``n_added`` counts added candidates."""

    n_own: int = 0
    n_received: int = 0
    n_matched: int = 0
    n_merged: int = 0
    n_added: int = 0
    n_suppressed: int = 0
    n_rejected_outside: int = 0
    n_rejected_self: int = 0
    n_rejected_invalid: int = 0
    n_rejected_stale: int = 0
    n_rejected_range: int = 0
    n_rejected_motion: int = 0
    n_rejected_los: int = 0
    n_queries_fused: int = 0

    @property
    def n_rejected_plausibility(self) -> int:
        """Points rejected by plausibility checks (a) + (b) + (c)."""
        return self.n_rejected_range + self.n_rejected_motion + self.n_rejected_los

    def as_dict(self) -> dict[str, int]:
        """All counts (including ``n_rejected_plausibility``) as a plain dict, e.g. for ``infos``."""
        d = {name: getattr(self, name) for name in _STAT_NAMES}
        d["n_rejected_plausibility"] = self.n_rejected_plausibility
        return d

    def __iter__(self) -> Iterator[tuple[str, int]]:
        """``dict(stats)`` works: iterates ``(name, count)`` pairs."""
        return iter(self.as_dict().items())


#: FusionStats' field names in declaration order (``dataclasses.fields`` per call costs more than the dict).
_STAT_NAMES: tuple[str, ...] = tuple(f.name for f in fields(FusionStats))


@dataclass(frozen=True, eq=False)
class FusionResult:
    """The fused reference points of one ego and frame.

    Attributes:
        objects: fused points in the ego frame; ``source`` is the ego's index for rows its own sensor
            saw (kept or matched) and the sender's for rows only known via V2V.
        has_vel: (N,) the row's velocity is a real estimate (else zero / unknown).
        has_size: (N,) the row's size is a real estimate (else a class default).
        from_v2v: (N,) the row exists only thanks to received points.
        support: (N,) number of distinct agents whose points back the row.
        stats: counts for this frame.
    """

    objects: ObjectSet
    has_vel: np.ndarray
    has_size: np.ndarray
    from_v2v: np.ndarray
    support: np.ndarray
    stats: FusionStats = field(default_factory=FusionStats)


def fusion_result(
    objects: ObjectSet,
    has_vel: np.ndarray,
    has_size: np.ndarray,
    from_v2v: np.ndarray,
    support: np.ndarray,
    stats: FusionStats,
) -> FusionResult:
    """``FusionResult(...)`` without the frozen ``__init__`` (the same instance; once per fusion call)."""
    return frozen_record(
        FusionResult, objects=objects, has_vel=has_vel, has_size=has_size, from_v2v=from_v2v, support=support,
        stats=stats,
    )  # fmt: skip
