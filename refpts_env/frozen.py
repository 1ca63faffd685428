"""Frozen dataclass records built on hot paths without the per-field ``object.__setattr__``.

A frozen dataclass's generated ``__init__`` stores each field with ``object.__setattr__``, which costs
more than the rest of building the small records the pipeline and the channel make per agent, packet
and frame. :func:`frozen_record` gives the same instance for a fraction of that.
"""

from __future__ import annotations

from typing import Any, TypeVar

_T = TypeVar("_T")


def frozen_record(cls: type[_T], **fields: Any) -> _T:
    """``cls(**fields)`` for a frozen dataclass without ``__post_init__``, given every field in declaration order:
    the same instance (attributes in that order: the same pickle) without the frozen ``__init__``'s
    ``object.__setattr__`` per field (most of its cost)."""
    obj = object.__new__(cls)
    obj.__dict__.update(fields)
    return obj


__all__ = ["frozen_record"]
