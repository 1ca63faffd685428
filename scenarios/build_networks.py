"""Regenerate the SUMO networks of the shipped scenarios.

Run as ``python scenarios/build_networks.py``. For every network it writes plain
``<name>.nod.xml`` / ``<name>.edg.xml`` / ``<name>.con.xml`` inputs, runs
``netconvert`` on them (coordinates kept as given, so occluder polygons in the
scenario files use the same world frame) and writes ``<name>.rou.xml`` with the
vehicle types ``car``, ``truck``, ``bus`` and the named routes. Background flows
are not in these files: :class:`refpts_env.backends.sumo.SumoConfig` describes
them and the backend writes them per episode. The output is deterministic (the
date stamp netconvert puts in its header comment is stripped).
"""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

NETWORKS_DIR = Path(__file__).resolve().parent / "networks"

#: Vehicle types shared by all networks: (id, attributes). Sizes follow typical
#: European vehicles; emergencyDecel is what commanded braking may use.
VTYPES: tuple[tuple[str, dict[str, str]], ...] = (
    (
        "car",
        {
            "vClass": "passenger",
            "length": "4.60",
            "width": "1.90",
            "height": "1.60",
            "minGap": "2.50",
            "accel": "2.60",
            "decel": "4.50",
            "emergencyDecel": "9.00",
            "sigma": "0.50",
            "maxSpeed": "50.00",
            "speedFactor": "normc(1.00,0.10,0.20,2.00)",
        },
    ),
    (
        "truck",
        {
            "vClass": "truck",
            "length": "12.00",
            "width": "2.55",
            "height": "3.80",
            "minGap": "3.00",
            "accel": "1.30",
            "decel": "4.00",
            "emergencyDecel": "7.00",
            "sigma": "0.50",
            "maxSpeed": "25.00",
            "speedFactor": "normc(1.00,0.05,0.20,2.00)",
        },
    ),
    (
        "bus",
        {
            "vClass": "bus",
            "length": "12.00",
            "width": "2.55",
            "height": "3.20",
            "minGap": "3.00",
            "accel": "1.20",
            "decel": "4.00",
            "emergencyDecel": "7.00",
            "sigma": "0.50",
            "maxSpeed": "27.00",
            "speedFactor": "normc(1.00,0.05,0.20,2.00)",
        },
    ),
)


@dataclass(frozen=True)
class NetSpec:
    """Plain description of one network (netconvert inputs and routes)."""

    name: str
    nodes: tuple[tuple[str, float, float, str], ...]  # id, x, y, type
    edges: tuple[dict[str, str], ...]
    connections: tuple[tuple[str, str, int, int], ...] = ()  # from, to, fromLane, toLane
    routes: tuple[tuple[str, str], ...] = ()  # id, space-separated edges
    lane_width: float = 3.5
    extra_args: tuple[str, ...] = field(default=())


def _edge(eid: str, frm: str, to: str, lanes: int, speed: float, **kw: str) -> dict[str, str]:
    d = {"id": eid, "from": frm, "to": to, "numLanes": str(lanes), "speed": f"{speed:.2f}"}
    d.update(kw)
    return d


def highway() -> NetSpec:
    """4-lane straight motorway, 2.5 km, 120 km/h."""
    return NetSpec(
        name="highway",
        nodes=(("h0", 0.0, 0.0, "priority"), ("h1", 2500.0, 0.0, "priority")),
        edges=(_edge("hw", "h0", "h1", 4, 33.33),),
        routes=(("main", "hw"),),
    )


def merge() -> NetSpec:
    """3-lane motorway with a single-lane on-ramp joining via a 250 m acceleration lane.

    Main road runs east along y in [-10.5, 0]; the ramp comes in from the south-west
    and becomes lane 0 of ``m_acc`` (y in [-14, -10.5]), which ends at node ``ma``.
    """
    return NetSpec(
        name="merge",
        nodes=(
            ("m0", 0.0, 0.0, "priority"),
            ("mj", 700.0, 0.0, "priority"),
            ("ma", 950.0, 0.0, "priority"),
            ("m1", 1800.0, 0.0, "priority"),
            ("r0", 250.0, -160.0, "priority"),
        ),
        edges=(
            _edge("m_in", "m0", "mj", 3, 33.33, priority="3"),
            _edge("m_acc", "mj", "ma", 4, 33.33, priority="3"),
            _edge("m_out", "ma", "m1", 3, 33.33, priority="3"),
            _edge(
                "ramp",
                "r0",
                "mj",
                1,
                22.22,
                priority="1",
                shape="250.00,-160.00 520.00,-40.00 640.00,-14.50 700.00,-10.50",
            ),
        ),
        connections=(
            ("ramp", "m_acc", 0, 0),
            ("m_in", "m_acc", 0, 1),
            ("m_in", "m_acc", 1, 2),
            ("m_in", "m_acc", 2, 3),
            ("m_acc", "m_out", 0, 0),
            ("m_acc", "m_out", 1, 0),
            ("m_acc", "m_out", 2, 1),
            ("m_acc", "m_out", 3, 2),
        ),
        routes=(("main", "m_in m_acc m_out"), ("ramp", "ramp m_acc m_out")),
    )


