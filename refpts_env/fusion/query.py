"""Selective top-K query fusion between homogeneous backbones (the paper's Eqs. 6-8)."""

from __future__ import annotations

import numpy as np

#: Largest finite float32: fused queries saturate here instead of overflowing to inf.
_F32_MAX = float(np.finfo(np.float32).max)


def split_query(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split (N, 2d) queries into positional and semantic halves (Eq. 6)."""
    if q.ndim != 2 or q.shape[1] % 2:
        raise ValueError(f"queries must be (N, 2d) with an even width, got {q.shape}")
    d = q.shape[1] // 2
    return q[:, :d], q[:, d:]


def present_queries(q: np.ndarray | None, n: int) -> np.ndarray:
    """(n,) bool: rows that actually carry a query (senders send top-K only; the rest are all zero)."""
    if q is None:
        return np.zeros(n, bool)
    return np.any(q != 0, axis=1)


def fuse_queries(
    ego_q: np.ndarray,
    ego_rows: np.ndarray,
    sender_q: np.ndarray,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Add ``lam * q_S,sem`` to the matched ego queries' semantic halves; positional halves unchanged.

    Eq. 7: ``q*_E,sem = q_E,sem + lam * q_S,sem``; Eq. 8: ``q*_E = [q_E,pos; q*_E,sem]``. An ego query
    matched by several senders receives the sum of their terms (the additive aggregation, applied per
    sender). Also returns the cosine agreement of each pair's semantic halves against the ego's
    *original* semantic half (0 for zero vectors), usable as a confidence cue. The sums are taken in
    float64 and saturate at the float32 range: legal float32 queries near the float32 maximum would
    otherwise overflow to inf.

    Args:
        ego_q: (N, 2d) ego queries (not modified).
        ego_rows: (P,) ego row of each matched pair.
        sender_q: (P, 2d) the sender's query of each pair.
        lam: the scaling coefficient lambda in (0, 1].

    Returns:
        ``(fused, cos)``: (N, 2d) float32 fused queries and (P,) cosine agreements.
    """
    if sender_q.shape[1] != ego_q.shape[1]:
        raise ValueError(f"query widths differ: ego {ego_q.shape[1]}, sender {sender_q.shape[1]}")
    _, e_sem = split_query(ego_q)
    _, s_sem = split_query(sender_q)
    d = e_sem.shape[1]
    fused = ego_q.astype(np.float64, copy=True)
    np.add.at(fused[:, d:], ego_rows, lam * s_sem.astype(np.float64))
    a = e_sem[ego_rows].astype(np.float64)
    b = s_sem.astype(np.float64)
    na = np.linalg.norm(a, axis=1)
    nb = np.linalg.norm(b, axis=1)
    den = na * nb
    cos = np.divide(np.sum(a * b, axis=1), den, out=np.zeros(len(ego_rows)), where=den > 0)
    np.clip(fused, -_F32_MAX, _F32_MAX, out=fused)
    return fused.astype(np.float32), cos
