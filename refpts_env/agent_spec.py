"""Connected-agent specifications shared by scenarios and backends."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from refpts_env.config import ConfigError, check_choice, check_range

#: Agent roles (``agents.role``): see :class:`AgentSpec`.
ROLES: tuple[str, ...] = ("ego", "sender", "send_only")


@dataclass(frozen=True)
class SpawnSpec:
    """Where a connected agent starts.

    Attributes:
        route: backend route name (SUMO: a route id of the scenario's network; highway-env
            intersection: an approach name such as ``"south"``; ignored on straight highways).
        lane: lane index at departure, 0 = rightmost.
        position_m: distance along the route (SUMO) or along the road (highway-env), metres.
        speed: initial speed, m/s.
    """

    route: str = ""
    lane: int = 0
    position_m: float = 0.0
    speed: float = 20.0

    def __post_init__(self) -> None:
        check_range("spawn.lane", self.lane, 0, 16)
        check_range("spawn.position_m", self.position_m, 0.0, 1e5)
        check_range("spawn.speed", self.speed, 0.0, 70.0)


@dataclass(frozen=True)
class AgentSpec:
    """One connected vehicle.

    Attributes:
        name: PettingZoo agent name.
        role: ``"ego"`` agents are evaluated (tracking, planning metrics); ``"sender"``
            agents drive and share but are not evaluated; ``"send_only"`` agents drive,
            perceive and share exactly as senders do, but receive, decode, fuse and track
            nothing (the pipeline builds no receiver, fusion or tracker for them): their
            messages reach the others bit for bit as a sender's would, at a sender's cost
            less the receiving side. A send-only agent is still a PettingZoo agent (action,
            reward, infos with complete comm counters); its observation is its own state
            with an empty object table, so it is driven by a ground-truth policy such as
            ``"oracle"`` (as the closed-loop studies drive their senders).
        detector: name of the detector profile (see ``refpts_env.perception``).
        vtype: vehicle type: ``"car"`` or ``"truck"``.
        spawn: start state.
        spawn_by_backend: start states that replace ``spawn`` on one backend, keyed by
            backend kind (route names and road coordinates differ between simulators; the
            scenario checks the names against the backend registry).
    """

    name: str
    role: Literal["ego", "sender", "send_only"] = "sender"
    detector: str = "perfect"
    vtype: Literal["car", "truck"] = "car"
    spawn: SpawnSpec = SpawnSpec()
    spawn_by_backend: dict[str, SpawnSpec] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ConfigError(f"agents.name must be a non-empty identifier, got {self.name!r}")
        # build() checks the Literal for TOML and overrides; direct construction is checked here.
        check_choice(f"agents.{self.name}.role", self.role, ROLES)
        check_choice(f"agents.{self.name}.vtype", self.vtype, ("car", "truck"))
        # backend names are checked against the registry by ScenarioConfig (cross-config)

    @property
    def receives(self) -> bool:
        """Whether the agent receives, fuses and tracks (every role but ``"send_only"``)."""
        return self.role != "send_only"

    def for_backend(self, kind: str) -> AgentSpec:
        """This agent with the spawn of backend ``kind`` in ``spawn``."""
        if kind not in self.spawn_by_backend:
            return self
        return replace(self, spawn=self.spawn_by_backend[kind], spawn_by_backend={})