def intersection() -> NetSpec:
    """Urban four-way priority crossing, 2 lanes each way, 50 km/h.

    The east-west road has priority; the north-south road must yield. Approach
    edges are ``<arm>_in`` (towards the centre), exits ``<arm>_out``; routes are
    named ``<from>2<to>`` (e.g. ``s2n`` goes straight from the south arm north).
    """
    arms = {"n": (0.0, 250.0), "s": (0.0, -250.0), "e": (250.0, 0.0), "w": (-250.0, 0.0)}
    nodes = [("c", 0.0, 0.0, "priority")] + [(a, x, y, "priority") for a, (x, y) in arms.items()]
    edges = []
    for a in arms:
        prio = "3" if a in "ew" else "1"
        edges.append(_edge(f"{a}_in", a, "c", 2, 13.89, priority=prio))
        edges.append(_edge(f"{a}_out", "c", a, 2, 13.89, priority=prio))
    routes = tuple((f"{a}2{b}", f"{a}_in {b}_out") for a in arms for b in arms if a != b)
    return NetSpec(name="intersection", nodes=tuple(nodes), edges=tuple(edges), routes=routes, lane_width=3.2)


def occluded_stop() -> NetSpec:
    """3-lane straight road, 1.5 km, 100 km/h (trucks at their 85-90 km/h limiter, cars faster)."""
    return NetSpec(
        name="occluded_stop",
        nodes=(("o0", 0.0, 0.0, "priority"), ("o1", 1500.0, 0.0, "priority")),
        edges=(_edge("road", "o0", "o1", 3, 27.78),),
        routes=(("main", "road"),),
    )


ALL: tuple[NetSpec, ...] = (highway(), merge(), intersection(), occluded_stop())


def _attrs(d: dict[str, str]) -> str:
    return " ".join(f'{k}="{v}"' for k, v in d.items())


def _netconvert() -> str:
    import sumo  # (the eclipse-sumo wheel; sets SUMO_HOME)

    return str(Path(sumo.SUMO_HOME) / "bin" / "netconvert")


def write_network(spec: NetSpec, root: Path = NETWORKS_DIR) -> Path:
    """Write the plain inputs, run netconvert and write the routes of ``spec``; returns its folder."""
    out = root / spec.name
    out.mkdir(parents=True, exist_ok=True)
    nod = out / f"{spec.name}.nod.xml"
    edg = out / f"{spec.name}.edg.xml"
    con = out / f"{spec.name}.con.xml"
    nod.write_text(
        "<nodes>\n"
        + "".join(f'    <node id="{i}" x="{x:.2f}" y="{y:.2f}" type="{t}"/>\n' for i, x, y, t in spec.nodes)
        + "</nodes>\n"
    )
    edg.write_text("<edges>\n" + "".join(f"    <edge {_attrs(e)}/>\n" for e in spec.edges) + "</edges>\n")
    con.write_text(
        "<connections>\n"
        + "".join(
            f'    <connection from="{f}" to="{t}" fromLane="{fl}" toLane="{tl}"/>\n'
            for f, t, fl, tl in spec.connections
        )
        + "</connections>\n"
    )
    net = out / f"{spec.name}.net.xml"
    cmd = [
        _netconvert(),
        "--node-files",
        str(nod),
        "--edge-files",
        str(edg),
        "--connection-files",
        str(con),
        "--output-file",
        str(net),
        "--offset.disable-normalization",
        "true",
        "--no-turnarounds",
        "true",
        "--default.lanewidth",
        f"{spec.lane_width:.2f}",
        "--junctions.corner-detail",
        "5",
        "--tls.guess",
        "false",
        "--no-warnings",
        "true",
        *spec.extra_args,
    ]
    subprocess.run(cmd, check=True, capture_output=True, cwd=out)
    # netconvert writes a date stamp and absolute input paths into a header comment: drop it.
    text = re.sub(r"<!--.*?-->\s*", "", net.read_text(), count=1, flags=re.S)
    net.write_text(text)
    rou = out / f"{spec.name}.rou.xml"
    rou.write_text(
        "<routes>\n"
        + "".join(f'    <vType id="{i}" {_attrs(a)}/>\n' for i, a in VTYPES)
        + "".join(f'    <route id="{i}" edges="{e}"/>\n' for i, e in spec.routes)
        + "</routes>\n"
    )
    return out


def main() -> int:
    """Regenerate every network; prints the folders written."""
    for spec in ALL:
        print(write_network(spec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
