"""The tracker's live tracks as structure-of-arrays (one row per track)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from refpts_env.types import ObjectClass

N_CLASSES = len(ObjectClass)


@dataclass(eq=False)
class TrackState:
    """All live tracks, one row each."""

    ids: np.ndarray
    x: np.ndarray  # (N, 4)
    p: np.ndarray  # (N, 4, 4)
    z: np.ndarray
    size: np.ndarray  # (N, 3)
    has_size: np.ndarray
    yaw: np.ndarray
    votes: np.ndarray  # (N, classes) association counts per class
    score_sum: np.ndarray
    hits: np.ndarray
    own_hits: np.ndarray  # hits by the ego's own sensor (not only via V2V)
    misses: np.ndarray
    born: np.ndarray
    born_vel: np.ndarray  # born with a supplied velocity
    last_t: np.ndarray
    gt_id: np.ndarray
    source: np.ndarray
    confirmed: np.ndarray

    @classmethod
    def empty(cls) -> TrackState:
        return cls(
            ids=np.zeros(0, np.int64),
            x=np.zeros((0, 4)),
            p=np.zeros((0, 4, 4)),
            z=np.zeros(0),
            size=np.zeros((0, 3)),
            has_size=np.zeros(0, bool),
            yaw=np.zeros(0),
            votes=np.zeros((0, N_CLASSES), np.int64),
            score_sum=np.zeros(0),
            hits=np.zeros(0, np.int64),
            own_hits=np.zeros(0, np.int64),
            misses=np.zeros(0, np.int64),
            born=np.zeros(0),
            born_vel=np.zeros(0, bool),
            last_t=np.zeros(0),
            gt_id=np.zeros(0, np.int64),
            source=np.zeros(0, np.int16),
            confirmed=np.zeros(0, bool),
        )

    @classmethod
    def alloc(cls, n: int) -> TrackState:
        """``n`` rows of uninitialized tracks (for a compiled kernel to fill)."""
        return cls(
            ids=np.empty(n, np.int64),
            x=np.empty((n, 4)),
            p=np.empty((n, 4, 4)),
            z=np.empty(n),
            size=np.empty((n, 3)),
            has_size=np.empty(n, bool),
            yaw=np.empty(n),
            votes=np.empty((n, N_CLASSES), np.int64),
            score_sum=np.empty(n),
            hits=np.empty(n, np.int64),
            own_hits=np.empty(n, np.int64),
            misses=np.empty(n, np.int64),
            born=np.empty(n),
            born_vel=np.empty(n, bool),
            last_t=np.empty(n),
            gt_id=np.empty(n, np.int64),
            source=np.empty(n, np.int16),
            confirmed=np.empty(n, bool),
        )

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def arrays(self) -> tuple[np.ndarray, ...]:
        """Every field, in field order."""
        return (
            self.ids, self.x, self.p, self.z, self.size, self.has_size, self.yaw, self.votes, self.score_sum,
            self.hits, self.own_hits, self.misses, self.born, self.born_vel, self.last_t, self.gt_id, self.source,
            self.confirmed,
        )  # fmt: skip

    def select(self, idx: np.ndarray) -> TrackState:
        return TrackState(*[getattr(self, name)[idx] for name in _FIELDS])

    def extend(self, other: TrackState) -> TrackState:
        return TrackState(*[np.concatenate([getattr(self, name), getattr(other, name)]) for name in _FIELDS])

    @property
    def cls(self) -> np.ndarray:
        return self.votes.argmax(axis=1).astype(np.int16)  # ties -> lowest class code


_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(TrackState))
