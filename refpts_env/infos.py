"""The per-agent ``infos`` dict, as a pure function of frame records."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

from refpts_env.frame import FrameRecord
from refpts_env.fusion.result import FusionStats

#: FusionStats' counters in ``FusionStats.as_dict`` order (looked up once, not per frame).
_STATS_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(FusionStats))


def fusion_counts(stats: FusionStats) -> dict[str, int]:
    """``dict(stats)`` (``FusionStats.as_dict``: every counter, then ``n_rejected_plausibility``), cheaper.

    ``as_dict`` asks ``dataclasses.fields`` on every call; this is called for every agent every frame.
    """
    state = stats.__dict__
    if type(stats) is FusionStats and tuple(state) == _STATS_FIELDS:
        # The instance holds exactly the counters, in order (a plain dataclass: what getattr reads): copy them.
        d = state.copy()
    else:
        d = {name: getattr(stats, name) for name in _STATS_FIELDS}
    d["n_rejected_plausibility"] = stats.n_rejected_plausibility
    return d


def agent_info(record: FrameRecord, i: int, last_odometer: float) -> dict[str, Any]:
    """``infos[agent]`` of agent ``i`` in ``record``.

    Args:
        record: the frame.
        i: agent index.
        last_odometer: the agent's odometer when it was last present (reported once it is gone).

    Returns:
        ``time``, ``frame``, ``speed``, ``lane`` (-1 when absent), ``collision``, ``on_road``,
        ``odometer``, ``comm`` (communication counters; empty without V2V); ``fusion`` (fusion
        counters) and ``n_tracks`` when the full pipeline ran for the agent.
    """
    col = record.columns()
    present = col.present[i]
    info: dict[str, Any] = {
        "time": float(record.world.time),
        "frame": record.index,
        "speed": col.speed[i] if present else 0.0,
        "lane": int(col.lane_index[i]) if present else -1,
        "collision": col.collided[i],
        "on_road": col.on_road[i] if present else False,
        "odometer": float(col.odometer[i]) if present else float(last_odometer),
    }
    a = record.agents[i]
    info["comm"] = dict(a.comm)
    if a.fused is not None:
        info["fusion"] = fusion_counts(a.fused.stats)
    if a.tracks is not None:
        info["n_tracks"] = len(a.tracks.objects)
    return info


def without_nan(metrics: dict[str, Any]) -> dict[str, Any]:
    """``metrics`` without its undefined (NaN) values: what ``infos["episode_metrics"]`` holds.

    Rows keep NaN for an undefined metric (``docs/columns.md``); ``infos`` leave it out, so two runs'
    infos compare equal exactly when they are the same.
    """
    return {k: v for k, v in metrics.items() if not (isinstance(v, float) and math.isnan(v))}


__all__ = ["agent_info", "fusion_counts", "without_nan"]
