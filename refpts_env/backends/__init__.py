"""Traffic backends behind one protocol, chosen by name through a registry."""

from __future__ import annotations

from collections.abc import Callable
from types import MappingProxyType
from typing import TYPE_CHECKING

from refpts_env.agent_spec import AgentSpec
from refpts_env.backends.base import AgentControl, Backend, BackendError

if TYPE_CHECKING:
    from refpts_env.scenario import BackendSpec


def _make_sumo(spec: BackendSpec, agents: tuple[AgentSpec, ...], sim_dt: float) -> Backend:
    from refpts_env.backends.sumo import SumoBackend

    assert spec.sumo is not None
    return SumoBackend(spec.sumo, agents, sim_dt)


def _make_highway(spec: BackendSpec, agents: tuple[AgentSpec, ...], sim_dt: float) -> Backend:
    from refpts_env.backends.highway import HighwayEnvBackend

    assert spec.highway_env is not None
    return HighwayEnvBackend(spec.highway_env, agents, sim_dt)


#: Backend factories by ``BackendSpec.kind`` (imported lazily: each pulls in its simulator).
BACKENDS: MappingProxyType[str, Callable[[BackendSpec, tuple[AgentSpec, ...], float], Backend]] = MappingProxyType(
    {"sumo": _make_sumo, "highway_env": _make_highway}
)


def make_backend(spec: BackendSpec, agents: tuple[AgentSpec, ...], sim_dt: float) -> Backend:
    """Instantiate the backend ``spec.kind`` for these agents."""
    try:
        factory = BACKENDS[spec.kind]
    except KeyError:
        raise BackendError(f"unknown backend {spec.kind!r}; known: {', '.join(BACKENDS)}") from None
    return factory(spec, tuple(a.for_backend(spec.kind) for a in agents), sim_dt)


__all__ = ["BACKENDS", "AgentControl", "Backend", "BackendError", "make_backend"]
