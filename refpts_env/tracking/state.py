"""The tracker's live tracks as structure-of-arrays (one row per track), and the same tracks packed into a few
row blocks with spare capacity (:class:`PackedTracks`, the compiled path's state)."""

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

    def copy(self) -> TrackState:
        """The tracks in arrays of their own (C-contiguous)."""
        return TrackState(*[a.copy() for a in self.arrays()])

    def extend(self, other: TrackState) -> TrackState:
        return TrackState(*[np.concatenate([getattr(self, name), getattr(other, name)]) for name in _FIELDS])

    @property
    def cls(self) -> np.ndarray:
        return self.votes.argmax(axis=1).astype(np.int16)  # ties -> lowest class code


_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(TrackState))


class PackedTracks:
    """The live tracks packed into five row blocks with spare rows, so that births and deaths rewrite rows in
    place (compiled, :func:`refpts_env.tracking._kernels.compact`) instead of allocating every field anew.

    Row ``k`` of each block is track ``k`` (the first ``n`` rows are live): ``f`` (float64) ``x`` in columns
    0-3, ``z`` 4, ``size`` 5-7, ``yaw`` 8, ``score_sum`` 9, ``born`` 10, ``last_t`` 11; ``p`` (float64, (cap, 4,
    4)) the covariances; ``i`` (int64) ``ids`` 0, ``hits`` 1, ``own_hits`` 2, ``misses`` 3, ``gt_id`` 4, ``votes``
    5 on; ``b`` (bool) ``has_size`` 0, ``born_vel`` 1, ``confirmed`` 2; ``src`` (int16) ``source``. The compiled
    kernels read the same layout (``_kernels.views``; ``tests/test_tracker.py`` checks they agree).
    """

    __slots__ = ("b", "cap", "f", "i", "n", "p", "src")

    def __init__(self, cap: int) -> None:
        self.f = np.zeros((cap, 12))
        self.p = np.zeros((cap, 4, 4))
        self.i = np.zeros((cap, 5 + N_CLASSES), np.int64)
        self.b = np.zeros((cap, 3), bool)
        self.src = np.zeros(cap, np.int16)
        self.n = 0
        self.cap = cap  # rows allocated

    @classmethod
    def from_state(cls, s: TrackState) -> PackedTracks:
        """The tracks ``s``, copied into blocks with spare capacity."""
        out = cls(max(2 * len(s), 16))
        out.n = len(s)
        v = out.state()
        for name in _FIELDS:
            getattr(v, name)[...] = getattr(s, name)
        return out

    def reserve(self, rows: int) -> None:
        """Room for at least ``rows`` tracks (the capacity at least doubles; live rows are kept)."""
        if rows <= self.cap:
            return
        grown = PackedTracks(max(2 * self.cap, rows))
        n = grown.n = self.n
        for name in ("f", "p", "i", "b", "src"):
            getattr(grown, name)[:n] = getattr(self, name)[:n]
        self.f, self.p, self.i, self.b, self.src = grown.f, grown.p, grown.i, grown.b, grown.src
        self.cap = grown.cap

    def state(self) -> TrackState:
        """The live tracks as a :class:`TrackState` of views into the blocks (writes go to the blocks)."""
        n, f, i, b = self.n, self.f, self.i, self.b
        return TrackState(
            ids=i[:n, 0],
            x=f[:n, 0:4],
            p=self.p[:n],
            z=f[:n, 4],
            size=f[:n, 5:8],
            has_size=b[:n, 0],
            yaw=f[:n, 8],
            votes=i[:n, 5:],
            score_sum=f[:n, 9],
            hits=i[:n, 1],
            own_hits=i[:n, 2],
            misses=i[:n, 3],
            born=f[:n, 10],
            born_vel=b[:n, 1],
            last_t=f[:n, 11],
            gt_id=i[:n, 4],
            source=self.src[:n],
            confirmed=b[:n, 2],
        )
