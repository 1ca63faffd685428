"""The static side of a SUMO network: the shipped files, their routes and vTypes, and the lane table.

Everything here is read once, when a backend is built (:func:`load_network`); nothing here
talks to a running simulation. Shapes and positions stay in SUMO's world coordinates, which
are the project's (x east, y north, metres).
"""

from __future__ import annotations

import bisect
import importlib.resources
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from refpts_env.config import check_choice

# Node types that make a junction by themselves (control or right-of-way rules).
_CONTROL_NODE_TYPES = frozenset(
    {
        "traffic_light",
        "traffic_light_unregulated",
        "traffic_light_right_on_red",
        "allway_stop",
        "priority_stop",
        "right_before_left",
        "left_before_right",
        "zipper",
    }
)


def networks_dir() -> Path:
    """Folder holding the shipped SUMO networks (one sub-folder per network)."""
    return Path(str(importlib.resources.files("refpts_scenarios"))) / "networks"


def available_networks() -> tuple[str, ...]:
    """Names of the shipped networks."""
    root = networks_dir()
    if not root.is_dir():
        return ()
    return tuple(sorted(p.name for p in root.iterdir() if (p / f"{p.name}.net.xml").is_file()))


@dataclass(frozen=True, eq=False)
class LaneInfo:
    """Static facts of one lane (internal junction lanes included).

    Attributes:
        num_lanes: lanes of its edge.
        width: lane width, metres.
        speed: lane speed limit, m/s.
        length: SUMO's lane length (the unit of lane positions), metres.
        junction: the lane ends at (or lies inside) a real junction.
        internal: an internal (junction) lane.
        shape: (K, 2) centre line.
        cum: (K,) cumulative length along ``shape``.
        cum_list: ``cum`` as Python floats (for :func:`bisect.bisect_right`, which is ``np.searchsorted``'s
            ``side="right"`` without the per-call numpy overhead).
        seg_heading: (K - 1) ``math.atan2(dy, dx)`` of each segment of ``shape``, computed once.
    """

    num_lanes: int
    width: float
    speed: float
    length: float
    junction: bool
    internal: bool
    shape: np.ndarray
    cum: np.ndarray
    cum_list: list[float] = field(init=False, repr=False)
    seg_heading: tuple[float, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # lane_heading runs per agent and frame: its lookups are done in Python floats, prepared here.
        d = self.shape[1:] - self.shape[:-1]
        object.__setattr__(self, "cum_list", [float(c) for c in self.cum])
        object.__setattr__(self, "seg_heading", tuple(math.atan2(dy, dx) for dx, dy in d.tolist()))


@dataclass(frozen=True, eq=False)
class Network:
    """One shipped network as the backend needs it.

    Attributes:
        name: folder name under :func:`networks_dir`.
        net_file: the ``.net.xml``.
        rou_file: the ``.rou.xml`` with its routes and vTypes.
        routes: route id -> edge ids.
        vtype_vmax: vType id -> maximum speed, m/s.
        lanes: lane id -> :class:`LaneInfo`.
        edge_len: edge id -> length, metres (non-internal edges).
        edge_lanes: edge id -> lane count (non-internal edges).
    """

    name: str
    net_file: Path
    rou_file: Path
    routes: dict[str, tuple[str, ...]]
    vtype_vmax: dict[str, float]
    lanes: dict[str, LaneInfo]
    edge_len: dict[str, float]
    edge_lanes: dict[str, int]


def load_network(name: str) -> Network:
    """Read network ``name`` (routes, vTypes and the lane table of its ``.net.xml``).

    Raises:
        ConfigError: ``name`` is not a shipped network (the message names ``backend.sumo.network``).
    """
    check_choice("backend.sumo.network", name, available_networks())
    folder = networks_dir() / name
    net_file = folder / f"{name}.net.xml"
    rou_file = folder / f"{name}.rou.xml"
    lanes, edge_len, edge_lanes = _load_lanes(net_file)
    return Network(
        name=name,
        net_file=net_file,
        rou_file=rou_file,
        routes=_read_routes(rou_file),
        vtype_vmax=_read_vtype_vmax(rou_file),
        lanes=lanes,
        edge_len=edge_len,
        edge_lanes=edge_lanes,
    )


def lane_heading(info: LaneInfo, lane_pos: float) -> float:
    """Direction (CCW from +x) of a lane's centre line at ``lane_pos`` metres along it."""
    cum = info.cum_list
    total = cum[-1]
    if total <= 0.0:
        return 0.0
    s = lane_pos * total / info.length if info.length > 0.0 else 0.0
    # The segment np.clip(np.searchsorted(cum, s, side="right") - 1, 0, K - 2) (a NaN ``s`` sorts last in both).
    k = min(max(bisect.bisect_right(cum, s) - 1, 0), len(cum) - 2)
    return info.seg_heading[k]


def _read_routes(path: Path) -> dict[str, tuple[str, ...]]:
    root = ET.parse(path).getroot()
    return {r.get("id", ""): tuple((r.get("edges") or "").split()) for r in root.iter("route")}


def _read_vtype_vmax(path: Path) -> dict[str, float]:
    root = ET.parse(path).getroot()
    return {t.get("id", ""): float(t.get("maxSpeed", "55.55")) for t in root.iter("vType")}


def _node_of_internal(lane_id: str) -> str:
    return lane_id[1:].rsplit("_", 2)[0]


def _real_junctions(net: Any) -> dict[str, bool]:
    """Per node: does it make a junction (several ways in or out, control rules, or a lane merge)?"""
    real_junction: dict[str, bool] = {}
    for node in net.getNodes():
        t = node.getType()
        n_in, n_out = len(node.getIncoming()), len(node.getOutgoing())
        targets: list[str] = []
        for e in node.getIncoming():
            for ln in e.getLanes():
                targets += [c.getToLane().getID() for c in ln.getOutgoing()]
        lane_merge = len(targets) != len(set(targets))  # two lanes feed one: a conflict (lane drop)
        real_junction[node.getID()] = t != "dead_end" and (
            n_in >= 2 or n_out >= 2 or t in _CONTROL_NODE_TYPES or lane_merge
        )
    return real_junction


def _load_lanes(net_path: Path) -> tuple[dict[str, LaneInfo], dict[str, float], dict[str, int]]:
    """Static lane table from the .net.xml: per lane info, edge lengths, edge lane counts."""
    import sumolib  # (only needed here)

    net = sumolib.net.readNet(str(net_path), withInternal=True)
    real_junction = _real_junctions(net)
    lanes: dict[str, LaneInfo] = {}
    edge_len: dict[str, float] = {}
    edge_lanes: dict[str, int] = {}
    for edge in net.getEdges(withInternal=True):
        internal = edge.getFunction() == "internal"
        if not internal:
            edge_len[edge.getID()] = float(edge.getLength())
            edge_lanes[edge.getID()] = edge.getLaneNumber()
        for ln in edge.getLanes():
            lid = ln.getID()
            node = _node_of_internal(lid) if internal else edge.getToNode().getID()
            shape = np.asarray(ln.getShape(), dtype=np.float64)[:, :2]
            seg = np.hypot(*np.diff(shape, axis=0).T)
            lanes[lid] = LaneInfo(
                num_lanes=edge.getLaneNumber(),
                width=float(ln.getWidth()),
                speed=float(ln.getSpeed()),
                length=float(ln.getLength()),
                junction=real_junction.get(node, False),
                internal=internal,
                shape=shape,
                cum=np.concatenate([[0.0], np.cumsum(seg)]),
            )
    return lanes, edge_len, edge_lanes
