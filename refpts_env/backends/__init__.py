"""Traffic backends behind one protocol, chosen by name through the one registry, :data:`BACKENDS`.

Each entry carries the backend's config type (importable without its simulator) and a factory
that imports the simulator only when called, so importing this package stays cheap.
:data:`BACKEND_NAMES` is the list every other module validates backend names against.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Protocol

from refpts_env.agent_spec import AgentSpec
from refpts_env.backends.base import AgentControl, Backend, BackendError
from refpts_env.backends.highway.config import HighwayEnvConfig
from refpts_env.backends.sumo.config import SumoConfig


class BackendChoice(Protocol):
    """What :func:`make_backend` needs of a ``[backend]`` table: ``kind`` and one attribute per backend name."""

    kind: str


#: ``factory(config, agents, sim_dt)`` of a backend.
BackendFactory = Callable[[Any, tuple[AgentSpec, ...], float], Backend]


@dataclass(frozen=True)
class BackendEntry:
    """One registered backend.

    Attributes:
        name: its ``BackendSpec.kind``; also the ``BackendSpec`` field (and TOML table
            ``[backend.<name>]``) that holds its config.
        config_type: its frozen config dataclass (importing it does not import the simulator).
        factory: ``factory(config, agents, sim_dt)`` builds the backend (imports the simulator).
    """

    name: str
    config_type: type
    factory: BackendFactory


def _make_sumo(cfg: SumoConfig, agents: tuple[AgentSpec, ...], sim_dt: float) -> Backend:
    from refpts_env.backends.sumo.backend import SumoBackend

    return SumoBackend(cfg, agents, sim_dt)


def _make_highway(cfg: HighwayEnvConfig, agents: tuple[AgentSpec, ...], sim_dt: float) -> Backend:
    from refpts_env.backends.highway.backend import HighwayEnvBackend

    return HighwayEnvBackend(cfg, agents, sim_dt)


#: The registered backends by name (read-only).
BACKENDS: MappingProxyType[str, BackendEntry] = MappingProxyType(
    {
        "sumo": BackendEntry("sumo", SumoConfig, _make_sumo),
        "highway_env": BackendEntry("highway_env", HighwayEnvConfig, _make_highway),
    }
)
#: Names of the registered backends, in registry order: ``("sumo", "highway_env")``.
BACKEND_NAMES: tuple[str, ...] = tuple(BACKENDS)


def make_backend(spec: BackendChoice, agents: tuple[AgentSpec, ...], sim_dt: float) -> Backend:
    """Instantiate the backend ``spec.kind`` for these agents.

    Args:
        spec: the scenario's backend table (``refpts_env.scenario.BackendSpec``: ``kind`` and one
            config attribute per backend name).
        agents: the connected agents; each is specialised with ``for_backend(spec.kind)``.
        sim_dt: simulation step, seconds.

    Raises:
        BackendError: unknown ``spec.kind``, or ``spec`` lacks that backend's config.
    """
    entry = BACKENDS.get(spec.kind)
    if entry is None:
        raise BackendError(f"unknown backend {spec.kind!r}; known: {', '.join(BACKEND_NAMES)}")
    cfg = getattr(spec, entry.name, None)
    if not isinstance(cfg, entry.config_type):
        raise BackendError(
            f"backend {entry.name!r} needs a {entry.config_type.__name__} in backend.{entry.name}, "
            f"got {type(cfg).__name__}"
        )
    return entry.factory(cfg, tuple(a.for_backend(spec.kind) for a in agents), sim_dt)


__all__ = [
    "BACKENDS",
    "BACKEND_NAMES",
    "AgentControl",
    "Backend",
    "BackendChoice",
    "BackendEntry",
    "BackendError",
    "BackendFactory",
    "make_backend",
]
