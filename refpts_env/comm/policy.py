"""Sharing policies: what a sender puts in its messages each frame.

A :class:`SharingPolicy` turns a sender's detections into at most two messages:

* the **query message** (only with ``top_k_queries > 0`` and detections that carry
  queries): the K most confident selected objects, with ``fields | Fields.QUERY`` (with
  ``top_k_min_score``, the K most confident rows scoring at least that, shared or not: a query
  detector's whole pool is ranked, as the paper's senders rank all their queries);
* the **main message**: every other selected object, most confident first, with the
  level's ``fields`` and no queries.

A row is in exactly one of them (their union is what the sender shares), because a
codec message carries queries for all of its objects or for none. The query
message comes first: under queue overload the channel drops a frame's *last*
packets first, i.e. the least confident objects of the main message.

Kinds:

* ``"fixed"``: one level, every object with ``score >= min_score``; the budget is ignored.
* ``"top_n"``: one level, the ``max_objects`` most confident; the budget is ignored.
* ``"adaptive"``: the paper's "adaptively adjusting the level of shared information
  based on network conditions": given a byte budget, the richest level of
  ``adaptive_levels`` that still carries at least ``min_coverage`` of the candidates,
  with as many objects (most confident first) as fit; if no level covers enough,
  the level carrying the most objects (the richest on ties). Then as many of the top-K queries as still fit.
  The default order pos_vel_size > pos_vel > pos_size > pos ranks velocity above size:
  velocity lets receivers compensate delay (fusion's ``compensate_delay``) and
  tracking predict, and it is the cheaper addition in both codec layouts.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from refpts_env.comm.message import LEVELS, Fields
from refpts_env.config import ConfigError, check_choice, check_range
from refpts_env.frozen import frozen_record
from refpts_env.types import ObjectSet

if TYPE_CHECKING:
    from refpts_env.comm.channel import ChannelConfig
    from refpts_env.comm.codec import Codec

_LEVEL_ORDER = ("pos_vel_size", "pos_vel", "pos_size", "pos")
_NO_ROWS = np.zeros(0, np.intp)
_NO_ROWS.flags.writeable = False  # (a shared constant)


@dataclass(frozen=True)
class PolicyConfig:
    """What a sender shares.

    Attributes:
        kind: "fixed", "top_n" or "adaptive" (see the module docstring).
        level: sharing level for "fixed" and "top_n", one of :data:`~refpts_env.comm.message.LEVELS`.
        max_objects: "top_n": how many (>= 1); "adaptive": an upper cap (0 = none); ignored by "fixed".
        top_k_queries: attach queries to the K most confident shared objects (0 = none; only
            when the detections carry queries, i.e. between homogeneous models).
        min_score: objects below this confidence are never shared, in [0, 1] (but see ``top_k_min_score``).
        top_k_min_score: None: the top-K queries are the K most confident *shared* objects; a number in
            [0, 1]: the K most confident rows scoring at least this, whether ``min_score`` shares them or
            not (they travel with their reference point in the query message). Not with "adaptive".
        adaptive_levels: levels "adaptive" may use, richest first (distinct LEVELS keys).
        min_coverage: "adaptive": a level is acceptable if it carries at least this fraction of
            the candidates, in (0, 1] (1 = a richer level only if nothing is left out).
        safety_factor: share of the estimated per-frame airtime a sender plans to use, in (0, 1]
            (CSMA never reaches 100 % utilisation; leave room for other traffic).
        min_loss_scale: lower bound of the delivery-ratio scaling of the budget, in [0, 1].
    """

    kind: Literal["fixed", "top_n", "adaptive"] = "fixed"
    level: str = "pos_vel_size"
    max_objects: int = 0
    top_k_queries: int = 0
    min_score: float = 0.0
    top_k_min_score: float | None = None
    adaptive_levels: tuple[str, ...] = _LEVEL_ORDER
    min_coverage: float = 1.0
    safety_factor: float = 0.5
    min_loss_scale: float = 0.25

    def __post_init__(self) -> None:
        check_choice("PolicyConfig.kind", self.kind, ("fixed", "top_n", "adaptive"))
        check_choice("PolicyConfig.level", self.level, LEVELS)
        check_range("PolicyConfig.max_objects", self.max_objects, 1 if self.kind == "top_n" else 0, 65535)
        check_range("PolicyConfig.top_k_queries", self.top_k_queries, 0, 65535)
        check_range("PolicyConfig.min_score", self.min_score, 0.0, 1.0)
        if self.top_k_min_score is not None:
            check_range("PolicyConfig.top_k_min_score", self.top_k_min_score, 0.0, 1.0)
            if self.kind == "adaptive":
                raise ConfigError(
                    "PolicyConfig.top_k_min_score needs kind 'fixed' or 'top_n' (adaptive budgets shared rows)"
                )
        if not self.adaptive_levels or len(set(self.adaptive_levels)) != len(self.adaptive_levels):
            raise ConfigError(
                f"PolicyConfig.adaptive_levels must be distinct and non-empty, got {self.adaptive_levels}"
            )
        for i, lv in enumerate(self.adaptive_levels):
            check_choice(f"PolicyConfig.adaptive_levels[{i}]", lv, LEVELS)
        check_range("PolicyConfig.min_coverage", self.min_coverage, 0.0, 1.0, lo_open=True)
        check_range("PolicyConfig.safety_factor", self.safety_factor, 0.0, 1.0, lo_open=True)
        check_range("PolicyConfig.min_loss_scale", self.min_loss_scale, 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class Selection:
    """What one sender shares in one frame.

    Iterating yields ``(fields, objects)`` per message to encode, query message first.

    Attributes:
        fields: the level's fields (never QUERY).
        objects: main-message rows, most confident first, ``query=None``.
        query_objects: the top-K rows with their queries, sent with ``fields | Fields.QUERY``
            (empty when no queries are shared).
        level: the level's name.
    """

    fields: Fields
    objects: ObjectSet
    query_objects: ObjectSet
    level: str

    def messages(self) -> list[tuple[Fields, ObjectSet]]:
        """The messages to encode: the query message (if any), then the main one (omitted only when
        it would be empty next to a query message; alone, an empty one is a pose heartbeat)."""
        out: list[tuple[Fields, ObjectSet]] = []
        if len(self.query_objects):
            out.append((self.fields | Fields.QUERY, self.query_objects))
        if len(self.objects) or not out:
            out.append((self.fields, self.objects))
        return out

    def __iter__(self) -> Iterator[tuple[Fields, ObjectSet]]:
        return iter(self.messages())

    @property
    def n_objects(self) -> int:
        """Objects shared in all messages."""
        return len(self.objects) + len(self.query_objects)

    def payload_bytes(self, codec: Codec) -> int:
        """Exact encoded size of all messages (``codec.message_bytes`` summed)."""
        return sum(
            codec.message_bytes(len(o), f, 0 if o.query is None or not f & Fields.QUERY else o.query.shape[1])
            for f, o in self.messages()
        )


class SharingPolicy:
    """Chooses a sender's fields and objects each frame.

    Args:
        cfg: the policy configuration.
        codec: the codec the messages will be encoded with (sizes and encodable ranges).
    """

    def __init__(self, cfg: PolicyConfig, codec: Codec) -> None:
        if not isinstance(cfg, PolicyConfig):
            raise ConfigError(f"cfg must be a PolicyConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.codec = codec
        # The empty query sets handed out, per query width (-1: none); see _no_rows.
        self._empty: dict[int, ObjectSet] = {}

    # ------------------------------------------------------------------ budget

    def estimate_budget(
        self,
        cfg_channel: ChannelConfig,
        n_senders_sharing: int,
        frame_dt: float,
        recent_delivery_ratio: float = 1.0,
    ) -> float:
        """Payload bytes this sender may offer per frame (``inf`` for an unlimited channel).

        On-air bytes ``B = capacity / 8 * frame_dt`` (divided by ``n_senders_sharing`` on a
        shared medium), scaled by ``safety_factor`` and by the recent delivery ratio clipped to
        ``[min_loss_scale, 1]`` (losses and queue drops usually mean congestion: offer less);
        then the per-packet overhead of the ``ceil(B / (max_payload + overhead))`` packets is
        subtracted. Approximate by design (the codec's packets may not be full); the channel
        enforces the real limit.

        Raises:
            ValueError: on a non-positive sender count or frame period, or a ratio outside [0, 1].
        """
        if isinstance(n_senders_sharing, bool) or not isinstance(n_senders_sharing, (int, np.integer)):
            raise ValueError(f"n_senders_sharing must be an integer, got {n_senders_sharing!r}")
        if n_senders_sharing < 1:
            raise ValueError(f"n_senders_sharing must be >= 1, got {n_senders_sharing}")
        if not (math.isfinite(frame_dt) and frame_dt > 0):
            raise ValueError(f"frame_dt must be a positive number of seconds, got {frame_dt!r}")
        r = 1.0 if recent_delivery_ratio is None or math.isnan(recent_delivery_ratio) else recent_delivery_ratio
        if not 0.0 <= r <= 1.0:
            raise ValueError(f"recent_delivery_ratio must be in [0, 1], got {recent_delivery_ratio!r}")
        if math.isinf(cfg_channel.capacity_bps):
            return math.inf
        share = 1 if cfg_channel.medium == "per_sender" else int(n_senders_sharing)
        on_air = cfg_channel.capacity_bps / 8.0 * frame_dt / share
        on_air *= self.cfg.safety_factor * min(1.0, max(self.cfg.min_loss_scale, r))
        o = cfg_channel.overhead_bytes
        packets = math.ceil(on_air / (cfg_channel.max_payload_bytes + o))
        return float(max(0, math.floor(on_air - packets * o)))

    # --------------------------------------------------------------- selection

    def select(self, dets: ObjectSet, budget_bytes: float | None = None) -> Selection:
        """Choose what to share from ``dets`` (the sender's detections, its local frame).

        Args:
            dets: detections; rows the codec cannot encode for a level are never chosen.
            budget_bytes: payload bytes (``Codec.message_bytes`` units) for "adaptive";
                ``None`` or ``inf`` = unlimited. Ignored by "fixed" and "top_n".

        Returns:
            The :class:`Selection`; iterate it for ``(fields, objects)`` messages.

        Raises:
            TypeError: if ``dets`` is not an ObjectSet.
            ValueError: if ``budget_bytes`` is NaN or negative.
        """
        if not isinstance(dets, ObjectSet):
            raise TypeError(f"dets must be an ObjectSet, got {type(dets).__name__}")
        budget = math.inf if budget_bytes is None else float(budget_bytes)
        if math.isnan(budget) or budget < 0:
            raise ValueError(f"budget_bytes must be >= 0 (or None), got {budget_bytes!r}")
        cfg = self.cfg
        # Most confident first; stable so equal scores keep detector order (deterministic).
        ranked = np.argsort(-dets.score, kind="stable")
        qdim = 0 if dets.query is None else int(dets.query.shape[1])
        if cfg.kind == "adaptive":
            level, rows, k = self._adaptive(dets, ranked[dets.score[ranked] >= cfg.min_score], budget, qdim)
        else:
            level = cfg.level
            # The confident rows in rank order, then the encodable ones: one mask over the rows, gathered once.
            rows = ranked[((dets.score >= cfg.min_score) & self.codec.encodable(dets, LEVELS[level]))[ranked]]
            if cfg.kind == "top_n":
                rows = rows[: cfg.max_objects]
            k = cfg.top_k_queries if qdim else 0
        fields = LEVELS[level]
        pool = rows
        if cfg.top_k_min_score is not None and k > 0:  # ranked over every row, shared or not
            pool = ranked[dets.score[ranked] >= cfg.top_k_min_score]
            pool = pool[self.codec.encodable(dets, fields)[pool]]
        q_rows = self._query_rows(dets, pool, fields, k)
        main = rows[~np.isin(rows, q_rows)] if q_rows.size else rows
        # rows and q_rows are integer index arrays: take() copies the rows select() would (no checks needed).
        objects = dets.take(main)
        # (Selection(...) of every field, in their order: a frozen dataclass without __post_init__)
        return frozen_record(
            Selection,
            fields=fields,
            objects=objects if objects.query is None else objects.updated(query=None),
            query_objects=dets.take(q_rows) if q_rows.size else self._no_rows(dets),
            level=level,
        )

    def _no_rows(self, dets: ObjectSet) -> ObjectSet:
        """``dets.take(<no rows>)``, built once per query width and reused (the usual frame shares no queries).

        An ObjectSet's dtypes and trailing shapes are canonical (its constructor makes them so), so a zero-row
        set depends on its query width only; with no rows there is nothing a holder could write.
        """
        key = -1 if dets.query is None else int(dets.query.shape[1])
        empty = self._empty.get(key)
        if empty is None:
            empty = self._empty[key] = dets.take(_NO_ROWS)
        return empty

    def _query_rows(self, dets: ObjectSet, rows: np.ndarray, fields: Fields, k: int) -> np.ndarray:
        """The first ``k`` of ``rows`` whose queries are encodable (rows are most confident first)."""
        if k <= 0 or dets.query is None or rows.size == 0:
            return rows[:0]
        ok = self.codec.encodable(dets, fields | Fields.QUERY)[rows]
        return rows[ok][:k]

    def _cost(self, n_main: int, k: int, fields: Fields, qdim: int) -> int:
        main = self.codec.message_bytes(n_main, fields) if n_main > 0 or k == 0 else 0
        return main + (self.codec.message_bytes(k, fields | Fields.QUERY, qdim) if k > 0 else 0)

    def _adaptive(self, dets: ObjectSet, order: np.ndarray, budget: float, qdim: int) -> tuple[str, np.ndarray, int]:
        cfg = self.cfg
        cap = cfg.max_objects if cfg.max_objects > 0 else None
        best: tuple[int, str, np.ndarray] | None = None
        chosen: tuple[str, np.ndarray] | None = None
        for level in cfg.adaptive_levels:
            f = LEVELS[level]
            cand = order[self.codec.encodable(dets, f)[order]][:cap]
            fit = cand.size if math.isinf(budget) else min(cand.size, self.codec.max_objects(budget, f))
            if fit >= math.ceil(cfg.min_coverage * cand.size):
                chosen = (level, cand[:fit])
                break
            if best is None or fit > best[0]:
                best = (fit, level, cand[:fit])
        if chosen is None:
            assert best is not None  # adaptive_levels is non-empty
            # Nothing fits at all: report the poorest level (an empty message is level-agnostic).
            chosen = (best[1], best[2]) if best[0] > 0 else (cfg.adaptive_levels[-1], best[2])
        level, rows = chosen
        k_max = min(cfg.top_k_queries, rows.size) if qdim else 0
        if k_max == 0 or math.isinf(budget):
            return level, rows, k_max
        f = LEVELS[level]
        q_ok = int(self.codec.encodable(dets, f | Fields.QUERY)[rows].sum())
        for k in range(min(k_max, q_ok), 0, -1):
            if self._cost(rows.size - k, k, f, qdim) <= budget:
                return level, rows, k
        return level, rows, 0
