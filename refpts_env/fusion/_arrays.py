"""Small array helpers of the per-call hot paths: the same results as the numpy calls they stand for, at a
fraction of their Python-level overhead (``ndarray.any``/``all`` and ``np.full`` go through Python wrappers
that cost several times the work on the tens of elements a fusion call has)."""

from __future__ import annotations

import numpy as np
from numpy.typing import DTypeLike


def any_set(mask: np.ndarray) -> bool:
    """``bool(mask.any())``: some element is nonzero (True; NaN counts as nonzero, as in ``any``)."""
    return np.count_nonzero(mask) > 0


def all_set(mask: np.ndarray) -> bool:
    """``bool(mask.all())``: every element is nonzero (True for an empty array, as ``all`` is)."""
    return np.count_nonzero(mask) == mask.size


def filled(n: int, value: object, dtype: DTypeLike) -> np.ndarray:
    """``np.full(n, value, dtype)``: the same array (``fill`` casts ``value`` as ``np.full``'s copy does)."""
    out = np.empty(n, dtype)
    out.fill(value)
    return out


__all__ = ["all_set", "any_set", "filled"]
