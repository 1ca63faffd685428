"""What enters the SUMO simulation: spawn points on routes and the per-episode route file.

The route file holds the seeded background flows (Poisson arrivals and a prefill), the
route tails the spawns need (``"<route>@<k>"`` = the route from its ``k``-th edge on) and
one ``<vehicle>`` per agent and scripted vehicle, departing at the end of the warm-up.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from refpts_env.backends.sumo.config import SumoConfig
from refpts_env.backends.sumo.network import Network
from refpts_env.config import ConfigError


@dataclass(frozen=True, eq=False)
class Spawn:
    """Where and how one agent or scripted vehicle enters.

    Attributes:
        sid: SUMO vehicle id.
        vtype: SUMO vType id.
        route_id: route id, possibly a route tail ``"<route>@<k>"``.
        edge: the edge it enters on.
        lane: lane index on that edge, 0 = rightmost.
        pos: front-bumper position along the edge, metres.
        speed: departure speed, m/s.
    """

    sid: str
    vtype: str
    route_id: str
    edge: str
    lane: int
    pos: float
    speed: float


def make_spawn(net: Network, sid: str, vtype: str, route: str, lane: int, pos: float, speed: float, who: str) -> Spawn:
    """The spawn ``pos`` metres along ``route`` (resolved to its edge), checked against the network.

    Raises:
        ConfigError: unknown route or vType, too fast for the vType, beyond the route, or no such lane;
            the message starts with ``who``.
    """
    if route not in net.routes:
        raise ConfigError(f"{who}: spawn.route {route!r} is not a route of {net.name}: {sorted(net.routes)}")
    vmax = net.vtype_vmax.get(vtype)
    if vmax is None:
        raise ConfigError(f"{who}: vtype {vtype!r} is not defined by {net.name}: {sorted(net.vtype_vmax)}")
    if speed > vmax:
        raise ConfigError(f"{who}: spawn speed must be in [0, {vmax:g}] for vtype {vtype!r}, got {speed:g}")
    edges = net.routes[route]
    start = 0.0
    for k, e in enumerate(edges):
        length = net.edge_len[e]
        if pos < start + length or k == len(edges) - 1:
            off = pos - start
            if off > length:
                raise ConfigError(f"{who}: spawn.position_m {pos} is beyond route {route!r} ({start + length:.1f} m)")
            nl = net.edge_lanes[e]
            if lane >= nl:
                raise ConfigError(f"{who}: spawn.lane must be in [0, {nl - 1}] on edge {e!r}, got {lane}")
            return Spawn(sid, vtype, route if k == 0 else f"{route}@{k}", e, lane, off, speed)
        start += length
    raise ConfigError(f"{who}: route {route!r} has no edges")  # pragma: no cover


def check_flow_routes(cfg: SumoConfig, net: Network) -> None:
    """Raise :class:`ConfigError` if a flow names a route the network lacks."""
    for f in cfg.flows:
        if f.route not in net.routes:
            raise ConfigError(f"flows.route {f.route!r} is not a route of {cfg.network}: {sorted(net.routes)}")


def flows_xml(cfg: SumoConfig, net: Network, spawns: Sequence[Spawn], sim_dt: float) -> str:
    """The episode's route file: background flows, route tails and the spawned vehicles."""
    p_truck, p_bus = cfg.truck_fraction, cfg.bus_fraction
    probs = [("car", 1.0 - p_truck - p_bus), ("truck", p_truck), ("bus", p_bus)]
    probs = [(t, p) for t, p in probs if p > 0.0]
    lines = [
        "<routes>",
        f'    <vTypeDistribution id="bg" vTypes="{" ".join(t for t, _ in probs)}" '
        f'probabilities="{" ".join(f"{p:.6f}" for _, p in probs)}"/>',
    ]
    for rid, edges in net.routes.items():
        for k in range(1, len(edges)):
            lines.append(f'    <route id="{rid}@{k}" edges="{" ".join(edges[k:])}"/>')
    for i, f in enumerate(cfg.flows):
        # traffic_scale is applied here, not with SUMO's --scale, which would also thin out the agents.
        if f.veh_per_hour * cfg.traffic_scale > 0.0:
            rate = f.veh_per_hour * cfg.traffic_scale / 3600.0
            lines.append(
                f'    <flow id="bg{i}_{f.route}" route="{f.route}" type="bg" begin="0" end="1000000" '
                f'period="exp({rate:.9f})" departLane="{f.depart_lane}" departSpeed="{f.depart_speed}"/>'
            )
        if f.prefill_per_km > 0.0:
            for k, e in enumerate(net.routes[f.route]):
                n = round(f.prefill_per_km * cfg.traffic_scale * net.edge_len[e] / 1000.0)
                if n > 0:
                    rid = f.route if k == 0 else f"{f.route}@{k}"
                    lines.append(
                        f'    <flow id="pre{i}_{k}_{f.route}" route="{rid}" type="bg" begin="0" end="1" '
                        f'number="{n}" departPos="random_free" departLane="random" departSpeed="desired"/>'
                    )
    # Agents and scripted vehicles enter at the end of the warm-up without insertion checks
    # (their spot has been cleared one step before; a commanded start must not be delayed).
    depart = round(cfg.warmup_s / sim_dt) * sim_dt
    for sp in spawns:
        lines.append(
            f'    <vehicle id="{sp.sid}" type="{sp.vtype}" route="{sp.route_id}" depart="{depart:.3f}" '
            f'departLane="{sp.lane}" departPos="{sp.pos:.3f}" departSpeed="{sp.speed:.3f}" speedFactor="1" '
            'insertionChecks="none"/>'
        )
    lines.append("</routes>")
    return "\n".join(lines) + "\n"
